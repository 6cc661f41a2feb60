"""The simulated work cell: the Panda, a table and the object, composed into one MuJoCo model (MjSpec).

Layout (world frame = the Panda's base frame, metres; +x points away from the robot, +z up):

  * The robot stands on the table: the table top is the robot's mounting plane, z = `table_height`
    = 0 by default (link0 is bolted to it). The table is a box 1.4 m x 1.4 m x 0.05 m spanning
    x in [-0.4, 1.0], y in [-0.7, 0.7] by default.
  * The object stands on the table top, the centre of its bounding box's bottom face at
    (`object_xy`, table_height) = (0.55, 0, 0) by default: 0.55 m in front of the base, where the
    Panda (reach about 0.85 m from its shoulder at z = 0.333 m) can look at it from the front, both
    sides, the top and, leaning over it, most of the back.
  * The object must fit the workspace: its longest extent at most `max_object_size_m` (0.4 m) and
    its footprint on the table.

Geom groups (mj_multiRay's geomgroup filter): 0 the object, 1 the MJCF's coarse robot capsules,
2 the robot's collision spheres (kinematics/panda/panda_spheres.json, added here as sphere geoms),
3 the table. Which robot geometry occludes the camera is `SceneConfig.robot_geoms`: "spheres" (the
default: fitted to the Panda's real link meshes, and the same spheres the planner avoids), "capsules"
or "none". Nothing is excluded from the rays: the hand's and fingers' spheres lie outside the
camera's field of view (tested), so the camera never sees its own mount. No geom collides
(contype 0): the model is for ray casting and viewing only.

The scene is a simulator: planning stages never import it; they see it only through the `Frame`s
that `osvp_jax.world.camera.render` makes.
"""

from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np

import kinematics
from osvp_jax.defaults import TABLE_HEIGHT
from osvp_jax.world.objects import WorldObject, load_object

GROUP_OBJECT = 0
GROUP_ROBOT_CAPSULES = 1
GROUP_ROBOT_SPHERES = 2
GROUP_TABLE = 3

_ROBOT_GEOMS = ("spheres", "capsules", "none")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Layout of the work cell (m); see the module docstring."""

    table_height: float = TABLE_HEIGHT  # z of the table top [m]; 0: the robot's mounting plane (base at z = 0)
    object_xy: tuple[float, float] = (0.55, 0.0)  # where the object's bottom centre stands [m]
    table_min_xy: tuple[float, float] = (-0.4, -0.7)  # table top corners [m]
    table_max_xy: tuple[float, float] = (1.0, 0.7)
    table_thickness: float = 0.05  # [m]
    max_object_size_m: float = 0.4  # longest extent the Panda can still look at from all around [m]
    robot_geoms: str = "spheres"  # robot geometry that occludes the camera: "spheres", "capsules", "none"
    object_rgba: tuple[float, float, float, float] = (0.85, 0.65, 0.3, 1.0)
    table_rgba: tuple[float, float, float, float] = (0.55, 0.45, 0.35, 1.0)
    robot_rgba: tuple[float, float, float, float] = (0.9, 0.9, 0.92, 1.0)

    def __post_init__(self):
        if self.robot_geoms not in _ROBOT_GEOMS:
            raise ValueError(f"SceneConfig.robot_geoms must be one of {_ROBOT_GEOMS}, got {self.robot_geoms!r}")
        if not (self.table_max_xy[0] > self.table_min_xy[0] and self.table_max_xy[1] > self.table_min_xy[1]):
            raise ValueError(
                f"SceneConfig: table_max_xy {self.table_max_xy} must exceed table_min_xy {self.table_min_xy}"
            )
        if not self.table_thickness > 0 or not self.max_object_size_m > 0:
            raise ValueError("SceneConfig: table_thickness and max_object_size_m must be positive")


class Scene:
    """A compiled MuJoCo work cell: `model`, `data` (at configuration `q`), the placed object and the robot.

    Attributes:
      model, data: mujoco.MjModel / MjData; `data` holds the kinematics at `q`.
      object: the WorldObject (object frame); `T_world_object` (4, 4) places it.
      object_mesh_world: trimesh of the object in the world frame (for ground truth and viewing).
      robot: the kinematics.Robot whose FK gives the camera pose.
      config: the SceneConfig.
      object_geom, table_geom: geom ids; `robot_bodies` the body ids of the robot.
    """

    def __init__(self, model, obj: WorldObject, T_world_object, robot, config: SceneConfig):
        self.model = model
        self.data = mujoco.MjData(model)
        self.object = obj
        self.T_world_object = np.asarray(T_world_object, np.float64)
        self.robot = robot
        self.config = config
        self.object_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "object")
        self.table_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
        mesh = obj.mesh.copy()
        mesh.apply_transform(self.T_world_object)
        self.object_mesh_world = mesh
        self.q = np.asarray(robot.home, np.float64)
        self.set_q(self.q)

    @property
    def object_center(self) -> np.ndarray:
        """Centre of the object's bounding box in the world (3,) [m]."""
        return np.asarray(self.object_mesh_world.bounds.mean(axis=0))

    def set_q(self, q) -> None:
        """Put the robot at joint configuration q (7,) [rad] and update the geom poses."""
        q = np.asarray(kinematics.check_q(self.robot, q), np.float64)
        if q.shape != (self.robot.n_dof,):
            raise ValueError(f"q must have shape ({self.robot.n_dof},), got {q.shape}")
        self.q = q
        self.data.qpos[: self.robot.n_dof] = q
        mujoco.mj_kinematics(self.model, self.data)

    def site_pose(self, name: str = "camera") -> np.ndarray:
        """T_world_site (4, 4) of an MJCF site at the current q (MuJoCo's own FK; for checks)."""
        sid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)
        if sid < 0:
            raise KeyError(f"no site named {name!r}")
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[sid].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[sid]
        return T


