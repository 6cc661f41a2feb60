"""Queries of a trained SDF for the optimizer: phi, grad phi by autodiff, and safe normals.

phi and grad phi are the quantities of Eqs. (3)-(5) of the paper (distance error, normal
n = grad phi / ||grad phi||, orientation error) and of the collision term exp(-phi(p) / tau).
All functions take points (..., 3) [m] in the world frame, are jitted and batch over points.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from osvp_jax import numerics
from osvp_jax.sdf.network import NetworkConfig, SDFParams, sdf

NORMAL_MIN_SQ = 1e-12  # an SDF gradient with ||grad||^2 at or below this gives the normal 0 (too flat)


def value_and_grad(config: NetworkConfig, params: SDFParams, p_world: jax.Array):
    """(phi (...,), grad phi (..., 3)) at points (..., 3): one forward and one reverse pass."""
    phi, vjp = jax.vjp(lambda x: sdf(config, params, x), p_world)
    (grad,) = vjp(jnp.ones_like(phi))
    return phi, grad


@functools.partial(jax.jit, static_argnums=0)
def sdf_values(config: NetworkConfig, params: SDFParams, p_world: jax.Array) -> jax.Array:
    """phi at points (..., 3) [m]."""
    return sdf(config, params, p_world)


@functools.partial(jax.jit, static_argnums=0)
def sdf_values_and_grads(config: NetworkConfig, params: SDFParams, p_world: jax.Array):
    """phi (...,) [m] and grad phi (..., 3) at points (..., 3)."""
    return value_and_grad(config, params, p_world)


@functools.partial(jax.jit, static_argnums=0)
def sdf_normals(config: NetworkConfig, params: SDFParams, p_world: jax.Array) -> jax.Array:
    """n = grad phi / ||grad phi|| (Eq. (4)), zero where grad phi ~ 0 (never NaN); (..., 3)."""
    return numerics.safe_normalize(value_and_grad(config, params, p_world)[1], NORMAL_MIN_SQ)


@functools.lru_cache(maxsize=None)
def sdf_apply(config: NetworkConfig):
    """The pure function apply(params, p_world (N, 3)) -> phi (N,) for an architecture.

    One function object per config (cached), so it can be a static argument while `params`
    stay traced: new parameters never recompile.
    """

    def apply(params: SDFParams, p_world: jax.Array) -> jax.Array:
        return sdf(config, params, p_world)

    apply.__name__ = apply.__qualname__ = f"sdf_apply[{config.width}x{config.n_layers}]"
    return apply


def as_function(config: NetworkConfig, params: SDFParams) -> jax.tree_util.Partial:
    """phi as a pytree-callable `sdf_fn(p_world (N, 3)) -> (N,)`.

    A `jax.tree_util.Partial`: its leaves are the parameters and its function is static, so it can
    be passed as an ordinary argument into a jitted function (e.g. the replanner's step), and a
    map with new parameters reuses the compiled code.
    """
    return jax.tree_util.Partial(sdf_apply(config), params)
