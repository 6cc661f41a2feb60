"""From frames to what the planner needs: the object's points in the first frame, its region, the
planner's prior M_p (Sec. IV-B) and the set of surface points observed so far.

The object is found without ground truth: the table top is known work-cell geometry (its height),
the robot's own collision spheres at the frame's configuration are known from its model, and the
object is the largest cluster of what is left (connected components of the radius graph).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from osvp_jax.frames import Frame, backproject
from osvp_jax.pipeline.config import PerceptionConfig
from osvp_jax.planner import Prior
from osvp_jax.sdf import Region, SDFMap


class PerceptionError(ValueError):
    """The object could not be found or modelled (the trial fails with this reason)."""


def _scene_keep(p: np.ndarray, config: PerceptionConfig, robot_spheres=None) -> np.ndarray:
    keep = p[:, 2] > config.table_height + config.above_table
    if robot_spheres is not None and len(p):
        c, r = (np.asarray(a, np.float64) for a in robot_spheres)
        d = np.linalg.norm(p[:, None, :] - c[None], axis=-1) - r[None]
        keep &= d.min(axis=1) > config.self_margin
    return keep


def scene_points(frame: Frame, config: PerceptionConfig, robot_spheres=None) -> np.ndarray:
    """World points (N, 3) of `frame` that are neither table nor robot (robot_spheres: (centres (S, 3),
    radii (S,)) at the frame's configuration, or None)."""
    p, _ = backproject(frame)
    return p[_scene_keep(p, config, robot_spheres)]


def _largest_component(points: np.ndarray, radius: float) -> np.ndarray:
    n = len(points)
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return label == np.bincount(label).argmax()


def largest_cluster(points: np.ndarray, radius: float) -> np.ndarray:
    """The points (M, 3) of the largest connected component of the graph 'closer than radius'."""
    return points if len(points) == 0 else points[_largest_component(points, radius)]


def object_mask(frame: Frame, config: PerceptionConfig, robot_spheres=None, min_points: int = 30) -> np.ndarray:
    """(H, W) bool: the pixels on the object (the largest cluster of what is neither table nor robot);
    PerceptionError when the frame shows no object."""
    p, _ = backproject(frame)
    keep = _scene_keep(p, config, robot_spheres)
    idx = np.flatnonzero(keep)
    if len(idx):
        idx = idx[_largest_component(p[idx], config.cluster_radius)]
    if len(idx) < min_points:
        raise PerceptionError(
            f"the initial frame shows no object above the table: {len(idx)} points in the largest cluster "
            f"(need {min_points}); the camera may look past the object or be too close to it"
        )
    mask = np.zeros(frame.valid().sum(), bool)
    mask[idx] = True
    out = np.zeros(frame.valid().shape, bool)
    out[frame.valid()] = mask
    return out


def object_points(frame: Frame, config: PerceptionConfig, robot_spheres=None, min_points: int = 30) -> np.ndarray:
    """The object's points in `frame` [m]; PerceptionError when the frame shows no object."""
    return backproject(segmented(frame, object_mask(frame, config, robot_spheres, min_points)))[0]


def segmented(frame: Frame, mask: np.ndarray) -> Frame:
    """The frame with its depth kept only on `mask` (the rest invalid: free space for the SDF)."""
    return dataclasses.replace(frame, depth=np.where(mask, np.asarray(frame.depth), 0.0).astype(np.float32))


def mirrored_points(points: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """The visible points mirrored through their farthest depth along the horizontal viewing
    direction: the unseen back, assumed as deep as the visible part (the symmetry prior of fit_prior)."""
    view = points.mean(0) - np.asarray(T_world_cam, np.float64)[:3, 3]
    view[2] = 0.0
    n = np.linalg.norm(view)
    a = view / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])
    t = points @ a
    return points + (2.0 * (t.max() - t))[:, None] * a


