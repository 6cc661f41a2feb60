"""The robot model: a frozen pytree built from an MJCF file by MuJoCo's parser.

The kinematic tree's topology (parents, which body carries which joint, names) is static and lives
in the pytree's metadata; the numbers (fixed offsets, joint axes, limits, sphere centres) are arrays,
so a whole robot passes through `jax.jit` and `vmap` like any other argument and a change of, say,
the camera offset never recompiles.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from kinematics import api

PANDA_DIR = Path(__file__).resolve().parent / "panda"
PANDA_MJCF = PANDA_DIR / "panda.xml"
PANDA_SPHERES = PANDA_DIR / "panda_spheres.json"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Robot:
    """A serial robot with fixed-axis revolute joints, an eye-in-hand camera and collision spheres.

    Frames are named as in `T_world_link` (pose of a link in the world frame). Lengths in m, angles
    in rad. `n_links` counts the bodies of the MJCF below the world body; `n_dof` the hinge joints.
    """

    # Arrays (traced).
    R_parent_link: jax.Array  # (n_links, 3, 3) fixed rotation of each link in its parent at q = 0
    p_parent_link: jax.Array  # (n_links, 3) fixed translation of each link in its parent
    joint_axis: jax.Array  # (n_links, 3) unit joint axis in the link frame (zeros where fixed)
    R_link_cam: jax.Array  # (3, 3) camera (optical frame: +z along the optical axis) in its link
    p_link_cam: jax.Array  # (3,)
    sphere_center_link: jax.Array  # (n_spheres, 3) sphere centres in their links' frames
    sphere_radii: jax.Array  # (n_spheres,)
    lower: jax.Array  # (n_dof,) joint position limits [rad]
    upper: jax.Array  # (n_dof,)
    velocity_limit: jax.Array  # (n_dof,) [rad/s]
    home: jax.Array  # (n_dof,) home configuration [rad]
    # Static topology (hashable, part of the treedef).
    link_names: tuple[str, ...] = dataclasses.field(metadata=dict(static=True))
    joint_names: tuple[str, ...] = dataclasses.field(metadata=dict(static=True))
    link_parent: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))  # -1: the world
    link_joint: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))  # -1: fixed link
    camera_link: int = dataclasses.field(metadata=dict(static=True))
    sphere_link: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))

    @property
    def n_links(self) -> int:
        return len(self.link_names)

    @property
    def n_dof(self) -> int:
        return len(self.joint_names)

    @property
    def n_spheres(self) -> int:
        return len(self.sphere_link)

    def link_index(self, name: str) -> int:
        try:
            return self.link_names.index(name)
        except ValueError:
            raise KeyError(f"no link named {name!r}; links are {self.link_names}") from None

    def astype(self, dtype) -> Robot:
        """The same robot with every array cast to `dtype`.

        Casting keeps the values, so a float32 robot cast up has float32-rounded constants; for a
        full-precision float64 model (gradient checks) use `load_panda(dtype=jnp.float64)` with
        float64 enabled.
        """
        return jax.tree.map(lambda a: jnp.asarray(a, dtype), self)

    # The kinematics, with input checks and batching; see kinematics.fk and kinematics.jacobians.
    def link_poses(self, q) -> jax.Array:
        """T_world_link of every link, (..., n_links, 4, 4), for q of shape (..., n_dof)."""
        return api.link_poses(self, q)

    def camera_pose(self, q) -> jax.Array:
        """T_world_cam, (..., 4, 4); camera +z is the optical axis."""
        return api.camera_pose(self, q)

    def sphere_centers(self, q) -> jax.Array:
        """Collision sphere centres in the world, (..., n_spheres, 3); radii in `sphere_radii`."""
        return api.sphere_centers(self, q)

    def camera_jacobian(self, q) -> jax.Array:
        """6 x n_dof geometric Jacobian of the camera frame: rows (v; omega) in the world frame."""
        return api.camera_jacobian(self, q)

    def position_jacobian(self, q) -> jax.Array:
        """J_p = d p_cam / d q, (..., 3, n_dof)."""
        return api.position_jacobian(self, q)

    def axis_jacobian(self, q) -> jax.Array:
        """J_z = d z_c / d q, (..., 3, n_dof), z_c the camera's optical axis in the world (Eq. 2)."""
        return api.axis_jacobian(self, q)

    def nullspace(self, q, damping: float = 1e-3) -> jax.Array:
        """Damped nullspace projector of J_p, N = I - J_p^+ J_p, (..., n_dof, n_dof) (Eq. 12)."""
        return api.nullspace(self, q, damping)

    def manipulability(self, q) -> jax.Array:
        """Yoshikawa manipulability sqrt(det(J J^T)) of the camera's geometric Jacobian, (...,)."""
        return api.manipulability(self, q)

    def within_limits(self, q, tol: float = 0.0) -> jax.Array:
        """True where lower - tol <= q <= upper + tol for every joint, (...,)."""
        return api.within_limits(self, q, tol)


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def _load_spheres(path: Path, link_names: tuple[str, ...]):
    try:
        data = json.loads(Path(path).read_text())
        entries = data["spheres"]
        names = [e["body"] for e in entries]
        centers = np.array([e["center"] for e in entries], dtype=np.float64).reshape(-1, 3)
        radii = np.array([e["radius"] for e in entries], dtype=np.float64).reshape(-1)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: cannot read collision spheres ({err})") from err
    unknown = sorted(set(names) - set(link_names))
    if unknown:
        raise ValueError(f"{path}: spheres on unknown bodies {unknown}; bodies are {link_names}")
    if len(radii) and (not np.all(np.isfinite(centers)) or not np.all(radii > 0)):
        raise ValueError(f"{path}: sphere centres must be finite and radii positive")
    return tuple(link_names.index(n) for n in names), centers, radii


