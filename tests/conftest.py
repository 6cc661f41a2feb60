"""Shared fixtures. Data under ../shared is optional: tests that need it skip with a message."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

REPO = Path(__file__).resolve().parents[1]
# ../shared beside the checkout; OSVP_SHARED points elsewhere (e.g. at nothing, to check the skips).
SHARED = Path(os.environ.get("OSVP_SHARED", REPO.parent / "shared"))
# the CLI's persistent compilation cache stays off in tests (nothing written under ~/.cache);
# tests/test_compile_cache.py passes its own folders
os.environ.setdefault("OSVP_JAX_CACHE", "off")


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or pytest.skip naming what is missing."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent (../shared is not beside the checkout); skipping this check")
    return path


@pytest.fixture(scope="session")
def robot():
    import kinematics

    return kinematics.load_panda()


@pytest.fixture
def x64():
    """Run the test body with float64 enabled."""
    with jax.enable_x64(True):
        yield


def cli_run(out: Path, cache: Path, *extra: str) -> subprocess.CompletedProcess:
    """`osvp-jax run` on the analytic sphere at 64x48 into `out`, in a new process, with the
    compilation cache `cache` (fails the test if the run does)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    cmd = [
        sys.executable,
        "-m",
        "osvp_jax.cli",
        "run",
        "--object",
        "sphere",
        "--image",
        "64x48",
        "--out",
        str(out),
        "--quiet",
        "--compile-cache",
        str(cache),
        *extra,
    ]
    run = subprocess.run(cmd, cwd=out.parent, env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    return run


@pytest.fixture(scope="session")
def sphere_run(tmp_path_factory) -> tuple[Path, Path]:
    """One small finished run (all outputs: metrics, trajectory, meshes, plots, report.html) made by
    the CLI with an empty compilation cache it fills: (its folder, the cache folder). Shared by the
    determinism, report, replay and end-to-end tests."""
    root = tmp_path_factory.mktemp("sphere_run")
    cli_run(root / "run", root / "cache")
    return root / "run", root / "cache"


# Under pytest-xdist (the README's test command runs `-n auto --dist loadgroup`): each test module runs
# on one worker, so its module fixtures are built once, and the modules that share the session fixture
# `sphere_run` run on the same one; the README's examples need no fixture and spread over the workers.
# The longest groups start first (on the 2-core CPU the sphere_run group and the notebooks take 5-12 min
# each, every other module 2.5 min or less), so that the workers finish close together.
SHARE_SPHERE_RUN = ("test_compile_cache.py", "test_report_replay.py", "test_pipeline_e2e.py")
SPREAD = ("test_readme.py",)
LONGEST_FIRST = (*SHARE_SPHERE_RUN, "test_notebooks.py")


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.path.name
        if name not in SPREAD:
            item.add_marker(pytest.mark.xdist_group("sphere_run" if name in SHARE_SPHERE_RUN else name))
    rank = {name: i for i, name in enumerate(LONGEST_FIRST + SPREAD)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each module keeps its order
