"""The fixed-size sliding window (Sec. IV-D 3): which w waypoints a step optimizes, cut out of the
path with `lax.dynamic_slice` (static size, traced start), and written back.

Waypoints outside the window stay fixed. The slice carries N_NEIGHBOURS fixed neighbours on each side
so that the tension and curvature stencils at the window's edges see the path around it; neighbours
beyond the path's ends are padding and masked out.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from osvp_jax.replan.energies import N_NEIGHBOURS, Window


def n_positions(n_waypoints: int, window: int, stride: int) -> int:
    """Number of window positions in one sweep: starts 0, stride, 2 stride, ..., the last one clamped
    to n_waypoints - window so that the path's end is always covered."""
    return math.ceil(max(n_waypoints - window, 0) / stride) + 1


def window_start(iteration: jax.Array, n_waypoints: int, window: int, stride: int, iters_per_window: int):
    """The start index of the window at `iteration` (traced int): `iters_per_window` iterations at each
    position, positions swept forward along the path and then again from the start."""
    k = (iteration // iters_per_window) % n_positions(n_waypoints, window, stride)
    return jnp.minimum(k * stride, n_waypoints - window).astype(jnp.int32)


def extract(q_path: jax.Array, start: jax.Array, window: int) -> Window:
    """The window q_path[start : start + window] with its fixed neighbours, as a `Window`
    (q (window + 4, n_dof), valid (window + 4,)). `start` may be traced; 0 <= start <= N - window."""
    n_wp, n_dof = q_path.shape
    m = N_NEIGHBOURS
    padded = jnp.pad(q_path, ((m, m), (0, 0)), mode="edge")
    q = jax.lax.dynamic_slice(padded, (start, 0), (window + 2 * m, n_dof))
    index = start - m + jnp.arange(window + 2 * m)
    return Window(q=q, valid=(index >= 0) & (index < n_wp))


def with_inner(win: Window, q_inner: jax.Array) -> Window:
    """The same window with its w optimized waypoints replaced by q_inner (w, n_dof)."""
    m = N_NEIGHBOURS
    return win._replace(q=jax.lax.dynamic_update_slice(win.q, q_inner, (m, 0)))


def embed(values: jax.Array, start: jax.Array, n_waypoints: int) -> jax.Array:
    """values (w, ...) placed at rows start..start+w of a zero array (n_waypoints, ...)."""
    full = jnp.zeros((n_waypoints,) + values.shape[1:], values.dtype)
    return jax.lax.dynamic_update_slice(full, values, (start,) + (0,) * (values.ndim - 1))


def _sweep(anchor: jax.Array, q: jax.Array, active: jax.Array, max_step: float) -> jax.Array:
    """Walk q (k, n_dof) from `anchor` (n_dof,): each active row is moved, joint by joint, to within
    max_step [rad] of the row before it (as already moved); inactive rows stay. A row already within
    the bound is returned bit for bit."""

    def visit(prev, row):
        q_i, a_i = row
        d = q_i - prev
        bounded = jnp.where(a_i & (jnp.abs(d) > max_step), prev + jnp.clip(d, -max_step, max_step), q_i)
        return bounded, bounded

    _, out = jax.lax.scan(visit, anchor, (q, active))
    return out


def bound_steps(q_path: jax.Array, start: jax.Array, window: int, active: jax.Array, max_step: float) -> jax.Array:
    """q_path (N, n_dof) with the window's active waypoints (`active` (window,) bool) moved so that no
    joint steps more than max_step [rad] between consecutive waypoints: a sweep forward from the
    waypoint before the window, then one backward from the waypoint after it (both fixed; at the
    path's ends, from the window's first and last waypoint). Where the two fixed neighbours are at
    most (window + 1) * max_step apart in every joint and all the window's waypoints are active,
    every step in and at the edges of the window is then within the bound (each backward move stays
    within the forward sweep's reach of the left neighbour). 0 <= start <= N - window."""
    win = extract(q_path, start, window)
    m = N_NEIGHBOURS
    forward = _sweep(win.q[m - 1], win.inner, active, max_step)
    # a window at the path's end has no waypoint after it: the backward sweep starts from its last
    right = jnp.where(win.valid[m + window], win.q[m + window], forward[-1])
    backward = _sweep(right, forward[::-1], active[::-1], max_step)[::-1]
    return jax.lax.dynamic_update_slice(q_path, backward, (start, 0))
