"""Tests of osvp_jax.replan.sharding: the batched replanner sharded over devices equals the
single-device batched replanner. The multi-device check runs tests/sharding_worker.py in a subprocess
with 4 CPU host devices (XLA_FLAGS must be set before jax is imported)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from sharding_worker import CENTER, CONFIG, RADIUS, params_for, paths

from osvp_jax import replan
from osvp_jax.replan import analytic_sdf, sharding

TESTS = Path(__file__).resolve().parent
# float32: rows are computed by the same code, but XLA vectorizes a local batch of 2 differently
# from one of 6, so results may differ in the last bits; 1e-6 rad is ~8 float32 ulps at |q| ~ 1.
Q_TOL = 1e-6


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharding") / "result.npz"
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS.parent), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    proc = subprocess.run(
        [sys.executable, str(TESTS / "sharding_worker.py"), str(out)], env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, f"sharding_worker.py failed:\n{proc.stderr[-4000:]}"
    return dict(np.load(out))


def test_sharded_run_equals_single_device_run_on_4_host_devices(four_devices):
    r = four_devices
    assert int(r["n_devices"]) == 4
    # B = 6 is padded to 8 rows, 2 per device, and the result stays split over the devices
    assert int(r["n_padded"]) == 8
    assert sorted(r["shard_devices"].tolist()) == [0, 1, 2, 3]
    assert r["shard_rows"].tolist() == [2, 2, 2, 2]
    assert r["out_spec"].tolist() == ["batch", "None", "None"]
    # the loop exchanges nothing between devices
    assert int(r["collectives"]) == 0
    # the padded rows never reach the results: 6 real paths, each equal to the single-device run
    assert r["q_sharded"].shape == r["q_ref"].shape == (6, 14, 7)
    assert np.abs(r["q_sharded"] - r["q0"]).max() > 0.05  # the steps moved the paths
    np.testing.assert_allclose(r["q_sharded"], r["q_ref"], rtol=0, atol=Q_TOL)
    np.testing.assert_array_equal(r["iteration"], np.full(6, 12))
    # step_sharded: the state after one more step, and a StepInfo of the 6 real paths
    np.testing.assert_allclose(r["q_step_sharded"], r["q_step_ref"], rtol=0, atol=Q_TOL)
    assert r["energy_sharded"].shape == (6,) and np.all(np.isfinite(r["energy_sharded"]))
    np.testing.assert_array_equal(r["info_start"], np.full(6, 4))  # window start of step 13 (stride 4, 3 iters)


def test_new_params_sdf_and_step_count_reuse_the_sharded_compilation(four_devices):
    r = four_devices
    assert int(r["cache_after"]) == int(r["cache_before"]) == 1
    assert np.abs(r["q_sharded2"] - r["q_sharded"]).max() > 1e-3  # the new params did change the result
    np.testing.assert_allclose(r["q_sharded2"], r["q_ref2"], rtol=0, atol=Q_TOL)


@pytest.fixture(scope="module")
def one_device(robot):
    """The worker's solver, SDF, params and paths, in this (one-device) process."""
    rp = replan.make_replanner(CONFIG)
    sdf = analytic_sdf.sphere(CENTER, RADIUS)
    params = params_for(0.25, 1.0)
    state = rp.init(paths(robot, 6), sdf, robot, params)
    return rp, sdf, params, state


def test_the_same_code_runs_on_one_device(robot, one_device, four_devices):
    rp, sdf, params, state = one_device
    np.testing.assert_array_equal(np.asarray(state.q), four_devices["q0"])
    mesh = sharding.batch_mesh(jax.devices()[:1])
    sharded = sharding.shard_state(state, mesh)
    assert sharded.n_real == sharded.n_padded == 6
    out = sharding.run_sharded(rp, sharded, sdf, robot, params, n_steps=12)
    assert out.state.q.sharding.mesh.devices.size == 1
    got = sharding.unshard(out)
    # equals the plain single-device run_batched of the same paths (run by the worker)
    np.testing.assert_allclose(np.asarray(got.q), four_devices["q_ref"], rtol=0, atol=Q_TOL)
    np.testing.assert_array_equal(np.asarray(got.iteration), np.full(6, 12))


def test_bad_input_gives_clear_errors(robot, one_device):
    rp, sdf, params, state = one_device
    mesh = sharding.batch_mesh(jax.devices()[:1])
    with pytest.raises(ValueError, match="at least one device"):
        sharding.batch_mesh([])
    with pytest.raises(ValueError, match="jax.Device"):
        sharding.batch_mesh(["gpu:0"])
    with pytest.raises(ValueError, match="axis 'batch'"):
        sharding.shard_state(state, jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("data",)))
    single = state._replace(q=state.q[0])
    with pytest.raises(ValueError, match=r"batched ReplanState .*\(B, N, n_dof\)"):
        sharding.shard_state(single, mesh)
    with pytest.raises(ValueError, match="shard_state"):
        sharding.run_sharded(rp, state, sdf, robot, params, 1)
    with pytest.raises(ValueError, match="already a ShardedState"):
        sharding.shard_state(sharding.shard_state(state, mesh), mesh)
    with pytest.raises(ValueError, match="leading axis"):
        sharding.shard_state(state._replace(iteration=state.iteration[:2]), mesh)
