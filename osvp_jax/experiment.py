"""The experiment harness of Section V: a simulated work cell, a random initial view, one method run
through the pipeline, and the metrics of Section V-A judged against the ground truth.

    outcome = run_trial("toy_duck", "ours", seed=0, out_dir="runs/duck")
    outcome.metrics["mde_m"], outcome.status, outcome.reason

This is the only module (besides the metrics) that touches the ground truth, and it does so after the
run, for the metrics; the pipeline sees the world through the `capture` callable alone.
"""

from __future__ import annotations

import dataclasses
import json
import math
import traceback
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from osvp_jax import baselines, files, ik, metrics, world
from osvp_jax.campaign import METRIC_KEYS
from osvp_jax.frames import Frame, Intrinsics
from osvp_jax.path import BridgeConfig
from osvp_jax.pipeline import (
    ExecutionConfig,
    OnlineViewsConfig,
    PerceptionError,
    PipelineConfig,
    PipelineResult,
    PlanningError,
    plan_ours,
    run_pipeline,
)
from osvp_jax.planner import Prior
from osvp_jax.planner.viewspace import ViewSpaceConfig, look_at_rotation, robot_collision_free


@dataclasses.dataclass(frozen=True)
class TrialConfig:
    """The experiment around the pipeline: the camera the simulator renders with, where the random
    initial view may be, and the metrics' sample sizes."""

    pipeline: PipelineConfig = PipelineConfig()
    camera: world.CameraConfig = world.CameraConfig()
    initial_distance: tuple[float, float] = (0.3, 0.45)  # [m] from the object's centre
    initial_elevation_deg: tuple[float, float] = (35.0, 75.0)
    initial_azimuth_deg: tuple[float, float] = (-180.0, 180.0)  # 180: from the robot's side
    n_surface_samples: int = 20_000  # true-surface samples for Chamfer and coverage
    coverage_radius: float = 0.005  # [m]


@dataclasses.dataclass(frozen=True, eq=False)
class TrialOutcome:
    """status 'ok' or 'failed' (reason says why); metrics has METRIC_KEYS (NaN where not measured);
    result is the PipelineResult (None when the pipeline failed)."""

    object: str
    method: str
    seed: int
    status: str
    reason: str
    metrics: dict
    result: PipelineResult | None

    def row(self) -> dict:
        return {"status": self.status, "reason": self.reason, **self.metrics}


@dataclasses.dataclass(frozen=True)
class Method:
    """A method of Table I: `name` (in results.csv, `--method`, `--methods`), `display` (the title of
    its rows in table.md), `plan_fn` (PlanContext -> ViewPlan), whether it `replans` while the robot
    moves, and what it changes in the trial's pipeline config (`pipeline_config`): `join` and
    `capture` (None: as configured), `online_views` (on, with the configured settings or the
    defaults), `paper_window` (the execution of `ExecutionConfig.paper`, the sliding window of 20),
    `price_bridges` (False: the path IK's branch choice ignores where a branch switch takes the
    camera, `JointPathConfig.excursion_weight` = 0) and `bridge` (the look-at bridges' settings;
    None: as configured)."""

    name: str
    display: str
    plan_fn: Callable
    replans: bool
    join: str | None = None
    capture: str | None = None
    online_views: bool = False
    paper_window: bool = False
    price_bridges: bool = True
    bridge: BridgeConfig | None = None

    def pipeline_config(self, config: PipelineConfig) -> PipelineConfig:
        """The pipeline config this method runs with, from the trial's."""
        if self.online_views:
            config = dataclasses.replace(config, online_views=config.online_views or OnlineViewsConfig())
        if self.paper_window:
            ex = config.execution
            rest = {f.name: getattr(ex, f.name) for f in dataclasses.fields(ex) if f.name != "replan"}
            config = dataclasses.replace(config, execution=ExecutionConfig.paper(**rest))
        if not self.price_bridges:
            config = dataclasses.replace(
                config, joint_path=dataclasses.replace(config.joint_path, excursion_weight=0.0)
            )
        if self.bridge is not None:
            config = dataclasses.replace(config, bridge=self.bridge)
        changes = {k: v for k, v in (("join", self.join), ("capture", self.capture)) if v is not None}
        return dataclasses.replace(config, **changes) if changes else config


#: Bridges that look at M_p's surface and hold d* from it, every one of them (the "ours-held-bridges"
#: ablation; ours holds only the reconfigurations, PipelineConfig.bridge; benchmarks/README.md,
#: "Bridges that hold d*").
HELD_BRIDGES = BridgeConfig(standoff_weight=1e4)
#: Bridges that look at the object's centre, none held at d*: the baselines' (Table I's rows).
CENTRE_BRIDGES = BridgeConfig()