def make_scene(obj, config: SceneConfig = SceneConfig(), *, robot=None, size_m: float | None = None) -> Scene:
    """Compose the Panda MJCF, the table and the object into one MuJoCo model.

    Args:
      obj: a WorldObject, or anything `load_object` takes (built-in name, benchmark name, file, trimesh).
      config: the layout (SceneConfig).
      robot: the kinematics.Robot whose MJCF is used (default: kinematics.load_panda()).
      size_m: passed to `load_object` when `obj` is not yet a WorldObject.
    Raises:
      ValueError if the object does not fit the workspace (naming its source) or MuJoCo rejects it.
    """
    obj = load_object(obj, size_m=size_m)
    robot = kinematics.load_panda() if robot is None else robot
    if obj.size > config.max_object_size_m:
        raise ValueError(
            f"{obj.source}: object too large for the workspace: longest extent {obj.size:.3f} m exceeds "
            f"SceneConfig.max_object_size_m = {config.max_object_size_m} m"
        )
    x, y = (float(v) for v in config.object_xy)
    lo_xy = np.array([x, y]) + obj.mesh.bounds[0, :2]
    hi_xy = np.array([x, y]) + obj.mesh.bounds[1, :2]
    if np.any(lo_xy < config.table_min_xy) or np.any(hi_xy > config.table_max_xy):
        raise ValueError(
            f"{obj.source}: object footprint x [{lo_xy[0]:.3f}, {hi_xy[0]:.3f}] y [{lo_xy[1]:.3f}, {hi_xy[1]:.3f}] m "
            f"leaves the table {config.table_min_xy}..{config.table_max_xy}"
        )
    T_world_object = np.eye(4)
    T_world_object[:3, 3] = (x, y, config.table_height)

    spec = mujoco.MjSpec.from_file(str(kinematics.PANDA_MJCF))
    _add_robot_spheres(spec, config)
    for geom in spec.geoms:  # the MJCF capsules: their own group, visible only when asked for
        if geom.group == 1:
            geom.rgba = config.robot_rgba
    tmin, tmax = np.asarray(config.table_min_xy, float), np.asarray(config.table_max_xy, float)
    spec.worldbody.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[*((tmax - tmin) / 2.0), config.table_thickness / 2.0],
        pos=[*((tmax + tmin) / 2.0), config.table_height - config.table_thickness / 2.0],
        group=GROUP_TABLE,
        contype=0,
        conaffinity=0,
        rgba=config.table_rgba,
    )
    mesh = obj.mesh
    spec_mesh = spec.add_mesh(
        name="object_mesh",
        uservert=np.asarray(mesh.vertices, np.float64).ravel().tolist(),
        userface=np.asarray(mesh.faces, np.int32).ravel().tolist(),
    )
    spec_mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # open meshes compile too
    spec.worldbody.add_geom(
        name="object",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname="object_mesh",
        pos=T_world_object[:3, 3].tolist(),
        group=GROUP_OBJECT,
        contype=0,
        conaffinity=0,
        rgba=config.object_rgba,
    )
    try:
        model = spec.compile()
    except Exception as err:  # MuJoCo raises ValueError/RuntimeError variants
        raise ValueError(f"{obj.source}: MuJoCo could not compile the scene with this mesh ({err})") from err
    return Scene(model, obj, T_world_object, robot, config)


def _add_robot_spheres(spec, config: SceneConfig) -> None:
    """The collision spheres of panda_spheres.json as sphere geoms of group GROUP_ROBOT_SPHERES."""
    spheres = json.loads(kinematics.PANDA_SPHERES.read_text())["spheres"]
    for i, s in enumerate(spheres):
        body = spec.body(s["body"])
        if body is None:
            raise ValueError(f"{kinematics.PANDA_SPHERES}: sphere {i} names body {s['body']!r}, absent from the MJCF")
        body.add_geom(
            name=f"sphere_{i}",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[float(s["radius"]), 0.0, 0.0],
            pos=[float(c) for c in s["center"]],
            group=GROUP_ROBOT_SPHERES,
            contype=0,
            conaffinity=0,
            rgba=config.robot_rgba,
        )
