#!/usr/bin/env python
"""Fit the Panda's collision-sphere set from the MuJoCo Menagerie collision geometry.

For every body of the arm (link0..link7, hand, left_finger, right_finger) the script

1. reads the body's collision geometry from the Menagerie model (mesh files, with the geoms'
   pos/quat/scale applied, so everything is in the body's own frame; for the fingers the
   finger visual meshes finger_0/finger_1 as convex hulls plus the fingertip pad boxes),
2. samples the solid densely: area-weighted points on its surface (plus the mesh vertices) and
   points inside it (rejection sampling with a winding-number inside test),
3. places K centres by k-means (scipy kmeans2, k-means++ init) on the interior points, trying a
   few fixed seeds and keeping the one with the least protrusion,
4. gives every centre the radius that covers the surface and interior points nearest to it, then
   alternately shrinks each radius to what the union still needs and nudges each centre by a
   small pattern search that lowers its protrusion while keeping every sample covered,
5. reports per body: sphere count, coverage of an independent surface sample, and how far the
   union of spheres extends outside the solid ("protrusion").

Everything is deterministic (fixed seeds) and runs in well under a minute on a laptop CPU.
Only the fitted numbers are written; nothing of the Menagerie model is copied.

    python kinematics/tools/fit_spheres.py [--menagerie DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import mujoco
import numpy as np
import trimesh
from scipy.cluster.vq import kmeans2

REPO = Path(__file__).resolve().parents[2]

# Bodies in MJCF order with their sphere budget (close to cuRobo's Panda sphere set).
BUDGET = {
    "link0": 2,
    "link1": 4,
    "link2": 4,
    "link3": 4,
    "link4": 4,
    "link5": 13,
    "link6": 3,
    "link7": 5,
    "hand": 18,
    "left_finger": 2,
    "right_finger": 2,
}
# Extra visual meshes used as solids for a body (the rubber fingertip pad).
EXTRA_MESHES = {"left_finger": ["finger_1"], "right_finger": ["finger_1"]}

N_SURFACE = 20000  # fit samples on the surface per body
N_VOLUME = 8000  # fit samples inside the solid per body
N_CHECK = 20000  # independent surface samples for the coverage report
N_SPHERE_DIRS = 192  # points per sphere surface for the protrusion estimate
KMEANS_SEEDS = range(8)
SEED = 0


# ----------------------------------------------------------------------------- geometry helpers
MIN_RADIUS = 0.005  # m


def quat_to_mat(q):
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def box_mesh(half, pos, quat):
    m = trimesh.creation.box(extents=2 * np.asarray(half, float))
    T = np.eye(4)
    T[:3, :3] = quat_to_mat(quat)
    T[:3, 3] = pos
    m.apply_transform(T)
    return m


def sample_surface(tris, n, rng):
    """Area-weighted uniform samples on a triangle soup (F, 3, 3), by trimesh, seeded from rng."""
    soup = trimesh.Trimesh(vertices=tris.reshape(-1, 3), faces=np.arange(3 * len(tris)).reshape(-1, 3), process=False)
    return trimesh.sample.sample_surface(soup, n, seed=int(rng.integers(2**31)))[0]


def winding_number(points, tris, chunk=4096):
    """Generalised winding number of closed triangle meshes (|w| ~ 1 inside, ~0 outside)."""
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, None, :]
        abc = tris[None] - p  # (n, F, 3, 3)
        a, b, c = abc[:, :, 0], abc[:, :, 1], abc[:, :, 2]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("nfi,nfi->nf", a, b) * lc
            + np.einsum("nfi,nfi->nf", b, c) * la
            + np.einsum("nfi,nfi->nf", c, a) * lb
        )
        out[s : s + chunk] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out


def point_triangle_distance(points, tris, chunk=2048):
    """Unsigned distance from each point to the nearest triangle (Ericson's closest point)."""
    out = np.empty(len(points))
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    ab, ac = b - a, c - a
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, :]
        ap = p - a
        d1, d2 = (ap * ab).sum(-1), (ap * ac).sum(-1)
        bp = p - b
        d3, d4 = (bp * ab).sum(-1), (bp * ac).sum(-1)
        cp = p - c
        d5, d6 = (cp * ab).sum(-1), (cp * ac).sum(-1)
        va = d3 * d6 - d5 * d4
        vb = d5 * d2 - d1 * d6
        vc = d1 * d4 - d3 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = 1.0 / (va + vb + vc)
            v = vb * denom
            w = vc * denom
            q = a + v[..., None] * ab + w[..., None] * ac  # interior of the face
            # edge regions
            t_ab = d1 / (d1 - d3)
            q = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[..., None], a + t_ab[..., None] * ab, q)
            t_ac = d2 / (d2 - d6)
            q = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[..., None], a + t_ac[..., None] * ac, q)
            t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            q = np.where(
                ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[..., None],
                b + t_bc[..., None] * (c - b),
                q,
            )
        # vertex regions
        q = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, q)
        q = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, q)
        q = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, q)
        out[s : s + chunk] = np.sqrt(((p - q) ** 2).sum(-1)).min(axis=1)
    return out


