"""Windowed execution with online replanning (Sec. IV-D, the loop of Fig. 2).

The camera moves along the joint path chunk by chunk (`replan.stride` waypoints). Before a chunk is
executed, the window of `replan.window` waypoints that starts at it is optimized for
`replan.iters_per_window` steps against the current SDF (the blend of M_c and M_p of
`osvp_jax.pipeline.blend`); executed waypoints lie before the window and stay fixed, so the path
stays continuous, and an update may not make a camera step longer than `max_camera_step`. The robot
moves from waypoint to waypoint along the joint-space line; the poses it passes through on a long
step are executed poses too (`interpolation_step`, `pose_spacing`). While a chunk is executed,
frames are captured (every `capture_spacing` metres or `capture_angle` radians) and update M_c and
the observed points. `replan=False` runs the same loop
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
    """What was executed: q (M, 7) [rad] and T_world_cam (M, 4, 4) per executed pose (the N waypoints
    and, where a step between two is long, the poses passed through on the joint-space line, see
    ExecutionConfig.interpolation_step), waypoint_index (M,) the waypoint each is on the way to (0 for the
    start); the path as planned before any optimization q_initial (N, 7);
    the frames' waypoint indices (the waypoint being moved to), poses and times; the errors the
    planner's own SDF predicted per waypoint (N,) (e_dist [m], e_orient) at the last replanning before
    it; timings [s] and messages."""

    q: np.ndarray
    T_world_cam: np.ndarray
    waypoint_index: np.ndarray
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


def _smooth_enough(robot, q_old, q_new, start: int, window: int, config: ExecutionConfig) -> bool:
    """True if no camera step of the window (and into it from the waypoint before) after the update is
    longer than `max_step_growth` x the longest step there before it (and 1 cm), nor longer than both
    `max_camera_step` and its own length before; and no joint step is larger than `max_joint_step`
    [rad] (None: any) or the largest one there before it."""
    lo, hi = max(start - 1, 0), min(start + window + 1, len(q_old))
    step = lambda q: np.linalg.norm(np.diff(np.asarray(robot.camera_pose(q[lo:hi]))[:, :3, 3], axis=0), axis=1)  # noqa: E731
    dq = lambda q: np.abs(np.diff(q[lo:hi], axis=0)).max()  # noqa: E731
    s_old, s_new = step(q_old), step(q_new)
    ok = s_new.max() <= config.max_step_growth * max(s_old.max(), 0.01)
    if config.max_camera_step is not None:
        ok &= bool(np.all(s_new <= np.maximum(config.max_camera_step, s_old) + 1e-9))
    if config.max_joint_step is not None:
        ok &= dq(q_new) <= max(config.max_joint_step, dq(q_old))
    return bool(ok)


RAMP_LEVELS = 17


def _ramped_update(robot, q_old, q_new, start: int, window: int, config: ExecutionConfig) -> np.ndarray | None:
    """The window's update applied per waypoint in part, ramping in from the fixed waypoint before the
    window and out to the one after it, so that no camera step is longer than both `max_camera_step`
    and its own length before: a correction too large for one step is spread over the waypoints next
    to the ends (the transition the robot would make anyway) instead of being scaled down everywhere.
    Each waypoint takes the largest fraction k / 16 that the steps from its neighbours allow, greedily
    from both ends; None if the result is still not smooth enough (or no cap is set)."""
    if config.max_camera_step is None:
        return None
    lo, hi = max(start - 1, 0), min(start + window + 1, len(q_old))
    fractions = np.linspace(1.0, 0.0, RAMP_LEVELS)  # sixteenths: a ramp climbs a large update in small steps
    delta = q_new[lo:hi] - q_old[lo:hi]
    cand = q_old[lo:hi][None] + fractions[:, None, None] * delta[None]  # (F, m, 7)
    F, m = cand.shape[:2]
    p = _camera_poses(robot, cand.reshape(F * m, -1))[:, :3, 3].reshape(F, m, 3)
    p_old = p[-1]  # fraction 0: the path before the update
    s_old = np.linalg.norm(np.diff(p_old, axis=0), axis=1)
    limit = np.maximum(config.max_camera_step, s_old)  # limit[j]: the step from waypoint j to j + 1
    moves = np.abs(delta).max(1) > 0
    pick = np.where(moves, 0, F - 1)  # index into fractions, per waypoint; only ever lowered
    for _ in range(4):  # forward from the start, backward from the end, until no step is too long
        before = pick.copy()
        for order in (range(1, m), range(m - 2, -1, -1)):
            for j in order:
                i = j - 1 if order.step == 1 else j + 1
                if not moves[j]:
                    continue
                ok = np.linalg.norm(p[:, j] - p[pick[i], i], axis=1) <= limit[min(i, j)] + 1e-9
                ok &= np.arange(F) >= pick[j]
                pick[j] = int(np.argmax(ok)) if ok.any() else F - 1
        if np.array_equal(pick, before):
            break
    q_try = q_old.copy()
    q_try[lo:hi] = cand[pick, np.arange(m)]
    return q_try if _smooth_enough(robot, q_old, q_try, start, window, config) else None


def joint_line(q_from: np.ndarray, q_to: np.ndarray, max_step: float | None) -> np.ndarray:
    """The configurations the robot passes through from q_from to q_to (7,) along the joint-space line,
    at most max_step [rad] apart in every joint, q_to included and q_from not: (k, 7), k >= 1."""
    k = 1 if max_step is None else max(1, int(np.ceil(np.abs(q_to - q_from).max() / max_step - 1e-9)))
    s = np.arange(1, k + 1)[:, None] / k
    return q_from + s * (q_to - q_from)


def _poses_through(robot, q_work: np.ndarray, start: int, stop: int, config: ExecutionConfig):
    """The chunk [start, stop) as the robot moves through it: to each waypoint along the joint-space
    line from the one before (waypoint 0 is where the camera already is), in steps of at most
    `interpolation_step` in every joint and, where the camera travels further than 1.5
    `pose_spacing` on the way, in as many equal joint steps as that travel needs at `pose_spacing`,
    so the executed poses lie about as densely along a long swing as along the path. Returns
    ([(waypoint index, q)], T_world_cam (k, 4, 4))."""
    idx = range(max(start, 1), stop)
    lines = [joint_line(q_work[i - 1], q_work[i], config.interpolation_step) for i in idx]
    if not lines:
        return [], np.zeros((0, 4, 4))
    T = _camera_poses(robot, np.concatenate([q_work[idx[0] - 1 : idx[0]], *lines]))
    refined = False
    if config.interpolation_step is not None and config.pose_spacing is not None:
        p, n = T[:, :3, 3], np.cumsum([0] + [len(line) for line in lines])
        for k, i in enumerate(idx):
            travel = np.linalg.norm(np.diff(p[n[k] : n[k + 1] + 1], axis=0), axis=1).sum()
            if travel > 1.5 * config.pose_spacing:
                n_steps = max(int(np.ceil(travel / config.pose_spacing)), len(lines[k]))
                lines[k] = joint_line(q_work[i - 1], q_work[i], np.abs(q_work[i] - q_work[i - 1]).max() / n_steps)
                refined = True
    steps = [(i, q_i) for i, line in zip(idx, lines) for q_i in line]
    # the poses of the first pass serve unless a step was cut finer (then only that chunk's FK again)
    return steps, (_camera_poses(robot, np.asarray([q for _, q in steps])) if refined else T[1:])


def poses_along(robot, q_path: np.ndarray, config: ExecutionConfig = ExecutionConfig()):
    """The poses the executor passes through along the joint path q_path (N, 7) without replanning
    (`_poses_through` over the whole path): (q (M, 7), T_world_cam (M, 4, 4), waypoint_index (M,)).
    A path this executor recorded (Execution.q) comes back as it is, up to the odd extra pose where a
    recorded step is a little over 1.5 pose_spacing; a path of waypoints gets the poses in between."""
    q_path = np.asarray(q_path, np.float64)
    steps, T = _poses_through(robot, q_path, 0, len(q_path), config)
    q = np.concatenate([q_path[:1], np.asarray([q_i for _, q_i in steps]).reshape(-1, q_path.shape[1])])
    T = np.concatenate([_camera_poses(robot, q_path[:1]), T.reshape(-1, 4, 4)])
    return q, T, np.asarray([0] + [i for i, _ in steps], int)


def _camera_poses(robot, q: np.ndarray) -> np.ndarray:
    """Camera poses (k, 4, 4) of q (k, 7), evaluated in batches padded to a multiple of 32 so that the
    varying number of poses per chunk reuses a few compilations."""
    k = len(q)
    if k == 0:
        return np.zeros((0, 4, 4))
    q_pad = np.concatenate([q, np.repeat(q[-1:], -k % 32, axis=0)])
    return np.asarray(robot.camera_pose(q_pad), np.float64)[:k]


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
        q_new[: max(start, 1)] = q_work[: max(start, 1)]  # executed waypoints (and the start) never move
        # the whole update if no camera step or joint jumps; else ramped in and out (a correction larger
        # than max_camera_step spread over the window's ends); else backtracking: the largest fraction
        # of the update that is smooth (all or nothing would leave a rejected window off d*, and then
        # every later window's pull back from it would jump too)
        if _smooth_enough(robot, q_work, q_new, start, rc.window, config):
            q_work = q_new
        elif (q_ramp := _ramped_update(robot, q_work, q_new, start, rc.window, config)) is not None:
            q_work = q_ramp
            counts["ramped"] += 1
        else:
            for fraction in (f for f in config.update_fractions if f < 1.0):
                q_try = q_work + fraction * (q_new - q_work)
                if _smooth_enough(robot, q_work, q_try, start, rc.window, config):
                    q_work = q_try
                    counts["partial"] += 1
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
        # waypoint 0 is where the camera already is: never moved
        frozen=np.concatenate([[True], np.zeros(n - 1, bool) if frozen is None else np.asarray(frozen, bool)[1:],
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
    towards = [0]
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
        steps, T_steps = _poses_through(robot, q_work, start, stop, config)
        for j, ((i, q_i), T_i) in enumerate(zip(steps, T_steps)):
            s_travel += float(np.linalg.norm(T_i[:3, 3] - poses[-1][:3, 3]))
            executed.append(q_i)
            poses.append(T_i)
            towards.append(i)
            moved = np.linalg.norm(T_i[:3, 3] - last_T[:3, 3]) >= config.capture_spacing
            turned = _rotation_angle(last_T[:3, :3], T_i[:3, :3]) >= config.capture_angle
            if moved or turned or (i == n - 1 and j == len(steps) - 1):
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
    if counts["ramped"]:
        messages.append(f"{counts['ramped']} replanning windows were ramped in and out (a step would have been longer than max_camera_step)")
    if counts["extra"]:
        messages.append(f"{counts['extra']} extra replanning rounds where a chunk was still off d* or the normal")
    if counts["unsmooth"]:
        messages.append(f"{counts['unsmooth']} replanning windows were not applied: the camera would have jumped")
    return Execution(
        q=np.asarray(executed), T_world_cam=np.asarray(poses), waypoint_index=np.asarray(towards, int), q_initial=q_path,
        frame_index=np.asarray(frames_i, int), frame_T_world_cam=np.asarray(frames_T).reshape(-1, 4, 4),
        frame_time=np.asarray(frames_t), e_dist_model=e_dist, e_orient_model=e_orient, timings=timings,
        messages=tuple(messages),
    )  # fmt: skip
