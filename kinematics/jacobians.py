"""Jacobians, nullspace projector and manipulability, all from autodiff of `kinematics.fk`.

Nothing here is hand-derived: J_p and J_z are forward-mode Jacobians of the camera position and axis,
and the angular rows of the geometric Jacobian come from dR/dq via omega_k^ = (dR/dq_k) R^T.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from kinematics import fk
from kinematics.model import Robot

FrameFn = Callable[[Robot, jax.Array], tuple[jax.Array, jax.Array]]


def position_jacobian(robot: Robot, q: jax.Array) -> jax.Array:
    """J_p(q) = d p(q) / d q of the camera position, (3, n_dof) [m/rad] (Sec. IV-D 2)."""
    return jax.jacfwd(fk.camera_position, argnums=1)(robot, q)


def axis_jacobian(robot: Robot, q: jax.Array) -> jax.Array:
    """J_z(q) = d z_c(q) / d q of the camera axis, (3, n_dof) [1/rad] (Sec. IV-D 2)."""
    return jax.jacfwd(fk.camera_axis, argnums=1)(robot, q)


def link_frame(link: int) -> FrameFn:
    """A frame function (robot, q) -> (R_world_link, p_world_link) for link index `link`."""

    def frame(robot: Robot, q: jax.Array):
        Rs, ps = fk.link_transforms(robot, q)
        return Rs[link], ps[link]

    return frame


def geometric_jacobian(robot: Robot, q: jax.Array, frame: FrameFn = fk.camera_transform) -> jax.Array:
    """The 6 x n_dof geometric Jacobian of a frame's origin: rows (v; omega) in world coordinates.

    v = J[:3] qdot is the origin's velocity (= J_p), omega = J[3:] qdot the angular velocity, with
    omega_k read off the skew matrix (dR/dq_k) R^T. Same convention as MuJoCo's mj_jac (jacp; jacr).
    """
    def frame_twice(qq):
        R, p = frame(robot, qq)
        return (R, p), R

    (dR, dp), R = jax.jacfwd(frame_twice, has_aux=True)(q)
    W = jnp.einsum("ijk,lj->kil", dR, R)  # (n_dof, 3, 3), each skew-symmetric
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
