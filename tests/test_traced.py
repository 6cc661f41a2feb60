"""osvp_jax.traced: jax.jit whose traced programs persist (jax.export). An exported program gives
the results of jax.jit bit for bit, a new process reads it instead of tracing, and a call that
cannot be keyed stably runs through plain jax.jit."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kinematics.model import load_panda
from osvp_jax import traced
from osvp_jax.pipeline.blend import surface_sdf
from osvp_jax.replan import optimizer

ROOT = Path(__file__).resolve().parent.parent


def _case(n_poses: int = 6):
    """A joint path (n_poses, 7) [rad], a point-cloud SDF (a pytree Partial) and the Panda."""
    robot = load_panda()
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.uniform(robot.lower, robot.upper, (n_poses, robot.n_dof)), jnp.float32)
    pts = rng.normal(size=(64, 3))
    pts = 0.05 * pts / np.linalg.norm(pts, axis=1, keepdims=True) + np.array([0.5, 0.0, 0.2])
    return q, surface_sdf(pts, (pts - [0.5, 0.0, 0.2]) / 0.05), robot


@pytest.fixture
def store(tmp_path, monkeypatch):
    """An empty trace store in tmp_path, and no program in memory."""
    monkeypatch.setattr(traced, "_folder", lambda: tmp_path)
    monkeypatch.setattr(traced, "_PROGRAMS", {})
    return tmp_path


def _bytes(tree) -> list[bytes]:
    return [np.asarray(x).tobytes() for x in jax.tree.leaves(tree)]


def test_an_exported_program_gives_jax_jits_results_and_is_kept_per_shape(store):
    f = traced.jit(optimizer.path_errors)
    q, sdf, robot = _case()
    before = traced.STATS["exported"]
    got = f(q, sdf, robot, 0.25)
    assert _bytes(got) == _bytes(jax.jit(optimizer.path_errors)(q, sdf, robot, 0.25))
    assert traced.STATS["exported"] == before + 1 and len(list(store.glob("path_errors-*.bin"))) == 1
    f(q + 0.01, sdf, robot, 0.3)  # new values, one program
    assert f._cache_size() == 1 and traced.STATS["exported"] == before + 1
    q9, _, _ = _case(9)
    f(q9, sdf, robot, 0.25)  # a new shape: a second program
    assert f._cache_size() == 2 and len(list(store.glob("path_errors-*.bin"))) == 2


def test_a_new_process_reads_the_program_and_gets_the_same_bits(tmp_path):
    """Two processes with the cache in one folder: the first exports path_errors, the second loads
    it without exporting and returns the same bytes."""
    script = (
        "import json, sys, numpy as np\n"
        "from osvp_jax import compile_cache, traced\n"
        f"compile_cache.enable({str(tmp_path / 'cache')!r})\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from tests.test_traced import _case\n"
        "from osvp_jax.replan import optimizer\n"
        "out = [np.asarray(e).tolist() for e in optimizer.path_errors_jit(*_case(), 0.25)]\n"
        "print(json.dumps({'stats': dict(traced.STATS), 'out': out}))\n"
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    runs = []
    for _ in range(2):
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    first, second = runs
    assert first["stats"].get("exported", 0) >= 1 and first["stats"].get("loaded", 0) == 0
    assert second["stats"].get("exported", 0) == 0 and second["stats"].get("loaded", 0) >= 1
    assert second["out"] == first["out"]
    assert list((tmp_path / "cache" / traced.SUBFOLDER).glob("path_errors-*.bin"))


def _apply(x, fn):
    return fn(x)


def test_a_closure_as_static_argument_runs_through_plain_jit(store):
    f = traced.jit(_apply, static_argnames="fn")
    scale = 3.0
    before = traced.STATS["unkeyed"]
    np.testing.assert_array_equal(np.asarray(f(jnp.ones(3), fn=lambda x: x * scale)), [3.0, 3.0, 3.0])
    assert traced.STATS["unkeyed"] == before + 1 and not list(store.iterdir())
    assert traced.stable_key(lambda x: x) is None and traced.stable_key(np.sin) is not None  # a ufunc's repr
    assert traced.stable_key(_apply) == f"{__name__}._apply"  # a module-level function: its name
    assert traced.stable_key(traced.named(object(), "mine")) == "mine"


def test_an_unreadable_file_is_exported_again(store):
    q, sdf, robot = _case()
    traced.jit(optimizer.path_errors)(q, sdf, robot, 0.25)
    (path,) = store.glob("path_errors-*.bin")
    path.write_bytes(b"not a program")
    traced._PROGRAMS.clear()  # as in a new process
    before = traced.STATS["exported"]
    with pytest.warns(UserWarning, match="unreadable"):
        got = traced.jit(optimizer.path_errors)(q, sdf, robot, 0.25)
    assert traced.STATS["exported"] == before + 1 and path.read_bytes() != b"not a program"
    assert _bytes(got) == _bytes(jax.jit(optimizer.path_errors)(q, sdf, robot, 0.25))
