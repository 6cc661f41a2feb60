"""Shared fixtures. Data under ../shared is optional: tests that need it skip with a message."""

from __future__ import annotations

import os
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
