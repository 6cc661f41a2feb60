"""The checked, batched, jitted entry points behind the `Robot` methods.

Each takes q of shape (n_dof,) or (..., n_dof), checks it (shape always; finiteness when q is a
concrete array, not a tracer), and maps a single-configuration function of `kinematics.fk` or
`kinematics.jacobians` over the leading axes with `vmap`, under one `jax.jit` per function.
FK itself accepts q outside the joint limits: optimizers pass through such values.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from kinematics import fk, jacobians

if TYPE_CHECKING:  # annotations only: kinematics.model imports this module's users
    from kinematics.model import Robot


def check_q(robot: Robot, q, name: str = "q", single: bool = False) -> jax.Array:
    """q as a float array of shape (..., n_dof), or exactly (n_dof,) if `single`; ValueError naming
    `name` if it is malformed (not an array, wrong shape, NaN or inf)."""
    if not isinstance(q, jax.Array | np.ndarray):
        try:
            q = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name} must be an array of joint angles [rad], got {type(q).__name__}") from err
    if single and q.shape != (robot.n_dof,):
        raise ValueError(
            f"{name} must be one configuration of shape ({robot.n_dof},) [rad], got shape {tuple(q.shape)}"
        )
    if q.ndim == 0 or q.shape[-1] != robot.n_dof:
        raise ValueError(
            f"{name} must have shape ({robot.n_dof},) or (..., {robot.n_dof}) for the {robot.n_dof} "
            f"joints {robot.joint_names}, got shape {tuple(q.shape)}"
        )
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(np.float64 if jax.config.jax_enable_x64 else np.float32)
    if not isinstance(q, jax.core.Tracer):
        finite = np.isfinite(np.asarray(q))
        if not finite.all():
            bad = tuple(int(i) for i in np.argwhere(~finite)[0])
            raise ValueError(f"{name} must be finite; found {np.asarray(q)[bad]} at index {bad}")
    return jnp.asarray(q, dtype=robot.lower.dtype)


def _batched(single):
    """Map `single(robot, q, *static)` over q's leading axes, jitted with `static` hashable."""

    @functools.partial(jax.jit, static_argnames="static")
    def run(robot, q, static=()):
        batch = q.shape[:-1]
        flat = q.reshape((-1, q.shape[-1]))
        out = jax.vmap(lambda qq: single(robot, qq, *static))(flat)
        return out.reshape(batch + out.shape[1:])

    @functools.wraps(single)
    def checked(robot: Robot, q, *static):
        return run(robot, check_q(robot, q), static=static)

    checked.jitted = run  # exposed for compile-count checks
    return checked


link_poses = _batched(fk.link_poses)
camera_pose = _batched(fk.camera_pose)
sphere_centers = _batched(fk.sphere_centers)
position_jacobian = _batched(jacobians.position_jacobian)
axis_jacobian = _batched(jacobians.axis_jacobian)
camera_jacobian = _batched(lambda robot, q: jacobians.geometric_jacobian(robot, q))
link_jacobian = _batched(jacobians.geometric_jacobian)
nullspace = _batched(
    lambda robot, q, damping: jacobians.nullspace_projector(jacobians.position_jacobian(robot, q), damping)
)
manipulability = _batched(lambda robot, q: jacobians.manipulability(jacobians.geometric_jacobian(robot, q)))


def within_limits(robot: Robot, q, tol: float = 0.0) -> jax.Array:
    """True where every joint satisfies lower - tol <= q <= upper + tol; shape q.shape[:-1]."""
    q = check_q(robot, q)
    return jnp.all((q >= robot.lower - tol) & (q <= robot.upper + tol), axis=-1)
