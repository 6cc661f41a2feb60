"""Numerical helpers shared by the stages."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def safe_norm(v: jax.Array, axis: int = -1) -> jax.Array:
    """||v|| along `axis`, 0 at v = 0 with a zero (not NaN) gradient there (double-where)."""
    sq = jnp.sum(jnp.square(v), axis=axis)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def safe_normalize(v: jax.Array, min_sq: float | None = None, fallback: jax.Array | float = 0.0) -> jax.Array:
    """v / ||v|| along the last axis; `fallback` (with a zero, finite gradient) where ||v||^2 <= min_sq
    (default: the dtype's smallest normal number) (double-where)."""
    sq = jnp.sum(jnp.square(v), axis=-1, keepdims=True)
    ok = sq > (jnp.finfo(v.dtype).tiny if min_sq is None else min_sq)
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, sq, 1.0)), fallback)


__all__ = ["safe_norm", "safe_normalize"]
