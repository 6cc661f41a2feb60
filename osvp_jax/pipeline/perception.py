"""From frames to what the planner needs: the object's points in the first frame, its region, the
planner's prior M_p (Sec. IV-B) and the set of surface points observed so far.

The object is found without ground truth: the table top is known work-cell geometry (its height),
the robot's own collision spheres at the frame's configuration are known from its model, and the
object is the largest cluster of what is left (connected components of the radius graph).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from osvp_jax.frames import Frame, backproject
from osvp_jax.pipeline.config import PerceptionConfig
from osvp_jax.planner import Prior
from osvp_jax.sdf import Region, SDFMap


class PerceptionError(ValueError):
    """The object could not be found or modelled (the trial fails with this reason)."""


def scene_points(frame: Frame, config: PerceptionConfig, robot_spheres=None) -> np.ndarray:
    """World points (N, 3) of `frame` that are neither table nor robot (robot_spheres: (centres (S, 3),
    radii (S,)) at the frame's configuration, or None)."""
    p, _ = backproject(frame)
    keep = p[:, 2] > config.table_height + config.above_table
    if robot_spheres is not None and len(p):
        c, r = (np.asarray(a, np.float64) for a in robot_spheres)
        d = np.linalg.norm(p[:, None, :] - c[None], axis=-1) - r[None]
        keep &= d.min(axis=1) > config.self_margin
    return p[keep]


def largest_cluster(points: np.ndarray, radius: float) -> np.ndarray:
    """The points (M, 3) of the largest connected component of the graph 'closer than radius'."""
    if len(points) == 0:
        return points
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    n = len(points)
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return points[label == np.bincount(label).argmax()]


def object_points(frame: Frame, config: PerceptionConfig, robot_spheres=None, min_points: int = 30) -> np.ndarray:
    """The object's points in `frame` [m]; PerceptionError when the frame shows no object."""
    pts = largest_cluster(scene_points(frame, config, robot_spheres), config.cluster_radius)
    if len(pts) < min_points:
        raise PerceptionError(
            f"the initial frame shows no object above the table: {len(pts)} points in the largest cluster "
            f"(need {min_points}); the camera may look past the object or be too close to it"
        )
    return pts


def object_region(points: np.ndarray, T_world_cam: np.ndarray, config: PerceptionConfig) -> Region:
    """An axis-aligned box around the object seen from one view: the visible points, the same points
    mirrored through the farthest visible depth along the horizontal viewing direction (the unseen
    back, as deep as the object is wide), down to the table, plus `region_margin`."""
    view = points.mean(0) - np.asarray(T_world_cam, np.float64)[:3, 3]
    view[2] = 0.0
    n = np.linalg.norm(view)
    a = view / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])
    t = points @ a
    mirrored = points + (2.0 * (t.max() - t))[:, None] * a
    allp = np.concatenate([points, mirrored])
    lo = allp.min(0) - config.region_margin
    hi = allp.max(0) + config.region_margin
    lo[2] = config.table_height + config.above_table / 2  # the table is not the object
    if np.any(hi - lo > config.max_extent):
        raise PerceptionError(
            f"the object's box {np.round(hi - lo, 3).tolist()} m exceeds max_extent {config.max_extent} m: "
            "this is not an object on the table (or the table height is wrong)"
        )
    return Region(tuple((lo + hi) / 2), tuple((hi - lo) / 2))


def prior_from_map(prior_map: SDFMap, voxel_size: float, mesh_voxel: float) -> Prior:
    """The planner's M_p from the SDF stage: surface points and normals of the voxelized phi and its
    marching-cubes mesh (Sec. IV-B); centre = the mesh's bounding-box centre."""
    try:
        mesh = prior_map.mesh(voxel_size=mesh_voxel)
    except ValueError as err:
        raise PerceptionError(f"the prior M_p has no surface: {err}") from err
    vox = prior_map.voxelize(voxel_size=voxel_size)
    if len(vox.surface_points) < 10:
        raise PerceptionError(f"the prior M_p has only {len(vox.surface_points)} surface voxels")
    return Prior(vox.surface_points, vox.surface_normals, mesh, mesh.bounds.mean(axis=0))


class ObservedPoints:
    """The surface points observed so far, one per voxel (insertion order), for the replanner's
    blend of the online map with the prior and for the fused point cloud."""

    def __init__(self, region: Region, config: PerceptionConfig):
        self.region = region
        self.config = config
        self._keys: dict[tuple, int] = {}
        self._points: list[np.ndarray] = []
        self.all_points: list[np.ndarray] = []  # every object point of every frame (the fused cloud)

    def add(self, frame: Frame) -> int:
        """Add the frame's points inside the region (above the table); returns how many voxels were new."""
        p, _ = backproject(frame)
        p = p[self.region.contains(p)]
        self.all_points.append(p.astype(np.float32))
        keys = np.floor(p / self.config.observed_voxel).astype(np.int64)
        new = 0
        for key, point in zip(map(tuple, keys), p):
            if key not in self._keys:
                self._keys[key] = len(self._points)
                self._points.append(point)
                new += 1
        return new

    def __len__(self) -> int:
        return len(self._points)

    def points(self) -> np.ndarray:
        """The observed surface points, one per voxel (M, 3) [m]."""
        return np.asarray(self._points, np.float64).reshape(-1, 3)

    def cloud(self) -> np.ndarray:
        return np.concatenate(self.all_points) if self.all_points else np.zeros((0, 3), np.float32)