def object_region(points: np.ndarray, T_world_cam: np.ndarray, config: PerceptionConfig) -> Region:
    """An axis-aligned box around the object seen from one view: the visible points and their mirror
    image (`mirrored_points`), down to the table, plus `map_region_margin`. PerceptionError if the visible
    points alone span more than `max_extent` (the mirror doubles the depth of an object seen end-on,
    a 20 cm banana or scissors pointing at the camera, so it does not count)."""
    seen = np.ptp(points, axis=0)
    seen[2] = points[:, 2].max() - config.table_height
    if np.any(seen > config.max_extent):
        raise PerceptionError(
            f"the object's visible points span {np.round(seen, 3).tolist()} m, more than max_extent "
            f"{config.max_extent} m: this is not an object on the table (or the table height is wrong)"
        )
    allp = np.concatenate([points, mirrored_points(points, T_world_cam)])
    lo = allp.min(0) - config.map_region_margin
    hi = allp.max(0) + config.map_region_margin
    lo[2] = config.table_height + config.above_table / 2  # the table is not the object
    return Region(tuple((lo + hi) / 2), tuple((hi - lo) / 2))


def prior_from_map(
    prior_map: SDFMap,
    voxel_size: float,
    mesh_voxel: float,
    evidence=None,
    evidence_radius: float = 0.03,
    table_height: float | None = None,
) -> Prior:
    """The planner's M_p from the SDF stage: surface points and normals of the voxelized phi and its
    marching-cubes mesh (Sec. IV-B); centre = the mesh's bounding-box centre. With `evidence` (E, 3),
    the visible points and their assumed back, surface points farther than evidence_radius [m] from
    all of them are dropped: the network's guesses where the frame says nothing (region corners
    outside the view) are not planned for. With table_height, the downward-facing points within 2 cm
    of the table (the underside the object stands on, never seen nor reachable) are dropped too."""
    try:
        mesh = prior_map.mesh(voxel_size=mesh_voxel)
    except ValueError as err:
        raise PerceptionError(f"the prior M_p has no surface: {err}") from err
    vox = prior_map.voxelize(voxel_size=voxel_size)
    pts, nrm = vox.surface_points, vox.surface_normals
    if evidence is not None and len(pts):
        d, _ = cKDTree(np.asarray(evidence, np.float64)).query(pts, distance_upper_bound=evidence_radius)
        pts, nrm = pts[np.isfinite(d)], nrm[np.isfinite(d)]
    if len(pts):  # orient the normals like the closed marching-cubes mesh's nearest faces (outward)
        _, _, face = trimesh.proximity.closest_point(mesh, pts)
        n_face = mesh.face_normals[face]
        dot = np.einsum("ij,ij->i", nrm, n_face)
        nrm = np.where((dot < 0.3)[:, None], n_face, nrm)
        # a degenerate marching-cubes face has a zero normal (trimesh), as has a voxel where grad phi
        # vanishes: such points have no direction to be seen from, and are dropped
        unit = np.linalg.norm(nrm, axis=1) > 0.5
        pts, nrm = pts[unit], nrm[unit]
    if table_height is not None:
        keep = ~((pts[:, 2] < table_height + 0.02) & (nrm[:, 2] < -0.5))
        pts, nrm = pts[keep], nrm[keep]
    if len(pts) < 10:
        raise PerceptionError(f"the prior M_p has only {len(pts)} surface voxels near the observed object")
    center = (pts.min(0) + pts.max(0)) / 2
    return Prior(pts, nrm, mesh, center)


def point_normals(points: np.ndarray, viewpoint: np.ndarray, k: int = 10) -> np.ndarray:
    """Unit normals (N, 3) of a point cloud (N, 3) by PCA of each point's k nearest neighbours (the
    direction of least variance), oriented toward the viewpoint (3,) that saw them."""
    n = len(points)
    if n == 0:
        return np.zeros((0, 3))
    k = min(k, n)
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx.reshape(n, k)] - points[idx.reshape(n, k)].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    normal = vecs[:, :, 0]
    flip = np.einsum("ij,ij->i", normal, np.asarray(viewpoint) - points) < 0
    return np.where(flip[:, None], -normal, normal)


