"""Windowed execution with online replanning (Sec. IV-D, the loop of Fig. 2).

The camera moves along the joint path chunk by chunk (`replan.stride` waypoints). Before a chunk is
executed, the horizon of `replan.window` waypoints that starts at it is optimized for
`replan.iters_per_window` steps against the current SDF (the blend of M_c and M_p of
`osvp_jax.pipeline.blend`); executed waypoints lie before it and stay fixed, so the path stays
continuous. With a horizon several chunks long (the default), a waypoint is optimized at every
chunk from when it enters the horizon until it is executed, so a correction found at the first
sight of a surface is spread over the waypoints before the camera gets there; the paper's sliding
window of 20 is `ExecutionConfig.paper()`. Each chunk is checked before it runs (`check_chunk`:
joint limits, continuity, predicted clearance from the map and the table); one that fails is
replanned with the collision and smoothness terms raised, then the chunk as it was before its
replanning is tried. If only continuity still fails (a joint step between two waypoints too long),
the chunk runs as joint-space moves whose every pose passed the limits and clearance checks, timed
within the joint velocity limits; if anything else fails the robot stops.
The robot moves from waypoint to waypoint along the joint-space line; the poses it passes through
on a long step are executed poses too (`interpolation_step`, `pose_spacing`), timed at the camera speed or slower
where a joint would exceed its velocity limit. While a chunk is executed, frames are captured
(every `capture_spacing` metres or `capture_angle` radians) and update M_c and the observed points.
`replan=False` runs the same loop without optimizing or checking (the baselines);
`capture_at` takes frames at given waypoints only (the baselines' images at their views).

The world is read only through `capture(q, time) -> Frame`: a simulator or a real camera.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import time
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from kinematics import fk
from kinematics.model import Robot
from osvp_jax.defaults import TABLE_HEIGHT
from osvp_jax.frames import Frame
from osvp_jax.pipeline.blend import current_surface, surface_box, surface_sdf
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
    it; n_chunks_rejected: chunks that failed the check before execution (`check_chunk`) at least once;
    stopped: why the robot stopped before the path's end ("" if it did not); timings [s] and messages."""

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
    n_chunks_rejected: int = 0
    stopped: str = ""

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


@functools.partial(jax.jit, static_argnames="skip")
def _sphere_clearances(robot, q, sdf, table_height, skip: tuple[int, ...]):
    """Per pose of q (k, 7): the least phi(c) - r over the collision spheres (the object, by `sdf`) and
    the least c_z - r - h over the spheres not on links `skip` (the table plane z = h) [m]; (k,), (k,)."""
    c = jax.vmap(fk.sphere_centers, (None, 0))(robot, q)  # (k, S, 3)
    r = robot.sphere_radii
    phi = sdf(c.reshape(-1, 3)).reshape(c.shape[:2]) - r
    keep = jnp.asarray([link not in skip for link in robot.sphere_link])
    table = jnp.where(keep, c[..., 2] - r - table_height, jnp.inf)
    return phi.min(axis=1), table.min(axis=1)


def check_chunk(
    robot,
    q_from: np.ndarray,
    q_waypoints: np.ndarray,
    q_through: np.ndarray,
    sdf,
    table_height: float,
    config: ExecutionConfig,
    continuity: bool = True,
) -> str:
    """Why the chunk may not be executed ("" if it may): q_from (7,) where the robot is, q_waypoints
    (k, 7) the chunk's waypoints, q_through (m, 7) every pose the robot passes through on the way.
    Checks the joint limits, continuity (no step between waypoints over `max_waypoint_step` in a
    joint; skipped if `continuity` is False) and the predicted clearance of every collision sphere
    from the current surface estimate `sdf` and the table (link0 excepted) of at least
    `safety_margin` [m]. Joint velocities are kept within Franka's limits by the timing
    (`step_time`), not checked here."""
    lo, hi = np.asarray(robot.lower, np.float64), np.asarray(robot.upper, np.float64)
    out = (q_through < lo - 1e-6) | (q_through > hi + 1e-6)
    if out.any():
        i, j = (int(x) for x in np.argwhere(out)[0])
        return f"joint {j + 1} at {q_through[i, j]:.3f} rad is outside its limits [{lo[j]:.3f}, {hi[j]:.3f}]"
    step = np.abs(np.diff(np.concatenate([q_from[None], q_waypoints]), axis=0)).max(axis=1)
    if continuity and step.size and step.max() > config.max_waypoint_step:
        return f"a joint step of {step.max():.2f} rad between two waypoints (> {config.max_waypoint_step} rad)"
    k = len(q_through)
    q_pad = np.concatenate([q_through, np.repeat(q_through[-1:], -k % 32, axis=0)])
    obj, tab = (
        np.asarray(x)[:k]
        for x in _sphere_clearances(robot, jnp.asarray(q_pad, robot.lower.dtype), sdf, table_height, (0,))
    )
    margin_mm = config.safety_margin * 1e3
    if obj.min() < config.safety_margin:
        return f"a collision sphere {obj.min() * 1e3:.1f} mm from the surface estimate (< {margin_mm:.0f} mm)"
    if tab.min() < config.safety_margin:
        return f"a collision sphere {tab.min() * 1e3:.1f} mm above the table (< {margin_mm:.0f} mm)"
    return ""


