"""Shared shaping losses: the groove of Eq. (13), RelaxedIK's swamp loss for joint limits (Sec. IV-D e)
and an overflow-free exponential for the collision penalty (Sec. IV-D d).

A neutral module of no pipeline stage: the global planner's IK and the replanner both use it. Every
function is elementwise and unreduced (as optax's losses are); reduce and weight at the call site.
Parameters are pytrees of arrays, so sweeping them never recompiles.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GrooveParams:
    """Parameters (A, s, c, r, p) of G(chi) = A exp(-(chi - s)^2 / (2 c^2)) + r (chi - s)^p, Eq. (13).

    Defaults are RelaxedIK's end-effector groove (references.md: t = 0, c = 0.1, f = 10, g = 2, with the
    Gaussian negative, A = -1): minimum G(s) = A = -1, narrow attraction of width c, quadratic tail r.
    `p` should be an even integer (or chi - s >= 0): Eq. (13) raises chi - s itself to the power p.
    """

    A: float | jax.Array = -1.0
    s: float | jax.Array = 0.0
    c: float | jax.Array = 0.1
    r: float | jax.Array = 10.0
    p: float | jax.Array = 2.0


def groove(chi: jax.Array, g: GrooveParams = GrooveParams()) -> jax.Array:
    """Eq. (13): G(chi; s, c, r, p) = A exp(-(chi - s)^2 / (2 c^2)) + r (chi - s)^p, elementwise.

    chi: raw scalar error(s), any shape (e.g. e_dist [m] or e_orient [1]). Returns G, same shape.
    """
    d = chi - g.s
    return g.A * jnp.exp(-jnp.square(d) / (2.0 * jnp.square(g.c))) + g.r * jnp.power(d, g.p)


def groove_derivative(chi: jax.Array, g: GrooveParams = GrooveParams()) -> jax.Array:
    """dG/dchi = -A (chi - s) / c^2 exp(-(chi - s)^2 / (2 c^2)) + r p (chi - s)^(p - 1), the factor G'
    of the chain rule in Sec. IV-D 2 a). Written out for tests and for users; the replanner itself
    differentiates `groove` by autodiff."""
    d = chi - g.s
    gauss = jnp.exp(-jnp.square(d) / (2.0 * jnp.square(g.c)))
    return -g.A * d / jnp.square(g.c) * gauss + g.r * g.p * jnp.power(d, g.p - 1.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SwampParams:
    """RelaxedIK's swamp loss for a joint range (references.md: f1 = f2 = 10, p = 20, 95% of the wall
    reached at the bounds)."""

    f1: float | jax.Array = 10.0
    f2: float | jax.Array = 10.0
    p: float | jax.Array = 20.0


def swamp(q: jax.Array, lower: jax.Array, upper: jax.Array, sw: SwampParams = SwampParams()) -> jax.Array:
    """Swamp-shaped joint-limit loss (Sec. IV-D e, after RelaxedIK), elementwise:

        x_n = (2 q - l - u) / (u - l),  b = (-1 / ln 0.05)^(1/p),
        L(q) = (f1 + f2 x_n^2) (1 - exp(-(x_n / b)^p)) - 1,

    flat at -1 inside the range, 0.95 (f1 + f2) - 1 at the bounds, steep beyond. q, lower, upper [rad]
    broadcast together; returns L of their broadcast shape. (x_n / b)^p is evaluated as
    ((x_n / b)^2)^(p / 2), which is the same for even p and has no negative base.
    """
    x_n = (2.0 * q - lower - upper) / (upper - lower)
    b = jnp.power(-1.0 / math.log(0.05), 1.0 / sw.p)
    wall = 1.0 - jnp.exp(-jnp.power(jnp.square(x_n / b), 0.5 * sw.p))
    return (sw.f1 + sw.f2 * jnp.square(x_n)) * wall - 1.0


def soft_exp(x: jax.Array, x_max: float = 20.0) -> jax.Array:
    """exp(x) for x <= x_max, continued linearly (value and slope matched) above it, so a deeply
    penetrating collision sphere gives a large finite penalty and gradient instead of inf."""
    xc = jnp.minimum(x, x_max)
    return jnp.exp(xc) * (1.0 + jnp.maximum(x - x_max, 0.0))


__all__ = ["GrooveParams", "SwampParams", "groove", "groove_derivative", "soft_exp", "swamp"]
