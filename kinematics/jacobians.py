"""Jacobians, nullspace projector and manipulability, all from autodiff of the forward kinematics.

Nothing here is hand-derived. For a frame F rigidly attached to link i downstream of joint k, FK
factors exactly as

    T_world_F(q) = P_k * Rot(axis_k, q_k) * S_k,

where P_k (joint k's link before its rotation) depends only on the joints before k and
S_k = T_world_link^-1 T_world_F only on those after it. Column k of every Jacobian is `jax.jvp` of
this product with respect to q_k alone: the forward-mode derivative of FK, with the common prefix and
suffix of the chain shared between the columns rather than re-traced for each one (5-14x faster
than `jax.jacfwd` through the whole chain, measured; see benchmarks/README.md). Tests compare every
Jacobian with central finite differences and with MuJoCo's mj_jacSite / mj_jacBody.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from kinematics import fk

if TYPE_CHECKING:  # annotations only: kinematics.model imports this module's users
    from kinematics.model import Robot


def _ancestor_joints(robot: Robot, link: int) -> tuple[int, ...]:
    """Joints on the path from the root to `link` (static)."""
    joints = []
    while link >= 0:
        if robot.link_joint[link] >= 0:
            joints.append(robot.link_joint[link])
        link = robot.link_parent[link]
    return tuple(sorted(joints))


def frame_derivatives(robot: Robot, q: jax.Array, link: int | None = None):
    """Pose of a frame and its derivatives with respect to every joint, from one walk of the tree.

    The frame is the camera when `link` is None, else the link with that index. Returns
    (R (3, 3), p (3,), dR (n_dof, 3, 3), dp (3, n_dof)); dR[k] = dR/dq_k, dp[:, k] = dp/dq_k.
    """
    Rs, ps, before_joint = fk.chain(robot, q)
    if link is None:
        R, p = fk.camera_from_chain(robot, Rs, ps)
        link = robot.camera_link
    else:
        R, p = Rs[link], ps[link]
    ancestors = set(_ancestor_joints(robot, link))
    dR_cols, dp_cols = [], []
    for k in range(robot.n_dof):
        if k not in ancestors:
            dR_cols.append(jnp.zeros_like(R))
            dp_cols.append(jnp.zeros_like(p))
            continue
        i = robot.link_joint.index(k)
        P_R, P_p = before_joint[k]
        S_R = Rs[i].T @ R  # the frame seen from link i: independent of q_k
        S_p = Rs[i].T @ (p - ps[i])

        def pose_in_qk(angle, P_R=P_R, P_p=P_p, S_R=S_R, S_p=S_p, i=i):
            R_link = P_R @ fk.axis_angle_rotation(robot.joint_axis[i], angle)
            return R_link @ S_R, R_link @ S_p + P_p

        _, (dR, dp) = jax.jvp(pose_in_qk, (q[k],), (jnp.ones_like(q[k]),))
        dR_cols.append(dR)
        dp_cols.append(dp)
    return R, p, jnp.stack(dR_cols), jnp.stack(dp_cols, axis=1)


def position_jacobian(robot: Robot, q: jax.Array) -> jax.Array:
    """J_p(q) = d p(q) / d q of the camera position, (3, n_dof) [m/rad] (Sec. IV-D 2)."""
    return frame_derivatives(robot, q)[3]


def axis_jacobian(robot: Robot, q: jax.Array) -> jax.Array:
    """J_z(q) = d z_c(q) / d q of the camera axis z_c = R e_z, (3, n_dof) [1/rad] (Sec. IV-D 2)."""
    return frame_derivatives(robot, q)[2][:, :, 2].T


def geometric_jacobian(robot: Robot, q: jax.Array, link: int | None = None) -> jax.Array:
    """The 6 x n_dof geometric Jacobian of the camera (link None) or of a link's origin.

    Rows (v; omega) in world coordinates: v = J[:3] qdot is the origin's velocity (= J_p),
    omega = J[3:] qdot the angular velocity, omega_k read off the skew matrix (dR/dq_k) R^T.
    Same convention as MuJoCo's mj_jacSite / mj_jacBody (jacp; jacr).
    """
    R, _, dR, dp = frame_derivatives(robot, q, link)
    W = dR @ R.T  # (n_dof, 3, 3), each skew-symmetric
    omega = 0.5 * jnp.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]])
    return jnp.concatenate([dp, omega], axis=0)


def damped_pinv(J: jax.Array, damping: float | jax.Array = 1e-3) -> jax.Array:
    """Damped least-squares pseudo-inverse J^+ = J^T (J J^T + damping^2 I)^-1, (n, m) for J (m, n)."""
    m = J.shape[0]
    A = J @ J.T + (damping**2) * jnp.eye(m, dtype=J.dtype)
    return jnp.linalg.solve(A, J).T  # A is symmetric, so (A^-1 J)^T = J^T A^-1


def nullspace_projector(J: jax.Array, damping: float | jax.Array = 1e-3) -> jax.Array:
    """N = I - J^+ J with the damped pseudo-inverse, (n, n), Eq. (12).

    In terms of J's singular values s_i and right singular vectors v_i,
    N = I - sum_i s_i^2 / (s_i^2 + damping^2) v_i v_i^T: exact where s_i >> damping, finite (no
    NaN) at singularities, where the lost direction simply stays in the nullspace.
    """
    n = J.shape[1]
    return jnp.eye(n, dtype=J.dtype) - damped_pinv(J, damping) @ J


def manipulability(J: jax.Array) -> jax.Array:
    """Yoshikawa's measure sqrt(det(J J^T)) >= 0."""
    return jnp.sqrt(jnp.maximum(jnp.linalg.det(J @ J.T), 0.0))
