"""The end-to-end pipeline of Fig. 2 (Sections IV-A to IV-D): one frame -> prior -> views -> path ->
windowed execution with online mapping and replanning. The world is read only through a
`capture(q, time) -> Frame` callable; the ground truth is never used here.
"""

from osvp_jax.pipeline.blend import current_surface, surface_box, surface_sdf
from osvp_jax.pipeline.config import ExecutionConfig, OnlineViewsConfig, PerceptionConfig, PipelineConfig
from osvp_jax.pipeline.execute import Capture, Execution, execute_path, padded_length, poses_along
from osvp_jax.pipeline.online_views import SurfaceEstimate, add_views, surface_estimate
from osvp_jax.pipeline.perception import ObservedPoints, PerceptionError, object_points, object_region, prior_from_map
from osvp_jax.pipeline.run import PipelineResult, PlanContext, PlanFn, PlanningError, plan_ours, run_pipeline

__all__ = [
    "Capture",
    "Execution",
    "ExecutionConfig",
    "ObservedPoints",
    "OnlineViewsConfig",
    "SurfaceEstimate",
    "add_views",
    "surface_estimate",
    "PerceptionConfig",
    "PerceptionError",
    "PipelineConfig",
    "PipelineResult",
    "PlanContext",
    "PlanFn",
    "PlanningError",
    "current_surface",
    "execute_path",
    "object_points",
    "object_region",
    "padded_length",
    "plan_ours",
    "poses_along",
    "prior_from_map",
    "run_pipeline",
    "surface_box",
    "surface_sdf",
]