def _check(
    robot, q_work, steps, lo: int, stop: int, sdf, table_height: float, config: ExecutionConfig, continuity: bool = True
) -> str:
    """`check_chunk` of the chunk [lo, stop) of q_work as the robot moves through it (`steps`)."""
    if not steps:
        return ""
    return check_chunk(
        robot, q_work[lo - 1], q_work[lo:stop], np.asarray([q for _, q in steps]), sdf, table_height, config, continuity
    )


def step_time(dq: np.ndarray, travel: float, speed: float, velocity_limit: np.ndarray) -> float:
    """Duration [s] of a joint step dq (7,) [rad] whose camera travel is `travel` [m]: the camera moves
    at `speed` [m/s] unless a joint would exceed its velocity limit [rad/s], then that joint sets it."""
    return max(travel / speed, float(np.max(np.abs(dq) / velocity_limit)))


def _rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def _replan_chunk(
    rp,
    state,
    q_work,
    sdf,
    robot,
    params,
    k: int,
    start: int,
    n: int,
    config: ExecutionConfig,
    d_star: float,
    counts: collections.Counter,
):
    """Optimize the horizon at `start` (the `replan.window` waypoints from the chunk about to be
    executed on) for `iters_per_window` steps against the current map; executed waypoints stay as
    they are (n: the path's length before padding). Returns (state, q_work, (e_dist, e_orient)),
    the last two the predicted errors along the whole path after the update."""
    rc = config.replan
    state = state._replace(
        q=jnp.asarray(q_work, state.q.dtype),
        iteration=jnp.asarray(k * rc.iters_per_window, jnp.int32),
        start=jnp.asarray(start, jnp.int32),
    )
    try:
        state = rp.run(state, sdf, robot, params, rc.iters_per_window)
    except ValueError:
        counts["rejected"] += 1  # a non-finite step was not applied; the path keeps its last finite values
        state = state._replace(n_rejected=state.n_rejected * 0)
    q_new = np.asarray(state.q, np.float64)
    q_new[: max(start, 1)] = q_work[: max(start, 1)]  # executed waypoints (and the start) never move
    q_new[n:] = q_new[n - 1]  # the padding follows the path's end, so its tension never pulls the end back
    errors = tuple(np.asarray(x) for x in rp.errors(q_new, sdf, robot, d_star))
    return state, q_new, errors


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
    table_height: float = TABLE_HEIGHT,
    replan: bool = True,
    capture_at: np.ndarray | None = None,
    t0: float = 0.0,
    progress: Callable[[int, int], None] | None = None,
) -> Execution:
    """Execute q_path (N, 7) [rad] from its first waypoint (where the camera already is and whose frame
    M_c has already seen). prior_surface: M_p's surface points and outward normals (N, 3) each, the
    fallback where nothing has been observed (see `osvp_jax.pipeline.blend`). capture_at: waypoint
    indices where frames are taken instead of by `capture_spacing` / `capture_angle` (None)."""
    q_path = np.asarray(q_path, np.float64)
    n = len(q_path)
    rc = config.replan
    n_pad = padded_length(n, rc.window, rc.stride)
    q_work = np.concatenate([q_path, np.repeat(q_path[-1:], n_pad - n, axis=0)])
    region = online_map.region
    params = ReplanParams(
        d_star=d_star,
        table_height=table_height,
        bound_center=np.asarray(region.center, np.float32),
        bound_radius=float(np.linalg.norm(region.half_extent)),
        groove_orient=config.groove_orient,
        # waypoint 0 is where the camera already is: never moved
        frozen=np.concatenate([[True], np.zeros(n - 1, bool), np.ones(n_pad - n, bool)]),
    )
    w = params.weights
    params = params.with_weights(ten=w.ten * config.smoothness_scale, curv=w.curv * config.smoothness_scale)
    # [s] map_update: the host's part (rays, carving, dispatch); the training runs on the device
    # meanwhile, and whatever waits for the device next (mostly the replanner) waits for it too
    # start: from this call until the robot first moves (the first chunk planned and checked; in a
    # process that has not compiled the loop's programs yet, their compilation)
    timings = {"replan": 0.0, "map_update": 0.0, "capture": 0.0, "start": 0.0}
    t_call = time.perf_counter()
    messages: list[str] = []
    e_dist = np.full(n, np.nan)
    e_orient = np.full(n, np.nan)
    rp = replanner_for(rc, config.max_gradient_norm) if replan else None
    state = None

    carving = FreeSpaceCarving(prior_surface[0], config.carve_margin, table_height)

    def current_sdf():
        kept = ~carving.free
        pts, nrm, _, _ = current_surface(
            observed.points(),
            observed.normals(),
            prior_surface[0][kept],
            prior_surface[1][kept],
            config.replace_radius,
            config.surface_size,
        )
        return surface_sdf(pts, nrm, config.surface_tau, box=surface_box(pts, region.lo, region.hi))

    if replan:
        # init checks the path and builds the state; its SDF check runs at every collision sphere of
        # every waypoint, too many points for the surface SDF: a small sphere in the region stands in
        placeholder = analytic_sdf.sphere(np.asarray(region.center), 0.01)
        state = rp.init(q_work, placeholder, robot, params, learning_rate=config.learning_rate)

    T_exec = np.asarray(robot.camera_pose(q_path[:1]), np.float64)
    last_T = T_exec[0]
    frames_i, frames_T, frames_t = [], [], []
    executed = [q_path[0]]
    poses = [T_exec[0]]
    towards = [0]
    counts = collections.Counter()
    capture_set = set() if capture_at is None else {int(i) for i in capture_at}
    stopped = ""
    t_now = t0
    v_lim = np.asarray(robot.velocity_limit, np.float64)
    w = params.weights
    k_safe = config.safety_weight_scale  # a failed chunk is replanned with its collision and smoothness terms raised
    safer = params.with_weights(
        collision=w.collision * k_safe, table=w.table * k_safe, ten=w.ten * k_safe, curv=w.curv * k_safe
    )
    for k, start in enumerate(range(0, n, rc.stride)):
        stop = min(start + rc.stride, n)
        if replan:
            t_r = time.perf_counter()
            sdf = current_sdf()
            q_before, state_before = q_work, state
            state, q_work, (ed, eo) = _replan_chunk(
                rp, state, q_work, sdf, robot, params, k, start, n, config, d_star, counts
            )
            steps, T_steps = _poses_through(robot, q_work, start, stop, config)
            # the chunk is checked before it runs; one that fails is replanned with the collision, table and
            # smoothness terms raised; if it still fails, the path as it was before this chunk's replanning is
            # executed if it passes; else the robot stops where it is
            lo = max(start, 1)
            problem = _check(robot, q_work, steps, lo, stop, sdf, table_height, config)
            counts["chunks_rejected"] += bool(problem)
            for _ in range(config.safety_rounds if problem else 0):
                state, q_work, (ed, eo) = _replan_chunk(
                    rp, state, q_work, sdf, robot, safer, k, start, n, config, d_star, counts
                )
                steps, T_steps = _poses_through(robot, q_work, start, stop, config)
                if not (problem := _check(robot, q_work, steps, lo, stop, sdf, table_height, config)):
                    break
            if problem:
                steps_b, T_b = _poses_through(robot, q_before, start, stop, config)
                if not _check(robot, q_before, steps_b, lo, stop, sdf, table_height, config):
                    q_work, state, steps, T_steps, problem = q_before, state_before, steps_b, T_b, ""
                    ed, eo = (np.asarray(x) for x in rp.errors(q_work, sdf, robot, d_star))
                    counts["reverted"] += 1
            if problem and not _check(robot, q_work, steps, lo, stop, sdf, table_height, config, continuity=False):
                problem = ""  # only continuity failed: the long steps run as checked joint-space moves
                counts["joint_moves"] += 1
            timings["replan"] += time.perf_counter() - t_r
            if problem:
                stopped = f"stopped before waypoint {lo} of {n}: {problem}"
                break
            e_dist[start:stop] = ed[start:stop]
            e_orient[start:stop] = eo[start:stop]
        else:
            steps, T_steps = _poses_through(robot, q_work, start, stop, config)
        if k == 0:
            timings["start"] = time.perf_counter() - t_call
        for j, ((i, q_i), T_i) in enumerate(zip(steps, T_steps)):
            travel = float(np.linalg.norm(T_i[:3, 3] - poses[-1][:3, 3]))
            dt = step_time(q_i - executed[-1], travel, config.speed, v_lim)
            counts["slowed"] += dt > travel / config.speed + 1e-12
            t_now += dt
            executed.append(q_i)
            poses.append(T_i)
            towards.append(i)
            at_waypoint = j == len(steps) - 1 or steps[j + 1][0] != i  # the step arrives at waypoint i
            if capture_at is None:
                moved = np.linalg.norm(T_i[:3, 3] - last_T[:3, 3]) >= config.capture_spacing
                turned = _rotation_angle(last_T[:3, :3], T_i[:3, :3]) >= config.capture_angle
                take = moved or turned or (i == n - 1 and at_waypoint)
            else:
                take = at_waypoint and i in capture_set
            if take:
                t_c = time.perf_counter()
                frame = capture(q_i, t_now)
                timings["capture"] += time.perf_counter() - t_c
                t_m = time.perf_counter()
                with warnings.catch_warnings():  # counted in the messages instead of one warning per frame
                    warnings.simplefilter("ignore", UserWarning)
                    used = online_map.submit(frame)  # the map trains while the arm moves on
                if replan:  # the carved prior feeds only the replanner's SDF
                    carving.add(frame)
                if used:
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
    if stopped:
        messages.append(stopped)
        timings["start"] = timings["start"] or time.perf_counter() - t_call  # it never moved: all of it
    if counts["chunks_rejected"]:
        messages.append(
            f"{counts['chunks_rejected']} chunks failed the check before execution (replanned with the "
            f"collision and smoothness terms x{config.safety_weight_scale:g})"
        )
    if counts["reverted"]:
        messages.append(
            f"{counts['reverted']} chunks were executed as planned before their replanning (the "
            "replanned one failed its check)"
        )
    if counts["joint_moves"]:
        messages.append(
            f"{counts['joint_moves']} chunks kept a joint step over {config.max_waypoint_step} rad and ran "
            "it as a joint-space move (every pose checked for limits and clearance)"
        )
    if counts["slowed"]:
        messages.append(f"{counts['slowed']} steps slowed below {config.speed} m/s by the joint velocity limits")
    if counts["rejected"]:
        messages.append(f"{counts['rejected']} replanning windows had a non-finite step (not applied)")
    if counts["skipped"]:
        messages.append(
            f"{counts['skipped']} of {len(frames_i)} frames did not show the object and were skipped by M_c"
        )
    return Execution(
        q=np.asarray(executed),
        T_world_cam=np.asarray(poses),
        waypoint_index=np.asarray(towards, int),
        q_initial=q_path,
        frame_index=np.asarray(frames_i, int),
        frame_T_world_cam=np.asarray(frames_T).reshape(-1, 4, 4),
        frame_time=np.asarray(frames_t),
        e_dist_model=e_dist,
        e_orient_model=e_orient,
        timings=timings,
        messages=tuple(messages),
        n_chunks_rejected=int(counts["chunks_rejected"]),
        stopped=stopped,
    )
