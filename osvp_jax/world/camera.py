"""The eye-in-hand RGB-D camera: depth by ray casting (mujoco.mj_multiRay) from the camera pose given by FK.

Model: a pinhole camera (`osvp_jax.frames.Intrinsics`; RealSense-D435-like default 640 x 480,
fx = fy = 615 px, principal point at the centre) at the robot's camera frame T_world_cam =
`robot.camera_pose(q)` (OpenCV axes: +z the optical axis, +x right, +y down). One ray per pixel
centre, direction R_world_cam (x/z, y/z, 1) normalised, is cast against the scene's geoms of the
groups the config enables (the object always; the table; the robot's spheres or capsules), and the
hit distance s along the unit ray becomes the z-depth d = s * dir_z. Depth outside [near, far] or
without a hit is 0 (invalid, as in a RealSense depth image).

Noise (optional, seeded; `CameraConfig.noisy()` is a D435-like preset):
  * depth-proportional Gaussian: d' = d (1 + noise_rel * N(0, 1)), i.e. sigma = noise_rel * d;
  * dropout at grazing incidence: with theta the angle between the ray and the surface normal,
    a pixel is dropped with probability clip((theta - theta0) / (90 deg - theta0), 0, 1),
    theta0 = `dropout_start_deg`; plus a uniform dropout rate `dropout_rate`.

RGB: the geom's colour times a headlight shading 0.3 + 0.7 |cos theta| (background grey). It is for
viewing and logging what the camera saw; no planning stage needs it (the paper's prior is built from
depth, iSDF-style).

A free camera (a 4 x 4 T_world_cam instead of q) sees no robot unless `q` is given too.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import mujoco
import numpy as np

from osvp_jax.frames import Frame, Intrinsics
from osvp_jax.world.scene import GROUP_OBJECT, GROUP_ROBOT_CAPSULES, GROUP_ROBOT_SPHERES, GROUP_TABLE, Scene


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Depth range [m], noise model and which geometry the camera sees (see the module docstring)."""

    near: float = 0.1  # [m] closest valid depth (D435 minimum depth about 0.1 m at low resolution)
    far: float = 3.0  # [m] farthest valid depth
    noise_rel: float = 0.0  # sigma of the depth noise as a fraction of the depth
    dropout_start_deg: float = 90.0  # incidence angle where grazing dropout starts (90: off)
    dropout_rate: float = 0.0  # probability that any valid pixel is dropped
    see_table: bool = True
    see_robot: bool = True  # robot geometry (scene.config.robot_geoms) occludes when the pose is a q
    background_rgb: tuple[int, int, int] = (90, 90, 100)

    def __post_init__(self):
        if not (0.0 < self.near < self.far):
            raise ValueError(f"CameraConfig: need 0 < near < far, got near={self.near}, far={self.far}")
        if not (self.noise_rel >= 0.0 and 0.0 <= self.dropout_rate <= 1.0):
            raise ValueError(
                f"CameraConfig: noise_rel must be >= 0 and dropout_rate in [0, 1], "
                f"got {self.noise_rel}, {self.dropout_rate}"
            )
        if not (0.0 <= self.dropout_start_deg <= 90.0):
            raise ValueError(f"CameraConfig: dropout_start_deg must be in [0, 90], got {self.dropout_start_deg}")

    @property
    def is_noisy(self) -> bool:
        return self.noise_rel > 0 or self.dropout_rate > 0 or self.dropout_start_deg < 90.0

    @classmethod
    def noisy(cls, **kwargs) -> CameraConfig:
        """A D435-like noisy camera: sigma = 0.3% of depth (1.5 mm at 0.5 m), dropout beyond 70 deg, 0.5% random."""
        return cls(**{"noise_rel": 0.003, "dropout_start_deg": 70.0, "dropout_rate": 0.005, **kwargs})


