"""The baselines' paths between views (SCVP, MA-SCVP, DM-OSVP; Sec. II-B of the paper): a straight
segment from view to view, or, where it would cut the sphere of radius rho about the object's
centre, the shortest way around it: entry tangent, great-circle arc, exit tangent (the edge cost of
`planner.ordering.sphere_avoiding_distances`, as a path). The camera looks at the centre throughout.
"""

from __future__ import annotations

import numpy as np

from osvp_jax.path.interpolate import PosePath, quaternions_wxyz
from osvp_jax.planner.viewspace import look_at_rotation


def avoided_radius(points: np.ndarray, fallback: float) -> float:
    """[m] The sphere the baselines' paths go around: sqrt(2) x the largest half-extent of the
    object's points (n, 3) (their code's size x sqrt(2)); `fallback` without points."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    return float(np.sqrt(2.0) * 0.5 * np.ptp(points, axis=0).max()) if len(points) else float(fallback)


def around_sphere(a: np.ndarray, b: np.ndarray, center: np.ndarray, radius: float, spacing: float) -> np.ndarray:
    """Points (k, 3) [m] about `spacing` apart from a to b (3,), a included and b not: the straight
    segment if it misses the sphere (center, radius), else tangent + arc + tangent in the plane of
    a, b and the centre (the radius shrinks to the nearer point's distance if a point is inside)."""
    ra, rb = a - center, b - center
    da, db = np.linalg.norm(ra), np.linalg.norm(rb)
    rho = min(radius, da, db)
    u = ra / da
    v = rb - np.dot(rb, u) * u
    theta = float(np.arccos(np.clip(np.dot(ra, rb) / (da * db), -1.0, 1.0)))
    alpha, beta = np.arccos(np.clip(rho / da, -1, 1)), np.arccos(np.clip(rho / db, -1, 1))
    if np.linalg.norm(v) < 1e-12 or theta <= alpha + beta or rho <= 0:
        pieces = [(a, b)]
    else:
        v = v / np.linalg.norm(v)

        def on(ang):
            return center + rho * (np.cos(ang) * u + np.sin(ang) * v)

        n_arc = max(2, int(np.ceil(rho * (theta - alpha - beta) / spacing)) + 1)
        arc = [on(x) for x in np.linspace(alpha, theta - beta, n_arc)]
        pieces = [(a, arc[0])] + list(zip(arc[:-1], arc[1:])) + [(arc[-1], b)]
    pts = []
    for p, q in pieces:
        k = max(1, int(np.ceil(np.linalg.norm(q - p) / spacing)))
        pts.append(p + np.arange(k)[:, None] / k * (q - p))
    return np.concatenate(pts)


def straight_segments(T_views, center, radius: float, spacing: float = 0.01) -> PosePath:
    """Dense poses through the views (n, 4, 4) in order along `around_sphere` segments, looking at
    the centre (3,); the views themselves exactly, at `view_index`."""
    T = np.asarray(T_views, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ValueError(f"T_views must have shape (n >= 1, 4, 4), got {T.shape}")
    if not (radius >= 0 and spacing > 0):
        raise ValueError(f"radius must be >= 0 and spacing > 0 m, got {radius}, {spacing}")
    center = np.asarray(center, np.float64)
    ps, segs, ts = [], [], []
    for s in range(len(T) - 1):
        p = around_sphere(T[s, :3, 3], T[s + 1, :3, 3], center, radius, spacing)
        ps.append(p)
        segs.append(np.full(len(p), s))
        ts.append(np.arange(len(p)) / len(p))
    ps.append(T[-1:, :3, 3])
    segs.append(np.full(1, max(len(T) - 2, 0)))
    ts.append(np.ones(1) if len(T) > 1 else np.zeros(1))
    p, seg, t = np.concatenate(ps), np.concatenate(segs), np.concatenate(ts)
    R = look_at_rotation(p, np.broadcast_to(center, p.shape))
    view_index = np.concatenate([np.flatnonzero(t == 0.0), [len(p) - 1]]) if len(T) > 1 else np.zeros(1, int)
    R[view_index] = T[:, :3, :3]
    return PosePath(p, R, quaternions_wxyz(R), seg, t, view_index)


__all__ = ["around_sphere", "avoided_radius", "straight_segments"]
