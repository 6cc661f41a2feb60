"""Test paths for the replanner: camera poses on an arc around a sphere, solved to joint space by
Levenberg-Marquardt with autodiff Jacobians (an independent, test-only IK), optionally perturbed."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from kinematics import fk

SPHERE_CENTER = np.array([0.55, 0.0, 0.2])
SPHERE_RADIUS = 0.1


def look_at_rotation(p_cam, target):
    """R_world_cam with +z from p_cam toward target and +y (image down) as close to world -z as can be."""
    z = target - p_cam
    z = z / np.linalg.norm(z)
    down = np.array([0.0, 0.0, -1.0])
    y = down - (down @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def arc_poses(n, standoff=0.25, tilt_deg=0.0, elevation_deg=65.0, azimuth_deg=(-45.0, 45.0)):
    """n camera poses (n, 4, 4) on an arc around the test sphere, at `standoff` from its surface, the
    camera turned by `tilt_deg` about its own x axis away from the centre."""
    az = np.deg2rad(np.linspace(*azimuth_deg, n))
    el = np.deg2rad(elevation_deg)
    rho = SPHERE_RADIUS + standoff
    T = np.zeros((n, 4, 4))
    t = np.deg2rad(tilt_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    for i, a in enumerate(az):
        d = np.array([-np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
        p = SPHERE_CENTER + rho * d
        T[i, :3, :3] = look_at_rotation(p, SPHERE_CENTER) @ Rx
        T[i, :3, 3] = p
        T[i, 3, 3] = 1.0
    return T


def _residual(robot, q, T):
    R, p = fk.camera_transform(robot, q)
    rot = 0.5 * jnp.sum(jnp.cross(R, T[:3, :3], axis=0), axis=1)
    return jnp.concatenate([p - T[:3, 3], 0.3 * rot])


@jax.jit
def _solve(robot, q0, T_all):
    def one(q, T):
        def it(_, q):
            r = _residual(robot, q, T)
            J = jax.jacfwd(lambda qq: _residual(robot, qq, T))(q)
            dq = jnp.linalg.solve(J.T @ J + 1e-4 * jnp.eye(q.shape[0]), -J.T @ r)
            return jnp.clip(q + dq, robot.lower + 0.05, robot.upper - 0.05)

        q = jax.lax.fori_loop(0, 20, it, q)
        return q, q

    return jax.lax.scan(one, q0, T_all)[1]


def ik_path(robot, T_all):
    """Joint path (n, 7) reaching the camera poses T_all (n, 4, 4), warm-started from home."""
    return np.asarray(_solve(robot, robot.home, jnp.asarray(T_all, robot.lower.dtype)))
