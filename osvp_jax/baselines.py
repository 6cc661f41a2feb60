"""The paper's two baselines as view-planning strategies in our harness (Sec. V; their learned
networks, a 3D diffusion prior and the SCVP/MA-SCVP set predictors, are out of reach here, so both
plan on the same one-frame prior M_p as ours and differ from it only in how views are chosen):

- `dm-osvp` (DM-OSVP, IROS 2024): 144 views on the upper hemisphere around the prior's centre at
  3x the object's radius, all looking at the centre; a set cover in which every surface point seen
  by more than 20 candidates must be seen by at least 6 selected views (the others by at least as
  many as see them, up to 6); shortest open path; no replanning.
- `ma-scvp` (MA-SCVP, T-RO 2025): the same 32 hemisphere directions as SCVP at 0.4 m; one
  next-best view after the first frame (the candidate that sees most prior points not yet observed),
  its frame added to the maps; then a set cover of the points still unobserved, Held-Karp order
  from the next-best view; no replanning.

Radii are scaled to what the Panda reaches around our objects: each is clipped to
[r + 0.15 m, r + 0.35 m], r the prior's radius (the camera then stays inside the depth range, above
the 0.1 m minimum depth, and most of the hemisphere stays reachable). DM-OSVP's spacing constraint
between selected views is left out. Candidates the Panda cannot reach (IK, limits, collisions) are
dropped, as for ours. Views are ordered by Held-Karp on Cartesian lengths around the sphere of
radius sqrt(2) x the object's largest half-extent (their code's edge cost); the experiment joins
them by the same straight segments and arcs (`path.straight_segments`) and takes images at the views
alone, or, in the "-video" ablations, by our SLERP path with frames along it.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from scipy.spatial import cKDTree

from osvp_jax.path import avoided_radius
from osvp_jax.pipeline import PlanContext
from osvp_jax.planner import ViewPlan, order_plan, reachable_candidates, set_cover, visibility_matrix, with_initial_view


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """View spaces and covers of the baselines (references.md: their papers' numbers)."""

    dm_views: int = 144
    dm_radius_factor: float = 3.0  # x the object's radius
    dm_min_seen: int = 20  # points seen by more candidates than this are constrained ...
    dm_k: int = 6  # ... to be seen by at least this many selected views
    ma_views: int = 32
    ma_radius: float = 0.4  # [m]
    radius_clip: tuple[float, float] = (0.15, 0.35)  # [m] added to the object's radius: the allowed range
    observed_tol: float = 0.01  # [m] a prior point within this of an observed point counts as observed


def clipped_radius(radius: float, object_radius: float, clip: tuple[float, float]) -> float:
    """radius [m] clipped to [object_radius + clip[0], object_radius + clip[1]]."""
    return float(np.clip(radius, object_radius + clip[0], object_radius + clip[1]))


def _planner_config(ctx: PlanContext):
    """The planner settings the baselines order with: Cartesian edge costs around `avoided_radius`."""
    radius = avoided_radius(ctx.prior.surface_points, ctx.prior.radius)
    return dataclasses.replace(ctx.config.planner, joint_weight=None, obstacle_radius=radius)


def _ordered(ctx: PlanContext, cands, A, cover, timings: dict, messages: list, first=(0,)) -> ViewPlan:
    """`order_plan` of the cover's views from `first` on (a greedy or time-limited cover is a fallback)."""
    fallback = cover.status in ("time_limit", "greedy")
    return order_plan(
        cands, A, cover.selected, cover, ctx.prior, _planner_config(ctx), timings, messages, fallback, first
    )


def _sphere_candidates(ctx: PlanContext, n_views: int, radius: float):
    vs = dataclasses.replace(
        ctx.config.planner_config().view_space,
        n_surface_views=0,
        n_sphere_views=n_views,
        hemisphere=True,
        sphere_radius=radius,
    )
    cands = with_initial_view(ctx.robot, ctx.q_start, reachable_candidates(ctx.robot, ctx.prior, vs))
    A = visibility_matrix(cands.T_world_cam, ctx.prior, ctx.config.planner.visibility)
    return cands, A


def plan_dm_osvp(ctx: PlanContext, config: BaselineConfig = BaselineConfig()) -> ViewPlan:
    """DM-OSVP's hemisphere view space and 6-fold cover of the well-seen points (module docstring)."""
    timings, messages = {}, []
    t0 = time.perf_counter()
    radius = clipped_radius(config.dm_radius_factor * ctx.prior.radius, ctx.prior.radius, config.radius_clip)
    cands, A = _sphere_candidates(ctx, config.dm_views, radius)
    timings["view_space"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    seen_by = np.asarray(A.sum(axis=0)).ravel()
    constrained = seen_by > config.dm_min_seen
    if not constrained.any():
        messages.append(
            f"no point is seen by more than {config.dm_min_seen} of {len(cands)} reachable candidates: "
            "every seen point is constrained"
        )
        constrained = seen_by > 0
    cover = set_cover(
        A[:, np.flatnonzero(constrained)], k=config.dm_k, forced=(0,), time_limit=ctx.config.planner.cover_time_limit
    )
    if cover.message != "optimal cover":
        messages.append(f"set cover ({cover.status}): {cover.message}")
    timings["set_cover"] = time.perf_counter() - t0
    messages.append(f"dm-osvp: {len(cands) - 1} of {config.dm_views} hemisphere views reachable at r = {radius:.3f} m")
    return _ordered(ctx, cands, A, cover, timings, messages)


def unobserved_points(prior_points: np.ndarray, observed: np.ndarray, tol: float) -> np.ndarray:
    """Mask of prior points (N, 3) farther than tol [m] from every observed point (M, 3)."""
    if len(observed) == 0:
        return np.ones(len(prior_points), bool)
    d, _ = cKDTree(observed).query(prior_points, distance_upper_bound=tol)
    return ~np.isfinite(d)


def plan_ma_scvp(ctx: PlanContext, config: BaselineConfig = BaselineConfig()) -> ViewPlan:
    """MA-SCVP's 32-view hemisphere, one next-best view with its frame, then a cover of what is still
    unobserved, ordered from the next-best view (module docstring)."""
    timings, messages = {}, []
    t0 = time.perf_counter()
    radius = clipped_radius(config.ma_radius, ctx.prior.radius, config.radius_clip)
    cands, A = _sphere_candidates(ctx, config.ma_views, radius)
    timings["view_space"] = time.perf_counter() - t0
    if len(cands) < 2:
        return order_plan(
            cands,
            A,
            [0],
            None,
            ctx.prior,
            _planner_config(ctx),
            timings,
            ["ma-scvp: no reachable hemisphere view"],
            True,
        )
    t0 = time.perf_counter()
    pts = ctx.prior.surface_points
    unseen = unobserved_points(pts, ctx.observed.cloud(), config.observed_tol)
    gain = np.asarray(A[:, np.flatnonzero(unseen)].sum(axis=1)).ravel()
    gain[0] = -1
    nbv = int(np.argmax(gain))
    frame = ctx.capture(cands.q[nbv], 0.0)  # the camera goes there first; the path below starts with it
    if ctx.online_map.update(frame).used:
        ctx.observed.add(frame)
    unseen = unobserved_points(pts, ctx.observed.cloud(), config.observed_tol)
    timings["next_best_view"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cols = np.flatnonzero(unseen & (np.asarray(A.sum(axis=0)).ravel() > 0))
    cover = set_cover(A[:, cols], k=1, forced=(0, nbv), time_limit=ctx.config.planner.cover_time_limit)
    if cover.message != "optimal cover":
        messages.append(f"set cover ({cover.status}): {cover.message}")
    timings["set_cover"] = time.perf_counter() - t0
    messages.append(
        f"ma-scvp: {len(cands) - 1} of {config.ma_views} hemisphere views reachable at r = {radius:.3f} m; "
        f"next-best view {nbv} sees {gain[nbv]} unobserved prior points"
    )
    return _ordered(ctx, cands, A, cover, timings, messages, first=(0, nbv))


__all__ = ["BaselineConfig", "clipped_radius", "plan_dm_osvp", "plan_ma_scvp", "unobserved_points"]
