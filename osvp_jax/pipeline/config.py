"""Settings of the end-to-end pipeline (Fig. 2 of the paper): one frozen dataclass per concern."""

from __future__ import annotations

import dataclasses

from osvp_jax.defaults import D_STAR, TABLE_HEIGHT
from osvp_jax.losses import GrooveParams
from osvp_jax.path import BridgeConfig, InterpolationConfig, JointPathConfig
from osvp_jax.planner import PlannerConfig, ViewSpaceConfig
from osvp_jax.replan import EnergyConfig, ReplanConfig
from osvp_jax.sdf import MapConfig, cpu_preset


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """How the planner finds the object in the first frame (no ground truth: the table plane is known
    work-cell geometry, the robot's own spheres are known from its model)."""

    table_height: float = TABLE_HEIGHT  # [m] z of the table top
    above_table: float = 0.004  # [m] points closer to the table are table
    self_margin: float = 0.01  # [m] points within a robot sphere + this are the robot itself
    cluster_radius: float = 0.015  # [m] neighbours closer than this belong to one cluster
    map_region_margin: float = 0.04  # [m] the online map's region: around the object's estimated box
    max_extent: float = 0.45  # [m] visible points spanning more than this are an error (not an object on the table)
    observed_voxel: float = 0.008  # [m] observed points are kept one per voxel of this size


