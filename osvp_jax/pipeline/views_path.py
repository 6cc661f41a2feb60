"""From ordered views to the joint path the executor follows (Sec. IV-C): dense poses through the
views, IK along them, and joint-space bridges where the IK switches branch. Shared by the initial
path and the views added online (`osvp_jax.pipeline.online_views`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from kinematics.model import Robot
from osvp_jax.path import (
    JointPath,
    PosePath,
    arc_misses,
    avoided_radius,
    bridge_jumps,
    densify,
    look_at_bridges,
    solve_joint_path,
    straight_segments,
)
from osvp_jax.pipeline.config import PipelineConfig
from osvp_jax.planner import Prior, ViewPlan


class PlanningError(RuntimeError):
    """The views could not be joined into an executable path (the trial fails with this reason)."""


def join_views(plan: ViewPlan, prior: Prior, config: PipelineConfig) -> PosePath:
    """The dense poses through the plan's views: SLERP about the centre (Sec. IV-C, `config.join ==
    "slerp"`) or the baselines' straight segments, around the sphere of radius sqrt(2) x the prior's
    largest half-extent where a segment would cut it ("straight")."""
    if config.join == "slerp":
        return densify(plan.T_world_cam, plan.center, config.interpolation)
    radius = avoided_radius(prior.surface_points, prior.radius)
    return straight_segments(plan.T_world_cam, plan.center, radius, config.interpolation.spacing)


def reach_check(robot: Robot, config: PipelineConfig):
    """The planner's check of the arm's reach along the arcs between views (`planner.ArcMisses`): the
    path IK's seeds and settings on the poses `join_views` would interpolate; None for straight joins
    (the baselines' segments are not these arcs)."""
    if config.join != "slerp":
        return None

    def check(T_a, T_b, center, q_views, n_samples):
        return arc_misses(
            robot, T_a, T_b, center, q_views, n_samples, config.joint_path, config.interpolation.exact_endpoints
        )

    return check


@dataclasses.dataclass(frozen=True, eq=False)
class ViewsPath:
    """The poses through the views, their IK (JointPath), and the bridged joint path q (K, 7) [rad]
    with original (K,) True at the IK's waypoints (False on bridges); messages."""

    poses: PosePath
    joint_path: JointPath
    q: np.ndarray
    original: np.ndarray
    messages: tuple[str, ...]


def path_through_views(
    robot: Robot, plan: ViewPlan, prior: Prior, q_start: np.ndarray, config: PipelineConfig, name: str = "path"
) -> ViewsPath:
    """Join the plan's views from q_start (7,) [rad] (where the robot is; the plan's first view);
    `name` names the path in the messages. Raises PlanningError when the path is too long or the IK
    fails on more than half of it."""
    messages = []
    poses = join_views(plan, prior, config)
    if len(poses) > config.max_waypoints:
        raise PlanningError(
            f"the {name} has {len(poses)} waypoints > max_waypoints={config.max_waypoints}; "
            "raise the interpolation spacing"
        )
    joint_path = solve_joint_path(
        robot, poses, q_start, config.joint_path, q_hints=plan.q, q_views=plan.q, bridge_step=config.max_bridge_step
    )
    if not joint_path.ok:
        messages.append(f"{name} IK: {joint_path.message}")
    if joint_path.success.mean() < 0.5:
        raise PlanningError(f"IK failed along the path between the views: {joint_path.message}")
    q, original = bridge_jumps(joint_path.q, config.max_bridge_step)
    if config.bridge is not None:
        standoff = config.bridge.standoff_weight > 0  # then the bridges look at and hold d* from M_p's surface
        q, original = look_at_bridges(
            robot,
            q,
            original,
            plan.center,
            config.perception.table_height,
            config.max_bridge_step,
            config.bridge,
            surface_points=prior.surface_points if standoff else None,
            d_star=config.d_star if standoff else None,
        )
    if len(q) > len(joint_path.q):
        messages.append(f"{len(q) - len(joint_path.q)} joint-space waypoints bridge IK branch switches")
    return ViewsPath(poses, joint_path, q, original, tuple(messages))


__all__ = ["PlanningError", "ViewsPath", "join_views", "path_through_views", "reach_check"]
