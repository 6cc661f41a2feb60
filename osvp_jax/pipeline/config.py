"""Settings of the end-to-end pipeline (Fig. 2 of the paper): one frozen dataclass per concern."""

from __future__ import annotations

import dataclasses

from osvp_jax.losses import GrooveParams
from osvp_jax.path import BridgeConfig, ConformConfig, InterpolationConfig, JointPathConfig
from osvp_jax.planner import PlannerConfig, ViewSpaceConfig
from osvp_jax.replan import EnergyConfig, ReplanConfig
from osvp_jax.sdf import MapConfig, cpu_preset


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """How the planner finds the object in the first frame (no ground truth: the table plane is known
    work-cell geometry, the robot's own spheres are known from its model)."""

    table_height: float = 0.0  # [m] z of the table top
    above_table: float = 0.004  # [m] points closer to the table are table
    self_margin: float = 0.01  # [m] points within a robot sphere + this are the robot itself
    cluster_radius: float = 0.015  # [m] neighbours closer than this belong to one cluster
    region_margin: float = 0.04  # [m] added around the object's estimated box (the online map's region)
    max_extent: float = 0.45  # [m] visible points spanning more than this are an error (not an object on the table)
    observed_voxel: float = 0.008  # [m] observed points are kept one per voxel of this size


