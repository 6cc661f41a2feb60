"""Training rays from depth frames: `check_frame` (raises `BadFrameError` for an unusable frame),
`frame_rays` (a frame's rays through the object region, with the prior's assumed back surface and
projection image when asked), `FrameRays` (the packed (R, `RAY_COLUMNS`) float32 rays of one frame)
and `host_rng` (a NumPy generator seeded by a JAX key, for the host-side ray draws).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from osvp_jax.frames import Frame, backproject
from osvp_jax.sdf.maps import MapConfig
from osvp_jax.sdf.region import Region
from osvp_jax.sdf.training import BIG, ProjectionImage


class BadFrameError(ValueError):
    """A frame that cannot be used: no valid depth, a bad pose, or no measurement of the object."""


RAY_COLUMNS = 10  # origin (3), direction (3), depth, back, t_near, t_far


class FrameRays(NamedTuple):
    """A frame's stored rays, padded to rays_stored, as one (R, 10) float32 array (one host -> device copy)."""

    packed: np.ndarray

    origin = property(lambda self: self.packed[:, 0:3])
    direction = property(lambda self: self.packed[:, 3:6])
    depth = property(lambda self: self.packed[:, 6])
    back = property(lambda self: self.packed[:, 7])
    t_near = property(lambda self: self.packed[:, 8])
    t_far = property(lambda self: self.packed[:, 9])


def check_frame(frame: Frame, name: str = "frame") -> None:
    """Raise BadFrameError naming what is wrong with `frame`."""
    if not isinstance(frame, Frame):
        raise BadFrameError(f"{name} must be an osvp_jax.frames.Frame, got {type(frame).__name__}")
    T = np.asarray(frame.T_world_cam, float)
    if not np.all(np.isfinite(T)):
        raise BadFrameError(f"{name}.T_world_cam has non-finite entries")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1) > 1e-3:
        raise BadFrameError(f"{name}.T_world_cam's rotation is not orthonormal")
    valid = frame.valid()
    if not valid.any():
        raise BadFrameError(f"{name}.depth has no valid pixel (all {valid.size} are 0, negative, NaN or inf)")


def _ray_box(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    t1, t2 = (lo - o) * inv, (hi - o) * inv
    enter, leave = np.minimum(t1, t2), np.maximum(t1, t2)
    enter = np.maximum(np.maximum(enter[:, 0], enter[:, 1]), enter[:, 2])  # faster than max(-1) on (N, 3)
    return np.maximum(enter, 0.0), np.minimum(np.minimum(leave[:, 0], leave[:, 1]), leave[:, 2])


def host_rng(key) -> np.random.Generator:
    """A NumPy generator seeded by a JAX PRNG key (typed or raw uint32): host-side draws, no device call."""
    data = jax.random.key_data(key) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.random.default_rng(np.asarray(data, np.uint32).ravel().tolist())


def frame_rays(
    frame: Frame,
    region: Region | None,
    config: MapConfig,
    rng: np.random.Generator,
    closing: bool,
    name="frame",
    image: bool = True,
):
    """Rays of `frame` that pass through the object region, at most `config.rays_stored` of them
    (a uniform draw by `rng` when more hit it).

    With `closing`, the assumed back surface of the prior (mirror through the farthest visible
    depth along the mean viewing direction) is attached to each object ray. Returns the region
    actually used (estimated from the points when `region` is None), the FrameRays and the
    projection image (None unless `image`: only the prior labels samples by projection).
    """
    check_frame(frame, name)
    p, d = backproject(frame)
    T = np.asarray(frame.T_world_cam, float)
    o = np.broadcast_to(T[:3, 3], p.shape)
    D = np.sqrt(np.einsum("ij,ij->i", p - o, p - o))
    is_obj = np.ones(len(p), bool) if region is None else region.contains(p, 1e-6)
    n_obj = int(is_obj.sum())
    if n_obj < config.schedule.min_object_rays:
        raise BadFrameError(
            f"{name} misses the object: {n_obj} of {len(p)} valid pixels hit the object region "
            f"(need {config.schedule.min_object_rays})"
        )
    back = np.full(len(p), BIG)
    back_pts = np.zeros((0, 3))
    if closing:
        a = d[is_obj].mean(0)
        a /= np.linalg.norm(a)
        t = (p[is_obj] - o[is_obj]) @ a
        t_max = np.quantile(t, 0.98)
        thick = np.maximum(2.0 * (t_max - t), config.prior.min_thickness)
        back[is_obj] = D[is_obj] + thick / np.maximum(d[is_obj] @ a, 0.2)
        back_pts = o[is_obj] + back[is_obj, None] * d[is_obj]
    if region is None:
        region = Region.from_points(np.concatenate([p[is_obj], back_pts]), config.prior.region_margin)
        is_obj = region.contains(p, 1e-6)
    t0, t1 = _ray_box(o, d, region.lo, region.hi)
    keep = np.flatnonzero((t1 > t0) & (t0 < D))
    if len(keep) > config.rays_stored:
        keep = keep[np.sort(rng.choice(len(keep), config.rays_stored, replace=False))]
    Dk, bk, t0k = D[keep], back[keep], t0[keep]
    t_far = np.maximum(np.minimum(np.where(bk < 0.5 * BIG, bk, Dk) + config.loss.behind, t1[keep]), t0k)
    packed = np.zeros((config.rays_stored, RAY_COLUMNS), np.float32)
    packed[:, 6:8] = (1.0, BIG)  # padding: depth 1, no back surface, empty [t_near, t_far]
    packed[: len(keep)] = np.column_stack([o[keep], d[keep], Dk, bk, t0k, t_far])
    rays = FrameRays(packed)
    if not image:
        return region, rays, None
    # Projection image (prior): front and back z-depth per pixel; background surfaces have no inside.
    K = frame.intrinsics
    depth_z = np.where(frame.valid(), np.asarray(frame.depth, np.float64), 0.0)
    back_z = depth_z.copy()
    if closing:
        v_idx, u_idx = np.nonzero(frame.valid())
        obj_pix = region.contains(p, 1e-6) & (back < 0.5 * BIG)
        bz = ((o + back[:, None] * d - T[:3, 3]) @ T[:3, :3])[:, 2]
        back_z[v_idx[obj_pix], u_idx[obj_pix]] = bz[obj_pix]
    img = ProjectionImage(
        jnp.asarray(depth_z, jnp.float32),
        jnp.asarray(back_z, jnp.float32),
        jnp.asarray(T[:3, :3], jnp.float32),
        jnp.asarray(T[:3, 3], jnp.float32),
        jnp.asarray([K.fx, K.fy, K.cx, K.cy], jnp.float32),
        jnp.asarray(bool(config.prior.invalid_is_free)),
    )
    return region, rays, img
