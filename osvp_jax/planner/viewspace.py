"""Candidate view space and its reachability filter (Sec. IV-C of the paper).

Candidates sit at the standoff d* from M_p's surface along its outward normals (camera +z toward the
surface), plus optional views on a (hemi)sphere around M_p's centre looking at it. A candidate is
kept only if the Panda reaches it: IK (the roll about the optical axis left free) within the joint
limits, and no collision sphere of the robot inside M_p (by its oriented-point signed distance) or
below the table (link0's spheres, which bulge below the base plane, excepted).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from kinematics.model import Robot
from osvp_jax import ik
from osvp_jax.defaults import D_STAR, TABLE_HEIGHT
from osvp_jax.planner.prior import Prior, signed_distance

SOURCE_SURFACE, SOURCE_SPHERE, SOURCE_INITIAL = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class ViewSpaceConfig:
    """Candidate generation and reachability settings (static)."""

    standoff: float = D_STAR  # d* [m], shared with the replanner and the metrics
    n_surface_views: int = 96  # normal-offset candidates (farthest-point subsample of P_surf)
    n_sphere_views: int = 48  # (hemi)sphere candidates around the centre; 0 for none
    hemisphere: bool = True  # sphere candidates only above the centre
    sphere_radius: float | None = None  # [m]; None: standoff + the prior's radius
    table_height: float = TABLE_HEIGHT  # [m] z of the table top
    min_camera_height: float = 0.05  # camera at least this far above the table [m]
    lift_low: bool = False  # normal-offset candidates below min_camera_height are turned up to it, not dropped
    collision_margin: float = 0.01  # clearance of every robot sphere [m]
    n_seeds: int = 8  # IK seeds per candidate (home + random)
    n_solutions: int = 4  # distinct IK solutions kept per candidate (the first: nearest to home)
    distinct_solution: float = 0.3  # [rad] solutions closer than this in every joint count as one
    ik: ik.IKConfig = ik.IKConfig(n_iters=40, free_roll=True)
    seed: int = 0

    def __post_init__(self):
        if not self.standoff > 0:
            raise ValueError(f"ViewSpaceConfig.standoff must be > 0 m, got {self.standoff}")
        if self.n_surface_views < 0 or self.n_sphere_views < 0:
            raise ValueError("ViewSpaceConfig.n_surface_views and n_sphere_views must be >= 0")
        if self.n_seeds < 1:
            raise ValueError(f"ViewSpaceConfig.n_seeds must be >= 1, got {self.n_seeds}")


@dataclasses.dataclass(frozen=True, eq=False)
class Candidates:
    """Reachable candidate views: achieved camera poses T_world_cam (M, 4, 4), joint solutions q (M, 7),
    source (M,) (0 surface-normal, 1 sphere, 2 initial view); n_generated before the filter;
    q_solutions (M, S, 7) distinct collision-free IK solutions of each view's position and optical
    axis (roll free; the first is q), solution_valid (M, S) which of them exist and T_solutions
    (M, S, 4, 4) the camera pose each reaches (they differ in the roll about the axis)."""

    T_world_cam: np.ndarray
    q: np.ndarray
    source: np.ndarray
    n_generated: int
    q_solutions: np.ndarray | None = None
    solution_valid: np.ndarray | None = None
    T_solutions: np.ndarray | None = None

    def solutions(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_solutions (M, S, 7), solution_valid (M, S), T_solutions (M, S, 4, 4)); q and T_world_cam
        alone when no alternatives were kept."""
        if self.q_solutions is None:
            return self.q[:, None], np.ones((len(self.q), 1), bool), self.T_world_cam[:, None]
        return self.q_solutions, self.solution_valid, self.T_solutions

    def __len__(self) -> int:
        return len(self.T_world_cam)


