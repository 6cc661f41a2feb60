"""Visibility P_v of M_p's surface points from each candidate view (Sec. III of the paper).

A point is seen from a view if it projects inside the image, its depth is in [near, far], the angle
between its outward normal and the direction to the camera is at most max_incidence, and the ray
from the camera reaches it before any other part of M_p's mesh (trimesh ray casting; embreex when
installed).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from osvp_jax.frames import Intrinsics
from osvp_jax.planner.prior import Prior


@dataclasses.dataclass(frozen=True)
class VisibilityConfig:
    """Camera model and visibility thresholds."""

    intrinsics: Intrinsics = Intrinsics.realsense_d435()
    near: float = 0.1  # [m] depth range
    far: float = 1.0  # [m]
    max_incidence_deg: float = 70.0  # [deg] between normal and direction to the camera
    occlusion_tol: float = 0.005  # [m] a first hit this close before the point still counts as the point

    def __post_init__(self):
        if not 0 < self.near < self.far:
            raise ValueError(f"VisibilityConfig needs 0 < near < far, got near={self.near}, far={self.far}")
        if not 0 < self.max_incidence_deg <= 90:
            raise ValueError(f"VisibilityConfig.max_incidence_deg must be in (0, 90], got {self.max_incidence_deg}")


def in_view(T_world_cam: np.ndarray, prior: Prior, config: VisibilityConfig) -> np.ndarray:
    """Frustum, depth-range and incidence test (no occlusion): bool (M, N) for poses (M, 4, 4)."""
    T = np.asarray(T_world_cam, np.float64)
    R, t = T[:, :3, :3], T[:, :3, 3]
    rel = prior.surface_points[None] - t[:, None]  # (M, N, 3) camera -> point, world
    p_cam = np.einsum("mji,mnj->mni", R, rel)
    z = p_cam[..., 2]
    K = config.intrinsics
    u, v = K.project(p_cam)
    inside = (z >= config.near) & (z <= config.far) & (u >= -0.5) & (u <= K.width - 0.5)
    inside &= (v >= -0.5) & (v <= K.height - 0.5)
    dist = np.linalg.norm(rel, axis=-1)
    cos_inc = -np.einsum("mnj,nj->mn", rel, prior.surface_normals) / np.maximum(dist, 1e-12)
    return inside & (cos_inc >= np.cos(np.deg2rad(config.max_incidence_deg)))


def visibility_matrix(T_world_cam: np.ndarray, prior: Prior, config: VisibilityConfig) -> sp.csr_matrix:
    """Sparse bool (M views, N points): entry (v, i) true iff p_i is in P_v (frustum, depth, incidence,
    not occluded by M_p's mesh)."""
    T = np.asarray(T_world_cam, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam must have shape (M, 4, 4), got {T.shape}")
    M, N = len(T), prior.n_points
    if M == 0 or N == 0:
        return sp.csr_matrix((M, N), dtype=bool)
    view, point = np.nonzero(in_view(T, prior, config))
    if len(view):
        origins = T[view, :3, 3]
        rel = prior.surface_points[point] - origins
        dist = np.linalg.norm(rel, axis=1)
        dirs = rel / dist[:, None]
        locations, ray, _ = prior.mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
        first = np.full(len(view), np.inf)
        first[ray] = np.linalg.norm(locations - origins[ray], axis=1)
        seen = first >= dist - config.occlusion_tol
        view, point = view[seen], point[seen]
    data = np.ones(len(view), bool)
    return sp.csr_matrix((data, (view, point)), shape=(M, N), dtype=bool)


__all__ = ["VisibilityConfig", "in_view", "visibility_matrix"]
