"""Conform the interpolated poses to the prior's standoff surface {x : |phi(x)| = d*} (an extension).

The paper's initial path (Sec. IV-C) interpolates between the views on a sphere about the prior's
centre c; only the online replanning (Sec. IV-D) then pulls it to d* from the surface. Between views
60 degrees apart that chord passes centimetres off d* wherever the object is not a sphere. With the
prior's SDF phi known before the robot moves, each interpolated position p is moved along its ray
from c, u = (p - c) / |p - c|, to the radius r where |phi(c + r u)| = d* (bisection, so the result
is continuous along the path wherever the standoff surface is star-shaped about c, unlike a
nearest-point projection, which jumps across the creases over concave parts), and the optical axis
is set to z = -n, n = grad phi / |grad phi| by autodiff, the direction of Eqs. (4)-(5). The views
themselves stay exact: where a view is not on the standoff surface, its offset fades out
(smoothstep) over `blend_length`, or 3 times the offset if longer, of arc on each side. The y axis
keeps the interpolated one, projected orthogonal to the new z.

Measured (dragon, seed 0): the initial poses' true MDE fell 58 -> 40 mm, but the path IK bridged
more branch switches and the executed path was worse, so the pipeline leaves it off by default
(`PipelineConfig.conform`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from osvp_jax.path.interpolate import PosePath, _bucket, _normalize, quaternions_wxyz


@dataclasses.dataclass(frozen=True)
class ConformConfig:
    """Static settings of the projection onto the standoff surface."""

    n_bisect: int = 24  # bisection steps along each radial line
    blend_length: float = 0.05  # [m] of arc (at least 3x the offset) over which a view's offset from d* fades
    max_shift: float = 0.15  # [m] farthest outward move along a ray (the bisection's upper bound)

    def __post_init__(self):
        if not self.n_bisect >= 1:
            raise ValueError(f"ConformConfig.n_bisect must be >= 1, got {self.n_bisect}")
        if not (self.blend_length > 0 and self.max_shift > 0):
            raise ValueError(f"ConformConfig blend_length and max_shift must be > 0 m, got {self}")


def _normals(phi, p):
    """phi(p) (N,) and n(p) = grad phi / |grad phi| (N, 3) by autodiff (zero where grad phi ~ 0)."""
    value, vjp = jax.vjp(phi, p)
    (grad,) = vjp(jnp.ones_like(value))
    return value, _normalize(grad, 0.0)


@functools.partial(jax.jit, static_argnames="config")
def _conform(phi, p, center, d_star, config: ConformConfig):
    """Radial bisection: per pose, r in [0, |p - c| + max_shift] with phi(c + r u) = d*, u = (p - c)/|p - c|."""
    rel = p - center
    u = _normalize(rel, 0.0)
    r0 = jnp.linalg.norm(rel, axis=1)

    def step(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        outside = jnp.abs(phi(center + mid[:, None] * u)) > d_star  # unsigned: a stray normal cannot flip it
        return jnp.where(outside, lo, mid), jnp.where(outside, mid, hi)

    lo, hi = jax.lax.fori_loop(0, config.n_bisect, step, (jnp.zeros_like(r0), r0 + config.max_shift))
    p = center + (0.5 * (lo + hi))[:, None] * u
    value, n = _normals(phi, p)
    return p, -jnp.sign(value)[:, None] * n


def _arc_to_views(p: np.ndarray, view_index: np.ndarray):
    """Per pose: arc length [m] back to the previous view and on to the next, and those views' slots."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    k = np.arange(len(p))
    j_prev = np.clip(np.searchsorted(view_index, k, side="right") - 1, 0, len(view_index) - 1)
    j_next = np.clip(np.searchsorted(view_index, k, side="left"), 0, len(view_index) - 1)
    return cum - cum[view_index[j_prev]], cum[view_index[j_next]] - cum, j_prev, j_next


def conform_to_standoff(path: PosePath, phi, center, d_star: float, config: ConformConfig = ConformConfig(),
                        min_z: float = -np.inf) -> PosePath:  # fmt: skip
    """The dense poses moved along their rays from `center` (3,) [m] onto {phi = d_star} [m], looking
    along -grad phi (module docstring); phi: (N, 3) -> (N,) a pytree-callable SDF (e.g. `surface_sdf`
    of the prior's points). No pose is moved down below min_z [m]; the views (path.view_index) are unchanged."""
    if not d_star > 0:
        raise ValueError(f"d_star must be > 0 m, got {d_star}")
    K = len(path)
    if K < 3:
        return path
    m = _bucket(K)
    p0 = np.asarray(path.p_world, np.float64)
    vi = np.asarray(path.view_index)
    dtype = jnp.float32
    c = jnp.asarray(center, dtype)
    pad = lambda x: jnp.asarray(np.concatenate([x, np.repeat(x[-1:], m - len(x), axis=0)]), dtype)  # noqa: E731
    p, z = _conform(phi, pad(p0), c, jnp.asarray(d_star, dtype), config)
    p, z = np.asarray(p, np.float64)[:K], np.asarray(z, np.float64)[:K]
    # each view's own offset from the standoff surface fades out along the arc on both sides
    dp = p0[vi] - p[vi]
    dz = path.R_world_cam[vi, :, 2] - z[vi]
    back, ahead, j_prev, j_next = _arc_to_views(p0, vi)
    length = np.maximum(config.blend_length, 3.0 * np.linalg.norm(dp, axis=1))  # offset slope <= 1/2 per arc

    def fade(s, j):  # smoothstep from 1 at the view to 0 at its blend length
        x = np.clip(s / length[j], 0.0, 1.0)
        return (1.0 - x * x * (3.0 - 2.0 * x))[:, None]

    w_prev, w_next = fade(back, j_prev), fade(ahead, j_next)
    p = p + w_prev * dp[j_prev] + (1 - w_prev) * w_next * dp[j_next]
    z = z + w_prev * dz[j_prev] + (1 - w_prev) * w_next * dz[j_next]
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    p[:, 2] = np.maximum(p[:, 2], np.minimum(min_z, p0[:, 2]))  # not lowered below min_z (or below p0)
    y = path.R_world_cam[:, :, 1]
    y = y - np.sum(y * z, axis=1, keepdims=True) * z
    y_alt = np.cross(z, path.R_world_cam[:, :, 0])  # where the old y is along the new z
    y = np.where(np.linalg.norm(y, axis=1, keepdims=True) > 1e-6, y, y_alt)
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    R = np.stack([np.cross(y, z), y, z], axis=-1)
    p[vi], R[vi] = p0[vi], path.R_world_cam[vi]
    return dataclasses.replace(path, p_world=p, R_world_cam=R, quat_wxyz=quaternions_wxyz(R))


__all__ = ["ConformConfig", "conform_to_standoff"]
