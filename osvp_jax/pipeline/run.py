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
from osvp_jax.frames import Frame, backproject
from osvp_jax.path import JointPath, PosePath, count_jumps
from osvp_jax.pipeline.blend import surface_box, surface_sdf
from osvp_jax.pipeline.config import OnlineViewsConfig, PipelineConfig
from osvp_jax.pipeline.execute import Capture, Execution, execute_path
from osvp_jax.pipeline.online_views import add_views, surface_estimate
from osvp_jax.pipeline.perception import (
    ObservedPoints,
    PerceptionError,
    mirrored_points,
    object_mask,
    object_region,
    prior_from_map,
    segmented,
)
from osvp_jax.pipeline.views_path import PlanningError, path_through_views, reach_check
from osvp_jax.planner import Prior, ViewPlan, plan_views
from osvp_jax.sdf import BadFrameError, OnlineMap, Region, SDFMap, fit_prior, observed_part, phi_at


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
    """Sec. IV-C: normal-offset and hemisphere candidates at d*, exact set cover, Held-Karp order
    (over the views' IK solutions, with the arcs out of the arm's reach priced in)."""
    check = reach_check(ctx.robot, ctx.config)
    return plan_views(ctx.prior, ctx.robot, ctx.q_start, ctx.config.planner_config(), arc_misses=check)


@dataclasses.dataclass(frozen=True, eq=False)
class PipelineResult:
    """One run: the initial frame, M_p (SDF and planner prior), the plan, the initial paths, the
    execution, M_c at the end, the reconstruction (M_c's mesh where observed, see
    PipelineConfig.reconstruction_radius; None if there is no surface) and the fused point cloud
    (P, 3) of all frames' object points; timings [s] (planning_s: initial frame to initial joint
    path; total_s: everything) and messages; diagnostics: n_reconfigurations (joint steps of the
    initial path's IK over PipelineConfig.max_bridge_step: branch switches the path bridges in joint space)
    and initial_max_abs_e_dist_prior_m (the initial path's largest |phi_p(p) - d*| against M_p's
    surface points, without ground truth)."""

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
    diagnostics: dict = dataclasses.field(default_factory=dict)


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
    frames: list[Frame] = []  # every frame taken (free-space carving of the coverage estimate)

    def recorded(q, t):
        frames.append(capture(q, t))
        return frames[-1]

    _progress(progress, "initial frame")
    frame0 = recorded(q_start, 0.0)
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
    plan = plan_fn(PlanContext(prior, robot, q_start, config, recorded, online, observed))
    messages += list(plan.messages)
    timings["view_planning"] = time.perf_counter() - t0
    if plan.n_views < 2:
        raise PlanningError(f"the planner found no reachable view besides the initial one ({'; '.join(plan.messages)})")

    _progress(progress, "initial path")
    t0 = time.perf_counter()
    views_path = path_through_views(robot, plan, prior, q_start, config, name="initial path")
    poses, joint_path, q_initial, original = views_path.poses, views_path.joint_path, views_path.q, views_path.original
    messages += list(views_path.messages)
    phi_prior = surface_sdf(
        prior.surface_points,
        prior.surface_normals,
        config.execution.surface_tau,
        box=surface_box(prior.surface_points, region.lo, region.hi),
    )
    p_initial = np.asarray(robot.camera_pose(q_initial))[:, :3, 3]
    diagnostics = {
        "n_reconfigurations": count_jumps(np.concatenate([q_start[None], joint_path.q]), config.max_bridge_step),
        "initial_max_abs_e_dist_prior_m": float(np.abs(np.asarray(phi_prior(p_initial)) - config.d_star).max()),
    }
    timings["path_ik"] = time.perf_counter() - t0
    timings["planning_s"] = time.perf_counter() - t_start

    _progress(progress, "execution", 0, len(q_initial))
    t0 = time.perf_counter()
    execution = execute_path(
        q_initial,
        robot,
        recorded,
        online,
        observed,
        (prior.surface_points, prior.surface_normals),
        config.execution,
        d_star=config.d_star,
        table_height=pc.table_height,
        replan=replan,
        capture_at=np.flatnonzero(original)[poses.view_index] if config.capture == "views" else None,
        progress=None if progress is None else (lambda d, n: progress("execution", d, n)),
    )
    messages += list(execution.messages)
    timings["execution"] = time.perf_counter() - t0
    timings["execution_start"] = execution.timings["start"]  # [s] of it before the robot first moved
    online_estimate = None  # the online rounds' last estimate: that of the final map, observed points and frames
    if config.online_views is not None:
        _progress(progress, "online views")
        t0 = time.perf_counter()
        more = add_views(
            execution, robot, recorded, online, observed, prior, frames, config, config.online_views, replan=replan
        )
        execution = more.execution
        messages += list(more.messages)
        timings["online_views"] = time.perf_counter() - t0
        timings["execution"] += more.execute_s
        diagnostics.update(n_online_views=more.n_views, online_path_m=more.path_length)
        online_estimate = more.estimate

    _progress(progress, "reconstruction")
    t0 = time.perf_counter()
    final_map = online.map
    cloud = observed.cloud()
    try:
        recon = final_map.mesh(voxel_size=config.mesh_voxel)
    except ValueError as err:
        recon = None
        messages.append(f"M_c has no surface to mesh: {err}")
    estimate = (
        online_estimate
        if online_estimate is not None
        else surface_estimate(
            (observed.points(), observed.normals()),
            (prior.surface_points, prior.surface_normals),
            recon,
            frames,
            OnlineViewsConfig(),
            config.execution.carve_margin,
            pc.table_height,
            lambda p: phi_at(final_map, p),
            cloud,
        )
    )
    diagnostics["coverage_estimate"] = estimate.coverage
    if recon is not None and config.reconstruction_radius is not None:
        recon = observed_part(recon, cloud, config.reconstruction_radius)
        if len(recon.faces) == 0:
            recon = None
            messages.append(f"M_c has no surface within {config.reconstruction_radius} m of an observed point")
    timings["reconstruction"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start
    return PipelineResult(
        method=method,
        initial_frame=frame0,
        region=region,
        prior_map=prior_map,
        prior=prior,
        plan=plan,
        pose_path=poses,
        joint_path=joint_path,
        execution=execution,
        final_map=final_map,
        reconstruction=recon,
        cloud=cloud,
        timings=timings,
        messages=tuple(messages),
        diagnostics=diagnostics,
    )


__all__ = ["PlanContext", "PlanFn", "PlanningError", "PerceptionError", "PipelineResult", "plan_ours", "run_pipeline"]
