"""Windowed execution with online replanning (Sec. IV-D, the loop of Fig. 2).

The camera moves along the joint path chunk by chunk (`replan.stride` waypoints). Before a chunk is
executed, the window of `replan.window` waypoints that starts at it is optimized for
`replan.iters_per_window` steps against the current SDF (the blend of M_c and M_p of
`osvp_jax.pipeline.blend`); executed waypoints lie before the window and stay fixed, so the path
stays continuous. While a chunk is executed, frames are captured (every `capture_spacing` metres or
`capture_angle` radians) and update M_c and the observed points. `replan=False` runs the same loop
without optimizing (the baselines).

The world is read only through `capture(q, time) -> Frame`: a simulator or a real camera.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import time
import warnings
from typing import Callable

import jax.numpy as jnp
import numpy as np

from kinematics.model import Robot
from osvp_jax.frames import Frame
from osvp_jax.pipeline.blend import current_surface, surface_sdf
from osvp_jax.pipeline.config import ExecutionConfig
from osvp_jax.pipeline.perception import FreeSpaceCarving, ObservedPoints
from osvp_jax.replan import ReplanParams, analytic_sdf, gradient_descent, make_replanner
from osvp_jax.sdf import OnlineMap

Capture = Callable[[np.ndarray, float], Frame]


@dataclasses.dataclass(frozen=True, eq=False)
class Execution:
    """What was executed: q (M, 7) [rad] and T_world_cam (M, 4, 4) per waypoint; the path as planned
    before any optimization q_initial (N, 7); the frames' waypoint indices, poses and times; the
    errors the planner's own SDF predicted per executed waypoint (e_dist [m], e_orient) at the last
    replanning before it; timings [s] and messages."""

    q: np.ndarray
    T_world_cam: np.ndarray
    q_initial: np.ndarray
    frame_index: np.ndarray
    frame_T_world_cam: np.ndarray
    frame_time: np.ndarray
    e_dist_model: np.ndarray
    e_orient_model: np.ndarray
    timings: dict
    messages: tuple[str, ...]

    @property
    def n_frames(self) -> int:
        return len(self.frame_index)


@functools.lru_cache(maxsize=8)
def replanner_for(config, max_norm: float | None):
    """One replanner (and so one set of compiled functions) per static config, shared by runs."""
    return make_replanner(config, gradient_descent(1e-3, max_norm))


def padded_length(n: int, window: int, stride: int) -> int:
    """Path length after padding: every chunk start must begin a full window, and lengths come in
    buckets of 256 waypoints so that paths of similar length share one compilation."""
    last_start = ((n - 1) // stride) * stride
    need = max(last_start + window, n)
    return -(-need // 256) * 256


def _smooth_enough(robot, q_old, q_new, start: int, window: int, growth: float, joint_step: float | None) -> bool:
    """True if no camera step of the window (and into it from the waypoint before) after the update is
    longer than `growth` x the longest step there before it (and 1 cm), and no joint step is larger
    than `joint_step` [rad] (None: any) or the largest one there before it."""
    lo, hi = max(start - 1, 0), min(start + window + 1, len(q_old))
    step = lambda q: np.linalg.norm(np.diff(np.asarray(robot.camera_pose(q[lo:hi]))[:, :3, 3], axis=0), axis=1)  # noqa: E731
    dq = lambda q: np.abs(np.diff(q[lo:hi], axis=0)).max()  # noqa: E731
    jumps = joint_step is not None and dq(q_new) > max(joint_step, dq(q_old))
    return bool(step(q_new).max() <= growth * max(step(q_old).max(), 0.01) and not jumps)


def _rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def _replan_chunk(rp, state, q_work, sdf, robot, params, k: int, start: int, stop: int, config: ExecutionConfig,
                  d_star: float, counts: collections.Counter):  # fmt: skip
    """Optimize the window at `start` before the chunk [start, stop) is executed: rounds of
    `iters_per_window` steps, each applied in full or in part (backtracking), while the chunk is still
    predicted off d* or the normal; returns (state, q_work, (e_dist, e_orient)), the last two the
    predicted errors along the whole path after the update. `counts` tallies what happened."""
    rc = config.replan
    errors = None
    for round_ in range(1 + config.extra_rounds):
        state = state._replace(q=jnp.asarray(q_work, state.q.dtype), iteration=jnp.asarray(k * rc.iters_per_window,
                               jnp.int32), start=jnp.asarray(start, jnp.int32))  # fmt: skip
        try:
            state = rp.run(state, sdf, robot, params, rc.iters_per_window)
        except ValueError:
            counts["rejected"] += 1  # a non-finite step was not applied; the path keeps its last finite values
            state = state._replace(n_rejected=state.n_rejected * 0)
        q_new = np.asarray(state.q, np.float64)
        q_new[:start] = q_work[:start]  # executed waypoints never move
        # backtracking: the largest fraction of the window's update under which neither the camera nor a
        # joint jumps (all or nothing would leave a rejected window off d*, and then every later window's
        # pull back from it would jump too)
        for fraction in config.update_fractions:
            q_try = q_work + fraction * (q_new - q_work)
            if _smooth_enough(robot, q_work, q_try, start, rc.window, config.max_step_growth, config.max_joint_step):
                q_work = q_try
                counts["partial"] += fraction < 1.0
                break
        else:
            counts["unsmooth"] += 1  # even the smallest fraction would make the camera jump: keep the path
            break
        # another round while the chunk about to be executed is still far off (its waypoints are final
        # once executed): large corrections take more than one round's steps
        errors = tuple(np.asarray(x) for x in rp.errors(q_work, sdf, robot, d_star))
        ed, eo = (x[start:stop] for x in errors)
        if not (np.abs(ed).max() > config.retry_dist or eo.max() > config.retry_orient):
            break
        counts["extra"] += round_ < config.extra_rounds
    if errors is None:  # the first round was not applied: q_work is unchanged
        errors = tuple(np.asarray(x) for x in rp.errors(q_work, sdf, robot, d_star))
    return state, q_work, errors


def execute_path(
    q_path: np.ndarray,
    robot: Robot,
    capture: Capture,
    online_map: OnlineMap,
    observed: ObservedPoints,
    prior_surface: tuple[np.ndarray, np.ndarray],
    config: ExecutionConfig,
    *,
    d_star: float,
    table_height: float = 0.0,
    replan: bool = True,
    frozen: np.ndarray | None = None,
    t0: float = 0.0,
    progress: Callable[[int, int], None] | None = None,
) -> Execution:
    """Execute q_path (N, 7) [rad] from its first waypoint (where the camera already is and whose frame
    M_c has already seen). prior_surface: M_p's surface points and outward normals (N, 3) each, the
    fallback where nothing has been observed (see `osvp_jax.pipeline.blend`). frozen (N,) bool:
    waypoints the replanner leaves as they are (the joint-space bridges of IK branch switches)."""
    q_path = np.asarray(q_path, np.float64)
    n = len(q_path)
    rc = config.replan
    n_pad = padded_length(n, rc.window, rc.stride)
    q_work = np.concatenate([q_path, np.repeat(q_path[-1:], n_pad - n, axis=0)])
    region = online_map.region
    params = ReplanParams(
        d_star=d_star, table_height=table_height, bound_center=np.asarray(region.center, np.float32),
        bound_radius=float(np.linalg.norm(region.half_extent)), groove_orient=config.groove_orient,
        frozen=np.concatenate([np.zeros(n, bool) if frozen is None else np.asarray(frozen, bool),
                               np.ones(n_pad - n, bool)]),
    )  # fmt: skip
    w = params.weights
    params = params.with_weights(ten=w.ten * config.smoothness_scale, curv=w.curv * config.smoothness_scale)
    timings = {"replan": 0.0, "map_update": 0.0, "capture": 0.0}
    messages: list[str] = []
    e_dist = np.full(n, np.nan)
    e_orient = np.full(n, np.nan)
    rp = replanner_for(rc, config.max_gradient_norm) if replan else None
    state = None

    carving = FreeSpaceCarving(prior_surface[0], config.carve_margin)

    def current_sdf():
        kept = ~carving.free
        pts, nrm, _, _ = current_surface(observed.points(), observed.normals(), prior_surface[0][kept],
                                         prior_surface[1][kept], config.replace_radius, config.surface_size)  # fmt: skip
        return surface_sdf(pts, nrm, config.surface_tau, box=(region.lo, region.hi))

    if replan:
        # init checks the path and builds the state; its SDF check runs at every collision sphere of
        # every waypoint, too many points for the surface SDF: a small sphere in the region stands in
        placeholder = analytic_sdf.sphere(np.asarray(region.center), 0.01)
        state = rp.init(q_work, placeholder, robot, params, learning_rate=config.learning_rate)

    T_exec = np.asarray(robot.camera_pose(q_path[:1]), np.float64)
    last_T = T_exec[0]
    s_travel = 0.0
    frames_i, frames_T, frames_t = [], [], []
    executed = [q_path[0]]
    poses = [T_exec[0]]
    counts = collections.Counter()
    for k, start in enumerate(range(0, n, rc.stride)):
        stop = min(start + rc.stride, n)
        if replan:
            t_r = time.perf_counter()
            sdf = current_sdf()
            state, q_work, (ed, eo) = _replan_chunk(rp, state, q_work, sdf, robot, params, k, start, stop, config,
                                                    d_star, counts)  # fmt: skip
            e_dist[start:stop] = ed[start:stop]
            e_orient[start:stop] = eo[start:stop]
            timings["replan"] += time.perf_counter() - t_r
        chunk = q_work[start:stop]
        T_chunk = np.asarray(robot.camera_pose(chunk), np.float64)
        for i, (q_i, T_i) in zip(range(start, stop), zip(chunk, T_chunk)):
            if i > 0:
                s_travel += float(np.linalg.norm(T_i[:3, 3] - poses[-1][:3, 3]))
                executed.append(q_i)
                poses.append(T_i)
            moved = np.linalg.norm(T_i[:3, 3] - last_T[:3, 3]) >= config.capture_spacing
            turned = _rotation_angle(last_T[:3, :3], T_i[:3, :3]) >= config.capture_angle
            if i > 0 and (moved or turned or i == n - 1):
                t_now = t0 + s_travel / config.speed
                t_c = time.perf_counter()
                frame = capture(q_i, t_now)
                timings["capture"] += time.perf_counter() - t_c
                t_m = time.perf_counter()
                with warnings.catch_warnings():  # counted in the messages instead of one warning per frame
                    warnings.simplefilter("ignore", UserWarning)
                    info = online_map.update(frame)
                if replan:  # the carved prior feeds only the replanner's SDF
                    carving.add(frame)
                if info.used:
                    observed.add(frame)
                else:
                    counts["skipped"] += 1
                timings["map_update"] += time.perf_counter() - t_m
                frames_i.append(i)
                frames_T.append(np.asarray(frame.T_world_cam, np.float64))
                frames_t.append(t_now)
                last_T = T_i
        if progress is not None:
            progress(stop, n)
    if counts["rejected"]:
        messages.append(f"{counts['rejected']} replanning windows had a non-finite step (not applied)")
    if counts["skipped"]:
        messages.append(f"{counts['skipped']} of {len(frames_i)} frames did not show the object and were skipped by M_c")
    if counts["partial"]:
        messages.append(f"{counts['partial']} replanning windows were applied in part (backtracking): the whole update jumped")
    if counts["extra"]:
        messages.append(f"{counts['extra']} extra replanning rounds where a chunk was still off d* or the normal")
    if counts["unsmooth"]:
        messages.append(f"{counts['unsmooth']} replanning windows were not applied: the camera would have jumped")
    return Execution(
        q=np.asarray(executed), T_world_cam=np.asarray(poses), q_initial=q_path,
        frame_index=np.asarray(frames_i, int), frame_T_world_cam=np.asarray(frames_T).reshape(-1, 4, 4),
        frame_time=np.asarray(frames_t), e_dist_model=e_dist, e_orient_model=e_orient, timings=timings,
        messages=tuple(messages),
    )  # fmt: skip