def fibonacci_sphere(n):
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


class Solid:
    """Union of closed triangle meshes (one body's collision geometry, in the body frame)."""

    def __init__(self, meshes, extra_surfaces=()):
        self.meshes = meshes
        self.tris = [np.asarray(m.triangles) for m in meshes]
        self.all_tris = np.concatenate(self.tris)
        # surfaces to be covered: the solids' boundaries plus e.g. a raw non-closed mesh
        self.surface_tris = np.concatenate([self.all_tris, *[np.asarray(t) for t in extra_surfaces]])
        self.lo = self.all_tris.reshape(-1, 3).min(0)
        self.hi = self.all_tris.reshape(-1, 3).max(0)

    def inside(self, p):
        ins = np.zeros(len(p), bool)
        for t in self.tris:
            ins |= np.abs(winding_number(p, t)) > 0.5
        return ins

    def outside_distance(self, p):
        """0 inside the union, else the distance to it (min over the member solids)."""
        d = np.zeros(len(p))
        out = ~self.inside(p)
        if out.any():
            d[out] = np.min([point_triangle_distance(p[out], t) for t in self.tris], axis=0)
        return d

    def sample_volume(self, n, rng):
        pts = []
        while sum(len(x) for x in pts) < n:
            c = self.lo + (self.hi - self.lo) * rng.random((n, 3))
            pts.append(c[self.inside(c)])
        return np.concatenate(pts)[:n]


# ----------------------------------------------------------------------------- Menagerie input
def load_solids(menagerie: Path):
    """Collision geometry of each body, in the body frame, from the Menagerie MJCF."""
    spec = mujoco.MjSpec.from_file(str(menagerie / "panda.xml"))
    meshdir = menagerie / (spec.meshdir or ".")
    mesh_files = {m.name: (meshdir / m.file, np.asarray(m.scale)) for m in spec.meshes}
    for m in spec.meshes:
        if np.any(np.asarray(m.refpos) != 0) or np.any(np.asarray(m.refquat) != [1, 0, 0, 0]):
            raise ValueError(f"mesh {m.name} has refpos/refquat; not handled")

    def load_mesh(name, pos=(0, 0, 0), quat=(1, 0, 0, 0)):
        path, scale = mesh_files[name]
        m = trimesh.load(path, force="mesh")
        m.apply_scale(scale)
        T = np.eye(4)
        T[:3, :3] = quat_to_mat(quat)
        T[:3, 3] = pos
        m.apply_transform(T)
        return m

    solids, notes = {}, {}
    for body in spec.bodies:
        if body.name not in BUDGET:
            continue
        meshes, extra, desc = [], [], []
        for g in body.geoms:
            if g.contype == 0 and g.conaffinity == 0:
                continue  # visual geom
            if g.type == mujoco.mjtGeom.mjGEOM_MESH:
                m = load_mesh(g.meshname, g.pos, g.quat)
                if m.is_watertight:
                    meshes.append(m)
                    desc.append(g.meshname)
                else:  # MuJoCo collides with the convex hull of a mesh anyway
                    meshes.append(m.convex_hull)
                    extra.append(m.triangles)
                    desc.append(f"hull({g.meshname})")
            elif g.type == mujoco.mjtGeom.mjGEOM_BOX:
                meshes.append(box_mesh(g.size, g.pos, g.quat))
                desc.append("box")
            else:
                raise ValueError(f"unhandled collision geom type {g.type} on {body.name}")
        for name in EXTRA_MESHES.get(body.name, []):
            m = load_mesh(name)  # visual geoms of the Menagerie model have identity pos/quat
            meshes.append(m.convex_hull)
            extra.append(m.triangles)
            desc.append(f"hull({name})")
        solids[body.name] = Solid(meshes, extra)
        notes[body.name] = " + ".join(f"{d} x{desc.count(d)}" if desc.count(d) > 1 else d for d in dict.fromkeys(desc))
    missing = set(BUDGET) - set(solids)
    if missing:
        raise ValueError(f"bodies not found in Menagerie model: {sorted(missing)}")
    return solids, notes


