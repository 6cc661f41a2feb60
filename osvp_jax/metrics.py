"""The evaluation metrics of Section V-A of the paper, judged against the ground truth.

Every function takes plain arrays and, where it needs the true object, the ground truth as
arguments (a signed-distance function, its normals, area-weighted surface samples, the surface
area): the metrics never see the learned SDF, and nothing here knows where the ground truth came
from. Units: metres, square metres; orientation errors are dimensionless (1 - cos).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

ArrayFn = Callable[[np.ndarray], np.ndarray]


def _points(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains non-finite values")
    return x


def path_length(p_world_cam) -> float:
    """L = sum_{i=2}^N ||p_i - p_{i-1}|| of the camera positions (N, 3) [m]."""
    p = _points(p_world_cam, "p_world_cam")
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def distance_errors(p_world_cam, sdf: ArrayFn, d_star: float) -> np.ndarray:
    """|e_dist| = |phi(p) - d*| per pose (Eq. 3), with phi the true signed distance [m]."""
    p = _points(p_world_cam, "p_world_cam")
    return np.abs(np.asarray(sdf(p), np.float64).reshape(-1) - d_star)


def orientation_errors(T_world_cam, normals: ArrayFn) -> np.ndarray:
    """e_orient = 1 - z_c . (-n(p)) per pose (Eq. 5), n the true outward unit normal at the camera
    position (the direction of grad phi there), z_c the camera's optical axis."""
    T = np.asarray(T_world_cam, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam must have shape (N, 4, 4), got {T.shape}")
    n = np.asarray(normals(T[:, :3, 3]), np.float64).reshape(-1, 3)
    return 1.0 - np.einsum("ij,ij->i", T[:, :3, 2], -n)


def mde(p_world_cam, sdf: ArrayFn, d_star: float) -> float:
    """Mean distance error, MDE = (1/N) sum_i |e_dist,i| [m] (Section V-A)."""
    return float(distance_errors(p_world_cam, sdf, d_star).mean())


def moe(T_world_cam, normals: ArrayFn) -> float:
    """Mean orientation error, MOE = (1/N) sum_i e_orient,i (Section V-A)."""
    return float(orientation_errors(T_world_cam, normals).mean())


def _spheres(sphere_centers, sphere_radii) -> tuple[np.ndarray, np.ndarray]:
    """Sphere centres (N, S, 3) and radii (S,) as float64, checked."""
    c = np.asarray(sphere_centers, np.float64)
    r = np.asarray(sphere_radii, np.float64).reshape(-1)
    if c.ndim != 3 or c.shape[1:] != (len(r), 3):
        raise ValueError(f"sphere_centers must have shape (N, {len(r)}, 3) for {len(r)} radii, got {c.shape}")
    if len(c) == 0:
        raise ValueError("sphere_centers holds no pose")
    return c, r


def clearances(sphere_centers, sphere_radii, sdf: ArrayFn) -> np.ndarray:
    """Per pose, the robot's clearance from the true object: min_s phi(c_s) - r_s over its collision
    spheres (centres (N, S, 3), radii (S,)) [m]; negative where a sphere reaches into the object.
    Not one of the paper's metrics: it checks what the collision term of Sec. IV-D.d is there for."""
    c, r = _spheres(sphere_centers, sphere_radii)
    phi = np.asarray(sdf(_points(c.reshape(-1, 3), "sphere_centers")), np.float64).reshape(c.shape[:2])
    return (phi - r).min(axis=1)


def clearance(sphere_centers, sphere_radii, sdf) -> float:
    """The least clearance over all poses (see `clearances`) [m]; negative: the robot touched the object.
    sdf: a function of points, or an object with `least_sdf(points, offsets)` (min phi - offset, e.g.
    `world.GroundTruth`, which skips the exact search for spheres far from the object)."""
    if not hasattr(sdf, "least_sdf"):
        return float(clearances(sphere_centers, sphere_radii, sdf).min())
    c, r = _spheres(sphere_centers, sphere_radii)
    return float(sdf.least_sdf(_points(c.reshape(-1, 3), "sphere_centers"), np.tile(r, len(c))))


def pdsa(n_surface_rays: int, surface_area_m2: float) -> float:
    """Point density per surface area, PDSA = N_rays∩surface / A_surface [1/m^2] (Section V-A)."""
    if surface_area_m2 <= 0:
        raise ValueError(f"surface_area_m2 must be positive, got {surface_area_m2}")
    return float(n_surface_rays) / float(surface_area_m2)


def count_surface_rays(points_world, sdf: ArrayFn, tol_m: float = 0.002) -> int:
    """How many back-projected camera rays ended on the true surface: |phi(x)| <= tol_m."""
    x = _points(points_world, "points_world")
    if len(x) == 0:
        return 0
    return int((np.abs(np.asarray(sdf(x), np.float64).reshape(-1)) <= tol_m).sum())


def nearest_distances(a, b) -> np.ndarray:
    """For each point of a (N, 3), the distance to its nearest neighbour in b (M, 3) [m]."""
    a, b = _points(a, "a"), _points(b, "b")
    if len(b) == 0:
        raise ValueError("the reference point set is empty")
    return cKDTree(b).query(a, k=1)[0]


def chamfer(P, Q) -> tuple[float, float]:
    """Chamfer distance between point sets P and Q, both ways.

    Returns (cd_sq [m^2], cd [m]): cd_sq = mean_p min_q ||p-q||^2 + mean_q min_p ||q-p||^2, the
    paper's formula (Section V-A), and cd, the same sum with plain (unsquared) distances.
    """
    d_pq, d_qp = nearest_distances(P, Q), nearest_distances(Q, P)
    return float((d_pq**2).mean() + (d_qp**2).mean()), float(d_pq.mean() + d_qp.mean())


def coverage(surface_samples, observed_points, radius_m: float = 0.005) -> float:
    """Fraction of the true surface samples within radius_m of an observed point."""
    s = _points(surface_samples, "surface_samples")
    o = _points(observed_points, "observed_points")
    if len(o) == 0:
        return 0.0
    return float((cKDTree(o).query(s, k=1, distance_upper_bound=radius_m)[0] <= radius_m).mean())
