"""Shared normalizing losses: RelaxedIK's groove and swamp shapes, pure JAX and elementwise.

Neutral module (no pipeline stage): the global planner's IK and the replanner both use it. Every
function is elementwise and unreduced, as optax's losses are; reduce (and weight) at the call site.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def groove(x: jax.Array, s=0.0, c=0.1, r=10.0, p=2.0, A=-1.0) -> jax.Array:
    """The parametric normalization of Eq. (13) of the paper, elementwise.

        G(x; s, c, r, p) = A exp(-(x - s)^2 / (2 c^2)) + r |x - s|^p

    A narrow Gaussian groove of width c around the goal s plus a polynomial tail for a gentle global
    pull. |x - s|^p equals (x - s)^p for the even p of RelaxedIK and keeps odd or fractional p
    defined. Defaults are RelaxedIK's (Rakita et al., RSS 2018): A = -1, s = 0, c = 0.1, r = 10,
    p = 2, so G(s) = -1 is the minimum. All parameters may be arrays (broadcast with x).
    """
    d = x - s
    return A * jnp.exp(-(d * d) / (2.0 * c * c)) + r * jnp.abs(d) ** p


def swamp(x: jax.Array, lower, upper, f1=10.0, f2=10.0, p=20.0) -> jax.Array:
    """RelaxedIK's swamp loss for a range [lower, upper] (joint limits), elementwise.

        x_n = (2 x - lower - upper) / (upper - lower),   b = (-1 / ln 0.05)^(1/p),
        S(x) = (f1 + f2 x_n^2) (1 - exp(-(x_n / b)^p)) - 1

    Flat at -1 well inside the range, 95% of the way up its wall (f1 + f2) at the bounds and steep
    beyond them; used for joint-limit avoidance (Sec. IV-D e of the paper, following RelaxedIK).
    p must be even (the default 20 is).
    """
    b = (-1.0 / math.log(0.05)) ** (1.0 / p)
    xn = (2.0 * x - lower - upper) / (upper - lower)
    return (f1 + f2 * xn * xn) * (1.0 - jnp.exp(-((xn / b) ** p))) - 1.0


__all__ = ["groove", "swamp"]