def look_at_rotation(p_world: np.ndarray, target_world: np.ndarray, y_hint=(-1.0, 0.0, 0.0)) -> np.ndarray:
    """R_world_cam (..., 3, 3) with +z from p toward target and +y the hint projected orthogonally
    (world z when the hint is parallel to the axis); x = y x z (right-handed)."""
    z = np.asarray(target_world, np.float64) - np.asarray(p_world, np.float64)
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    hint = np.broadcast_to(np.asarray(y_hint, np.float64), z.shape)
    y = hint - np.sum(hint * z, -1, keepdims=True) * z
    bad = np.linalg.norm(y, axis=-1, keepdims=True) < 1e-6
    alt = np.broadcast_to(np.array([0.0, 0.0, 1.0]), z.shape)
    alt = alt - np.sum(alt * z, -1, keepdims=True) * z
    y = np.where(bad, alt, y)
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def farthest_point_indices(points: np.ndarray, k: int) -> np.ndarray:
    """k indices of points (N, 3) by farthest-point sampling from the first point."""
    n = len(points)
    k = min(k, n)
    if k == 0:
        return np.zeros(0, int)
    idx = np.zeros(k, int)
    d = np.linalg.norm(points - points[0], axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(points - points[idx[i]], axis=1))
    return idx


