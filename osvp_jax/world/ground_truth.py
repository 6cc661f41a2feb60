"""Ground truth of the true object, for evaluation only: exact signed distance, normals, surface samples.

The planner never reads this module (it sees the world only through `Frame`s); metrics do.

Signed distance (exact, from the mesh; negative inside):
  * distance: the closest point on the triangle mesh. Triangles are bucketed by size (radius of
    their vertices about the centroid; bins doubling from 2x the median); per bucket, the k nearest
    centroids (KD-tree) are candidates, and the closest point on each is computed exactly (Ericson,
    Real-Time Collision Detection, 5.1.5). The result is certified exact when, in every bucket, the
    k-th centroid is farther than the best distance plus the bucket's largest radius (no other
    triangle can be closer); for points without that certificate (typically more than a few mm from
    the surface), every triangle whose centroid lies within (best distance + bucket radius) is
    tested: exact.
  * sign: the angle-weighted pseudo-normal of the closest feature (face, edge or vertex;
    Baerentzen & Aanaes 2005), exact for closed, consistently oriented meshes. The sign of an open
    mesh (`closed` False) is not meaningful.
Normal at a query point: the gradient of the signed distance, sign * (p - c) / |p - c| (c the closest
point): the face normal when c lies inside a face; within 1e-7 m of the surface, the pseudo-normal.
Surface samples: area-weighted uniform samples with their face normals (trimesh.sample).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
import trimesh
from scipy.spatial import cKDTree

_ON_SURFACE_M = 1e-7  # below this distance a point counts as on the surface (normal = pseudo-normal)
_CHUNK = 32768
_LEAST_BATCH = 256  # points refined at a time by `least_sdf`, nearest bound first


class SurfaceQuery(NamedTuple):
    """Per query point: signed distance [m], outward unit normal, closest surface point [m], its face."""

    sdf: np.ndarray  # (...,)
    normal: np.ndarray  # (..., 3)
    closest: np.ndarray  # (..., 3)
    face: np.ndarray  # (...,) int


def closest_points_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to points p, all (N, 3); returns (closest (N, 3), region (N,)).

    region: 0, 1, 2 the vertex a, b, c; 3 the edge ab, 4 the edge bc, 5 the edge ca; 6 the face interior.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ca = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = 1.0 / (va + vb + vc)
    conditions = [
        (d1 <= 0) & (d2 <= 0),  # vertex a
        (d3 >= 0) & (d4 <= d3),  # vertex b
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),  # edge ab
        (d6 >= 0) & (d5 <= d6),  # vertex c
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),  # edge ca
        (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),  # edge bc
    ]
    region = np.select(conditions, [0, 1, 3, 2, 5, 4], default=6)
    v, w = vb * denom, vc * denom
    out = a + ab * v[:, None] + ac * w[:, None]  # face interior
    out = np.where((region == 0)[:, None], a, out)
    out = np.where((region == 1)[:, None], b, out)
    out = np.where((region == 2)[:, None], c, out)
    out = np.where((region == 3)[:, None], a + ab * t_ab[:, None], out)
    out = np.where((region == 5)[:, None], a + ac * t_ca[:, None], out)
    out = np.where((region == 4)[:, None], b + (c - b) * t_bc[:, None], out)
    return out, region


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0, v / np.where(n > 0, n, 1.0), 0.0)


class GroundTruth:
    """Exact signed distance, normals and surface samples of a triangle mesh in the world frame.

    Build it from `Scene.object_mesh_world` (`GroundTruth.from_scene(scene)`) or any trimesh.
    Points are (..., 3) arrays [m] in the mesh's frame; results batch over the leading axes.
    """

    def __init__(self, mesh: trimesh.Trimesh, k: int = 16):
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError("GroundTruth needs a non-empty trimesh.Trimesh")
        self.mesh = mesh
        self.closed = bool(mesh.is_watertight)
        self._tri = np.asarray(mesh.triangles, np.float64)  # (F, 3, 3)
        self._faces = np.asarray(mesh.faces)
        centroids = self._tri.mean(axis=1)
        radius = np.linalg.norm(self._tri - centroids[:, None], axis=-1).max(axis=1)
        # Buckets of triangles by size (radius up to 2x the median, 2x-4x, 4x-8x, ...), one KD-tree of
        # centroids each, so that a few large triangles do not weaken the certificate of the rest.
        self._k = int(min(k, len(centroids)))
        r_med = float(np.median(radius))
        n_edges = int(np.ceil(np.log2(max(radius.max() / max(r_med, 1e-300), 2.0))))
        edges = r_med * 2.0 ** np.arange(1, n_edges + 1)
        label = np.searchsorted(edges, radius, side="left")
        self._buckets = []
        for b in range(len(edges) + 1):
            ids = np.nonzero(label == b)[0]
            if len(ids) == 0:
                continue
            self._buckets.append((cKDTree(centroids[ids]), ids, float(radius[ids].max()), int(min(self._k, len(ids)))))
        # Angle-weighted pseudo-normals of faces, edges and vertices (Baerentzen & Aanaes 2005).
        fn = np.asarray(mesh.face_normals, np.float64)
        self._face_normal = fn
        vn = np.zeros((len(mesh.vertices), 3))
        np.add.at(vn, self._faces.ravel(), (np.asarray(mesh.face_angles)[..., None] * fn[:, None, :]).reshape(-1, 3))
        self._vertex_normal = _unit(vn)
        edge_of_face = np.asarray(mesh.faces_unique_edges)  # (F, 3): edges (v0 v1), (v1 v2), (v2 v0)
        en = np.zeros((len(mesh.edges_unique), 3))
        np.add.at(en, edge_of_face.ravel(), np.repeat(fn, 3, axis=0))
        self._edge_normal = _unit(en)
        self._edge_of_face = edge_of_face

    @classmethod
    def from_scene(cls, scene) -> GroundTruth:
        """The ground truth of a Scene's object, in the world frame."""
        return cls(scene.object_mesh_world)

    @property
    def area(self) -> float:
        """Surface area [m^2]."""
        return float(self.mesh.area)

    def query(self, points) -> SurfaceQuery:
        """Signed distance, normal, closest point and face for points (..., 3) [m]."""
        p = np.asarray(points, np.float64)
        if p.ndim == 0 or p.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError("points must be finite (found NaN or inf)")
        batch = p.shape[:-1]
        flat = p.reshape(-1, 3)
        parts = [self._query_flat(flat[i : i + _CHUNK]) for i in range(0, len(flat), _CHUNK)] or [
            self._query_flat(flat)
        ]
        sdf, normal, closest, face = (np.concatenate(x) for x in zip(*parts))
        return SurfaceQuery(
            sdf.reshape(batch), normal.reshape(batch + (3,)), closest.reshape(batch + (3,)), face.reshape(batch)
        )

    def sdf(self, points) -> np.ndarray:
        """Signed distance [m] to the surface, negative inside, at points (..., 3); shape (...,)."""
        return self.query(points).sdf

    def normals(self, points) -> np.ndarray:
        """Outward unit normal (the SDF gradient) at points (..., 3); shape (..., 3)."""
        return self.query(points).normal

    def surface_samples(self, n: int, seed=0) -> tuple[np.ndarray, np.ndarray]:
        """n area-weighted uniform samples on the surface and their outward face normals, (n, 3) each."""
        if int(n) <= 0:
            raise ValueError(f"n must be a positive number of samples, got {n}")
        points, face = trimesh.sample.sample_surface(self.mesh, int(n), seed=seed)
        return np.asarray(points, np.float64), self._face_normal[face]

    def least_sdf(self, points, offsets=0.0) -> float:
        """min_i sdf(p_i) - offset_i [m] over points (N, 3) and offsets (N,) or a scalar: exactly the
        value of `(self.sdf(points) - offsets).min()`. On a closed mesh a point outside the mesh's
        bounding box lies outside, so its sdf is at least its distance bound: such points are refined
        in the order of their bounds, until the next bound cannot beat the least value found (robot
        spheres far from the object then cost a KD-tree query each, not a search over the triangles
        near them)."""
        p = np.asarray(points, np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise ValueError(f"points must have shape (N, 3) with N >= 1, got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError("points must be finite (found NaN or inf)")
        off = np.broadcast_to(np.asarray(offsets, np.float64), (len(p),))
        lo, hi = self.mesh.bounds
        least, far = np.inf, []
        for i in range(0, len(p), _CHUNK):
            pc, oc = p[i : i + _CHUNK], off[i : i + _CHUNK]
            nearest = self._nearest(pc)
            dist, bound = nearest[0], nearest[4]
            out = self.closed & (bound < dist) & np.any((pc < lo) | (pc > hi), axis=1)
            if (~out).any():
                phi = self._exact(pc[~out], *(x[~out] for x in nearest))[0]
                least = min(least, float((phi - oc[~out]).min()))
            far.append((pc[out], oc[out], [x[out] for x in nearest], np.minimum(dist, bound)[out] - oc[out]))
        pc, oc, lower = (np.concatenate([f[k] for f in far]) for k in (0, 1, 3))
        nearest = [np.concatenate([f[2][k] for f in far]) for k in range(5)]
        order = np.argsort(lower, kind="stable")
        for i in range(0, len(order), _LEAST_BATCH):
            rows = order[i : i + _LEAST_BATCH]
            if lower[rows[0]] >= least:  # no point left can go below the least value found
                break
            phi = self._exact(pc[rows], *(x[rows] for x in nearest))[0]
            least = min(least, float((phi - oc[rows]).min()))
        return least

    def _query_flat(self, p):
        return self._exact(p, *self._nearest(p))

    def _exact(self, p, dist, closest, region, face, bound):
        """Signed distance, normal, closest point and face from `_nearest`'s candidates (its arrays,
        updated in place): points without the certificate are refined."""
        uncertain = np.nonzero(bound < dist)[0]
        for i in range(0, len(uncertain), 1024):  # not certified: all triangles that could be closer
            rows = uncertain[i : i + 1024]
            dist[rows], closest[rows], region[rows], face[rows] = self._refine(p[rows], dist[rows])
        pseudo = self._pseudo_normal(face, region)
        diff = p - closest
        sign = np.where(np.einsum("ij,ij->i", diff, pseudo) < 0, -1.0, 1.0)
        on_surface = dist < _ON_SURFACE_M
        safe = np.where(on_surface, 1.0, dist)
        normal = np.where(on_surface[:, None], pseudo, sign[:, None] * diff / safe[:, None])
        return sign * dist, normal, closest, face

    def _refine(self, p, dist):
        """Exact closest point over every triangle whose centroid lies within dist + (bucket radius) of p."""
        pt, tri = [], []
        for tree, ids, r_max, _ in self._buckets:
            lists = tree.query_ball_point(p, dist + r_max, return_sorted=False)
            lens = np.fromiter(map(len, lists), np.int64, len(lists))
            pt.append(np.repeat(np.arange(len(p)), lens))
            tri.append(ids[np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(lens.sum()))])
        pt, tri = np.concatenate(pt), np.concatenate(tri)
        T = self._tri[tri]
        c, region = closest_points_on_triangles(p[pt], T[:, 0], T[:, 1], T[:, 2])
        d = np.linalg.norm(p[pt] - c, axis=1)
        order = np.lexsort((d, pt))
        first = order[np.r_[0, np.nonzero(np.diff(pt[order]))[0] + 1]]  # the nearest pair of each point
        return d[first], c[first], region[first], tri[first]

    def _nearest(self, p):
        """Closest point among each bucket's k nearest centroids, and the certificate bound."""
        n = len(p)
        cand, bound = [], np.full(n, np.inf)
        for tree, ids, r_max, kb in self._buckets:
            kq = kb
            dist_c, j = tree.query(p, k=kq)
            dist_c, j = dist_c.reshape(n, kq), j.reshape(n, kq)
            cand.append(ids[j])
            if kq < len(ids):  # the other triangles of this bucket are at least this far
                bound = np.minimum(bound, dist_c[:, -1] - r_max)
        idx = np.concatenate(cand, axis=1)
        k = idx.shape[1]
        tri = self._tri[idx].reshape(-1, 3, 3)
        pk = np.repeat(p, k, axis=0)
        c, region = closest_points_on_triangles(pk, tri[:, 0], tri[:, 1], tri[:, 2])
        d = np.linalg.norm(pk - c, axis=1).reshape(n, k)
        best = np.argmin(d, axis=1)
        rows = np.arange(n)
        return d[rows, best], c.reshape(n, k, 3)[rows, best], region.reshape(n, k)[rows, best], idx[rows, best], bound

    def _pseudo_normal(self, face, region):
        out = self._face_normal[face].copy()
        for r in (0, 1, 2):  # vertices
            m = region == r
            out[m] = self._vertex_normal[self._faces[face[m], r]]
        for r, e in ((3, 0), (4, 1), (5, 2)):  # edges ab, bc, ca
            m = region == r
            out[m] = self._edge_normal[self._edge_of_face[face[m], e]]
        return out
