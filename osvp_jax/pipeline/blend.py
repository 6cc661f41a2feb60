"""The SDF the replanner sees during execution: the current surface estimate, M_c where the camera
has observed the object and the prior M_p where it has not (Sec. IV-D), as a signed distance to a
set of oriented surface points.

    S      = observed points (normals from M_c)  U  prior surface points farther than r_replace from them
    d(x)   = min_j ||x - s_j||, differentiated as sum_j w_j ||x - s_j|| with w = softmax(-||x - s_j|| / tau)
    phi(x) = sign(sum_j w_j n_j . (x - s_j)) d(x)   (negative only inside the object's box)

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

from osvp_jax.replan.analytic_sdf import safe_norm

FAR = 1e3  # [m] where padding points sit


def _surface_phi(points, normals, tau, lo, hi, x):
    d = safe_norm(x[:, None, :] - points[None])  # (N, P)
    w = jax.nn.softmax(-d / tau, axis=1)
    soft = jnp.sum(w * d, axis=1)
    dist = jnp.min(d, axis=1) + (soft - jax.lax.stop_gradient(soft))  # value: nearest; gradient: smooth
    side = jnp.sum(w * jnp.einsum("pk,npk->np", normals, x[:, None, :] - points[None]), axis=1)
    inside_box = jnp.all((x >= lo) & (x <= hi), axis=1)  # only points in the object's box can be inside it
    return jnp.where((side < 0) & inside_box, -dist, dist)


def surface_sdf(points, normals, tau: float = 0.005, box=None) -> Partial:
    """phi: (N, 3) -> (N,) [m], the signed smooth distance to oriented points (P, 3) with unit normals
    (P, 3) (module docstring); a pytree-callable, so new points never recompile. box = (lo (3,),
    hi (3,)) [m]: a box that contains the object; outside it phi is never negative (a stray point
    with a wrong normal cannot make a far camera 'inside'). Default: unbounded."""
    pts = jnp.asarray(points, jnp.float32)
    nrm = jnp.asarray(normals, jnp.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        raise ValueError(f"points and normals must both have shape (P, 3), got {pts.shape} and {nrm.shape}")
    if not tau > 0:
        raise ValueError(f"tau must be > 0 m, got {tau}")
    lo, hi = (np.full(3, -np.inf), np.full(3, np.inf)) if box is None else box
    return Partial(_surface_phi, pts, nrm, jnp.asarray(tau, jnp.float32), jnp.asarray(lo, jnp.float32),
                   jnp.asarray(hi, jnp.float32))  # fmt: skip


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


__all__ = ["FAR", "current_surface", "surface_sdf", "thin"]