#: The methods by name, in Table I's order: ours and the two baselines (as their papers describe them:
#: straight paths, images at the views, each pose's IK branch chosen without pricing where a switch
#: takes the camera), then the ablations: ours learning online views, the paper's sliding window of
#: 20, ours with bridges held at d*, our initial path executed as planned, and the baselines joined
#: by our SLERP path with video capture. The first three are Table I's main rows (`osvp-jax bench`'s default).
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("ours", "Ours", plan_ours, replans=True),
        *(
            Method(
                name,
                display,
                plan,
                replans=False,
                join="straight",
                capture="views",
                price_bridges=False,
                bridge=CENTRE_BRIDGES,
            )
            for name, display, plan in (
                ("dm-osvp", "DM-OSVP", baselines.plan_dm_osvp),
                ("ma-scvp", "MA-SCVP", baselines.plan_ma_scvp),
            )
        ),
        Method("ours-online", "Ours + online views", plan_ours, replans=True, online_views=True),
        Method("ours-paper", "Ours, paper's window (20)", plan_ours, replans=True, paper_window=True),
        Method("ours-held-bridges", "Ours, bridges held at d*", plan_ours, replans=True, bridge=HELD_BRIDGES),
        Method("ours-no-replan", "Ours without replanning", plan_ours, replans=False),
        Method(
            "dm-osvp-video", "DM-OSVP, our path and video", baselines.plan_dm_osvp, replans=False, bridge=CENTRE_BRIDGES
        ),
        Method(
            "ma-scvp-video", "MA-SCVP, our path and video", baselines.plan_ma_scvp, replans=False, bridge=CENTRE_BRIDGES
        ),
    )
}
#: Each method's title in table.md (`display` of `osvp_jax.campaign.format_table`), in METHODS' order.
METHOD_DISPLAY: dict[str, str] = {name: m.display for name, m in METHODS.items()}


