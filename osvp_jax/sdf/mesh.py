"""Meshes and voxels of a trained SDF (Section IV-B: "processed by the marching cubes algorithm
[21], which extracts a polygonal mesh that is voxelized and corresponds to M_p").

The grid covers the object region plus two voxels, where phi > 0 by construction (the region
clip of `osvp_jax.sdf.network.sdf`), so the marching-cubes surface is closed.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import skimage.measure
import trimesh
from scipy.spatial import cKDTree

from osvp_jax import numerics
from osvp_jax.sdf import query


def _grid(region, voxel_size: float, pad: int):
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    lo = region.lo - pad * voxel_size
    n = np.ceil((region.hi + pad * voxel_size - lo) / voxel_size).astype(int) + 1
    if np.prod(n) > 64_000_000:
        raise ValueError(f"voxel_size {voxel_size} m gives a {tuple(n)} grid; choose a larger one")
    axes = [lo[i] + voxel_size * np.arange(n[i]) for i in range(3)]
    return lo, n, axes


def _eval(sdf_map, points: np.ndarray, chunk: int = 65536, grads: bool = False):
    out, out_g = [], []
    dtype = sdf_map.params.center.dtype
    for i in range(0, len(points), chunk):
        block = np.zeros((chunk, 3), np.float32)  # one shape: one compilation
        m = min(chunk, len(points) - i)
        block[:m] = points[i : i + m]
        if grads:
            phi, g = query.sdf_values_and_grads(sdf_map.network, sdf_map.params, jnp.asarray(block, dtype))
            out_g.append(np.asarray(g)[:m])
        else:
            phi = query.sdf_values(sdf_map.network, sdf_map.params, jnp.asarray(block, dtype))
        out.append(np.asarray(phi)[:m])
    phi = np.concatenate(out) if out else np.zeros(0)
    return (phi, np.concatenate(out_g)) if grads else phi


def phi_at(sdf_map, points) -> np.ndarray:
    """phi [m] of the map at any number of points (N, 3) [m], in blocks of one shape (one compilation)."""
    return _eval(sdf_map, np.asarray(points, np.float32).reshape(-1, 3))


def sdf_grid(sdf_map, voxel_size: float, pad: int = 2):
    """phi sampled on a grid over the region: (values (nx, ny, nz), origin (3,)) [m]."""
    lo, n, axes = _grid(sdf_map.region, voxel_size, pad)
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return _eval(sdf_map, pts).reshape(tuple(n)), lo


def extract_mesh(sdf_map, voxel_size: float = 0.004) -> trimesh.Trimesh:
    """The zero level set by skimage's marching cubes, outward-facing, in the world frame [m]."""
    vol, lo = sdf_grid(sdf_map, voxel_size)
    if not (vol.min() < 0 < vol.max()):
        raise ValueError(f"phi has no zero crossing in the region (min {vol.min():.4f}, max {vol.max():.4f} m)")
    verts, faces, _, _ = skimage.measure.marching_cubes(vol, level=0.0, spacing=(voxel_size,) * 3)
    # skimage already shares vertices between faces; trimesh's merging of near vertices would break
    # the closed surface at near-degenerate triangles, so the mesh is kept as marching cubes made it.
    mesh = trimesh.Trimesh(verts + lo, faces, process=False)
    if mesh.is_volume and mesh.volume < 0:
        mesh.invert()
    return mesh


def observed_part(mesh: trimesh.Trimesh, points: np.ndarray, radius: float) -> trimesh.Trimesh:
    """The faces of `mesh` whose centroid lies within `radius` [m] of an observed point (P, 3).

    A map learned from depth frames has a zero level set also where no ray ever reached (the back of
    the region, the object's underside): the network's unconstrained guess there. Keeping only what
    lies near the measured surface is the reconstruction proper; an empty point set gives an empty mesh.
    """
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    points = np.asarray(points, np.float64).reshape(-1, 3)
    keep = np.zeros(len(mesh.faces), bool)
    if len(points) and len(keep):
        dist, _ = cKDTree(points).query(mesh.triangles_center, distance_upper_bound=radius)
        keep = np.isfinite(dist)
    if not keep.any():
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int), process=False)
    return mesh.submesh([np.flatnonzero(keep)], append=True)


@dataclasses.dataclass(frozen=True)
class VoxelGrid:
    """Voxelized M_p for the view planner (Section III: M_p and its surface points P_surf)."""

    occupancy: np.ndarray  # (nx, ny, nz) bool, phi(voxel centre) <= 0
    origin: np.ndarray  # (3,) centre of voxel (0, 0, 0), world [m]
    voxel_size: float  # [m]
    surface_index: np.ndarray  # (M, 3) int, occupied voxels with a free 6-neighbour
    surface_points: np.ndarray  # (M, 3) their centres projected onto phi = 0: p - phi n [m]
    surface_normals: np.ndarray  # (M, 3) unit outward normals grad phi / ||grad phi||

    def centers(self, index: np.ndarray) -> np.ndarray:
        return self.origin + self.voxel_size * np.asarray(index, float)


def voxelize(sdf_map, voxel_size: float = 0.005) -> VoxelGrid:
    """Occupancy of phi over the region and the surface voxels' points and normals."""
    vol, lo = sdf_grid(sdf_map, voxel_size, pad=1)
    occ = vol <= 0.0
    padded = np.pad(occ, 1, constant_values=False)
    free_nb = np.zeros_like(occ)
    for ax in range(3):
        for s in (-1, 1):
            free_nb |= ~np.roll(padded, s, axis=ax)[1:-1, 1:-1, 1:-1]
    surf = np.argwhere(occ & free_nb)
    centers = lo + voxel_size * surf
    phi, g = _eval(sdf_map, centers, grads=True)
    n = np.asarray(numerics.safe_normalize(jnp.asarray(g), query.NORMAL_MIN_SQ))
    return VoxelGrid(occ, lo, float(voxel_size), surf, centers - phi[:, None] * n, n)
