"""The persistent compilation cache (osvp_jax.compile_cache): where it lives, that a run reading it
gives bit-identical results to one compiling afresh, and the compile counter."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from osvp_jax import compile_cache

REPO = Path(__file__).resolve().parents[1]

# A small case of the pipeline's own compiled code: 30 replanner steps on the analytic sphere, from an
# arc of 20 waypoints with the standoff 3 cm off and the camera tilted 20 degrees.
CHILD = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, sys.argv[3])
    from osvp_jax import compile_cache
    compile_cache.enable(sys.argv[1])
    import numpy as np
    import kinematics
    from osvp_jax import replan
    from osvp_jax.replan import analytic_sdf
    from replan_paths import SPHERE_CENTER, SPHERE_RADIUS, arc_poses, ik_path

    robot = kinematics.load_panda()
    sdf = analytic_sdf.sphere(SPHERE_CENTER, SPHERE_RADIUS)
    rp = replan.make_replanner(replan.ReplanConfig(window=20, stride=10, iters_per_window=10))
    with compile_cache.CompileLog() as log:
        state = rp.init(ik_path(robot, arc_poses(20, standoff=0.28, tilt_deg=20.0)), sdf, robot)
        for _ in range(30):
            state, _ = rp.step(state, sdf, robot, replan.ReplanParams())
        q = np.asarray(state.q)
    np.save(sys.argv[2], q)
    print(log.compiles, log.cache_hits)
    """
)


def _child(tmp_path: Path, cache: str, name: str) -> tuple[np.ndarray, int, int]:
    out = tmp_path / f"{name}.npy"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    run = subprocess.run([sys.executable, "-c", CHILD, cache, str(out), str(REPO / "tests")], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    compiles, hits = map(int, run.stdout.split()[-2:])
    return np.load(out), compiles, hits


def test_cached_run_is_bit_identical_to_an_uncached_one(tmp_path):
    cache = tmp_path / "cache"
    # the first process finds the cache empty: it compiles everything, as without a cache, and writes it
    q_first, compiles_first, hits_first = _child(tmp_path, str(cache), "first")
    assert hits_first == 0 and any(cache.iterdir()), "the first run wrote nothing to the cache"
    q_cached, compiles_cached, hits_cached = _child(tmp_path, str(cache), "cached")
    # the second reads what the first compiled (compilations under MIN_COMPILE_S are not written)
    assert hits_cached >= 1 and compiles_cached == compiles_first
    assert q_cached.tobytes() == q_first.tobytes()


def test_resolve_the_folder(monkeypatch, tmp_path):
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.resolve() == tmp_path / "xdg" / "osvp-jax" / "jax"
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "mine"))
    assert compile_cache.resolve() == tmp_path / "mine"
    assert compile_cache.resolve(tmp_path / "arg") == tmp_path / "arg"  # the argument wins
    for off in ("off", "OFF", "none", "0"):
        monkeypatch.setenv(compile_cache.ENV, off)
        assert compile_cache.resolve() is None
    assert compile_cache.resolve("off") is None


def test_unusable_folder_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match=str(blocker / "sub")):
        compile_cache.enable(blocker / "sub")


def test_compile_log_counts_compilations_per_stage():
    x7, x9, x11 = jnp.ones(7), jnp.ones(9), jnp.ones(11)
    f = jax.jit(lambda x: jnp.cos(x) * 3.0 + 0.123456)
    with compile_cache.CompileLog() as log:
        log.stage = "a"
        f(x7).block_until_ready()
        f(x7).block_until_ready()  # same shape: no new compilation
        log.stage = "b"
        f(x9).block_until_ready()  # a new shape compiles again
    assert log.per_stage["a"]["compiles"] == 1 and log.per_stage["b"]["compiles"] == 1
    assert log.compiles == 2 and log.compile_s > 0
    f(x11).block_until_ready()  # after exit: not counted
    assert log.compiles == 2
