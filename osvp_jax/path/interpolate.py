"""Poses between consecutive views: SLERP translation and axis-projected rotation (Sec. IV-C).

Translation: with a, b the unit directions from the prior's centre c toward views v_i, v_{i+1} and
theta = arccos(a . b),

    d(t) = sin((1 - t) theta) / sin(theta) a + sin(t theta) / sin(theta) b,    p(t) = r(t) d(t) + c,

where r(t) = (1 - t) r_i + t r_{i+1} interpolates the views' distances from c linearly (constant when
they are equal). Rotation: z_c(t) = (c - p(t)) / |c - p(t)|; the y axis is the linear interpolation
of the views' y axes projected orthogonally to z_c(t) and normalized; x = y x z. Views that do not
look exactly at c (normal-offset views) would then not be met at the endpoints; with
`exact_endpoints` the axis becomes z(t) = normalize(z_c(t) + (1 - t) dz_i + t dz_{i+1}), dz the
view's own axis minus z_c at that end, which is the paper's z_c wherever the views look at c.
Near-parallel directions (sin theta ~ 0) fall back to a normalized lerp (double-where, no NaN).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from osvp_jax import traced
from osvp_jax.numerics import safe_normalize


@dataclasses.dataclass(frozen=True)
class InterpolationConfig:
    """Spacing of the dense poses (static)."""

    spacing: float = 0.01  # [m] between consecutive positions along the path
    angle_spacing: float = 0.05  # [rad] at most between consecutive orientations
    exact_endpoints: bool = True  # see the module docstring

    def __post_init__(self):
        if not (self.spacing > 0 and self.angle_spacing > 0):
            raise ValueError(f"InterpolationConfig spacings must be > 0, got {self.spacing}, {self.angle_spacing}")


@dataclasses.dataclass(frozen=True, eq=False)
class PosePath:
    """Dense poses: p_world (K, 3) [m], R_world_cam (K, 3, 3), quat_wxyz (K, 4) (sign-continuous),
    segment (K,) the view pair each pose lies on, t (K,) its parameter, view_index (n_views,) the
    indices of the views in the dense sequence."""

    p_world: np.ndarray
    R_world_cam: np.ndarray
    quat_wxyz: np.ndarray
    segment: np.ndarray
    t: np.ndarray
    view_index: np.ndarray

    def __len__(self) -> int:
        return len(self.p_world)

    @property
    def T_world_cam(self) -> np.ndarray:
        T = np.zeros((len(self), 4, 4))
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = self.R_world_cam, self.p_world, 1.0
        return T

    @property
    def length(self) -> float:
        """L = sum |p_i - p_{i-1}| [m] (Sec. V-A of the paper)."""
        return float(np.linalg.norm(np.diff(self.p_world, axis=0), axis=1).sum())


def _normalize(v, fallback):
    """v / |v|, or `fallback` where |v|^2 <= 1e-18 (finite values and gradients)."""
    return safe_normalize(v, 1e-18, fallback)


def interpolate_pose(T_a, T_b, center, t, exact_endpoints: bool = True):
    """The pose at t in [0, 1] between T_a and T_b (4, 4) about `center` (3,); (p (3,), R (3, 3))."""
    rel_a, rel_b = T_a[:3, 3] - center, T_b[:3, 3] - center
    r_a, r_b = jnp.linalg.norm(rel_a), jnp.linalg.norm(rel_b)
    a, b = rel_a / r_a, rel_b / r_b
    cos_t = jnp.clip(jnp.dot(a, b), -1.0, 1.0)
    theta = jnp.arccos(cos_t)
    sin_t = jnp.sin(theta)
    big = sin_t > 1e-6
    safe_sin = jnp.where(big, sin_t, 1.0)
    d_slerp = (jnp.sin((1.0 - t) * theta) * a + jnp.sin(t * theta) * b) / safe_sin
    d = jnp.where(big, d_slerp, _normalize((1.0 - t) * a + t * b, a))
    r = (1.0 - t) * r_a + t * r_b
    p = r * d + center

    def toward_center(p_):
        return _normalize(center - p_, -d)

    z = toward_center(p)
    if exact_endpoints:
        dz_a = T_a[:3, 2] - toward_center(T_a[:3, 3])
        dz_b = T_b[:3, 2] - toward_center(T_b[:3, 3])
        z = _normalize(z + (1.0 - t) * dz_a + t * dz_b, z)
    y = (1.0 - t) * T_a[:3, 1] + t * T_b[:3, 1]
    y = y - jnp.dot(y, z) * z
    x_lerp = (1.0 - t) * T_a[:3, 0] + t * T_b[:3, 0]
    y_alt = _normalize(jnp.cross(z, x_lerp), jnp.array([0.0, 0.0, 1.0], z.dtype))
    y = _normalize(y, y_alt)
    x = jnp.cross(y, z)
    return p, jnp.stack([x, y, z], axis=-1)


@traced.jit(static_argnames="exact_endpoints")
def interpolate_batch(T_a, T_b, center, t, exact_endpoints: bool = True):
    """vmap of `interpolate_pose` over pose pairs and parameters: T_a, T_b (K, 4, 4), t (K,)."""
    return jax.vmap(lambda A, B, s: interpolate_pose(A, B, center, s, exact_endpoints))(T_a, T_b, t)


def padded_size(n: int) -> int:
    """Pad sizes to powers of two (at least 64) so that path lengths do not each recompile."""
    return max(64, 1 << (n - 1).bit_length())


def _padded(T_a, T_b, center, t, exact):
    n = len(t)
    m = padded_size(n)

    def pad(x):
        return np.concatenate([x, np.repeat(x[-1:], m - n, axis=0)])

    p, R = interpolate_batch(pad(T_a), pad(T_b), np.asarray(center, np.float32), pad(t).astype(np.float32), exact)
    return np.asarray(p, np.float64)[:n], np.asarray(R, np.float64)[:n]


def quaternions_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) of rotations (K, 3, 3), signs chosen so consecutive ones agree."""
    q = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q


