"""The geometric prior M_p as the planner sees it: plain arrays and a mesh (Sec. III of the paper).

The SDF stage hands over surface points with outward normals and a marching-cubes mesh; the planner
never imports that stage. `Prior.from_mesh` builds one from any trimesh mesh (tests and benchmarks
use analytic shapes and the benchmark objects).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from scipy.spatial import cKDTree


@dataclasses.dataclass(frozen=True, eq=False)
class Prior:
    """M_p: P_surf (N, 3) [m] with outward unit normals (N, 3), the mesh for ray casting, centre c (3,)."""

    surface_points: np.ndarray
    surface_normals: np.ndarray
    mesh: trimesh.Trimesh
    center: np.ndarray

    def __post_init__(self):
        pts = np.asarray(self.surface_points, np.float64)
        nrm = np.asarray(self.surface_normals, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"Prior.surface_points must have shape (N, 3), got {pts.shape}")
        if nrm.shape != pts.shape:
            raise ValueError(f"Prior.surface_normals must match surface_points {pts.shape}, got {nrm.shape}")
        if not (np.isfinite(pts).all() and np.isfinite(nrm).all()):
            raise ValueError("Prior.surface_points and surface_normals must be finite")
        center = np.asarray(self.center, np.float64)
        if center.shape != (3,) or not np.isfinite(center).all():
            raise ValueError(f"Prior.center must be a finite (3,) point, got {self.center!r}")
        if not isinstance(self.mesh, trimesh.Trimesh):
            raise ValueError(f"Prior.mesh must be a trimesh.Trimesh, got {type(self.mesh).__name__}")
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        if len(pts) and (length < 1e-9).any():
            raise ValueError("Prior.surface_normals contains zero vectors; normals must be unit length")
        object.__setattr__(self, "surface_points", pts)
        object.__setattr__(self, "surface_normals", nrm / np.where(length > 0, length, 1.0))
        object.__setattr__(self, "center", center)

    @property
    def n_points(self) -> int:
        return len(self.surface_points)

    @property
    def is_empty(self) -> bool:
        return self.n_points == 0 or len(self.mesh.faces) == 0

    @property
    def radius(self) -> float:
        """Largest distance of a surface point from the centre [m] (0 for an empty prior)."""
        if self.n_points == 0:
            return 0.0
        return float(np.linalg.norm(self.surface_points - self.center, axis=1).max())

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, n_points: int = 1000, seed: int = 0, center=None) -> Prior:
        """Sample n_points evenly on `mesh` with their faces' outward normals; centre = bounding-box centre."""
        if not isinstance(mesh, trimesh.Trimesh):
            raise ValueError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
        if n_points < 0:
            raise ValueError(f"n_points must be >= 0, got {n_points}")
        if len(mesh.faces) == 0 or n_points == 0:
            pts = np.zeros((0, 3))
            nrm = np.zeros((0, 3))
        else:
            pts, face = trimesh.sample.sample_surface_even(mesh, n_points, seed=seed)
            if len(pts) < n_points:  # rejection sampling can return fewer; top up uniformly
                more, more_face = trimesh.sample.sample_surface(mesh, n_points - len(pts), seed=seed)
                pts, face = np.concatenate([pts, more]), np.concatenate([face, more_face])
            nrm = mesh.face_normals[face]
        if center is None:
            center = mesh.bounds.mean(axis=0) if len(mesh.vertices) else np.zeros(3)
        return cls(surface_points=pts, surface_normals=nrm, mesh=mesh, center=np.asarray(center, np.float64))


def signed_distance(prior: Prior, points: np.ndarray, tree: cKDTree | None = None) -> np.ndarray:
    """Approximate signed distance [m] of points (..., 3) to M_p from its oriented surface points:
    the distance to the nearest surface point, negative where the point lies behind that point's
    normal (inside). +inf for an empty prior."""
    points = np.asarray(points, np.float64)
    if prior.n_points == 0:
        return np.full(points.shape[:-1], np.inf)
    tree = tree if tree is not None else cKDTree(prior.surface_points)
    flat = points.reshape(-1, 3)
    dist, idx = tree.query(flat)
    side = np.einsum("ij,ij->i", flat - prior.surface_points[idx], prior.surface_normals[idx])
    return np.where(side < 0, -dist, dist).reshape(points.shape[:-1])


__all__ = ["Prior", "signed_distance"]
