"""Views planned online for surface that the one-frame prior missed (beyond the paper, Sec. IV-C's
planner run again on what the camera has learnt), and the planner's own coverage estimate.

The current surface estimate S, without ground truth:

    S = observed points  U  prior points above the table that no frame carved and no observed point
        replaced
        U  frontier: M_c's surface within `frontier_reach` of an observed point, not observed, and
           not carved by any frame
        U  rim: where the object meets the table, the edge of the footprint below (half a voxel out
           and up from its outer cells), its normals outward and horizontal
        U  footprint: the table under the object (the convex hull, in x-y, of S's points less than
           `base_height` above the table, where no frame saw the table), which no camera can see;
           observed where within `observed_radius` of an observed point (a thin part's underside)

(the frontier is the map's continuation of the observed surface into space no ray has reached:
where a leaf or an edge goes on past what the camera saw). A point of S is observed when an observed
point lies within `observed_radius`; less than `rim_height` above the table, only when a point of
the fused cloud as low lies within `rim_radius`: the points seen on an object's side lie within
observed_radius of the rim beneath it, which a camera above the rim does not see. The estimated
coverage is the share of S's voxels (`voxel`) that hold an observed point, each voxel weighted by the
area it holds (an estimate of the true coverage, whose surface samples include the object's
underside); the observable coverage leaves the footprint out, the rim's coverage is the observed
share of its points (a band too narrow for the voxels), and the two decide when to stop.

After the planned path, while either is below `target_coverage` and the view and path budgets last,
the global planner (view space, visibility, set cover, order) is run on S with the unobserved points
as the only ones to cover, starting at the current view. Its candidates too low for the camera are
lifted to the lowest camera height (the rim's views look along the table), and its occluder is M_c's
surface less what frames saw through (a map fatter than the object at its rim would hide the rim).
The new views are joined by the same path and IK and executed with the same replanning, so M_c and
the observed points keep growing. Points that a round planned for are not planned for again (on a
development trial, drill s0, three rounds planned views for the same 15 points and observed none).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np
import scipy.spatial
import trimesh
from scipy.spatial import cKDTree

from kinematics.model import Robot
from osvp_jax.defaults import TABLE_HEIGHT
from osvp_jax.frames import Frame
from osvp_jax.pipeline.config import OnlineViewsConfig, PipelineConfig
from osvp_jax.pipeline.execute import Capture, Execution, execute_path
from osvp_jax.pipeline.perception import FreeSpaceCarving, ObservedPoints
from osvp_jax.pipeline.views_path import PlanningError, ViewsPath, path_through_views, reach_check
from osvp_jax.planner import Prior, plan_views
from osvp_jax.sdf import OnlineMap, phi_at


@dataclasses.dataclass(frozen=True, eq=False)
class SurfaceEstimate:
    """S of the module docstring: points (N, 3) [m], outward normals (N, 3), observed (N,) bool,
    on_table (N,) bool (the footprint), rim (N,) bool (the footprint's rim); coverage (the observed
    share of S's area, counted in voxels of `voxel` [m], see `_area_shares`) and observable_coverage
    (the same without the footprint); n_frontier (points of S from M_c's frontier)."""

    points: np.ndarray
    normals: np.ndarray
    observed: np.ndarray
    on_table: np.ndarray
    rim: np.ndarray
    coverage: float
    observable_coverage: float
    n_frontier: int
    voxel: float

    @property
    def rim_coverage(self) -> float:
        """The observed share of the rim's points (1 without a rim): a band too narrow for the voxel
        count, which the lowest views must see."""
        return float(self.observed[self.rim].mean()) if self.rim.any() else 1.0

    @property
    def targets(self) -> np.ndarray:
        """(N,) bool: the points views are planned for (unobserved, not on the table)."""
        return ~self.observed & ~self.on_table

    @property
    def n_unobserved_voxels(self) -> int:
        """Voxels of the targets that hold no observed point (of the rim's targets: all of them,
        since the observed points beside the rim are not the rim)."""
        if not len(self.points):
            return 0
        seen = {tuple(k) for k in _voxels(self.points[self.observed & ~self.rim], self.voxel)}
        rim = {tuple(k) for k in _voxels(self.points[self.targets & self.rim], self.voxel)}
        others = _voxels(self.points[self.targets & ~self.rim], self.voxel)
        return len(rim) + sum(tuple(k) not in seen and tuple(k) not in rim for k in others)


def _voxels(points: np.ndarray, voxel: float) -> np.ndarray:
    return np.unique(np.floor(np.asarray(points) / voxel).astype(np.int64), axis=0)


def footprint(points: np.ndarray, table_height: float, base_height: float, spacing: float) -> np.ndarray:
    """Points (K, 3) [m] on the table plane, `spacing` apart, inside the x-y convex hull of those of
    `points` (N, 3) less than base_height above it (none if fewer than 3 such points or they are
    collinear)."""
    base = np.asarray(points, np.float64).reshape(-1, 3)
    base = base[base[:, 2] < table_height + base_height, :2]
    if len(base) < 3:
        return np.zeros((0, 3))
    try:
        hull = scipy.spatial.Delaunay(base)
    except scipy.spatial.QhullError:
        return np.zeros((0, 3))
    lo, hi = base.min(axis=0), base.max(axis=0)
    gx, gy = (np.arange(a + spacing / 2, b, spacing) for a, b in zip(lo, hi))
    grid = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
    inside = grid[hull.find_simplex(grid) >= 0]
    return np.concatenate([inside, np.full((len(inside), 1), table_height)], axis=1)


def footprint_rim(base: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """The edge of a footprint (points (K, 3) on a grid `spacing` apart, as `footprint` gives them):
    its points with fewer than 4 grid neighbours, and their outward horizontal normals (away from the
    mean of the footprint points within 2 spacings; away from the footprint's centre for a point
    alone). (E, 3) [m] and (E, 3)."""
    base = np.asarray(base, np.float64).reshape(-1, 3)
    if not len(base):
        return np.zeros((0, 3)), np.zeros((0, 3))
    tree = cKDTree(base[:, :2])
    n_near = np.array([len(i) for i in tree.query_ball_point(base[:, :2], 1.01 * spacing)]) - 1
    edge = base[n_near < 4]
    local = np.array([base[i, :2].mean(axis=0) for i in tree.query_ball_point(edge[:, :2], 2.01 * spacing)])
    out = edge[:, :2] - local
    alone = np.linalg.norm(out, axis=1) < 1e-3 * spacing
    out[alone] = edge[alone, :2] - base[:, :2].mean(axis=0)
    length = np.linalg.norm(out, axis=1)
    ok = length > 1e-3 * spacing  # a footprint of one point has no outward direction
    normals = np.zeros((int(ok.sum()), 3))
    normals[:, :2] = out[ok] / length[ok, None]
    return edge[ok], normals


def _carved(points: np.ndarray, frames: list[Frame], margin: float, table_height: float | None = None) -> np.ndarray:
    carving = FreeSpaceCarving(points, margin, table_height)
    for frame in frames:
        carving.add(frame)
    return carving.free


def surface_estimate(
    observed: tuple[np.ndarray, np.ndarray],
    prior_surface: tuple[np.ndarray, np.ndarray],
    map_mesh: trimesh.Trimesh | None,
    frames: list[Frame],
    config: OnlineViewsConfig,
    carve_margin: float = 0.015,
    table_height: float = TABLE_HEIGHT,
    map_phi: Callable[[np.ndarray], np.ndarray] | None = None,
    cloud: np.ndarray | None = None,
) -> SurfaceEstimate:
    """S and its estimated coverage (module docstring) from the observed points and their normals,
    M_p's surface points and normals ((P, 3) [m] each), M_c's marching-cubes mesh (None: no
    frontier), the frames taken so far (free-space carving) and M_c's phi (points (P, 3) -> (P,)
    [m]; prior points where it is below -observed_radius lie inside the object; None: not used) and
    the fused cloud (C, 3) [m] that decides the rim (None: the observed points)."""
    obs_p, obs_n = (np.asarray(a, np.float64).reshape(-1, 3) for a in observed)
    tree = cKDTree(obs_p) if len(obs_p) else None
    low = obs_p if cloud is None else np.asarray(cloud, np.float64).reshape(-1, 3)
    low = low[low[:, 2] < table_height + config.rim_height]
    tree_low = cKDTree(low) if len(low) else None

    def near_observed(points, radius, rim=False):
        t = tree_low if rim else tree
        if t is None or len(points) == 0:
            return np.zeros(len(points), bool)
        return np.isfinite(t.query(points, distance_upper_bound=radius)[0])

    def observed_at(points):  # on the rim, only what was seen of the rim counts
        rim = points[:, 2] < table_height + config.rim_height
        seen = np.zeros(len(points), bool)
        seen[~rim] = near_observed(points[~rim], config.observed_radius)
        seen[rim] = near_observed(points[rim], config.rim_radius, rim=True)
        return seen

    prior_p, prior_n = (np.asarray(a, np.float64).reshape(-1, 3) for a in prior_surface)
    keep = ~_carved(prior_p, frames, carve_margin, table_height) & ~observed_at(prior_p)
    keep &= prior_p[:, 2] > table_height  # not the prior's guess into the table
    if map_phi is not None and keep.any():
        keep[keep] &= np.asarray(map_phi(prior_p[keep])) >= -config.observed_radius
    front_p = front_n = np.zeros((0, 3))
    if map_mesh is not None and len(map_mesh.faces):
        c, n = np.asarray(map_mesh.triangles_center), np.asarray(map_mesh.face_normals)
        _, first = np.unique(np.floor(c / config.voxel).astype(np.int64), axis=0, return_index=True)
        c, n = c[first], n[first]
        band = near_observed(c, config.frontier_reach) & ~observed_at(c)
        band &= c[:, 2] > table_height + config.voxel  # not the map's guess into the table
        band[band] &= ~_carved(c[band], frames, carve_margin, table_height)
        front_p, front_n = c[band], n[band]
    surface = np.concatenate([obs_p, prior_p[keep], front_p])
    base_p = footprint(surface, table_height, config.base_height, config.voxel)
    # the table seen there (a frame measured it, or beyond): not under the object
    base_p = base_p[~_carved(base_p, frames, -0.003)]
    rim_p, rim_n = footprint_rim(base_p, config.voxel)
    rim_p += config.voxel / 2 * (rim_n + [0.0, 0.0, 1.0])  # the cell's outer edge, in the voxels above the table
    n_before_rim = len(surface)
    surface = np.concatenate([surface, rim_p])
    base_seen = near_observed(base_p, config.observed_radius)  # the underside of a thin part seen from above
    base_p[:, 2] -= config.voxel / 2  # below the table plane: voxels of their own
    points = np.concatenate([surface, base_p])
    normals = np.concatenate([obs_n, prior_n[keep], front_n, rim_n, np.tile([0.0, 0.0, -1.0], (len(base_p), 1))])
    seen = np.zeros(len(points), bool)
    seen[: len(obs_p)] = True
    seen[n_before_rim : len(surface)] = observed_at(rim_p)
    seen[len(surface) :] = base_seen
    rim = np.zeros(len(points), bool)
    rim[n_before_rim : len(surface)] = True
    on_table = np.zeros(len(points), bool)
    on_table[len(surface) :] = True
    coverage, observable = _area_shares(points, normals, seen, on_table, config.voxel)
    return SurfaceEstimate(points, normals, seen, on_table, rim, coverage, observable, len(front_p), config.voxel)


def _area_shares(points, normals, seen, on_table, voxel: float) -> tuple[float, float]:
    """(observed area / area, the same without the points on the table), areas counted in voxels:
    a surface of normal n crosses about (|n_x| + |n_y| + |n_z|) voxels per voxel face of area, so
    each voxel weighs 1 / (|n_x| + |n_y| + |n_z|) of its first point's normal."""
    if not len(points):
        return 0.0, 0.0
    _, first, inv = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    w = 1.0 / np.maximum(np.abs(normals[first]).sum(axis=1), 1.0)
    seen_v = np.bincount(inv, weights=seen, minlength=len(first)) > 0
    table_v = np.bincount(inv, weights=~on_table, minlength=len(first)) == 0
    above = w[~table_v].sum()
    return float(w[seen_v].sum() / w.sum()), float(w[seen_v & ~table_v].sum() / above) if above > 0 else 0.0


def concatenate(a: Execution, b: Execution) -> Execution:
    """The execution of a's path followed by b's, b starting where a ended: its first pose is a's
    last one and is not repeated, its first waypoint is a's last one (or, where a stopped before its
    path's end, its own entry after a's waypoints); b's waypoint and frame indices follow a's.
    stopped: b's reason, else a's (the robot stopped once and went on)."""
    shared = 0 if a.stopped else 1
    off = len(a.q_initial) - shared
    return Execution(
        q=np.concatenate([a.q, b.q[1:]]),
        T_world_cam=np.concatenate([a.T_world_cam, b.T_world_cam[1:]]),
        waypoint_index=np.concatenate([a.waypoint_index, b.waypoint_index[1:] + off]),
        q_initial=np.concatenate([a.q_initial, b.q_initial[shared:]]),
        frame_index=np.concatenate([a.frame_index, b.frame_index + off]),
        frame_T_world_cam=np.concatenate([a.frame_T_world_cam, b.frame_T_world_cam]),
        frame_time=np.concatenate([a.frame_time, b.frame_time]),
        e_dist_model=np.concatenate([a.e_dist_model, b.e_dist_model[shared:]]),
        e_orient_model=np.concatenate([a.e_orient_model, b.e_orient_model[shared:]]),
        timings={k: a.timings.get(k, 0.0) + b.timings.get(k, 0.0) for k in {*a.timings, *b.timings}},
        messages=a.messages + b.messages,
        n_chunks_rejected=a.n_chunks_rejected + b.n_chunks_rejected,
        stopped=b.stopped or a.stopped,
    )


def camera_path_length(robot: Robot, q: np.ndarray) -> float:
    """Length [m] of the camera's path through the waypoints q (K, 7)."""
    p = np.asarray(robot.camera_pose(np.asarray(q)), np.float64)[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def views_reached(path: ViewsPath, execution: Execution) -> int:
    """How many of the path's views after its first (where the robot was) the execution of path.q
    reached: all of them, or where the robot stopped, those up to its last waypoint."""
    view_waypoints = np.flatnonzero(path.original)[path.poses.view_index[1:]]
    if not execution.stopped:
        return len(view_waypoints)
    last = int(execution.waypoint_index[-1]) if len(execution.waypoint_index) else 0
    return int(np.sum(view_waypoints <= last))


@dataclasses.dataclass(frozen=True, eq=False)
class OnlineViews:
    """What the rounds added: the execution (planned path and added views), views added, their
    camera path [m], the final estimate, and why the rounds stopped (the last message)."""

    execution: Execution
    n_views: int
    path_length: float
    estimate: SurfaceEstimate
    messages: tuple[str, ...]
    execute_s: float  # [s] wall time of executing the added views (their planning excluded)


def add_views(
    execution: Execution,
    robot: Robot,
    capture: Capture,
    online: OnlineMap,
    observed: ObservedPoints,
    prior: Prior,
    frames: list[Frame],
    config: PipelineConfig,
    online_config: OnlineViewsConfig,
    *,
    replan: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> OnlineViews:
    """Rounds of online views after `execution` (the planned path, executed to its end or to where
    the robot stopped: the views then start from there); `frames` holds every frame taken so far and
    grows with the new ones (capture must append them)."""
    pc, ex = config.perception, config.execution
    budget_m = online_config.max_extra_path * camera_path_length(robot, execution.q_initial)
    used_m, n_added, messages, execute_s = 0.0, 0, [], 0.0

    def estimate():
        try:
            mesh = online.map.mesh(voxel_size=config.mesh_voxel)
        except ValueError:
            mesh = None
        est = surface_estimate(
            (observed.points(), observed.normals()),
            (prior.surface_points, prior.surface_normals),
            mesh,
            frames,
            online_config,
            ex.carve_margin,
            pc.table_height,
            lambda p: phi_at(online.map, p),
            observed.cloud(),
        )
        return est, mesh

    planner = config.planner_config()  # the rim's views lifted to the lowest camera height
    planner = dataclasses.replace(planner, view_space=dataclasses.replace(planner.view_space, lift_low=True))
    arc_misses = reach_check(robot, config)
    est, mesh = estimate()
    stop = ""
    tried = np.zeros((0, 3))  # [m] targets of earlier rounds: their views were planned, and had their chance
    for round_i in range(online_config.max_rounds + 1):
        fresh = est.targets.copy()
        if len(tried) and fresh.any():
            fresh[fresh] = ~np.isfinite(cKDTree(tried).query(est.points[fresh], distance_upper_bound=est.voxel)[0])
        if min(est.observable_coverage, est.rim_coverage) >= online_config.target_coverage:
            stop = (
                f"estimated coverage {est.observable_coverage:.3f} of the surface above the table and "
                f"{est.rim_coverage:.3f} of its rim reached the target {online_config.target_coverage}"
            )
        elif est.n_unobserved_voxels < online_config.min_unobserved:
            stop = f"{est.n_unobserved_voxels} unobserved voxels left (< {online_config.min_unobserved})"
        elif round_i == online_config.max_rounds:
            n = online_config.max_rounds
            stop = "the round is spent" if n == 1 else f"the {n} rounds are spent"
        elif n_added >= online_config.max_views:
            stop = f"the view budget ({online_config.max_views}) is spent"
        elif not fresh.any():
            stop = f"every one of the {int(est.targets.sum())} unobserved points was planned for in an earlier round"
        if stop:
            break
        q_now = execution.q[-1]
        occluder = prior.mesh if mesh is None else not_seen_through(mesh, frames, ex.carve_margin, pc.table_height)
        surface = Prior(est.points, est.normals, occluder, prior.center)
        plan = plan_views(surface, robot, q_now, planner, targets=fresh, arc_misses=arc_misses)
        tried = np.concatenate([tried, est.points[fresh]])
        keep = min(plan.n_views, 1 + online_config.max_views - n_added)
        path, length, stop = None, 0.0, ""
        while keep >= 2:  # the fewest views dropped from the end that fit the remaining path budget
            try:
                path = path_through_views(robot, _first_views(plan, keep), surface, q_now, config, name="online path")
            except PlanningError as err:
                stop = f"round {round_i + 1}: {err}"
                break
            length = camera_path_length(robot, path.q)
            if used_m + length <= budget_m:
                break
            path, keep = None, keep - 1
        if path is None:
            if not stop:  # no planning error: no view, or none that fits the budget
                stop = (
                    f"no reachable view of the unobserved surface fits the path budget ({budget_m:.2f} m, "
                    f"{used_m:.2f} m used)"
                    if plan.n_views >= 2
                    else "no reachable view sees the unobserved surface"
                )
            break
        t0 = float(execution.frame_time[-1]) if len(execution.frame_time) else 0.0
        uncarved = ~_carved(prior.surface_points, frames, ex.carve_margin)  # what the frames so far left of M_p
        t_exec = time.perf_counter()
        more = execute_path(
            path.q,
            robot,
            capture,
            online,
            observed,
            (prior.surface_points[uncarved], prior.surface_normals[uncarved]),
            ex,
            d_star=config.d_star,
            table_height=pc.table_height,
            replan=replan,
            t0=t0,
            progress=progress,
        )
        execute_s += time.perf_counter() - t_exec
        execution = concatenate(execution, more)
        reached = views_reached(path, more)
        if more.stopped:  # count what was executed, not what was planned
            length = camera_path_length(robot, more.q)
        used_m += length
        n_added += reached
        messages.append(
            f"online views, round {round_i + 1}: estimated coverage {est.coverage:.3f}, "
            f"{reached} view{'s' if reached != 1 else ''} added for {int(fresh.sum())} unobserved points "
            f"({est.n_frontier} on M_c's frontier), {length:.2f} m"
            + (f" (the robot stopped after {reached} of {keep - 1}: {more.stopped})" if more.stopped else "")
        )
        est, mesh = estimate()
    messages.append(f"online views: {n_added} added, {used_m:.2f} m; {stop}")
    return OnlineViews(execution, n_added, used_m, est, tuple(messages), execute_s)


def not_seen_through(mesh: trimesh.Trimesh, frames: list[Frame], margin: float, table_height: float) -> trimesh.Trimesh:
    """The faces of M_c's mesh whose centres no frame has carved (free-space carving with `margin`
    [m] and the table rule): the occluder of the online rounds, without the map's guesses in space
    that rays crossed, such as a rim fatter than the object, which would hide the rim from the views
    planned for it; the mesh itself where no face would be left."""
    faces = np.flatnonzero(~_carved(np.asarray(mesh.triangles_center), frames, margin, table_height))
    return mesh.submesh([faces], append=True) if len(faces) else mesh


def _first_views(plan, k: int):
    """The plan with only its first k views (in visiting order)."""
    return dataclasses.replace(
        plan, T_world_cam=plan.T_world_cam[:k], q=plan.q[:k], candidate_index=plan.candidate_index[:k]
    )


__all__ = [
    "OnlineViews",
    "SurfaceEstimate",
    "add_views",
    "concatenate",
    "footprint",
    "surface_estimate",
    "views_reached",
]