def fibonacci_directions(n: int, hemisphere: bool) -> np.ndarray:
    """n near-uniform unit directions (n, 3) on the sphere, or on its z >= 0 half."""
    i = np.arange(n) + 0.5
    z = 1.0 - i / n if hemisphere else 1.0 - 2.0 * i / n
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    s = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def generate_candidates(
    prior: Prior, config: ViewSpaceConfig, targets: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unfiltered candidates: positions p_world (M, 3), rotations R_world_cam (M, 3, 3), source (M,).
    The normal-offset ones come from the surface points `targets` (bool (N,); None: all). Candidates
    whose camera would be below table_height + min_camera_height are dropped, or with lift_low, the
    normal-offset ones turned up about the horizontal until the camera is at that height (the lowest
    view of a rim that faces down; dropped where that needs more than 90 degrees)."""
    ps, zs, src = [], [], []
    pool = np.arange(prior.n_points) if targets is None else np.flatnonzero(targets)
    if len(pool) and config.n_surface_views:
        idx = pool[farthest_point_indices(prior.surface_points[pool], config.n_surface_views)]
        n = prior.surface_normals[idx]
        if config.lift_low:
            n = lifted_normals(prior.surface_points[idx], n, config)
        ps.append(prior.surface_points[idx] + config.standoff * n)
        zs.append(-n)
        src.append(np.full(len(idx), SOURCE_SURFACE))
    if config.n_sphere_views:
        radius = config.sphere_radius if config.sphere_radius is not None else config.standoff + prior.radius
        u = fibonacci_directions(config.n_sphere_views, config.hemisphere)
        ps.append(prior.center + radius * u)
        zs.append(-u)
        src.append(np.full(len(u), SOURCE_SPHERE))
    if not ps:
        return np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, int)
    p, z, s = np.concatenate(ps), np.concatenate(zs), np.concatenate(src)
    keep = p[:, 2] >= config.table_height + config.min_camera_height
    p, z, s = p[keep], z[keep], s[keep]
    return p, look_at_rotation(p, p + z), s


def lifted_normals(points: np.ndarray, normals: np.ndarray, config: ViewSpaceConfig) -> np.ndarray:
    """The normals (N, 3) turned up in their vertical plane where points + standoff * normal would be
    below table_height + min_camera_height, to the elevation that puts it at that height; a normal
    with no horizontal part, or a point too low for any elevation, is left as it is (and dropped)."""
    n = np.asarray(normals, np.float64).copy()
    sin_min = (config.table_height + config.min_camera_height - points[:, 2]) / config.standoff + 1e-6
    horiz = np.linalg.norm(n[:, :2], axis=1)
    lift = (n[:, 2] < sin_min) & (horiz > 1e-6) & (sin_min <= 1.0)
    s = sin_min[lift]  # in (-1, 1]: above n_z >= -1, at most 1 by the mask
    n[lift, :2] = n[lift, :2] / horiz[lift, None] * np.sqrt(1.0 - s**2)[:, None]
    n[lift, 2] = s
    return n


def robot_collision_free(
    robot: Robot, q: np.ndarray, prior: Prior, config: ViewSpaceConfig, tree: cKDTree | None = None
) -> np.ndarray:
    """True where no collision sphere at q (..., 7) is within collision_margin of M_p's surface points,
    inside M_p (by the nearest oriented point, within the prior's radius of the surface) or below the
    table (link0's spheres excepted); shape q.shape[:-1]."""
    centers = np.asarray(robot.sphere_centers(q), np.float64)  # (..., S, 3)
    radii = np.asarray(robot.sphere_radii, np.float64)
    not_base = np.asarray(robot.sphere_link) != robot.link_index("link0")
    table_ok = np.all((centers[..., 2] - radii >= config.table_height + config.collision_margin) | ~not_base, -1)
    sd = signed_distance(prior, centers, tree)
    # "inside" by the nearest normal is trusted only within the prior's radius of its surface: far
    # away the nearest point's normal says nothing (e.g. the base beside a pot's downward bottom)
    inside = (sd < 0) & (-sd < prior.radius)
    object_ok = np.all((np.abs(sd) >= radii + config.collision_margin) & ~inside, axis=-1)
    return table_ok & object_ok


def reachable_candidates(
    robot: Robot,
    prior: Prior,
    config: ViewSpaceConfig,
    weights: ik.IKWeights | None = None,
    targets: np.ndarray | None = None,
) -> Candidates:
    """Generate the candidates (normal offsets from the surface points `targets`, see
    `generate_candidates`) and keep the reachable ones, each with its IK solution (nearest to home
    among the collision-free converged seeds) and its achieved pose (FK of that solution); the
    collision check uses all of M_p's surface points."""
    weights = weights if weights is not None else ik.IKWeights()
    p, R, src = generate_candidates(prior, config, targets)
    n_gen = len(p)
    if n_gen == 0:
        return Candidates(np.zeros((0, 4, 4)), np.zeros((0, robot.n_dof)), np.zeros(0, int), 0)
    dtype = robot.lower.dtype
    seeds = ik.random_seeds(robot, jax.random.key(config.seed), config.n_seeds)
    n_pad = -(-n_gen // 32) * 32  # pad to a multiple of 32 so that candidate counts share compilations

    def pad(x):
        return np.concatenate([x, np.repeat(x[-1:], n_pad - n_gen, axis=0)])

    res = ik.solve_seeds(
        robot,
        jnp.asarray(pad(p), dtype),
        jnp.asarray(pad(R), dtype),
        seeds,
        jnp.zeros((n_pad, robot.n_dof), dtype),
        weights,
        config.ik,
    )
    res = jax.tree.map(lambda x: x[:n_gen], res)
    q_all = np.asarray(res.q)
    tree = cKDTree(prior.surface_points) if prior.n_points else None
    free = robot_collision_free(robot, q_all, prior, config, tree)
    best, found = ik.pick_best(res, usable=free, q_ref=np.asarray(robot.home))
    q = q_all[np.arange(n_gen), best][found]
    T = np.asarray(robot.camera_pose(q), np.float64) if len(q) else np.zeros((0, 4, 4))
    usable = np.asarray(res.success) & free
    Qs, valid = distinct_solutions(
        q_all[found], usable[found], best[found], config.n_solutions, config.distinct_solution
    )
    flat = Qs.reshape(-1, robot.n_dof)
    Ts = (
        np.asarray(robot.camera_pose(flat), np.float64).reshape(Qs.shape[:2] + (4, 4))
        if len(flat)
        else np.zeros(Qs.shape[:2] + (4, 4))
    )
    return Candidates(
        T_world_cam=T, q=q, source=src[found], n_generated=n_gen, q_solutions=Qs, solution_valid=valid, T_solutions=Ts
    )


def distinct_solutions(q_seeds: np.ndarray, usable: np.ndarray, first: np.ndarray, n_keep: int, tol: float):
    """Per target, up to n_keep usable solutions among its seeds' (q_seeds (M, n_seeds, d)) that differ
    from each other by more than tol [rad] in some joint, the seed `first` (M,) first; returns
    (Q (M, n_keep, d), valid (M, n_keep)). Unused slots repeat the first solution."""
    M, n_seeds, d = q_seeds.shape
    Q = np.repeat(q_seeds[np.arange(M), first][:, None], n_keep, axis=1)
    valid = np.zeros((M, n_keep), bool)
    valid[:, 0] = True
    for m in range(M):
        k = 1
        for s in range(n_seeds):
            if k == n_keep:
                break
            if usable[m, s] and np.all(np.abs(Q[m, :k] - q_seeds[m, s]).max(axis=1) > tol):
                Q[m, k], valid[m, k] = q_seeds[m, s], True
                k += 1
    return Q, valid


__all__ = [
    "Candidates",
    "ViewSpaceConfig",
    "distinct_solutions",
    "farthest_point_indices",
    "fibonacci_directions",
    "generate_candidates",
    "lifted_normals",
    "look_at_rotation",
    "reachable_candidates",
    "robot_collision_free",
]