def method_setup(method: str, config: PipelineConfig) -> tuple[Callable, bool, PipelineConfig]:
    """(plan_fn, replan, pipeline config) of a method of METHODS (see `Method`) for the trial's
    pipeline config; ValueError for an unknown method."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {list(METHODS)}")
    m = METHODS[method]
    return m.plan_fn, m.replans, m.pipeline_config(config)


def initial_configuration(scene, robot, seed: int, config: TrialConfig, n_draws: int = 32) -> np.ndarray:
    """A random reachable initial view (the experimenter's choice, Sec. V): camera positions drawn
    around the true object's centre (distance, elevation, azimuth in the config's ranges) looking at
    it; the first draw whose IK converges within the limits without touching table or object."""
    rng = np.random.default_rng(seed)
    c = scene.object_center
    dist = rng.uniform(*config.initial_distance, n_draws)
    el = np.deg2rad(rng.uniform(*config.initial_elevation_deg, n_draws))
    az = np.deg2rad(rng.uniform(*config.initial_azimuth_deg, n_draws))
    eye = c + dist[:, None] * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    R = look_at_rotation(eye, np.broadcast_to(c, eye.shape))
    vs = ViewSpaceConfig()  # the same IK call shape as the planner's candidates: one compilation
    seeds = ik.random_seeds(robot, jax.random.key(seed), vs.n_seeds)
    dtype = robot.lower.dtype
    res = ik.solve_seeds(
        robot,
        jnp.asarray(eye, dtype),
        jnp.asarray(R, dtype),
        seeds,
        jnp.zeros((n_draws, robot.n_dof), dtype),
        ik.IKWeights(),
        vs.ik,
    )
    q_all = np.asarray(res.q, np.float64)
    obstacle = Prior.from_mesh(scene.object_mesh_world, n_points=500, seed=seed)
    free = robot_collision_free(robot, q_all, obstacle, vs)
    best, found = ik.pick_best(res, usable=free, q_ref=np.asarray(robot.home))
    if not found.any():
        raise PlanningError(
            f"no reachable initial view among {n_draws} random draws around the object at "
            f"{np.round(c, 3).tolist()} (is the object within the Panda's reach?)"
        )
    i = int(np.flatnonzero(found)[0])
    return q_all[i, best[i]]


class SimulatedCamera:
    """capture(q, time) -> Frame from the simulator; keeps every frame's count of pixels on the object
    (ground truth, for PDSA only; the pipeline never sees it)."""

    def __init__(self, scene, intrinsics: Intrinsics, config: world.CameraConfig, seed: int):
        self.scene, self.intrinsics, self.config = scene, intrinsics, config
        self._rng = np.random.default_rng(seed)
        self.object_pixels: list[int] = []
        self.poses: list[np.ndarray] = []

    def __call__(self, q, time: float) -> Frame:
        key = int(self._rng.integers(2**31)) if self.config.is_noisy else None
        frame, mask = world.render_with_mask(
            self.scene, np.asarray(q, np.float64), self.intrinsics, config=self.config, key=key, time=time
        )
        self.object_pixels.append(int(mask.sum()))
        self.poses.append(np.asarray(frame.T_world_cam))
        return frame


def compute_metrics(
    result: PipelineResult,
    gt: world.GroundTruth,
    camera: SimulatedCamera,
    config: TrialConfig,
    seed: int = 0,
    robot=None,
) -> dict:
    """Section V-A against the ground truth: L, MDE, MOE over all executed poses, PDSA over all frames,
    Chamfer (squared [m^2] as in the paper, and mean distance [m]) of the reconstruction, coverage;
    and, given the robot, its clearance from the object over all executed poses (at most
    ExecutionConfig.interpolation_step apart in every joint; NaN without the robot); realtime_factor
    over the whole execution, startup_s [s] of it before the robot first moved, and
    realtime_factor_moving over the rest (the work per chunk against the camera's motion)."""
    d_star = config.pipeline.d_star
    T = result.execution.T_world_cam
    samples, _ = gt.surface_samples(config.n_surface_samples, seed=seed)
    if result.reconstruction is not None and len(result.reconstruction.faces):
        import trimesh

        recon_pts, _ = trimesh.sample.sample_surface(result.reconstruction, config.n_surface_samples, seed=seed)
        chamfer_sq, chamfer_m = metrics.chamfer(recon_pts, samples)
    else:
        chamfer_sq = chamfer_m = math.nan
    path = path_metrics(result.execution.q, T, robot, gt, d_star)
    speed = config.pipeline.execution.speed
    execution_s = result.timings.get("execution", math.nan)
    startup_s = float(result.timings.get("execution_start", math.nan))
    return {
        **{k: path[k] for k in ("path_length_m", "mde_m", "moe")},
        "pdsa_per_m2": metrics.pdsa(sum(camera.object_pixels), gt.area),
        "chamfer_sq_m2": float(chamfer_sq),
        "chamfer_m": float(chamfer_m),
        "coverage": metrics.coverage(samples, result.cloud, config.coverage_radius),
        "clearance_m": path["clearance_m"],
        "n_views": int(result.plan.n_views) + int(result.diagnostics.get("n_online_views", 0)),
        "planning_s": float(result.timings["planning_s"]),
        "total_s": float(result.timings["total_s"]),
        "d_star_m": float(d_star),
        "max_abs_e_dist_m": path["max_abs_e_dist_m"],
        "n_reconfigurations": int(result.diagnostics.get("n_reconfigurations", -1)),
        "n_chunks_rejected": int(result.execution.n_chunks_rejected),
        "joint_limit_violations": path["joint_limit_violations"],
        "stopped_early": 1.0 if result.execution.stopped else 0.0,
        "coverage_estimate": float(result.diagnostics.get("coverage_estimate", math.nan)),
        "realtime_factor": realtime_factor(path["path_length_m"], speed, execution_s),
        "startup_s": startup_s,
        "realtime_factor_moving": realtime_factor(path["path_length_m"], speed, execution_s - startup_s),
    }


def realtime_factor(path_length: float, speed: float, execution_s: float) -> float:
    """(executed path length [m] / camera speed [m/s]) / execution wall time [s]: >= 1 keeps up with the
    camera (map updates, replanning, checks and the simulated captures included)."""
    return path_length / speed / execution_s if execution_s > 0 else math.nan


SKIP_START = 0.10  # [m] of path before max_abs_e_dist counts (the initial view is the experimenter's)


def max_abs_e_dist(p: np.ndarray, sdf, d_star: float, skip: float = SKIP_START) -> float:
    """The largest |e_dist| [m] over the camera positions p (M, 3) after the first `skip` [m] of path."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    keep = s > skip if (s > skip).any() else np.ones(len(p), bool)
    return float(np.abs(metrics.distance_errors(p[keep], sdf, d_star)).max())


def path_metrics(q, T_world_cam, robot, gt: world.GroundTruth, d_star: float) -> dict:
    """The metrics of an executed path alone (joint path q (M, 7), its camera poses (M, 4, 4)): L, MDE,
    MOE (Section V-A), the largest |e_dist| [m] after the first 10 cm, and the robot's clearance from the object and the
    number of poses outside the joint limits (NaN without the robot)."""
    p = np.asarray(T_world_cam)[:, :3, 3]
    clearance = violations = math.nan
    if robot is not None:
        centers = np.asarray(robot.sphere_centers(jnp.asarray(q, robot.lower.dtype)))
        clearance = metrics.clearance(centers, robot.sphere_radii, gt)
        violations = int((~np.asarray(robot.within_limits(np.asarray(q), 1e-6))).sum())
    return {
        "path_length_m": metrics.path_length(p),
        "mde_m": metrics.mde(p, gt.sdf, d_star),
        "moe": metrics.moe(T_world_cam, gt.normals),
        "clearance_m": clearance,
        "max_abs_e_dist_m": max_abs_e_dist(p, gt.sdf, d_star),
        "joint_limit_violations": violations,
    }


def remeasure_campaign(out_dir, config: TrialConfig = TrialConfig(), progress: bool = True) -> list[dict]:
    """Re-measure the recorded trials of a campaign folder with today's metrics: for every ok row of
    out_dir/results.csv, L, MDE, MOE and the clearance from its trajectory.npz, the joint path taken
    through the poses the executor passes through (`poses_along`: a path recorded before the executor
    moved through long steps gets them; a recent one stays as it is); PDSA, CD and coverage stay as
    recorded (they need the frames). Rewrites results.csv, table.md and summary.json; returns the rows.
    ValueError naming the file for a missing results.csv or trajectory."""
    from osvp_jax import campaign
    from osvp_jax.pipeline import poses_along

    out = Path(out_dir)
    csv_path = out / "results.csv"
    if not csv_path.is_file():
        raise ValueError(f"{csv_path}: no results.csv (is {out} a campaign folder?)")
    rows = campaign.read_results(csv_path)
    ok = [r for r in rows if r["status"] == "ok"]
    files = [campaign.trial_dir_for(out, r["object"], r["method"], r["seed"]) / "trajectory.npz" for r in ok]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise ValueError(f"{len(missing)} ok trials have no trajectory to re-measure, e.g. {missing[0]}")
    from tqdm.auto import tqdm

    scenes: dict = {}
    for r, file in tqdm(list(zip(ok, files)), desc="re-measuring", unit="trial", disable=not progress):
        if r["object"] not in scenes:
            scene = world.make_scene(r["object"])
            scenes[r["object"]] = (scene.robot, world.GroundTruth.from_scene(scene))
        robot, gt = scenes[r["object"]]
        q, T, _ = poses_along(robot, np.load(file)["q"], config.pipeline.execution)
        r.update(path_metrics(q, T, robot, gt, float(r["d_star_m"])))
    campaign.rewrite_results(out, rows, display=METHOD_DISPLAY)
    return rows


def nan_metrics(config: TrialConfig) -> dict:
    out = {k: math.nan for k in METRIC_KEYS}
    out["d_star_m"] = float(config.pipeline.d_star)
    return out


def run_trial(
    obj,
    method: str = "ours",
    seed: int = 0,
    out_dir=None,
    config: TrialConfig = TrialConfig(),
    *,
    progress: Callable | None = None,
    plots: bool = True,
    meshes: bool = True,
) -> TrialOutcome:
    """One trial: load the object (a name, a mesh file or a WorldObject), draw the initial view from
    `seed`, run `method`, compute the metrics and, with out_dir, write metrics.json, trajectory.npz,
    object_world.ply, reconstruction.ply and the plots. Expected failures (an object that does not
    load or is out of reach, no prior, no path) give status 'failed' with the reason; the outputs
    written so far stay."""
    plan_fn, replan, pipeline_config = method_setup(method, config.pipeline)
    name = getattr(obj, "name", str(obj))
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    try:
        # the simulated table stands where the planner is told it is (PerceptionConfig.table_height)
        scene = world.make_scene(obj, world.SceneConfig(table_height=pipeline_config.perception.table_height))
        if out is not None and meshes:
            with files.atomic_path(out / "object_world.ply") as tmp:
                scene.object_mesh_world.export(tmp)
        robot = scene.robot
        q_start = initial_configuration(scene, robot, seed, config)
        w, h = config.pipeline.image
        camera = SimulatedCamera(scene, Intrinsics.realsense_d435(w, h), config.camera, seed)
        result = run_pipeline(
            camera,
            robot,
            q_start,
            pipeline_config,
            jax.random.key(seed),
            method=method,
            plan_fn=plan_fn,
            replan=replan,
            progress=progress,
        )
    except (ValueError, PerceptionError, PlanningError) as err:
        reason = f"{type(err).__name__}: {err}"
        if out is not None:
            (out / "error.txt").write_text(traceback.format_exc())
            _write_json(out / "metrics.json", {**nan_metrics(config), "status": "failed", "reason": reason})
        return TrialOutcome(name, method, seed, "failed", reason, nan_metrics(config), None)
    gt = world.GroundTruth.from_scene(scene)
    m = compute_metrics(result, gt, camera, config, seed, robot)
    if out is not None:
        write_outputs(out, result, m, robot, gt, config, plots=plots, meshes=meshes)
    return TrialOutcome(name, method, seed, "ok", "", m, result)


def campaign_trial(obj: str, method: str, seed: int, trial_dir, config: TrialConfig = TrialConfig()) -> dict:
    """The trial function of `osvp_jax.campaign.run_campaign`: run_trial writing metrics.json and
    trajectory.npz into trial_dir (no meshes, no plots: a campaign has hundreds of trials), as a row."""
    return run_trial(obj, method, seed, trial_dir, config, plots=False, meshes=False).row()


def _write_json(path: Path, data: dict) -> None:
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in data.items()}
    files.write_text(path, json.dumps(clean, indent=2) + "\n")


def write_outputs(
    out: Path, result: PipelineResult, m: dict, robot, gt, config: TrialConfig, plots: bool = True, meshes: bool = True
):
    """metrics.json, trajectory.npz, reconstruction.ply (and the plots) into `out`."""
    ex = result.execution
    T_init = np.asarray(robot.camera_pose(ex.q_initial), np.float64)
    with files.atomic_path(out / "trajectory.npz") as tmp:
        np.savez_compressed(
            tmp,
            q=ex.q,
            T_world_cam=ex.T_world_cam,
            waypoint_index=ex.waypoint_index,
            initial_T_world_cam=T_init,
            initial_q=ex.q_initial,
            frame_index=ex.frame_index,
            frame_T_world_cam=ex.frame_T_world_cam,
            frame_time=ex.frame_time,
            e_dist_model=ex.e_dist_model,
            e_orient_model=ex.e_orient_model,
            views_T_world_cam=result.plan.T_world_cam,
        )
    if meshes and result.reconstruction is not None:
        with files.atomic_path(out / "reconstruction.ply") as tmp:
            result.reconstruction.export(tmp)
    _write_json(
        out / "metrics.json",
        {
            **m,
            "status": "ok",
            "reason": "",
            "method": result.method,
            "stopped": result.execution.stopped,
            "diagnostics": result.diagnostics,
            "timings_s": result.timings,
            "messages": list(result.messages),
        },
    )
    if plots:
        write_plots(out, result, robot, gt, config)


def write_plots(out: Path, result: PipelineResult, robot, gt, config: TrialConfig) -> list[Path]:
    """camera_paths.png (initial beside executed, coloured by the true distance error) and errors.png."""
    from osvp_jax import plots

    d_star = config.pipeline.d_star
    ex = result.execution
    p_init = np.asarray(robot.camera_pose(ex.q_initial), np.float64)
    p_exec = ex.T_world_cam
    e_init = metrics.distance_errors(p_init[:, :3, 3], gt.sdf, d_star)
    e_exec = metrics.distance_errors(p_exec[:, :3, 3], gt.sdf, d_star)
    o_init = metrics.orientation_errors(p_init, gt.normals)
    o_exec = metrics.orientation_errors(p_exec, gt.normals)

    def arc(T):
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1))])

    mesh = gt.mesh
    return [
        plots.plot_camera_paths(
            mesh.vertices,
            mesh.faces,
            p_init[:, :3, 3],
            e_init,
            p_exec[:, :3, 3],
            e_exec,
            out / "camera_paths.png",
            d_star=d_star,
            title=result.method,
        ),
        plots.plot_error_curves(arc(p_init), e_init, o_init, arc(p_exec), e_exec, o_exec, out / "errors.png"),
    ]


__all__ = [
    "METHODS",
    "METHOD_DISPLAY",
    "Method",
    "METRIC_KEYS",
    "SimulatedCamera",
    "method_setup",
    "campaign_trial",
    "TrialConfig",
    "TrialOutcome",
    "compute_metrics",
    "realtime_factor",
    "path_metrics",
    "remeasure_campaign",
    "initial_configuration",
    "nan_metrics",
    "run_trial",
    "write_outputs",
    "write_plots",
]
