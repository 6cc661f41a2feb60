"""The whole pipeline of Fig. 2: initial frame -> prior M_p -> views V*, order, initial joint path ->
windowed execution that captures frames, learns M_c and replans each window against it.

    result = run_pipeline(capture, robot, q_start, PipelineConfig(), key=jax.random.key(0))

`capture(q, time) -> Frame` is the only access to the world. Which views are planned is a function
argument (`plan_fn`), so the baselines run in the same harness with only the planning changed.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import numpy as np
import trimesh

from kinematics.model import Robot
from osvp_jax.frames import Frame
from osvp_jax.path import JointPath, PosePath, bridge_jumps, conform_to_standoff, densify, look_at_bridges
from osvp_jax.path import false_runs, solve_joint_path
from osvp_jax.pipeline.config import PipelineConfig
from osvp_jax.pipeline.execute import Capture, Execution, execute_path
from osvp_jax.frames import backproject
from osvp_jax.pipeline.perception import ObservedPoints, PerceptionError, object_mask, object_region, prior_from_map
from osvp_jax.pipeline.blend import surface_sdf
from osvp_jax.pipeline.perception import mirrored_points, segmented
from osvp_jax.planner import Prior, ViewPlan, plan_views
from osvp_jax.sdf import BadFrameError, OnlineMap, Region, SDFMap, fit_prior, observed_part


class PlanningError(RuntimeError):
    """The views could not be joined into an executable path (the trial fails with this reason)."""


@dataclasses.dataclass(frozen=True, eq=False)
class PlanContext:
    """What a view planner may use: the prior, the robot at q_start, the config, and (for planners
    that look again before committing, like MA-SCVP's next-best view) the camera and the maps."""

    prior: Prior
    robot: Robot
    q_start: np.ndarray
    config: PipelineConfig
    capture: Capture
    online_map: OnlineMap
    observed: ObservedPoints


PlanFn = Callable[[PlanContext], ViewPlan]


def plan_ours(ctx: PlanContext) -> ViewPlan:
    """Sec. IV-C: normal-offset and hemisphere candidates at d*, exact set cover, Held-Karp order."""
    return plan_views(ctx.prior, ctx.robot, ctx.q_start, ctx.config.planner_config())


@dataclasses.dataclass(frozen=True, eq=False)
class PipelineResult:
    """One run: the initial frame, M_p (SDF and planner prior), the plan, the initial paths, the
    execution, M_c at the end, the reconstruction (M_c's mesh where observed, see
    PipelineConfig.reconstruction_radius; None if there is no surface) and the fused point cloud
    (P, 3) of all frames' object points; timings [s] (planning_s: initial frame to initial joint
    path; total_s: everything) and messages."""

    method: str
    initial_frame: Frame
    region: Region
    prior_map: SDFMap
    prior: Prior
    plan: ViewPlan
    pose_path: PosePath
    joint_path: JointPath
    execution: Execution
    final_map: SDFMap
    reconstruction: trimesh.Trimesh | None
    cloud: np.ndarray
    timings: dict
    messages: tuple[str, ...]


def freeze_short_runs(frozen: np.ndarray, min_run: int) -> np.ndarray:
    """frozen (N,) bool with every run of unfrozen waypoints shorter than min_run frozen as well: a
    few free waypoints between fixed ones would be pulled alone toward the surface and spike."""
    out = np.asarray(frozen, bool).copy()
    for a, b in false_runs(out):
        if b - a < min_run:
            out[a:b] = True
    return out


def _progress(progress, stage, done=None, total=None):
    if progress is not None:
        progress(stage, done, total)


def run_pipeline(
    capture: Capture,
    robot: Robot,
    q_start,
    config: PipelineConfig = PipelineConfig(),
    key=None,
    *,
    method: str = "ours",
    plan_fn: PlanFn = plan_ours,
    replan: bool = True,
    progress: Callable | None = None,
) -> PipelineResult:
    """Run Fig. 2 from the robot at q_start (7,) [rad]. progress(stage, done, total) is called as it
    goes. Raises PerceptionError (no object, no prior) or PlanningError (no usable path)."""
    key = jax.random.key(0) if key is None else key
    k_prior, k_map = jax.random.split(key)
    q_start = np.asarray(q_start, np.float64)
    pc = config.perception
    timings: dict = {}
    messages: list[str] = []
    t_start = time.perf_counter()

    _progress(progress, "initial frame")
    frame0 = capture(q_start, 0.0)
    spheres = (np.asarray(robot.sphere_centers(q_start)), np.asarray(robot.sphere_radii))
    object_frame = segmented(frame0, object_mask(frame0, pc, spheres))
    visible = backproject(object_frame)[0]
    region = object_region(visible, frame0.T_world_cam, pc)
    timings["perception"] = time.perf_counter() - t_start

    _progress(progress, "prior M_p")
    t0 = time.perf_counter()
    try:  # the prior's own region: the object's visible points and their assumed back, tight
        prior_map = fit_prior(object_frame, config.sdf, k_prior)
    except BadFrameError as err:
        raise PerceptionError(f"the prior could not be fitted: {err}") from err
    evidence = np.concatenate([visible, mirrored_points(visible, frame0.T_world_cam)])
    prior = prior_from_map(prior_map, config.prior_voxel, config.mesh_voxel, evidence, table_height=pc.table_height)
    timings["prior"] = time.perf_counter() - t0

    online = OnlineMap(region, config.sdf, k_map)
    observed = ObservedPoints(region, pc)
    if online.update(frame0).used:
        observed.add(frame0)

    _progress(progress, "view planning")
    t0 = time.perf_counter()
    plan = plan_fn(PlanContext(prior, robot, q_start, config, capture, online, observed))
    messages += list(plan.messages)
    timings["view_planning"] = time.perf_counter() - t0
    if plan.n_views < 2:
        raise PlanningError(f"the planner found no reachable view besides the initial one ({'; '.join(plan.messages)})")

    _progress(progress, "initial path")
    t0 = time.perf_counter()
    poses = densify(plan.T_world_cam, plan.center, config.interpolation)
    if config.conform is not None:
        phi_prior = surface_sdf(prior.surface_points, prior.surface_normals, config.conform_tau)
        poses = conform_to_standoff(poses, phi_prior, plan.center, config.d_star, config.conform,
                                    min_z=pc.table_height + config.conform_min_height)  # fmt: skip
    if len(poses) > config.max_waypoints:
        raise PlanningError(f"the initial path has {len(poses)} waypoints > max_waypoints={config.max_waypoints}; "
                            "raise the interpolation spacing")  # fmt: skip
    joint_path = solve_joint_path(robot, poses, q_start, config.joint_path, q_hints=plan.q)
    if not joint_path.ok:
        messages.append(f"initial path IK: {joint_path.message}")
    if joint_path.success.mean() < 0.5:
        raise PlanningError(f"IK failed along the path between the views: {joint_path.message}")
    q_initial, original = bridge_jumps(joint_path.q, config.max_joint_step)
    if config.bridge is not None:
        targets = prior.surface_points if config.bridge_target == "surface" else None
        q_initial, original = look_at_bridges(robot, q_initial, original, plan.center, pc.table_height,
                                              config.max_joint_step, config.bridge, targets)  # fmt: skip
    # with freeze_bridges, the bridges and 2 waypoints on each side are not replanned (a reconfiguration
    # has no pose to fix); measured on the sphere, freezing them made MDE worse (30.9 vs 19.4 mm), so off
    frozen = None
    if config.freeze_bridges:
        frozen = freeze_short_runs(np.convolve(~original, np.ones(5), mode="same") > 0, min_run=10)
    if len(q_initial) > len(joint_path.q):
        messages.append(f"{len(q_initial) - len(joint_path.q)} joint-space waypoints bridge IK branch switches")
    timings["path_ik"] = time.perf_counter() - t0
    timings["planning_s"] = time.perf_counter() - t_start

    t0 = time.perf_counter()
    execution = execute_path(
        q_initial, robot, capture, online, observed, (prior.surface_points, prior.surface_normals), config.execution,
        d_star=config.d_star, table_height=pc.table_height, replan=replan, frozen=frozen,
        progress=None if progress is None else (lambda d, n: progress("execution", d, n)),
    )  # fmt: skip
    messages += list(execution.messages)
    timings["execution"] = time.perf_counter() - t0

    _progress(progress, "reconstruction")
    t0 = time.perf_counter()
    final_map = online.map
    cloud = observed.cloud()
    try:
        recon = final_map.mesh(voxel_size=config.mesh_voxel)
    except ValueError as err:
        recon = None
        messages.append(f"M_c has no surface to mesh: {err}")
    if recon is not None and config.reconstruction_radius is not None:
        recon = observed_part(recon, cloud, config.reconstruction_radius)
        if len(recon.faces) == 0:
            recon = None
            messages.append(f"M_c has no surface within {config.reconstruction_radius} m of an observed point")
    timings["reconstruction"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start
    return PipelineResult(
        method=method, initial_frame=frame0, region=region, prior_map=prior_map, prior=prior, plan=plan,
        pose_path=poses, joint_path=joint_path, execution=execution, final_map=final_map, reconstruction=recon,
        cloud=cloud, timings=timings, messages=tuple(messages),
    )  # fmt: skip


__all__ = ["PlanContext", "PlanFn", "PlanningError", "PerceptionError", "PipelineResult", "plan_ours", "run_pipeline"]
