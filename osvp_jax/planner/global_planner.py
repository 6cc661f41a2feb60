"""The global view planner of Sec. IV-C: view space -> visibility -> exact set cover -> Held-Karp order.

`plan_views(prior, robot, q_start)` returns the ordered views V* (first the current camera view,
forced into the cover) with their joint solutions, the coverage, the stage timings and, whenever the
input forced a fallback (empty prior, no reachable candidate, a cover time-out), a flag and the
reason. Joining the views by interpolated poses and IK is the next stage, `osvp_jax.path`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp

from kinematics import check_q
from kinematics.model import Robot
from osvp_jax import ik
from osvp_jax.planner.ordering import EXACT_MAX, joint_aware_path, shortest_open_path, sphere_avoiding_distances
from osvp_jax.planner.prior import Prior
from osvp_jax.planner.setcover import CoverResult, set_cover
from osvp_jax.planner.viewspace import SOURCE_INITIAL, SOURCE_SPHERE, Candidates, ViewSpaceConfig, reachable_candidates
from osvp_jax.planner.visibility import VisibilityConfig, visibility_matrix


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Settings of the whole global planner (static)."""

    view_space: ViewSpaceConfig = ViewSpaceConfig()
    visibility: VisibilityConfig = VisibilityConfig()
    coverage_k: int = 1  # k-fold coverage
    cover_time_limit: float = 10.0  # [s] HiGHS limit; the incumbent is returned after it
    exact_max: int = EXACT_MAX  # Held-Karp up to this many views, the 2-opt/Or-opt heuristic above
    obstacle_radius: float | None = None  # [m] sphere the edge costs avoid; None: the prior's radius
    joint_weight: float | None = 0.1  # [m/rad] IK-solution distance in the edge cost (joint_aware_path); None: none
    reach_samples: int = 8  # interior poses per arc checked by the IK for the order (0: no check)
    reach_penalty: float = 2.0  # [m] added to an arc's edge cost per unit of its poses out of reach

    def __post_init__(self):
        if not (isinstance(self.reach_samples, int) and self.reach_samples >= 0):
            raise ValueError(f"PlannerConfig.reach_samples must be an int >= 0, got {self.reach_samples!r}")
        if not self.reach_penalty >= 0:
            raise ValueError(f"PlannerConfig.reach_penalty must be >= 0 m, got {self.reach_penalty}")


# arc_misses(T_a (P, 4, 4), T_b (P, 4, 4), center (3,), q_views (n, 7), n_samples) -> (P,) fraction of
# the arcs' sample poses the arm cannot reach (osvp_jax.path.reach.arc_misses with its robot bound)
ArcMisses = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int], np.ndarray]
REACH_ROUNDS = 4  # orders re-solved with the arcs found out of reach priced in


@dataclasses.dataclass(frozen=True, eq=False)
class ViewPlan:
    """The ordered views V* and how they were found.

    T_world_cam (K, 4, 4) and q (K, 7) in visiting order, the first being the current view; coverage
    = covered / coverable surface points; fallback True (with the reasons in messages) when the result
    is not the exact optimum of the problem as posed.
    """

    T_world_cam: np.ndarray
    q: np.ndarray
    candidate_index: np.ndarray  # (K,) rows of `visibility`
    candidates: Candidates
    visibility: sp.csr_matrix  # (M candidates, N points)
    cover: CoverResult | None
    order_cost: float  # [m] of the edge costs along the order
    order_exact: bool
    coverage: float
    n_uncoverable: int
    center: np.ndarray
    fallback: bool
    messages: tuple[str, ...]
    timings: dict  # stage -> seconds

    @property
    def n_views(self) -> int:
        return len(self.T_world_cam)


