"""Analytic test scenes for the SDF stage: a sphere and a box, depth frames rendered by exact ray
intersection, and their ground-truth signed distances and normals.

Independent of the simulator (issue 3): everything here is closed-form numpy, so the SDF stage is
tested against truth it cannot share code with.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from osvp_jax.frames import Frame, Intrinsics


@dataclasses.dataclass(frozen=True)
class Sphere:
    center: tuple = (0.5, 0.0, 0.1)  # [m]
    radius: float = 0.06  # [m]

    def sdf(self, p):
        return np.linalg.norm(p - np.asarray(self.center), axis=-1) - self.radius

    def normal(self, p):
        d = p - np.asarray(self.center)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def ray_hit(self, o, d):
        """Ray parameter t of the first hit of o + t d (d any length), inf where it misses."""
        oc = o - np.asarray(self.center)
        a = np.sum(d * d, -1)
        b = 2 * np.sum(oc * d, -1)
        c = np.sum(oc * oc, -1) - self.radius**2
        disc = b * b - 4 * a * c
        t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        return np.where((disc >= 0) & (t > 0), t, np.inf)

    def edge_distance(self, p):
        """Distance to the nearest edge (a sphere has none) [m]."""
        return np.full(len(p), np.inf)

    def surface_samples(self, n, rng):
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        return np.asarray(self.center) + self.radius * v


@dataclasses.dataclass(frozen=True)
class Box:
    center: tuple = (0.5, 0.0, 0.08)  # [m]
    half: tuple = (0.05, 0.04, 0.03)  # half extents [m]

    def sdf(self, p):
        q = np.abs(p - np.asarray(self.center)) - np.asarray(self.half)
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)

    def normal(self, p):
        """Outward face normal of the face nearest to p (exact on faces, away from edges)."""
        q = (p - np.asarray(self.center)) / np.asarray(self.half)
        axis = np.argmax(np.abs(q), axis=-1)
        n = np.zeros_like(p)
        n[np.arange(len(p)), axis] = np.sign(q[np.arange(len(p)), axis])
        return n

    def edge_distance(self, p):
        """For points on the box surface: distance to the nearest edge of their face [m]."""
        r = np.asarray(self.half) - np.abs(p - np.asarray(self.center))
        return np.sort(r, axis=-1)[:, 1]  # smallest is ~0 (the face's own axis)

    def ray_hit(self, o, d):
        lo = np.asarray(self.center) - np.asarray(self.half)
        hi = np.asarray(self.center) + np.asarray(self.half)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - o) / d
            t2 = (hi - o) / d
        tmin = np.nanmax(np.minimum(t1, t2), -1)
        tmax = np.nanmin(np.maximum(t1, t2), -1)
        return np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam of a camera at `eye` whose +z looks at `target`, +y pointing down (OpenCV)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def render(shape, T_world_cam, intrinsics: Intrinsics, time: float = 0.0) -> Frame:
    """A depth frame of `shape` alone (background without measurement: depth 0)."""
    dirs_cam = intrinsics.pixel_directions().reshape(-1, 3)  # z = 1: t is the z-depth
    T = np.asarray(T_world_cam, float)
    d_world = dirs_cam @ T[:3, :3].T
    o = np.broadcast_to(T[:3, 3], d_world.shape)
    t = shape.ray_hit(o, d_world)
    depth = np.where(np.isfinite(t), t, 0.0).reshape(intrinsics.height, intrinsics.width)
    return Frame(depth=depth.astype(np.float32), intrinsics=intrinsics, T_world_cam=T, time=time)


def ring_poses(target, n: int, radius: float = 0.3, elevation_deg: float = 35.0, phase_deg: float = 10.0):
    """n camera poses on a ring around `target`, looking at it from `elevation_deg` above."""
    target = np.asarray(target, float)
    el = np.deg2rad(elevation_deg)
    poses = []
    for k in range(n):
        az = np.deg2rad(phase_deg) + 2 * np.pi * k / n
        eye = target + radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(look_at(eye, target))
    return poses


def views(shape, n: int, width: int = 80, height: int = 60, **ring) -> list[Frame]:
    """n frames of `shape` from a ring of poses; alternating elevations so the top is seen well."""
    K = Intrinsics.realsense_d435(width, height)
    target = np.asarray(shape.center)
    poses = []
    for k, T in enumerate(ring_poses(target, n, **ring)):
        poses.append(T)
    if n >= 4:  # tilt every other view higher so the top face is seen from above as well
        high = ring_poses(target, n, elevation_deg=65.0, **{k: v for k, v in ring.items() if k != "elevation_deg"})
        poses = [high[k] if k % 2 else poses[k] for k in range(n)]
    return [render(shape, T, K, time=float(k)) for k, T in enumerate(poses)]


def observed_surface(frames, stride: int = 1):
    """True surface points seen in `frames` (back-projected exact depths) and their frame index."""
    from osvp_jax.frames import backproject

    pts = [backproject(f, stride)[0] for f in frames]
    return np.concatenate(pts), np.concatenate([np.full(len(p), i) for i, p in enumerate(pts)])
