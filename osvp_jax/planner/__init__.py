"""Global view planner (Sec. IV-C of the paper): candidate view space, visibility, exact set cover
(scipy.optimize.milp / HiGHS) and Held-Karp order, on a prior M_p given as plain arrays and a mesh.

    prior = Prior.from_mesh(mesh, n_points=1000)
    plan = plan_views(prior, robot, q_start)          # ViewPlan: ordered views, q, coverage, timings
"""

from osvp_jax.planner import ordering, setcover, viewspace, visibility
from osvp_jax.planner.global_planner import (
    ArcMisses,
    PlannerConfig,
    ViewPlan,
    order_plan,
    plan_views,
    with_initial_view,
)
from osvp_jax.planner.ordering import held_karp, heuristic_path, shortest_open_path, sphere_avoiding_distances
from osvp_jax.planner.prior import Prior, signed_distance
from osvp_jax.planner.setcover import CoverResult, greedy_cover, set_cover
from osvp_jax.planner.viewspace import Candidates, ViewSpaceConfig, reachable_candidates
from osvp_jax.planner.visibility import VisibilityConfig, visibility_matrix

__all__ = [
    "ArcMisses",
    "Candidates",
    "CoverResult",
    "PlannerConfig",
    "Prior",
    "ViewPlan",
    "ViewSpaceConfig",
    "VisibilityConfig",
    "greedy_cover",
    "held_karp",
    "heuristic_path",
    "order_plan",
    "ordering",
    "plan_views",
    "reachable_candidates",
    "set_cover",
    "setcover",
    "shortest_open_path",
    "signed_distance",
    "sphere_avoiding_distances",
    "viewspace",
    "visibility",
    "visibility_matrix",
    "with_initial_view",
]
