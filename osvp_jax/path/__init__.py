"""Paths between the planned views (Sec. IV-C of the paper): SLERP/axis-projection interpolation
into dense, evenly spaced poses and RelaxedIK-style IK to the joint-space initial path q(t).

    poses = densify(plan.T_world_cam, plan.center, InterpolationConfig(spacing=0.01))
    joint_path = solve_joint_path(robot, poses, q_start, q_hints=plan.q)
"""

from osvp_jax.path.bridge import BridgeConfig, look_at_bridges
from osvp_jax.path.interpolate import (
    InterpolationConfig,
    PosePath,
    densify,
    interpolate_batch,
    interpolate_pose,
    quaternions_wxyz,
)
from osvp_jax.path.joint_path import JointPath, JointPathConfig, bridge_jumps, count_jumps, false_runs, solve_joint_path
from osvp_jax.path.reach import arc_misses
from osvp_jax.path.straight import around_sphere, avoided_radius, straight_segments

__all__ = [
    "BridgeConfig",
    "arc_misses",
    "around_sphere",
    "avoided_radius",
    "InterpolationConfig",
    "JointPath",
    "JointPathConfig",
    "PosePath",
    "bridge_jumps",
    "count_jumps",
    "densify",
    "false_runs",
    "interpolate_batch",
    "interpolate_pose",
    "look_at_bridges",
    "quaternions_wxyz",
    "solve_joint_path",
    "straight_segments",
]