def densify(T_views, center, config: InterpolationConfig = InterpolationConfig()) -> PosePath:
    """Dense, evenly spaced poses through the views (n, 4, 4) in order: per segment the count is
    ceil(max(length / spacing, angle / angle_spacing)) and t is spaced evenly in arc length."""
    T = np.asarray(T_views, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ValueError(f"T_views must have shape (n >= 1, 4, 4), got {T.shape}")
    center = np.asarray(center, np.float64)
    if (np.linalg.norm(T[:, :3, 3] - center, axis=1) < 1e-9).any():
        raise ValueError("a view lies at the centre c: its direction from c is undefined")
    exact = config.exact_endpoints
    if len(T) == 1:
        return PosePath(
            T[:, :3, 3], T[:, :3, :3], quaternions_wxyz(T[:, :3, :3]), np.zeros(1, int), np.zeros(1), np.zeros(1, int)
        )
    n_seg = len(T) - 1
    fine = np.linspace(0.0, 1.0, 129)
    Ta = np.repeat(T[:-1], len(fine), axis=0)
    Tb = np.repeat(T[1:], len(fine), axis=0)
    pf, Rf = _padded(Ta, Tb, center, np.tile(fine, n_seg), exact)
    pf, Rf = pf.reshape(n_seg, len(fine), 3), Rf.reshape(n_seg, len(fine), 3, 3)
    ts, segs = [], []
    for s in range(n_seg):
        step = np.linalg.norm(np.diff(pf[s], axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(step)])
        rel = np.einsum("kji,kjl->kil", Rf[s, :-1], Rf[s, 1:])
        ang = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)).sum()
        k = max(1, int(np.ceil(max(cum[-1] / config.spacing, ang / config.angle_spacing) - 1e-9)))
        u = np.linspace(0.0, 1.0, k + 1)[:-1]
        t = np.interp(u * cum[-1], cum, fine) if cum[-1] > 1e-12 else u
        ts.append(t)
        segs.append(np.full(k, s))
    ts.append(np.ones(1))
    segs.append(np.full(1, n_seg - 1))
    t, seg = np.concatenate(ts), np.concatenate(segs)
    p, R = _padded(T[seg], T[seg + 1], center, t, exact)
    view_index = np.concatenate([np.flatnonzero(t == 0.0), [len(t) - 1]])
    # the views themselves, exactly (float64), at their indices
    p[view_index], R[view_index] = T[:, :3, 3], T[:, :3, :3]
    return PosePath(p, R, quaternions_wxyz(R), seg, t, view_index)


__all__ = [
    "InterpolationConfig",
    "PosePath",
    "densify",
    "interpolate_batch",
    "interpolate_pose",
    "padded_size",
    "quaternions_wxyz",
]
