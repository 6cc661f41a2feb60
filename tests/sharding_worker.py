"""Run by tests/test_sharding.py in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4
(the flag must be set before jax is imported): the replanner run sharded over 4 CPU host devices and
on one device, results written to the .npz given as argv[1] for the test to compare.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharding_worker.py OUT.npz
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

import kinematics
from osvp_jax import replan
from osvp_jax.replan import analytic_sdf, sharding

CENTER = np.array([0.55, 0.0, 0.2], np.float32)
RADIUS = 0.1
# Cheap to compile, and with the bounded collision queries (lax.top_k), the op that jit's sharding
# propagation would gather across devices.
CONFIG = replan.ReplanConfig(
    window=8,
    stride=4,
    iters_per_window=3,
    nullspace=False,
    energy=replan.EnergyConfig(terms=("dist", "orient", "collision"), sphere_queries=8, normal_gradient=False),
)


def paths(robot, batch: int, n_waypoints: int = 14, seed: int = 1) -> np.ndarray:
    """`batch` distinct smooth joint paths (batch, n_waypoints, 7) near the home pose [rad]."""
    rng = np.random.default_rng(seed)
    t = np.linspace(-0.5, 0.5, n_waypoints)[:, None]
    q = np.asarray(robot.home) + rng.uniform(-0.2, 0.2, (batch, 1, 7)) + t * rng.uniform(-0.4, 0.4, (batch, 1, 7))
    return np.clip(q, np.asarray(robot.lower) + 0.05, np.asarray(robot.upper) - 0.05).astype(np.float32)


def params_for(d_star: float, dist_weight: float) -> replan.ReplanParams:
    base = replan.ReplanParams(bound_center=jnp.asarray(CENTER), bound_radius=RADIUS, d_star=d_star)
    return base.with_weights(dist=dist_weight)


def main(out_path: str) -> None:
    robot = kinematics.load_panda()
    sdf = analytic_sdf.sphere(CENTER, RADIUS)
    params = params_for(0.25, 1.0)
    rp = replan.make_replanner(CONFIG)
    batch = 6  # not a multiple of the 4 devices: padded to 8
    state = rp.init(paths(robot, batch), sdf, robot, params)
    n_steps = 12

    mesh = sharding.batch_mesh()
    sharded = sharding.shard_state(state, mesh)
    out = sharding.run_sharded(rp, sharded, sdf, robot, params, n_steps)
    step_state, info = sharding.step_sharded(rp, out, sdf, robot, params)
    ref = rp.run_batched(state, sdf, robot, params, n_steps)
    ref_step = rp.run_batched(ref, sdf, robot, params, 1)  # = step_batched's state, without a compile

    _, run_fn = sharding.sharded_functions(rp, mesh)
    # the loop's compiled HLO, lowered with run_sharded's argument shardings (a compilation cache hit)
    args = jax.device_put((sdf, robot, params, jnp.asarray(n_steps, jnp.int32)), NamedSharding(mesh, PartitionSpec()))
    hlo = run_fn.lower(sharded.state, *args).compile().as_text()
    # New params, weights, SDF centre and step count: must reuse the compiled loop.
    cache_before = run_fn._cache_size()
    params2 = params_for(0.3, 2.0)
    sdf2 = analytic_sdf.sphere(CENTER + np.float32(0.02), RADIUS)
    out2 = sharding.run_sharded(rp, sharded, sdf2, robot, params2, n_steps + 3)
    ref2 = rp.run_batched(state, sdf2, robot, params2, n_steps + 3)
    cache_after = run_fn._cache_size()

    q_shards = out.state.q.addressable_shards
    np.savez(
        out_path,
        n_devices=len(jax.devices()),
        n_padded=sharded.n_padded,
        q0=np.asarray(state.q),
        q_sharded=np.asarray(sharding.unshard(out).q),
        q_ref=np.asarray(ref.q),
        q_step_sharded=np.asarray(sharding.unshard(step_state).q),
        q_step_ref=np.asarray(ref_step.q),
        energy_sharded=np.asarray(info.energy),
        info_start=np.asarray(info.start),
        q_sharded2=np.asarray(sharding.unshard(out2).q),
        q_ref2=np.asarray(ref2.q),
        iteration=np.asarray(sharding.unshard(out).iteration),
        shard_devices=np.array([s.device.id for s in q_shards]),
        shard_rows=np.array([s.data.shape[0] for s in q_shards]),
        out_spec=np.array([str(axis) for axis in out.state.q.sharding.spec]),
        collectives=np.array(sum(sharding.collectives(hlo).values())),
        cache_before=cache_before,
        cache_after=cache_after,
    )


if __name__ == "__main__":
    main(sys.argv[1])