def load_robot(
    mjcf_path: str | Path,
    camera_site: str = "camera",
    spheres_path: str | Path | None = None,
    dtype=jnp.float32,
) -> Robot:
    """Parse an MJCF file with MuJoCo and build a `Robot`.

    Every body below the world body becomes a link; each link carries at most one hinge joint located
    at the link's origin (true of DH-style models). The camera is the site `camera_site`. Velocity
    limits come from the custom numeric `velocity_limits` (inf if absent), the home configuration
    from the keyframe `home` (zeros if absent).
    """
    mjcf_path = Path(mjcf_path)
    try:
        model = mujoco.MjModel.from_xml_path(str(mjcf_path))
    except (ValueError, OSError) as err:
        raise ValueError(f"{mjcf_path}: MuJoCo cannot load this MJCF ({err})") from err

    link_names, parents, link_joint = [], [], []
    R_parent_link, p_parent_link, axes = [], [], []
    for body in range(1, model.nbody):
        link_names.append(model.body(body).name or f"body{body}")
        parents.append(int(model.body_parentid[body]) - 1)
        R_parent_link.append(_quat_to_mat(model.body_quat[body]))
        p_parent_link.append(np.array(model.body_pos[body]))
        n_jnt = int(model.body_jntnum[body])
        if n_jnt == 0:
            link_joint.append(-1)
            axes.append(np.zeros(3))
            continue
        jnt = int(model.body_jntadr[body])
        if n_jnt > 1 or model.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"{mjcf_path}: body {link_names[-1]!r} must have at most one hinge joint")
        if np.linalg.norm(model.jnt_pos[jnt]) > 1e-12:
            raise ValueError(f"{mjcf_path}: joint of body {link_names[-1]!r} must sit at the body origin")
        link_joint.append(jnt)
        axes.append(np.array(model.jnt_axis[jnt]) / np.linalg.norm(model.jnt_axis[jnt]))
    if sorted(j for j in link_joint if j >= 0) != list(range(model.njnt)):
        raise ValueError(f"{mjcf_path}: only hinge joints, one per body, are supported")

    joint_names = tuple(model.joint(j).name for j in range(model.njnt))
    limited = model.jnt_limited.astype(bool)
    lower = np.where(limited, model.jnt_range[:, 0], -np.inf)
    upper = np.where(limited, model.jnt_range[:, 1], np.inf)
    try:
        velocity_limit = np.array(model.numeric("velocity_limits").data)
    except KeyError:
        velocity_limit = np.full(model.njnt, np.inf)
    try:
        home = np.array(model.key("home").qpos)
    except KeyError:
        home = np.zeros(model.njnt)

    try:
        site = model.site(camera_site)
    except KeyError:
        raise ValueError(f"{mjcf_path}: no site named {camera_site!r} for the camera") from None
    camera_link = int(site.bodyid[0]) - 1

    link_names = tuple(link_names)
    if spheres_path is None:
        sphere_link, centers, radii = (), np.zeros((0, 3)), np.zeros(0)
    else:
        sphere_link, centers, radii = _load_spheres(Path(spheres_path), link_names)

    def arr(x):
        return jnp.asarray(np.asarray(x, dtype=np.float64), dtype=dtype)

    return Robot(
        R_parent_link=arr(R_parent_link),
        p_parent_link=arr(p_parent_link),
        joint_axis=arr(axes),
        R_link_cam=arr(_quat_to_mat(site.quat)),
        p_link_cam=arr(site.pos),
        sphere_center_link=arr(centers),
        sphere_radii=arr(radii),
        lower=arr(lower),
        upper=arr(upper),
        velocity_limit=arr(velocity_limit),
        home=arr(home),
        link_names=link_names,
        joint_names=joint_names,
        link_parent=tuple(parents),
        link_joint=tuple(link_joint),
        camera_link=camera_link,
        sphere_link=sphere_link,
    )


def load_panda(dtype=jnp.float32) -> Robot:
    """The project's Franka Emika Panda (kinematics/panda/panda.xml) with its collision spheres."""
    return load_robot(PANDA_MJCF, camera_site="camera", spheres_path=PANDA_SPHERES, dtype=dtype)