@dataclasses.dataclass(frozen=True)
class ExecutionConfig:
    """Windowed execution with online replanning (Sec. IV-D): before each chunk of `replan.stride`
    waypoints is executed, `replan.iters_per_window` steps optimize the window of `replan.window`
    waypoints that starts at it against the current map. A frame is captured at the first waypoint,
    then whenever the camera has moved `capture_spacing` [m] or turned `capture_angle` [rad]."""

    replan: ReplanConfig = ReplanConfig(
        window=20, stride=10, iters_per_window=40, energy=EnergyConfig(sphere_queries=32, normal_gradient=False)
    )
    learning_rate: float = 1e-3  # eta of Eq. (11)
    max_step_growth: float = 3.0  # a window update is cut back if it makes a camera step this much longer
    # [m] ... or longer than this (and than that step was before it); an update that would be is first
    # ramped in from the executed waypoint and out to the next unoptimized one (per waypoint, in
    # sixteenths), else scaled down by update_fractions. Without the bound the growth rule ratchets
    # (1 -> 3 -> 9 cm over successive windows): in session 6's table (seeds 0-3), 20 of ours' 44
    # executed paths had camera steps of 10-46 cm between two waypoints (the baselines': at most 8 cm),
    # which the robot makes as joint-space swings off d* and the normal (armadillo seed 0: one swing
    # put the hand 2.5 cm into the object). Five of those trials, mean MDE / MOE: None 20.7 mm / 0.057,
    # 0.03 23.6 mm / 0.032, 0.05 19.4 mm / 0.031. None: the growth rule only
    max_camera_step: float | None = 0.05
    update_fractions: tuple[float, ...] = (1.0, 0.5, 0.25, 0.125)  # tried in turn (backtracking); else dropped
    # [rad] nor may it make a joint step larger than this (or than the largest there before); measured
    # with 0.1 (drill seed 1, dragon seed 0), MDE 4.9 -> 19.7 and 7.3 -> 23.3 mm: the guard cuts back
    # the updates that pull a chunk back to d*, so None (off)
    max_joint_step: float | None = None
    # up to extra_rounds more rounds of iters_per_window steps while the chunk about to be executed is
    # predicted more than retry_dist [m] off d* or retry_orient off the normal (0: the paper's one round).
    # Large corrections (a prior 20 cm short of the true surface) need them: drill seed 1, dragon seed 0,
    # MOE 0.0286 -> 0.0131, 0.0211 -> 0.0119, MDE 8.4 -> 4.1, 13.1 -> 7.5 mm
    extra_rounds: int = 2
    retry_dist: float = 0.02  # [m]
    retry_orient: float = 0.05
    smoothness_scale: float = 1.0  # multiplies the paper's tension and curvature weights (3.0, 1.5)
    # the orientation groove of Eq. (13): RelaxedIK's c = 0.1 pulls little near its minimum (the slope at
    # e_orient = 0.01 is 1/9 of c = 0.03's), leaving e_orient ~ 0.009 (median); c = 0.03, seed 0, with the
    # look-at bridges: bunny MOE 0.0120 -> 0.0040, drill 0.0170 -> 0.0078, armadillo 0.0282 -> 0.0204, at
    # MDE 7.0 -> 9.3, 10.5 -> 13.6, 26.2 -> 31.5 mm
    groove_orient: GrooveParams = GrooveParams(c=0.03)
    max_gradient_norm: float | None = 20.0  # clip |dE/dq| of a window step: at most eta * 20 rad per step
    capture_spacing: float = 0.06  # [m]
    capture_angle: float = 0.25  # [rad]
    replace_radius: float = 0.02  # [m] prior surface points this close to an observed point are dropped
    carve_margin: float = 0.015  # [m] prior surface points a frame saw this far past are dropped (free space)
    surface_size: int = 8192  # points of the surface estimate the replanner's SDF is built from (static)
    surface_tau: float = 0.004  # [m] softness of its nearest distance
    speed: float = 0.1  # [m/s] camera speed along the path (frame time stamps only)
    # [rad] the robot moves from waypoint to waypoint along the joint-space line; where a step is longer
    # than this in some joint, the poses it passes through (this far apart) are executed poses too:
    # frames may be captured there and the metrics see them. None: waypoints only (a long step's
    # camera swing is then neither observed nor measured: session 6's table, re-measured through the
    # swings with these settings, ours: MDE 5.5 -> 8.5 mm, MOE 0.0096 -> 0.0165; the baselines' barely
    # change)
    interpolation_step: float | None = 0.05
    # [m] ... and where the camera travels more than 1.5x this between two waypoints, that step is cut
    # into pieces of about this length (the path's waypoint spacing), so that the metrics, which
    # average over executed poses, weigh a swing by its length like the rest of the path
    pose_spacing: float | None = 0.01

    def __post_init__(self):
        if not (self.update_fractions and all(0 < f <= 1 for f in self.update_fractions)):
            raise ValueError(f"ExecutionConfig.update_fractions must be fractions in (0, 1], got {self.update_fractions}")
        if not (isinstance(self.extra_rounds, int) and self.extra_rounds >= 0):
            raise ValueError(f"ExecutionConfig.extra_rounds must be an int >= 0, got {self.extra_rounds!r}")
        if self.max_joint_step is not None and not self.max_joint_step > 0:
            raise ValueError(f"ExecutionConfig.max_joint_step must be > 0 rad or None, got {self.max_joint_step!r}")
        for name in ("max_camera_step", "interpolation_step", "pose_spacing"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"ExecutionConfig.{name} must be > 0 or None, got {v!r}")
        for name in ("retry_dist", "retry_orient"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExecutionConfig.{name} must be > 0, got {getattr(self, name)!r}")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Everything one run needs. `image` is (width, height) of the depth frames the planner asks for."""

    d_star: float = 0.25  # [m] standoff, shared by the view space, the replanner and the metrics
    image: tuple[int, int] = (160, 120)
    sdf: MapConfig = dataclasses.field(default_factory=cpu_preset)
    perception: PerceptionConfig = PerceptionConfig()
    planner: PlannerConfig = PlannerConfig(
        view_space=ViewSpaceConfig(n_surface_views=64, n_sphere_views=32), cover_time_limit=10.0
    )
    interpolation: InterpolationConfig = InterpolationConfig(spacing=0.01)
    # ConformConfig(): the interpolated poses moved onto the prior's d* surface before the IK (an
    # extension; dragon, seed 0: initial-path MDE 58 -> 40 mm, but 69 -> 99 bridged waypoints and the
    # executed MDE 36.0 -> 44.2 mm, so off by default). None: the paper's interpolated path
    conform: ConformConfig | None = None
    conform_tau: float = 0.01  # [m] softness of the prior's surface distance for conforming (its normals)
    conform_min_height: float = 0.05  # [m] above the table, the lowest camera position of a conformed path
    joint_path: JointPathConfig = JointPathConfig()
    execution: ExecutionConfig = ExecutionConfig()
    prior_voxel: float = 0.006  # [m] voxels of M_p for the planner's surface points
    mesh_voxel: float = 0.004  # [m] marching-cubes voxels of the meshes
    # the reconstruction keeps M_c's surface within this distance of an observed point (sdf.observed_part);
    # the rest is the network's guess where no ray reached (plant, seed 0: 87% of the mesh's area for ours,
    # 72% for DM-OSVP, 40-80 mm from the object). None: the whole marching-cubes mesh
    reconstruction_radius: float | None = 0.01
    max_joint_step: float = 0.1  # [rad] larger steps of the initial joint path are bridged (bridge_jumps)
    # the bridges reshaped so that the camera looks at the object's centre (path.look_at_bridges);
    # None: the linear joint-space bridges
    bridge: BridgeConfig | None = BridgeConfig()
    # where the bridges look: "center" (plan.center) or "surface" (the nearest of the prior's surface
    # points, the MOE's own target); with extra replanning rounds, drill seed 1 / dragon seed 0: MOE
    # 0.0131 / 0.0119 at the centre, 0.0193 / 0.0115 at the surface (an uncertain prior misleads it)
    bridge_target: str = "center"
    freeze_bridges: bool = False  # keep the bridges (and 2 waypoints around them) out of the replanning
    max_waypoints: int = 1024  # longer initial paths are an error (raise spacing)

    def __post_init__(self):
        if not self.d_star > 0:
            raise ValueError(f"PipelineConfig.d_star must be > 0 m, got {self.d_star}")
        w, h = self.image
        if not (isinstance(w, int) and isinstance(h, int) and w >= 16 and h >= 12):
            raise ValueError(f"PipelineConfig.image must be (width, height) ints >= (16, 12), got {self.image}")
        if self.reconstruction_radius is not None and not self.reconstruction_radius > 0:
            raise ValueError(
                f"PipelineConfig.reconstruction_radius must be > 0 m or None, got {self.reconstruction_radius}"
            )
        if self.bridge_target not in ("surface", "center"):
            raise ValueError(f"PipelineConfig.bridge_target must be 'surface' or 'center', got {self.bridge_target!r}")

    def planner_config(self) -> PlannerConfig:
        """The planner config with the view space's standoff set to d*."""
        vs = dataclasses.replace(self.planner.view_space, standoff=self.d_star)
        return dataclasses.replace(self.planner, view_space=vs)