def with_initial_view(robot: Robot, q_start: np.ndarray, cands: Candidates) -> Candidates:
    T0 = np.asarray(robot.camera_pose(q_start), np.float64)[None]
    q0 = np.asarray(q_start, np.float64)[None]
    Qs, valid, Ts = cands.solutions()
    return Candidates(
        T_world_cam=np.concatenate([T0, cands.T_world_cam]),
        q=np.concatenate([q0, cands.q]),
        source=np.concatenate([[SOURCE_INITIAL], cands.source]),
        n_generated=cands.n_generated,
        q_solutions=np.concatenate([np.repeat(q0[:, None], Qs.shape[1], axis=1), Qs]),  # the start: where it is
        solution_valid=np.concatenate([np.eye(1, Qs.shape[1], dtype=bool), valid]),
        T_solutions=np.concatenate([np.repeat(T0[:, None], Qs.shape[1], axis=1), Ts]),
    )


def plan_views(
    prior: Prior,
    robot: Robot,
    q_start,
    config: PlannerConfig = PlannerConfig(),
    weights: ik.IKWeights | None = None,
    targets: np.ndarray | None = None,
    arc_misses: ArcMisses | None = None,
) -> ViewPlan:
    """Plan V* for the prior M_p, starting at the robot configuration q_start (7,) [rad]. targets
    (bool (N,) over M_p's surface points; None: all): the points to cover; the others still occlude
    and are kept clear of (the views added online for unobserved surface). arc_misses: the arm's
    reach along an arc, priced into the order (see `order_plan`)."""
    check_q(robot, q_start, name="q_start", single=True)  # shape (7,), finite
    q_start = np.asarray(q_start, np.float64)
    if not bool(robot.within_limits(q_start, 1e-6)):
        raise ValueError(f"q_start {q_start.round(4).tolist()} is outside the joint limits")
    timings, messages, fallback = {}, [], False
    vs = config.view_space
    if prior.is_empty:
        messages.append(
            "empty prior (no surface points or no mesh faces): fallback to the sphere views "
            "around its centre, nothing to cover"
        )
        fallback = True
        vs = dataclasses.replace(vs, n_surface_views=0, n_sphere_views=max(vs.n_sphere_views, 16))

    t0 = time.perf_counter()
    if targets is not None:
        targets = np.asarray(targets, bool)
        if targets.shape != (prior.n_points,):
            raise ValueError(f"targets must be a bool mask of shape ({prior.n_points},), got {targets.shape}")
    cands = with_initial_view(robot, q_start, reachable_candidates(robot, prior, vs, weights, targets))
    timings["view_space"] = time.perf_counter() - t0
    n_reach = len(cands) - 1
    if n_reach == 0:
        messages.append(
            f"none of the {cands.n_generated} candidate views is reachable (IK within the limits "
            "and collision-free); fallback: the current view only"
        )
        fallback = True

    t0 = time.perf_counter()
    A = visibility_matrix(cands.T_world_cam, prior, config.visibility)
    if targets is not None:
        A = A[:, np.flatnonzero(targets)].tocsr()
    timings["visibility"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    cover = None
    if prior.is_empty:
        selected = np.flatnonzero((cands.source == SOURCE_SPHERE) | (cands.source == SOURCE_INITIAL))
    else:
        cover = set_cover(A, k=config.coverage_k, forced=(0,), time_limit=config.cover_time_limit)
        selected = cover.selected
        if cover.status != "optimal":
            fallback = fallback or cover.status in ("time_limit", "greedy")
        if cover.message != "optimal cover":
            messages.append(f"set cover ({cover.status}): {cover.message}")
    timings["set_cover"] = time.perf_counter() - t0

    return order_plan(cands, A, selected, cover, prior, config, timings, messages, fallback, arc_misses=arc_misses)


def order_plan(
    cands: Candidates,
    A: sp.csr_matrix,
    selected,
    cover: CoverResult | None,
    prior: Prior,
    config: PlannerConfig,
    timings: dict,
    messages: list,
    fallback: bool,
    first=(0,),
    arc_misses: ArcMisses | None = None,
) -> ViewPlan:
    """Order the selected candidates (indices into `cands`, rows of A) into the shortest open path
    that begins with the candidates `first` in that order (the current view: index 0), and assemble
    the ViewPlan. Shared by `plan_views` and the baselines.

    With arc_misses (and config.reach_samples > 0), the arcs of the order found are checked for the
    arm's reach, each arc's out-of-reach fraction times config.reach_penalty is added to its edge
    cost, and the order is solved again, until its arcs are all checked (at most REACH_ROUNDS)."""
    t0 = time.perf_counter()
    first = [int(i) for i in first]
    rest = np.setdiff1d(np.asarray(selected, int), first)
    selected = np.concatenate([[first[-1]], rest]).astype(int)
    radius = config.obstacle_radius if config.obstacle_radius is not None else prior.radius
    D = sphere_avoiding_distances(cands.T_world_cam[selected, :3, 3], prior.center, radius)
    Qs, valid, Ts = cands.solutions()

    def solve_order(D):
        if config.joint_weight is None or Qs.shape[1] == 1:
            order, cost, exact = shortest_open_path(D, 0, config.exact_max)
            return order, np.zeros(len(order), int), cost, exact
        return joint_aware_path(D, Qs[selected], valid[selected], config.joint_weight, 0, config.exact_max)

    order, sol, cost, exact = solve_order(D)
    if arc_misses is not None and config.reach_samples > 0 and len(selected) > 1:
        T_sel = cands.T_world_cam[selected]
        missed = np.full(D.shape, np.nan)  # out-of-reach fraction of each arc checked
        for _ in range(REACH_ROUNDS):
            edges = np.array([(a, b) for a, b in zip(order[:-1], order[1:]) if np.isnan(missed[a, b])], int)
            if not len(edges):
                break
            a, b = edges[:, 0], edges[:, 1]
            frac = arc_misses(T_sel[a], T_sel[b], prior.center, Qs[selected, 0], config.reach_samples)
            missed[a, b] = missed[b, a] = frac
            order, sol, cost, exact = solve_order(D + config.reach_penalty * np.nan_to_num(missed))
        along = missed[order[:-1], order[1:]]
        if np.nansum(along) > 0:
            messages.append(
                f"{int((along > 0).sum())} of {len(order) - 1} arcs between the views leave the arm's reach "
                f"at some of their {config.reach_samples} poses checked (the best order found keeps them)"
            )
    if not exact:
        messages.append(f"{len(selected)} views > exact_max={config.exact_max}: order by 2-opt/Or-opt heuristic")
    for a, b in zip(first[:-1], first[1:]):
        cost += float(np.linalg.norm(cands.T_world_cam[a, :3, 3] - cands.T_world_cam[b, :3, 3]))
    timings["order"] = time.perf_counter() - t0

    idx = np.concatenate([first[:-1], selected[order]]).astype(int)
    sol = np.concatenate([np.zeros(len(first) - 1, int), sol])  # each view's chosen IK solution
    hits = np.asarray(A[idx].sum(axis=0)).ravel() > 0 if A.shape[1] else np.zeros(0, bool)
    coverable = np.asarray(A.sum(axis=0)).ravel() > 0 if A.shape[1] else np.zeros(0, bool)
    coverage = float(hits.sum() / coverable.sum()) if coverable.any() else 0.0
    return ViewPlan(
        T_world_cam=Ts[idx, sol],
        q=Qs[idx, sol],
        candidate_index=idx,
        candidates=cands,
        visibility=A,
        cover=cover,
        order_cost=float(cost),
        order_exact=bool(exact),
        coverage=coverage,
        n_uncoverable=int((~coverable).sum()),
        center=prior.center,
        fallback=fallback,
        messages=tuple(messages),
        timings=timings,
    )


__all__ = ["ArcMisses", "PlannerConfig", "ViewPlan", "order_plan", "plan_views", "with_initial_view"]