# ----------------------------------------------------------------------------- fitting
def required_radii(centres, radii, pts, order=None):
    """Shrink each radius (in turn) to what still keeps every point covered by the union."""
    radii = radii.copy()
    d = np.linalg.norm(pts[:, None, :] - centres[None], axis=2)  # (N, K)
    order = np.argsort(-radii) if order is None else order
    for k in order:
        others = np.delete(np.arange(len(centres)), k)
        covered = (d[:, others] <= radii[others]).any(axis=1) if len(others) else np.zeros(len(pts), bool)
        radii[k] = d[~covered, k].max() if (~covered).any() else 0.0
    return radii


def sphere_protrusion(solid, c, r, centres, radii, k, dirs):
    """Outside distances of the exposed part of sphere k's surface (not inside other spheres)."""
    p = c + r * dirs
    others = np.delete(np.arange(len(centres)), k)
    if len(others):
        exposed = ~(np.linalg.norm(p[:, None] - centres[others][None], axis=2) < radii[others]).any(1)
        p = p[exposed]
    if len(p) == 0:
        return np.zeros(0)
    return solid.outside_distance(p)


def union_protrusion(solid, centres, radii, dirs):
    out = [sphere_protrusion(solid, centres[k], radii[k], centres, radii, k, dirs) for k in range(len(centres))]
    return np.concatenate(out)


def sphere_cost(solid, c, r, centres, radii, k, dirs):
    """Protrusion integrated over the exposed surface of sphere k (area-weighted mean)."""
    d = sphere_protrusion(solid, c, r, centres, radii, k, dirs)
    return (4 * np.pi * r * r / len(dirs)) * d.sum()


def refine(solid, centres, radii, pts, dirs, steps=(0.004, 0.002, 0.001)):
    """Pattern search on each centre: accept moves that lower its protrusion (coverage kept)."""
    moves = np.concatenate([np.eye(3), -np.eye(3)])
    d = np.linalg.norm(pts[:, None, :] - centres[None], axis=2)
    for step in steps:
        for k in range(len(centres)):
            others = np.delete(np.arange(len(centres)), k)
            covered = (d[:, others] <= radii[others]).any(axis=1) if len(others) else np.zeros(len(pts), bool)
            mine = pts[~covered]
            if len(mine) == 0:
                continue
            best = sphere_cost(solid, centres[k], radii[k], centres, radii, k, dirs)
            improved = True
            while improved:
                improved = False
                for mv in moves:
                    c = centres[k] + step * mv
                    r = np.linalg.norm(mine - c, axis=1).max()
                    cost = sphere_cost(solid, c, r, centres, radii, k, dirs)
                    if cost < best - 1e-12:
                        best, centres[k], radii[k], improved = cost, c, r, True
                        d[:, k] = np.linalg.norm(pts - c, axis=1)
                        break
        radii = required_radii(centres, radii, pts)
        d = np.linalg.norm(pts[:, None, :] - centres[None], axis=2)
    return centres, radii


def fit_body(solid, k, rng_seed):
    rng = np.random.default_rng(rng_seed)
    surf = np.concatenate([sample_surface(solid.surface_tris, N_SURFACE, rng), solid.surface_tris.reshape(-1, 3)])
    vol = solid.sample_volume(N_VOLUME, rng)
    pts = np.concatenate([surf, vol])  # everything to be covered
    dirs = fibonacci_sphere(64)  # coarse, for choosing among k-means seeds and for the refinement
    best = None
    for s in KMEANS_SEEDS:
        centres, _ = kmeans2(vol, k, minit="++", seed=int(rng_seed * 100 + s))
        if len(np.unique(centres.round(6), axis=0)) < k:
            continue
        lab = np.linalg.norm(pts[:, None] - centres[None], axis=2).argmin(1)
        radii = np.array([np.linalg.norm(pts[lab == j] - centres[j], axis=1).max() for j in range(k)])
        radii = required_radii(centres, radii, pts)
        prot = union_protrusion(solid, centres, radii, dirs)
        score = prot.mean() + 0.1 * radii.mean()
        if best is None or score < best[0]:
            best = (score, centres.copy(), radii.copy())
    _, centres, radii = best
    centres, radii = refine(solid, centres, radii, pts, dirs)
    keep = radii >= MIN_RADIUS  # a sphere the others made redundant (shrunk to ~0) is dropped
    return centres[keep], radii[keep]


