"""The neutral frame type through which the planner reads the world.

A `Frame` is what a depth camera on a robot delivers: a depth image, the pinhole intrinsics, the
camera pose T_world_cam (from the robot's forward kinematics) and a time stamp. The simulator
produces frames; a RealSense on a real Panda could too. No planning stage reads anything else of the
world (and never the ground truth).

Conventions (OpenCV / RealSense): camera +x right, +y down, +z along the optical axis; pixel (u, v)
has its centre at image coordinates (u, v), u the column; depth is the z coordinate in the camera
frame [m] (not the distance along the ray); depth 0 or NaN means "no measurement".
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics. The image size is static (it sets array shapes); the rest are numbers."""

    fx: float  # [px]
    fy: float  # [px]
    cx: float  # [px]
    cy: float  # [px]
    width: int = dataclasses.field(metadata=dict(static=True))
    height: int = dataclasses.field(metadata=dict(static=True))

    @classmethod
    def realsense_d435(cls, width: int = 640, height: int = 480) -> Intrinsics:
        """RealSense-D435-like depth intrinsics: fx = fy = 615 px at 640 x 480, scaled to the size."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width} x {height}")
        f = 615.0 * width / 640.0
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v) (...,) of camera-frame points (..., 3), continuous (pixel centres at
        integers). Points with z <= 1e-9 (at or behind the camera) get finite values; mask them by z."""
        z = p_cam[..., 2]
        zs = np.where(z > 1e-9, z, 1.0)
        return self.fx * p_cam[..., 0] / zs + self.cx, self.fy * p_cam[..., 1] / zs + self.cy

    def pixel_directions(self) -> np.ndarray:
        """Camera-frame directions (x/z, y/z, 1) through every pixel centre, (height, width, 3)."""
        u = np.arange(self.width, dtype=np.float64)
        v = np.arange(self.height, dtype=np.float64)
        uu, vv = np.meshgrid(u, v)
        return np.stack([(uu - self.cx) / self.fx, (vv - self.cy) / self.fy, np.ones_like(uu)], axis=-1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Frame:
    """One depth frame: depth (H, W) [m], intrinsics, T_world_cam (4, 4), time [s], optional RGB."""

    depth: np.ndarray  # (height, width) float32 [m]; 0 or NaN = invalid
    intrinsics: Intrinsics
    T_world_cam: np.ndarray  # (4, 4)
    time: float = 0.0  # [s]
    rgb: np.ndarray | None = None  # (height, width, 3) uint8, optional

    def __post_init__(self):
        shape = (self.intrinsics.height, self.intrinsics.width)
        depth_shape = getattr(self.depth, "shape", None)
        if depth_shape is not None and tuple(depth_shape) != shape:
            raise ValueError(f"Frame.depth has shape {tuple(depth_shape)}, intrinsics say {shape}")
        pose_shape = getattr(self.T_world_cam, "shape", None)
        if pose_shape is not None and tuple(pose_shape) != (4, 4):
            raise ValueError(f"Frame.T_world_cam must be (4, 4), got {tuple(pose_shape)}")

    def valid(self) -> np.ndarray:
        """Mask of pixels with a measurement, (H, W)."""
        d = np.asarray(self.depth)
        return np.isfinite(d) & (d > 0)


def backproject(frame: Frame, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World points of the valid pixels and the unit ray directions from the camera to them.

    Returns (points_world (N, 3), directions_world (N, 3)), N the number of valid pixels on the
    `stride`-subsampled grid; directions point away from the camera.
    """
    dirs_cam = frame.intrinsics.pixel_directions()[::stride, ::stride]
    depth = np.asarray(frame.depth, np.float64)[::stride, ::stride]
    valid = frame.valid()[::stride, ::stride]
    T = np.asarray(frame.T_world_cam, np.float64)
    p_cam = dirs_cam[valid] * depth[valid][:, None]
    points = p_cam @ T[:3, :3].T + T[:3, 3]
    rays = dirs_cam[valid] @ T[:3, :3].T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return points, rays
