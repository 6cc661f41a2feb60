"""Analytic signed distance functions as pure JAX functions: sphere, box, union (and a half-space).

Each constructor returns a `jax.tree_util.Partial`: a callable phi(x: (N, 3)) -> (N,) [m] whose
parameters (centres, sizes) are pytree leaves, so an SDF passes through `jax.jit` as an ordinary
argument and moving the object never recompiles. Negative inside, positive outside (Sec. III).
Gradients are NaN-free everywhere (double-`where` at the centre and on the box's medial axes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.tree_util import Partial

from osvp_jax.numerics import safe_norm


def _check_points(x: jax.Array) -> None:
    if x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"SDF query points x must have shape (N, 3), got {tuple(x.shape)}")


def _sphere(center, radius, x):
    _check_points(x)
    return safe_norm(x - center) - radius


def sphere(center, radius) -> Partial:
    """phi(x) = ||x - center|| - radius; center (3,) [m], radius [m] > 0."""
    center = jnp.asarray(center)
    if center.shape != (3,):
        raise ValueError(f"sphere center must have shape (3,), got {center.shape}")
    if not float(radius) > 0:
        raise ValueError(f"sphere radius must be positive, got {radius}")
    return Partial(_sphere, center, jnp.asarray(radius))


def _box(center, half_extents, R_world_box, x):
    _check_points(x)
    p_box = (x - center) @ R_world_box  # rows: R^T (x - c)
    d = jnp.abs(p_box) - half_extents
    outside = safe_norm(jnp.maximum(d, 0.0))
    inside = jnp.minimum(jnp.max(d, axis=-1), 0.0)
    return outside + inside


def box(center, half_extents, R_world_box=None) -> Partial:
    """Exact SDF of an oriented box: centre (3,) [m], half_extents (3,) [m] > 0, R_world_box (3, 3)."""
    center = jnp.asarray(center)
    half_extents = jnp.asarray(half_extents)
    if center.shape != (3,) or half_extents.shape != (3,):
        raise ValueError(f"box center and half_extents must have shape (3,), got {center.shape}, {half_extents.shape}")
    if not bool(jnp.all(half_extents > 0)):
        raise ValueError(f"box half_extents must be positive, got {half_extents}")
    R = jnp.eye(3, dtype=center.dtype) if R_world_box is None else jnp.asarray(R_world_box)
    if R.shape != (3, 3):
        raise ValueError(f"box R_world_box must have shape (3, 3), got {R.shape}")
    return Partial(_box, center, half_extents, R)


def _half_space(point, normal, x):
    _check_points(x)
    return (x - point) @ normal


def half_space(point, normal) -> Partial:
    """phi(x) = (x - point) . n for the half-space behind the plane through `point` with unit normal n
    (positive on the side n points to), e.g. a table top: half_space((0, 0, h), (0, 0, 1))."""
    normal = jnp.asarray(normal)
    nn = float(jnp.linalg.norm(normal))
    if normal.shape != (3,) or not nn > 0:
        raise ValueError(f"half_space normal must be a nonzero (3,) vector, got {normal}")
    return Partial(_half_space, jnp.asarray(point), normal / nn)


def _union(parts, x):
    return jnp.min(jnp.stack([phi(x) for phi in parts]), axis=0)


def union(*sdfs) -> Partial:
    """phi(x) = min_i phi_i(x): the union of the shapes (exact outside, a bound inside)."""
    if not sdfs:
        raise ValueError("union needs at least one SDF")
    return Partial(_union, tuple(as_sdf(s) for s in sdfs))


def as_sdf(phi) -> Partial:
    """Any callable phi(x: (N, 3)) -> (N,) as a `Partial` (already one: returned unchanged). A plain
    function becomes a static part of the compiled call (a new function object recompiles); wrap
    learned parameters as Partial(apply_fn, params) so that they stay traced."""
    if isinstance(phi, Partial):
        return phi
    if not callable(phi):
        raise ValueError(f"sdf must be a callable phi(x: (N, 3)) -> (N,), got {type(phi).__name__}")
    return Partial(phi)