def _unit_directions(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Unit camera-frame ray directions (H*W, 3) through the pixel centres and their z components."""
    values = (float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy))
    if not all(np.isfinite(values)) or values[0] <= 0 or values[1] <= 0:
        raise ValueError(f"intrinsics must have finite fx, fy > 0 and finite cx, cy, got {values}")
    return _cached_directions(*values, int(intrinsics.width), int(intrinsics.height))


@functools.lru_cache(maxsize=16)
def _cached_directions(fx, fy, cx, cy, width, height):
    d = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height).pixel_directions().reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    d.setflags(write=False)
    return d, np.ascontiguousarray(d[:, 2])


def look_at(eye_world, target_world, up_world=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam (4, 4) of a camera at `eye_world` looking at `target_world`, image up along `up_world`.

    OpenCV axes: z = (target - eye)/|target - eye|, y (image down) = -(up projected orthogonal to z), x = y x z.
    """
    eye = np.asarray(eye_world, np.float64)
    z = np.asarray(target_world, np.float64) - eye
    if not (np.isfinite(z).all() and np.linalg.norm(z) > 1e-9):
        raise ValueError(f"look_at: eye {eye} and target {target_world} must be finite and distinct")
    z /= np.linalg.norm(z)
    up = np.asarray(up_world, np.float64)
    y = -(up - np.dot(up, z) * z)
    if np.linalg.norm(y) < 1e-6:  # looking along `up`: pick any image-up orthogonal to z
        y = -(np.array([1.0, 0.0, 0.0]) - z[0] * z)
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = np.cross(y, z), y, z, eye
    return T


def _rng(key) -> np.random.Generator:
    """A NumPy generator from an int seed, a numpy Generator or a JAX PRNG key."""
    if isinstance(key, np.random.Generator):
        return key
    if isinstance(key, int | np.integer):
        return np.random.default_rng(int(key))
    if isinstance(key, jax.Array):
        data = jax.random.key_data(key) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else key
        return np.random.default_rng(np.asarray(data, np.uint32).ravel().tolist())
    raise ValueError(f"key must be an int seed, a numpy Generator or a JAX PRNG key, got {type(key).__name__}")


_GROUP_CULLED = 5  # a geom group no render enables


def _outside_frustum(scene: Scene, T_world_cam, geomgroup, cos_max: float, cutoff: float) -> np.ndarray:
    """Ids of enabled geoms whose bounding spheres miss the cone around all pixel rays (or lie beyond cutoff)."""
    model, data = scene.model, scene.data
    ids = np.nonzero(geomgroup[model.geom_group] > 0)[0]
    c_cam = (data.geom_xpos[ids] - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]  # centres in the camera frame
    r = model.geom_rbound[ids]
    dist = np.linalg.norm(c_cam, axis=1)
    inside = dist <= r
    cos_c = np.where(inside, 1.0, c_cam[:, 2] / np.where(inside, 1.0, dist))
    ang = np.arccos(np.clip(cos_c, -1.0, 1.0)) - np.arcsin(np.clip(r / np.where(inside, 1.0, dist), 0.0, 1.0))
    visible = inside | ((ang <= np.arccos(cos_max) + 1e-6) & (dist - r <= cutoff))
    visible |= r <= 0  # planes and such (rbound 0): never culled
    return ids[~visible]


def _check_pose(T) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_world_cam must be a finite (4, 4) pose, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
        raise ValueError("T_world_cam's rotation block is not a rotation (R^T R != I or det R < 0)")
    return T


def render(scene: Scene, pose, intrinsics: Intrinsics | None = None, **kwargs) -> Frame:
    """Render one RGB-D frame of `scene` from the eye-in-hand camera (see `render_with_mask` for the arguments)."""
    return render_with_mask(scene, pose, intrinsics, **kwargs)[0]


def render_with_mask(
    scene: Scene,
    pose,
    intrinsics: Intrinsics | None = None,
    *,
    config: CameraConfig = CameraConfig(),
    key=None,
    q=None,
    time: float = 0.0,
) -> tuple[Frame, np.ndarray]:
    """Render one RGB-D frame of `scene` and the ground-truth mask of its pixels on the object.

    Args:
      scene: a Scene from `make_scene`.
      pose: joint configuration q (7,) [rad] (the robot moves there, its geometry may occlude, and
        T_world_cam = robot.camera_pose(q) by FK), or a free camera pose T_world_cam (4, 4).
      intrinsics: pinhole intrinsics (default Intrinsics.realsense_d435(), 640 x 480).
      config: depth range, noise, visible geometry.
      key: seed of the noise (int, numpy Generator or JAX PRNG key); required when config is noisy.
      q: with a free pose, the robot configuration to show (default: no robot).
      time: time stamp of the frame [s].
    Returns:
      Frame(depth (H, W) float32 z-depth [m], 0 = invalid; intrinsics; T_world_cam (4, 4) float64;
      time; rgb (H, W, 3) uint8), and object_mask (H, W) bool: valid pixels whose ray hit the object
      (ground truth: for metrics such as PDSA, never for the planner).
    """
    intrinsics = Intrinsics.realsense_d435() if intrinsics is None else intrinsics
    pose_arr = np.asarray(pose, np.float64)
    show_robot = config.see_robot
    if pose_arr.shape == (scene.robot.n_dof,):
        scene.set_q(pose_arr)
        T_world_cam = np.asarray(scene.robot.camera_pose(pose_arr), np.float64)
    elif pose_arr.shape == (4, 4):
        T_world_cam = _check_pose(pose_arr)
        if q is not None:
            scene.set_q(q)
        show_robot = show_robot and q is not None
    else:
        raise ValueError(f"pose must be q ({scene.robot.n_dof},) or T_world_cam (4, 4), got shape {pose_arr.shape}")
    if config.is_noisy and key is None:
        raise ValueError("render: config is noisy, so pass key= (an int seed or a JAX PRNG key)")

    geomgroup = np.zeros(6, np.uint8)
    geomgroup[GROUP_OBJECT] = 1
    geomgroup[GROUP_TABLE] = config.see_table
    if show_robot and scene.config.robot_geoms == "spheres":
        geomgroup[GROUP_ROBOT_SPHERES] = 1
    elif show_robot and scene.config.robot_geoms == "capsules":
        geomgroup[GROUP_ROBOT_CAPSULES] = 1

    dirs_cam, dir_z = _unit_directions(intrinsics)
    n = dirs_cam.shape[0]
    vec = np.ascontiguousarray(dirs_cam @ T_world_cam[:3, :3].T)
    geomid = np.empty(n, np.int32)
    dist = np.empty(n, np.float64)
    normal = np.empty(3 * n, np.float64)
    cutoff = config.far / float(dir_z.min())
    model = scene.model
    culled = _outside_frustum(scene, T_world_cam, geomgroup, float(dir_z.min()), cutoff)
    saved = model.geom_group[culled].copy()
    model.geom_group[culled] = _GROUP_CULLED  # geoms no ray can reach: skip them, results unchanged
    try:
        mujoco.mj_multiRay(
            model,
            scene.data,
            np.ascontiguousarray(T_world_cam[:3, 3]),
            vec.ravel(),
            geomgroup,
            1,
            -1,
            geomid,
            dist,
            normal,
            n,
            cutoff,
        )
    finally:
        model.geom_group[culled] = saved
    normal = normal.reshape(n, 3)
    depth = dist * dir_z
    hit = (geomid >= 0) & (dist >= 0)
    cos_inc = np.abs(np.einsum("ij,ij->i", normal, vec))  # |cos| of the angle between ray and normal

    if config.is_noisy:
        rng = _rng(key)
        depth = depth * (1.0 + config.noise_rel * rng.standard_normal(n))
        theta0 = np.deg2rad(config.dropout_start_deg)
        theta = np.arccos(np.clip(cos_inc, 0.0, 1.0))
        p_drop = np.clip((theta - theta0) / max(np.pi / 2 - theta0, 1e-9), 0.0, 1.0) if theta0 < np.pi / 2 else 0.0
        p_drop = 1.0 - (1.0 - p_drop) * (1.0 - config.dropout_rate)
        hit &= rng.random(n) >= p_drop
    valid = hit & (depth >= config.near) & (depth <= config.far)
    depth = np.where(valid, depth, 0.0).astype(np.float32)

    # Colour per geom (the last row: background), times the headlight shading.
    palette = np.vstack([model.geom_rgba[:, :3] * 255.0, np.asarray(config.background_rgb, np.float64)])
    shade = np.where(hit, 0.3 + 0.7 * cos_inc, 1.0).astype(np.float32)
    colour = palette.astype(np.float32)[np.where(hit, geomid, -1)]
    rgb = np.clip(colour * shade[:, None] + 0.5, 0, 255).astype(np.uint8)
    H, W = intrinsics.height, intrinsics.width
    frame = Frame(
        depth=depth.reshape(H, W),
        intrinsics=intrinsics,
        T_world_cam=T_world_cam,
        time=float(time),
        rgb=rgb.reshape(H, W, 3),
    )
    return frame, (valid & (geomid == scene.object_geom)).reshape(H, W)


def default_view(
    scene: Scene, distance: float = 0.45, elevation_deg: float = 35.0, azimuth_deg: float = 180.0
) -> np.ndarray:
    """T_world_cam of a free camera looking at the object's centre from `distance` [m].

    Azimuth is measured about +z from +x (180 deg: from the robot's side), elevation above the
    horizontal plane through the centre.
    """
    c = scene.object_center
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    eye = c + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return look_at(eye, c)
