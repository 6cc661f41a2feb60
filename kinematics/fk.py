"""Forward kinematics in pure JAX, for one configuration (batch with `vmap`).

Transforms are kept as (R, p) pairs, R (3, 3) and p (3,), and composed link by link along the
static tree: T_world_link = T_world_parent * T_parent_link(fixed) * RotAxis(q_joint).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

if TYPE_CHECKING:  # annotations only: kinematics.model imports this module's users
    from kinematics.model import Robot


def axis_angle_rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues' formula R = I + sin(a) K + (1 - cos(a)) K^2 for a unit `axis` (3,); (3, 3)."""
    x, y, z = axis[0], axis[1], axis[2]
    s, c = jnp.sin(angle), jnp.cos(angle)
    t = 1.0 - c
    return jnp.stack(
        [
            jnp.stack([c + t * x * x, t * x * y - s * z, t * x * z + s * y]),
            jnp.stack([t * x * y + s * z, c + t * y * y, t * y * z - s * x]),
            jnp.stack([t * x * z - s * y, t * y * z + s * x, c + t * z * z]),
        ]
    )


def chain(robot: Robot, q: jax.Array):
    """Walk the tree once: per link its world rotation and position, and for each joint the
    parent-side frame (R, p) of its link before the joint's rotation. Lists, for reuse by
    `kinematics.jacobians`."""
    assert q.shape == (robot.n_dof,), q.shape
    Rs, ps, before_joint = [], [], {}
    for i in range(robot.n_links):
        R, p = robot.R_parent_link[i], robot.p_parent_link[i]
        parent = robot.link_parent[i]
        if parent >= 0:
            R, p = Rs[parent] @ R, Rs[parent] @ p + ps[parent]
        joint = robot.link_joint[i]
        if joint >= 0:
            before_joint[joint] = (R, p)
            R = R @ axis_angle_rotation(robot.joint_axis[i], q[joint])
        Rs.append(R)
        ps.append(p)
    return Rs, ps, before_joint


def link_transforms(robot: Robot, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rotations (n_links, 3, 3) and positions (n_links, 3) of every link in the world frame."""
    Rs, ps, _ = chain(robot, q)
    return jnp.stack(Rs), jnp.stack(ps)


def homogeneous(R: jax.Array, p: jax.Array) -> jax.Array:
    """Stack R (..., 3, 3) and p (..., 3) into T (..., 4, 4), Eq. (1)."""
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], R.dtype), R.shape[:-2] + (1, 4))
    return jnp.concatenate([jnp.concatenate([R, p[..., None]], axis=-1), bottom], axis=-2)


def link_poses(robot: Robot, q: jax.Array) -> jax.Array:
    """T_world_link for every link, (n_links, 4, 4)."""
    return homogeneous(*link_transforms(robot, q))


def camera_from_chain(robot: Robot, Rs, ps) -> tuple[jax.Array, jax.Array]:
    """R_world_cam, p_world_cam from the link frames of `chain`: the camera link times T_link_cam."""
    R_link, p_link = Rs[robot.camera_link], ps[robot.camera_link]
    return R_link @ robot.R_link_cam, R_link @ robot.p_link_cam + p_link


def camera_transform(robot: Robot, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """R_world_cam (3, 3) and p_world_cam (3,); only the camera's chain of links is evaluated."""
    Rs, ps, _ = chain(robot, q)  # XLA prunes the links the camera does not depend on
    return camera_from_chain(robot, Rs, ps)


def camera_pose(robot: Robot, q: jax.Array) -> jax.Array:
    """T_world_cam, (4, 4); the camera axis z_c = R e_z is its third column (Eq. 2)."""
    return homogeneous(*camera_transform(robot, q))


def camera_position(robot: Robot, q: jax.Array) -> jax.Array:
    """p(q), the camera position in the world (3,) [m]."""
    return camera_transform(robot, q)[1]


def camera_axis(robot: Robot, q: jax.Array) -> jax.Array:
    """z_c(q) = R(q) e_z, the unit optical axis in the world (3,), Eq. (2)."""
    return camera_transform(robot, q)[0][:, 2]


def sphere_centers(robot: Robot, q: jax.Array) -> jax.Array:
    """World positions of the collision sphere centres, (n_spheres, 3)."""
    Rs, ps = link_transforms(robot, q)
    idx = jnp.asarray(robot.sphere_link, dtype=jnp.int32)
    return jnp.einsum("sij,sj->si", Rs[idx], robot.sphere_center_link) + ps[idx]