@dataclasses.dataclass(frozen=True)
class ExecutionConfig:
    """Execution with online replanning (Sec. IV-D): before each chunk of `replan.stride` waypoints is
    executed, `replan.iters_per_window` steps optimize the `replan.window` waypoints from it on (the
    horizon) against the current map, and the chunk is checked (`execute.check_chunk`). A frame is
    captured at the first waypoint, then whenever the camera has moved `capture_spacing` [m] or
    turned `capture_angle` [rad]. `paper()` is the paper's setting: one sliding window of 20."""

    replan: ReplanConfig = ReplanConfig(
        window=60,
        stride=10,
        iters_per_window=20,
        joint_step_bound=0.2,
        energy=EnergyConfig(sphere_queries=96, normal_gradient=False),
    )
    learning_rate: float = 1e-3  # eta of Eq. (11)
    smoothness_scale: float = 1.0  # multiplies the paper's tension and curvature weights (3.0, 1.5)
    groove_orient: GrooveParams = GrooveParams(c=0.03)  # Eq. (13) for e_orient; RelaxedIK's c = 0.1 pulls little near 0
    max_gradient_norm: float | None = 20.0  # clip |dE/dq_i| per waypoint: a step moves one by at most eta * 20 rad
    capture_spacing: float = 0.06  # [m]
    capture_angle: float = 0.25  # [rad]
    replace_radius: float = 0.02  # [m] prior surface points this close to an observed point are dropped
    carve_margin: float = 0.015  # [m] prior surface points a frame saw this far past are dropped (free space)
    surface_size: int = 8192  # points of the surface estimate the replanner's SDF is built from (static)
    surface_tau: float = 0.004  # [m] softness of its nearest distance
    speed: float = 0.1  # [m/s] camera speed along the path, slower where a joint would exceed its velocity limit
    safety_margin: float = 0.01  # [m] least predicted clearance of every collision sphere (map, table) in a chunk
    max_waypoint_step: float = 0.3  # [rad] longest joint step between two waypoints of a chunk (continuity check)
    safety_rounds: int = 4  # replanning rounds for a chunk that fails its check, before the robot stops
    safety_weight_scale: float = 10.0  # the collision, table, tension and curvature weights x this in those rounds
    interpolation_step: float | None = 0.05  # [rad] longer joint steps run in executed pieces this small; None: none
    pose_spacing: float | None = 0.01  # [m] a step whose camera travels over 1.5x this is cut into such pieces

    @classmethod
    def paper(cls, **changes) -> ExecutionConfig:
        """The paper's replanning (Sec. IV-D, V): one sliding window of 20 waypoints, gradient descent
        with eta = 0.001 (Eq. 11), 40 steps per window position."""
        replan = ReplanConfig(
            window=20, stride=10, iters_per_window=40, energy=EnergyConfig(sphere_queries=32, normal_gradient=False)
        )
        return cls(**{"replan": replan, **changes})

    def __post_init__(self):
        if not (isinstance(self.safety_rounds, int) and self.safety_rounds >= 0):
            raise ValueError(f"ExecutionConfig.safety_rounds must be an int >= 0, got {self.safety_rounds!r}")
        if not self.safety_margin >= 0:
            raise ValueError(f"ExecutionConfig.safety_margin must be >= 0 m, got {self.safety_margin!r}")
        for name in ("max_waypoint_step", "safety_weight_scale", "speed", "capture_spacing", "capture_angle"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExecutionConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("interpolation_step", "pose_spacing"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"ExecutionConfig.{name} must be > 0 or None, got {v!r}")


@dataclasses.dataclass(frozen=True)
class OnlineViewsConfig:
    """When and how far views are added online (`osvp_jax.pipeline.online_views`)."""

    target_coverage: float = 0.95  # no more views once the estimated coverage above the table reaches this
    max_rounds: int = 3  # planning rounds after the planned path
    max_views: int = 8  # views added in all rounds together
    max_extra_path: float = 0.3  # camera path the added views may take, as a share of the planned path's length
    observed_radius: float = 0.01  # [m] a point of S this close to an observed point is observed
    rim_height: float = 0.01  # [m] a point of S this close above the table (the rim, under the object's side) ...
    rim_radius: float = 0.005  # [m] ... is observed only this close to a point of the fused cloud as low
    frontier_reach: float = 0.04  # [m] M_c's surface this close to an observed point is frontier
    base_height: float = 0.015  # [m] surface points this close above the table outline the object's footprint
    voxel: float = 0.008  # [m] voxels in which coverage is counted
    min_unobserved: int = 8  # voxels: fewer unobserved ones end the rounds

    def __post_init__(self):
        if not 0 < self.target_coverage <= 1:
            raise ValueError(f"OnlineViewsConfig.target_coverage must be in (0, 1], got {self.target_coverage!r}")
        for name in ("max_rounds", "max_views", "min_unobserved"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ValueError(f"OnlineViewsConfig.{name} must be an int >= 0, got {v!r}")
        for name in (
            "max_extra_path",
            "observed_radius",
            "rim_height",
            "rim_radius",
            "frontier_reach",
            "base_height",
            "voxel",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"OnlineViewsConfig.{name} must be > 0, got {getattr(self, name)!r}")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Everything one run needs. `image` is (width, height) of the depth frames the planner asks for."""

    d_star: float = D_STAR  # [m] standoff, shared by the view space, the replanner and the metrics
    image: tuple[int, int] = (160, 120)
    sdf: MapConfig = dataclasses.field(default_factory=cpu_preset)
    perception: PerceptionConfig = PerceptionConfig()
    planner: PlannerConfig = PlannerConfig(
        view_space=ViewSpaceConfig(n_surface_views=64, n_sphere_views=32), cover_time_limit=10.0
    )
    interpolation: InterpolationConfig = InterpolationConfig(spacing=0.01)
    join: str = "slerp"  # views joined by SLERP about the centre, or "straight" segments (the baselines')
    capture: str = "video"  # frames along the path, or at the "views" only (the baselines' images)
    # the path IK, whose branch choice prices each bridged step's camera excursion at 300 per m
    joint_path: JointPathConfig = JointPathConfig(excursion_weight=300.0)
    execution: ExecutionConfig = ExecutionConfig()
    prior_voxel: float = 0.006  # [m] voxels of M_p for the planner's surface points
    mesh_voxel: float = 0.004  # [m] marching-cubes voxels of the meshes
    # [m] the reconstruction is M_c's surface within this of an observed point (sdf.observed_part); None: all of it
    reconstruction_radius: float | None = 0.01
    max_bridge_step: float = 0.1  # [rad] steps of the initial joint path larger than this are bridged (bridge_jumps)
    # bridges that look at the object (path.look_at_bridges); those that turn a joint >= 1.5 rad hold d*; None: linear
    bridge: BridgeConfig | None = BridgeConfig(standoff_weight=1e4, hold_min_travel=1.5)
    max_waypoints: int = 1024  # longer initial paths are an error (raise spacing)
    online_views: OnlineViewsConfig | None = None  # views added online for unseen surface; None: the planned ones only

    def __post_init__(self):
        if not self.d_star > 0:
            raise ValueError(f"PipelineConfig.d_star must be > 0 m, got {self.d_star}")
        w, h = self.image
        if not (isinstance(w, int) and isinstance(h, int) and w >= 16 and h >= 12):
            raise ValueError(f"PipelineConfig.image must be (width, height) ints >= (16, 12), got {self.image}")
        if self.join not in ("slerp", "straight"):
            raise ValueError(f"PipelineConfig.join must be 'slerp' or 'straight', got {self.join!r}")
        if self.capture not in ("video", "views"):
            raise ValueError(f"PipelineConfig.capture must be 'video' or 'views', got {self.capture!r}")
        if self.reconstruction_radius is not None and not self.reconstruction_radius > 0:
            raise ValueError(
                f"PipelineConfig.reconstruction_radius must be > 0 m or None, got {self.reconstruction_radius}"
            )

    def planner_config(self) -> PlannerConfig:
        """The planner config with the view space's standoff set to d* and its table height to the
        perception's (the one source of both)."""
        vs = dataclasses.replace(
            self.planner.view_space, standoff=self.d_star, table_height=self.perception.table_height
        )
        return dataclasses.replace(self.planner, view_space=vs)
