"""The SDF the replanner sees during execution: the current surface estimate, M_c where the camera
has observed the object and the prior M_p where it has not (Sec. IV-D), as a signed distance to a
set of oriented surface points.

    S      = observed points (normals from M_c)  U  prior surface points farther than r_replace from them
    d(x)   = min_j ||x - s_j||, differentiated as sum_j w_j ||x - s_j|| with w = softmax(-||x - s_j|| / tau)
    phi(x) = sign(sum_j w_j n_j . (x - s_j)) d(x)   (negative only inside the object's box B, and
             only where d(x) <= half B's shortest side: no point of an object is deeper inside it)

(the value is the exact nearest distance; its gradient is that of the softmax-weighted distance, so
the normal turns smoothly between neighbouring points instead of jumping).

Why points and not the networks' phi: the neural maps are trained on the truncation band and the
free space along the rays (iSDF's losses), so their values 0.25 m from the surface, where the camera
is, are bounds rather than distances (measured on the analytic sphere: 7 cm off at d* = 0.25 m). The
distance to the surface points is right at any range; grad phi is the (weighted) unit vector from
the nearest surface points, i.e. the normal direction of Eqs. (4)-(5). The networks still give the
normals of the observed points and the reconstruction. Static shapes: S is padded far away.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial
from scipy.spatial import cKDTree

FAR = 1e3  # [m] where padding points sit


def _real(points: np.ndarray) -> np.ndarray:
    """(P,) bool: the points (P, 3) that are not padding (padding sits at FAR)."""
    return np.abs(points).max(axis=1) < FAR / 2 if len(points) else np.zeros(0, bool)


def _surface_phi(points_c, points_sq, normals, normal_offsets, center, tau, lo, hi, max_depth, x):
    """phi of the module docstring at x (N, 3), from the points relative to `center` (P, 3), their
    squared norms (P,), the normals (P, 3) and n_j . (s_j - center) (P,): the (N, P) distances come
    from one matrix product (|x|^2 + |s|^2 - 2 x.s, centred so float32 keeps ~0.1 um), and the side
    from two, so no (N, P, 3) array is formed."""
    xc = x - center
    hi_prec = jax.lax.Precision.HIGHEST  # no TF32 on GPUs: d^2 needs float32's mantissa
    d2 = jnp.sum(xc * xc, axis=1)[:, None] + points_sq[None] - 2.0 * jnp.matmul(xc, points_c.T, precision=hi_prec)
    d = jnp.sqrt(jnp.maximum(d2, 1e-12))  # (N, P)
    w = jax.nn.softmax(-d / tau, axis=1)
    soft = jnp.sum(w * d, axis=1)
    dist = jnp.min(d, axis=1) + (soft - jax.lax.stop_gradient(soft))  # value: nearest; gradient: smooth
    # sum_j w_j n_j . (x - s_j) = (sum_j w_j n_j) . (x - c) - sum_j w_j n_j . (s_j - c)
    side = jnp.sum(jnp.matmul(w, normals, precision=hi_prec) * xc, axis=1) - jnp.matmul(
        w, normal_offsets, precision=hi_prec
    )
    inside_box = jnp.all((x >= lo) & (x <= hi), axis=1)  # only points in the object's box can be inside it
    return jnp.where((side < 0) & inside_box & (dist <= max_depth), -dist, dist)


def surface_sdf(points, normals, tau: float = 0.005, box=None) -> Partial:
    """phi: (N, 3) -> (N,) [m], the signed smooth distance to oriented points (P, 3) with unit normals
    (P, 3) (module docstring); a pytree-callable, so new points never recompile. box = (lo (3,),
    hi (3,)) [m]: a box that contains the object; outside it phi is never negative (a stray point
    with a wrong normal cannot make a far camera 'inside'), nor deeper than half its shortest side
    (see `surface_box` for one fitted to the points). Default: unbounded."""
    pts = np.asarray(points, np.float32)
    nrm = np.asarray(normals, np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        raise ValueError(f"points and normals must both have shape (P, 3), got {pts.shape} and {nrm.shape}")
    if not tau > 0:
        raise ValueError(f"tau must be > 0 m, got {tau}")
    lo, hi = (np.full(3, -np.inf), np.full(3, np.inf)) if box is None else (np.asarray(b, np.float64) for b in box)
    real = _real(pts)
    center = (
        0.5 * (lo + hi)
        if np.all(np.isfinite(lo) & np.isfinite(hi))
        else pts[real].mean(axis=0)
        if real.any()
        else np.zeros(3)
    )
    max_depth = 0.5 * float(np.min(hi - lo))
    pts_c = (pts - center).astype(np.float32)

    def f32(a):
        return jnp.asarray(a, jnp.float32)

    return Partial(
        _surface_phi,
        f32(pts_c),
        f32(np.sum(pts_c.astype(np.float64) ** 2, axis=1)),
        f32(nrm),
        f32(np.sum(nrm * pts_c, axis=1)),
        f32(center),
        f32(tau),
        f32(lo),
        f32(hi),
        f32(max_depth),
    )


def surface_box(points: np.ndarray, lo, hi, margin: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The box (lo (3,), hi (3,)) [m] of the real (not padding) points (P, 3), grown by `margin` [m]
    and kept within the region [lo, hi]: the object's box for `surface_sdf`. The region the map was
    given is looser (it is grown around the first frame's points), and a point in it far from the
    object, behind a thin part whose normals face away, would otherwise count as deep inside."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    real = pts[_real(pts)]
    if not len(real):
        return lo, hi
    return np.clip(real.min(axis=0) - margin, lo, hi), np.clip(real.max(axis=0) + margin, lo, hi)


def thin(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of at most n of the points, evenly spread over their order."""
    return np.arange(len(points)) if len(points) <= n else np.linspace(0, len(points) - 1, n).astype(int)


def current_surface(observed, observed_normals, prior_points, prior_normals, replace_radius: float, size: int):
    """S of the module docstring, padded to `size` points: (points (size, 3), normals (size, 3),
    number of observed points used, number of prior points used). Observed points take up to half
    of `size` when the prior needs the rest."""
    observed = np.asarray(observed, np.float64).reshape(-1, 3)
    prior_points = np.asarray(prior_points, np.float64).reshape(-1, 3)
    if len(observed) and len(prior_points):
        d, _ = cKDTree(observed).query(prior_points, distance_upper_bound=replace_radius)
        unseen = ~np.isfinite(d)
    else:
        unseen = np.ones(len(prior_points), bool)
    p_idx = np.flatnonzero(unseen)
    n_prior = min(len(p_idx), size - min(len(observed), size // 2))
    p_idx = p_idx[thin(p_idx, n_prior)]
    o_idx = thin(observed, size - len(p_idx))
    pts = np.full((size, 3), FAR, np.float32)
    nrm = np.zeros((size, 3), np.float32)
    nrm[:, 2] = 1.0
    k = len(o_idx)
    pts[:k], nrm[:k] = observed[o_idx], np.asarray(observed_normals).reshape(-1, 3)[o_idx]
    pts[k : k + len(p_idx)], nrm[k : k + len(p_idx)] = prior_points[p_idx], np.asarray(prior_normals)[p_idx]
    return pts, nrm, k, len(p_idx)


__all__ = ["FAR", "current_surface", "surface_box", "surface_sdf", "thin"]
