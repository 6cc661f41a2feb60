"""The batched IK solvers against the single solve they batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from kinematics import fk
from osvp_jax import ik


def test_batched_solves_equal_vmap_of_the_single_solve(robot):
    """solve and solve_seeds run the LM loop outside their vmap; they must give vmap(solve_single)'s
    numbers (vmap of the loop) bit for bit, on targets in and out of reach (solve_seeds with the
    roll free, as the view space calls it; solve with the full orientation, as the path does)."""
    rng = np.random.default_rng(3)
    dtype = robot.lower.dtype
    B, S = 5, 3
    q_goal = rng.uniform(robot.lower, robot.upper, (B, robot.n_dof))
    R, p = jax.vmap(fk.camera_transform, (None, 0))(robot, jnp.asarray(q_goal, dtype))  # reachable
    p = p.at[0].set(jnp.array([2.0, 0.0, 0.5], dtype))  # out of reach
    q_prev = jnp.asarray(np.clip(q_goal + rng.normal(0.0, 0.2, q_goal.shape), robot.lower, robot.upper), dtype)
    seeds = ik.random_seeds(robot, jax.random.key(5), S)
    w = ik.IKWeights(smoothness=0.01)
    free, full = ik.IKConfig(n_iters=20, free_roll=True), ik.IKConfig(n_iters=20)

    def single(cfg):
        def one(rob, pi, Ri, qi, qp, wi):  # everything an argument, as in ik.solve: no constant folding
            return ik.solve_single(rob, pi, Ri, qi, qp, wi, cfg)

        return one

    per_seed = jax.vmap(single(free), (None, None, None, 0, None, None))
    ref = jax.jit(jax.vmap(per_seed, (None, 0, 0, None, 0, None)))(robot, p, R, seeds, q_prev, w)
    got = ik.solve_seeds(robot, p, R, seeds, q_prev, w, free)
    ref1 = jax.jit(jax.vmap(single(full), (None, 0, 0, 0, 0, None)))(robot, p, R, q_prev, q_prev, w)
    got1 = ik.solve(robot, p, R, q_prev, q_prev, w, full)
    for a, b in ((ref, got), (ref1, got1)):
        assert a.q.shape == b.q.shape
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x))
    ok = np.asarray(got1.success)
    assert ok[1:].any() and not ok[0].any()  # both kinds of target
