"""The SDF the replanner sees during execution: the online map M_c where it has observed the surface,
the prior M_p where it has not (Sec. IV-D: M_c is learned while the camera moves; until a region is
seen, M_p is the best guess).

    phi(x) = w(x) phi_c(x) + (1 - w(x)) phi_p(x),
    w(x)   = exp(-(max(d_obs(x) - |phi_c(x)|, 0) / sigma)^2),

with d_obs(x) the distance from x to the nearest observed surface point. Where M_c's surface near x
has been observed, the nearest observed point is about as far as M_c's surface (d_obs ~ |phi_c|,
w ~ 1); where M_c's nearest surface is an extrapolation nobody has seen, observed points are
farther away than it and the prior takes over within a few sigma. w is smooth almost everywhere, and
the replanner differentiates through the blend by autodiff like through any SDF.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.tree_util import Partial

from osvp_jax.replan.analytic_sdf import safe_norm


def _nearest_distance(observed: jax.Array, x: jax.Array) -> jax.Array:
    """min_j ||x_i - o_j|| for x (N, 3), observed (P, 3) (padding far away)."""
    d2 = jnp.sum(jnp.square(x[:, None, :] - observed[None]), axis=-1)
    j = jnp.argmin(d2, axis=1)
    return safe_norm(x - observed[j])


def blend_weight(phi_c: jax.Array, d_obs: jax.Array, sigma) -> jax.Array:
    """w in [0, 1]: 1 where M_c's surface near x was observed, toward 0 where it was not."""
    gap = jnp.maximum(d_obs - jnp.abs(phi_c), 0.0) / sigma
    return jnp.exp(-jnp.square(gap))


def _blended(phi_c_fn, phi_p_fn, observed, sigma, x):
    phi_c = phi_c_fn(x)
    phi_p = phi_p_fn(x)
    w = blend_weight(phi_c, _nearest_distance(observed, x), sigma)
    return w * phi_c + (1.0 - w) * phi_p


def blended_sdf(phi_c_fn, phi_p_fn, observed_points, sigma: float) -> Partial:
    """phi (N, 3) -> (N,) blending M_c (phi_c_fn) with M_p (phi_p_fn) by the observed points (P, 3);
    a pytree-callable (maps and points are leaves: new ones never recompile)."""
    obs = jnp.asarray(observed_points, jnp.float32)
    if obs.ndim != 2 or obs.shape[1] != 3:
        raise ValueError(f"observed_points must have shape (P, 3), got {tuple(obs.shape)}")
    return Partial(_blended, phi_c_fn, phi_p_fn, obs, jnp.asarray(sigma, jnp.float32))


def blend_weights(phi_c_fn, observed_points, sigma: float, x) -> jax.Array:
    """w(x) at points (N, 3), for logging and plots."""
    x = jnp.asarray(x, jnp.float32)
    return blend_weight(phi_c_fn(x), _nearest_distance(jnp.asarray(observed_points, jnp.float32), x), sigma)


__all__ = ["blend_weight", "blend_weights", "blended_sdf"]