class FreeSpaceCarving:
    """Which of the prior's surface points the frames have shown to be free space: a point whose pixel
    measured a depth beyond it by more than `margin` [m] lies on a ray that passed through it (space
    carving). M_p guesses the unseen back of the object; where that guess stands in front of the real
    surface, observed points are too far from it to replace it (current_surface's replace_radius),
    and the replanner would keep the camera at d* from a phantom surface.

    With `table_height` [m] given, a point whose pixel saw the table (its ray ended less than
    `above_table` [m] above it) is carved too when it lies no more than `margin` past that end: a
    prior point on the table top, which the depth-beyond rule can never remove, since every ray
    through it ends on the table at its own depth."""

    def __init__(
        self, points: np.ndarray, margin: float = 0.015, table_height: float | None = None, above_table: float = 0.004
    ):
        self.points = np.asarray(points, np.float64).reshape(-1, 3)
        self.margin = float(margin)
        self.table_height = None if table_height is None else float(table_height)
        self.above_table = float(above_table)
        self.free = np.zeros(len(self.points), bool)

    def add(self, frame: Frame) -> int:
        """Carve with one frame (its valid depths, including the table's); returns how many points were new."""
        T = np.asarray(frame.T_world_cam, np.float64)
        p = (self.points - T[:3, 3]) @ T[:3, :3]  # camera frame
        k = frame.intrinsics
        z = p[:, 2]
        u, v = (np.round(x).astype(np.int64) for x in k.project(p))
        inside = (z > 1e-6) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        u, v = np.clip(u, 0, k.width - 1), np.clip(v, 0, k.height - 1)
        depth = np.asarray(frame.depth, np.float64)[v, u]
        measured = inside & np.isfinite(depth) & (depth > 0)
        free = depth > z + self.margin
        if self.table_height is not None:
            ray = k.pixel_directions()[v, u]  # through the pixel's centre, z = 1
            hit = ray * np.where(measured, depth, 0.0)[:, None]  # where the pixel's ray ended (camera frame)
            hit_z = hit @ T[2, :3] + T[2, 3]  # its height in the world
            free |= (hit_z < self.table_height + self.above_table) & (z < depth + self.margin)
        carved = measured & free & ~self.free
        self.free |= carved
        return int(carved.sum())


class ObservedPoints:
    """The surface points observed so far, one per voxel (insertion order) with PCA normals, for the
    replanner's surface estimate and for the fused point cloud."""

    def __init__(self, region: Region, config: PerceptionConfig):
        self.region = region
        self.config = config
        self._keys: dict[tuple, int] = {}
        self._points: list[np.ndarray] = []
        self._normals: list[np.ndarray] = []
        self.all_points: list[np.ndarray] = []  # every object point of every frame (the fused cloud)

    def add(self, frame: Frame) -> int:
        """Add the frame's points inside the region (above the table); returns how many voxels were new."""
        p, _ = backproject(frame)
        p = p[self.region.contains(p)]
        self.all_points.append(p.astype(np.float32))
        normals = point_normals(p, np.asarray(frame.T_world_cam)[:3, 3])
        keys = np.floor(p / self.config.observed_voxel).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)  # the frame's first point in each voxel
        new = 0
        for i in np.sort(first):  # in the frame's order
            key = tuple(keys[i])
            if key not in self._keys:
                self._keys[key] = len(self._points)
                self._points.append(p[i])
                self._normals.append(normals[i])
                new += 1
        return new

    def __len__(self) -> int:
        return len(self._points)

    def points(self) -> np.ndarray:
        """The observed surface points, one per voxel (M, 3) [m]."""
        return np.asarray(self._points, np.float64).reshape(-1, 3)

    def normals(self) -> np.ndarray:
        """Their unit normals (M, 3), toward the camera that first saw them."""
        return np.asarray(self._normals, np.float64).reshape(-1, 3)

    def cloud(self) -> np.ndarray:
        return np.concatenate(self.all_points) if self.all_points else np.zeros((0, 3), np.float32)