def report(solid, centres, radii, seed):
    rng = np.random.default_rng(seed)
    chk = sample_surface(solid.surface_tris, N_CHECK, rng)
    gap = (np.linalg.norm(chk[:, None] - centres[None], axis=2) - radii).min(1)  # >0: not covered
    prot = union_protrusion(solid, centres, radii, fibonacci_sphere(N_SPHERE_DIRS))
    return {
        "cov0": float((gap <= 0).mean()),
        "cov1": float((gap <= 0.001).mean()),
        "gap_max": float(max(gap.max(), 0.0)),
        "prot_mean": float(prot.mean()) if len(prot) else 0.0,
        "prot_p95": float(np.percentile(prot, 95)) if len(prot) else 0.0,
        "prot_max": float(prot.max()) if len(prot) else 0.0,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--menagerie",
        type=Path,
        default=REPO.parent / "shared" / "reference" / "franka_emika_panda",
        help="MuJoCo Menagerie franka_emika_panda directory (default: ../shared/reference/franka_emika_panda "
        "relative to the repository root)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=REPO / "kinematics" / "panda" / "panda_spheres.json",
        help="output JSON (default: kinematics/panda/panda_spheres.json)",
    )
    ap.add_argument("--decimals", type=int, default=5, help="rounding of centres/radii in metres (default 5)")
    args = ap.parse_args(argv)

    t0 = time.time()
    solids, notes = load_solids(args.menagerie)
    spheres, rows = [], []
    fitted = {}
    for i, (body, k) in enumerate(BUDGET.items()):
        twin = next((b for b in fitted if np.array_equal(solids[b].surface_tris, solids[body].surface_tris)), None)
        if twin is not None and len(fitted[twin][0]) == k:
            centres, radii = fitted[twin]  # identical geometry (right finger = left finger): same spheres
        else:
            centres, radii = fit_body(solids[body], k, SEED + i)
        fitted[body] = (centres, radii)
        # round outward so that rounding never uncovers a sample
        centres = np.round(centres, args.decimals)
        radii = np.ceil(radii * 10**args.decimals) / 10**args.decimals + 10.0**-args.decimals
        rows.append((body, len(radii), notes[body], report(solids[body], centres, radii, 1000 + i)))
        for c, r in zip(centres, radii):
            spheres.append(
                {
                    "body": body,
                    "center": [round(float(x), args.decimals) for x in c],
                    "radius": round(float(r), args.decimals),
                }
            )

    data = {
        "description": (
            "Collision spheres of the Franka Panda, fitted by kinematics/tools/fit_spheres.py to the MuJoCo "
            "Menagerie collision geometry (link meshes; fingers: hulls of the finger meshes + pad boxes, "
            "fingers closed). Per body: k-means of interior samples -> centres, radius = cover all surface "
            "and interior samples, then shrink/pattern-search to reduce protrusion. Units: metres. "
            "Centres are in each body's own frame (MJCF body frames of kinematics/panda/panda.xml)."
        ),
        "spheres": spheres,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    lines = ",\n".join("  " + json.dumps(sp) for sp in spheres)
    args.out.write_text(
        "{\n" + f'"description": {json.dumps(data["description"])},\n"spheres": [\n{lines}\n]\n' + "}\n"
    )

    print(
        f"{'body':13s} {'n':>3s} {'cov@0mm':>8s} {'cov@1mm':>8s} {'gap max':>8s} "
        f"{'prot mean':>9s} {'prot p95':>8s} {'prot max':>8s}  geometry"
    )
    for body, k, note, r in rows:
        print(
            f"{body:13s} {k:3d} {100 * r['cov0']:7.2f}% {100 * r['cov1']:7.2f}% {1e3 * r['gap_max']:6.2f}mm "
            f"{1e3 * r['prot_mean']:7.1f}mm {1e3 * r['prot_p95']:6.1f}mm {1e3 * r['prot_max']:6.1f}mm  {note}"
        )
    print(f"total {len(spheres)} spheres -> {args.out}  ({time.time() - t0:.1f} s)")


if __name__ == "__main__":
    main()
