"""Whether the arm can follow the arc between two views: IK at a few poses along it.

The view order decides which arcs the camera flies (Sec. IV-C: SLERP about the centre). An arc
that leaves the arm's workspace (behind the base, too low, too far) makes the path IK miss its
poses, and the joint path then bridges them in joint space, far from d*. `arc_misses` samples
`n_samples` interior poses of each arc and solves them from shared seeds (the views' own IK
solutions and random configurations, all at once); the fraction of poses that no seed reaches is
the price the view order pays for that arc (`osvp_jax.planner.order_plan`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from kinematics.model import Robot
from osvp_jax import ik as ik_core
from osvp_jax.path.interpolate import interpolate_batch, padded_size
from osvp_jax.path.joint_path import JointPathConfig, branch_seeds, padded_hints


def arc_misses(
    robot: Robot,
    T_a: np.ndarray,
    T_b: np.ndarray,
    center,
    q_views: np.ndarray,
    n_samples: int = 8,
    config: JointPathConfig = JointPathConfig(),
    exact_endpoints: bool = True,
) -> np.ndarray:
    """Fraction of the arcs' interior poses that the IK reaches from none of its seeds.

    T_a, T_b (P, 4, 4): the arcs' end views; center (3,) [m]: the SLERP centre; q_views (n, 7)
    [rad]: seeds in the views' branches (one solution per view), with `config.n_branch_seeds`
    random ones (the seeds, IK settings and padding of `solve_joint_path`'s branch choice, so the
    two share a compilation when their pose counts pad alike); exact_endpoints as in
    `InterpolationConfig`. Returns (P,) in [0, 1]."""
    T_a, T_b = np.asarray(T_a, np.float64), np.asarray(T_b, np.float64)
    if T_a.shape != T_b.shape or T_a.ndim != 3 or T_a.shape[1:] != (4, 4):
        raise ValueError(f"T_a and T_b must both be (P, 4, 4), got {T_a.shape} and {T_b.shape}")
    if not (isinstance(n_samples, int) and n_samples >= 1):
        raise ValueError(f"n_samples must be an int >= 1, got {n_samples!r}")
    P = len(T_a)
    if P == 0:
        return np.zeros(0)
    t = np.tile(np.arange(1, n_samples + 1) / (n_samples + 1), P)
    n = P * n_samples
    m = padded_size(n)
    rows = np.minimum(np.arange(m), n - 1)
    dtype = robot.lower.dtype
    p, R = interpolate_batch(
        jnp.asarray(np.repeat(T_a, n_samples, axis=0)[rows], dtype),
        jnp.asarray(np.repeat(T_b, n_samples, axis=0)[rows], dtype),
        jnp.asarray(center, dtype),
        jnp.asarray(t[rows], dtype),
        exact_endpoints,
    )
    seeds = branch_seeds(robot, padded_hints(q_views, robot.n_dof), config)
    res = ik_core.solve_seeds(
        robot,
        p,
        R,
        jnp.asarray(seeds, dtype),
        jnp.zeros((m, robot.n_dof), dtype),
        ik_core.IKWeights(smoothness=0.0),
        config.retry_ik,
    )
    reached = np.asarray(res.success).any(axis=1)[:n].reshape(P, n_samples)
    return 1.0 - reached.mean(axis=1)


__all__ = ["arc_misses"]
