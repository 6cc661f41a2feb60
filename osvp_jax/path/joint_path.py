"""The joint-space initial path q(t) by RelaxedIK-style IK along the dense poses (Sec. IV-C).

Each pose is solved from the previous waypoint's solution (warm start) with a smoothness groove
toward it, in one jitted `lax.scan` over the (padded) path. Waypoints that miss the tolerances or
jump by more than `max_joint_step` are re-solved from many seeds at once (vmap: random
configurations, the previous and next waypoints, the views' own IK solutions), keeping the solution
closest to the previous waypoint. What still fails is reported in `success` and `message`; it is never
silently kept as a success.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from kinematics import check_q
from kinematics.model import Robot
from osvp_jax import ik as ik_core
from osvp_jax import traced
from osvp_jax.path.interpolate import PosePath, padded_size


@dataclasses.dataclass(frozen=True)
class JointPathConfig:
    """Static settings of the path IK."""

    # the roll about the optical axis is free (a view fixes position and axis: 5 constraints on 7 joints)
    ik: ik_core.IKConfig = ik_core.IKConfig(n_iters=20, free_roll=True)  # per warm-started waypoint
    retry_ik: ik_core.IKConfig = ik_core.IKConfig(n_iters=40, free_roll=True)  # for the multi-seed retries
    n_retry_seeds: int = 24
    branch_choice: bool = True  # pick each waypoint's IK branch by dynamic programming (see select_branches)
    n_branch_seeds: int = 16  # random seeds per waypoint for the branch choice (plus the views' solutions)
    max_joint_step: float = 0.3  # [rad] largest |q_i - q_{i-1}| accepted between waypoints
    excursion_weight: float = 0.0  # [1/m] branch-choice cost per metre a bridged step's camera leaves its chord
    seed: int = 0

    def __post_init__(self):
        if not self.excursion_weight >= 0:
            raise ValueError(f"JointPathConfig.excursion_weight must be >= 0 [1/m], got {self.excursion_weight}")


@dataclasses.dataclass(frozen=True, eq=False)
class JointPath:
    """q (K, 7) [rad] with per-waypoint errors and success; ok when every waypoint succeeded."""

    q: np.ndarray
    position_error: np.ndarray  # (K,) [m]
    rotation_error: np.ndarray  # (K,) [rad]
    success: np.ndarray  # (K,) bool: within tolerances and no jump beyond max_joint_step
    largest_step: float  # [rad] the largest |q_i - q_{i-1}| in any joint along q
    message: str

    @property
    def ok(self) -> bool:
        return bool(self.success.all())


@traced.jit(static_argnames="config")
def _scan_path(robot, p, R, mask, q_start, weights, config: ik_core.IKConfig):
    def body(q_prev, xs):
        p_i, R_i, m_i = xs
        res = ik_core.solve_single(robot, p_i, R_i, q_prev, q_prev, weights, config)
        q_next = jnp.where(m_i, res.q, q_prev)
        return q_next, res

    _, out = jax.lax.scan(body, q_start, (p, R, mask))
    return out


def solve_joint_path(
    robot: Robot,
    path: PosePath,
    q_start,
    config: JointPathConfig = JointPathConfig(),
    weights: ik_core.IKWeights | None = None,
    q_hints=None,
    q_views=None,
    bridge_step: float = 0.1,
) -> JointPath:
    """IK along the dense poses from q_start (7,) [rad]; q_hints (H, 7) are extra retry seeds; q_views
    (n_views, 7) the views' chosen IK solutions (at path.view_index): each pose is also solved from
    the joint-space interpolation between its segment's two, a seed in the branch the order chose.
    bridge_step [rad]: steps larger than this will be bridged (`bridge_jumps`); the branch choice
    prices their camera excursion with `config.excursion_weight`."""
    weights = weights if weights is not None else ik_core.IKWeights(smoothness=0.01)
    dtype = robot.lower.dtype
    K = len(path)
    m = padded_size(K)

    def pad(x):
        return np.concatenate([x, np.repeat(x[-1:], m - K, axis=0)])

    mask = np.arange(m) < K
    check_q(robot, q_start, name="q_start", single=True)  # shape (7,), finite
    q_start = np.asarray(q_start, np.float64)
    p = jnp.asarray(pad(path.p_world), dtype)
    R = jnp.asarray(pad(path.R_world_cam), dtype)
    out = _scan_path(robot, p, R, mask, jnp.asarray(q_start, dtype), weights, config.ik)
    q = np.array(out.q, np.float64)[:K]
    pos = np.array(out.position_error, np.float64)[:K]
    rot = np.array(out.rotation_error, np.float64)[:K]
    good = np.array(out.success)[:K]

    def jumps(q):
        prev = np.concatenate([q_start[None], q[:-1]])
        return np.abs(q - prev).max(axis=1)

    # retries: every bad waypoint from the same seeds in one batched call (random configurations and
    # the views' own solutions), then, in path order, the success nearest to the previous waypoint
    # (within max_joint_step when one is); two rounds, since a fixed waypoint can leave its successor
    # with a jump. No smoothness pull here: a far previous waypoint would bias the pose.
    retry_weights = dataclasses.replace(weights, smoothness=0.0)
    base = np.asarray(ik_core.random_seeds(robot, jax.random.key(config.seed), config.n_retry_seeds), np.float64)
    hints = padded_hints(q_hints, robot.n_dof)
    seeds = np.concatenate([hints, base])
    for _ in range(2):
        bad = np.flatnonzero(~good | (jumps(q) > config.max_joint_step))
        if len(bad) == 0:
            break
        nb = max(8, 1 << (len(bad) - 1).bit_length())
        rows = np.concatenate([bad, np.repeat(bad[-1:], nb - len(bad))])
        # per bad waypoint: its neighbours' current solutions, then the shared seeds; flattened
        own = np.stack([np.concatenate([[q_start], q])[rows], q[np.minimum(rows + 1, K - 1)]], axis=1)
        S = own.shape[1] + len(seeds)
        init = np.concatenate([own, np.broadcast_to(seeds, (nb,) + seeds.shape)], axis=1).reshape(-1, robot.n_dof)
        flat = ik_core.solve(
            robot,
            jnp.asarray(np.repeat(path.p_world[rows], S, axis=0), dtype),
            jnp.asarray(np.repeat(path.R_world_cam[rows], S, axis=0), dtype),
            jnp.asarray(init, dtype),
            jnp.asarray(init, dtype),
            retry_weights,
            config.retry_ik,
        )
        res = jax.tree.map(lambda x: np.asarray(x).reshape((nb, S) + x.shape[1:]), flat)
        rq = np.asarray(res.q, np.float64)
        rok = np.asarray(res.success)
        for r, i in enumerate(bad):  # in path order, so each choice sees the fixed previous waypoint
            prev = q_start if i == 0 else q[i - 1]
            cand_q = np.concatenate([rq[r][rok[r]], q[i][None]]) if good[i] else rq[r][rok[r]]
            if len(cand_q) == 0:
                continue
            step_i = np.abs(cand_q - prev).max(axis=1)
            j = int(np.argmin(step_i))
            if good[i] and j == len(cand_q) - 1:
                continue  # the scan's own solution is still the nearest
            k = int(np.flatnonzero(rok[r])[j])
            q[i], pos[i], rot[i], good[i] = (
                rq[r, k],
                float(res.position_error[r, k]),
                float(res.rotation_error[r, k]),
                True,
            )
    if config.branch_choice:
        own = None if q_views is None else view_interpolated_seeds(path, q_views)
        q, pos, rot, good = select_branches(
            robot, path, q_start, q, pos, rot, good, hints, config, retry_weights, own, bridge_step
        )
    step = jumps(q)
    success = good & (step <= config.max_joint_step)
    n_fail = int((~success).sum())
    msg = (
        "all waypoints solved"
        if n_fail == 0
        else (
            f"{n_fail} of {K} waypoints failed (IK beyond {float(weights.tol_position) * 1e3:.1f} mm / "
            f"{float(weights.tol_rotation):.3f} rad or a joint step > {config.max_joint_step} rad): first at "
            f"index {int(np.flatnonzero(~success)[0])}"
        )
    )
    return JointPath(
        q=q, position_error=pos, rotation_error=rot, success=success, largest_step=float(step.max()), message=msg
    )


def view_interpolated_seeds(path: PosePath, q_views) -> np.ndarray:
    """Per pose, (1 - t) q_a + t q_b with q_a, q_b the solutions of its segment's views; (K, 7)."""
    q_views = np.asarray(q_views, np.float64)
    if len(q_views) != len(path.view_index):
        raise ValueError(f"q_views must have one row per view ({len(path.view_index)}), got {q_views.shape}")
    seg = np.minimum(path.segment, len(q_views) - 2) if len(q_views) > 1 else np.zeros(len(path), int)
    b = np.minimum(seg + 1, len(q_views) - 1)
    t = path.t[:, None]
    return (1.0 - t) * q_views[seg] + t * q_views[b]


def padded_hints(q_hints, n_dof: int) -> np.ndarray:
    """q_hints (H, n_dof) [rad] with copies of the last up to a multiple of 8 rows (plans of 5-8 views
    share compilations); (0, n_dof) for None."""
    if q_hints is None:
        return np.zeros((0, n_dof))
    hints = np.asarray(q_hints, np.float64).reshape(-1, n_dof)
    return np.concatenate([hints, np.repeat(hints[-1:], -len(hints) % 8, axis=0)]) if len(hints) else hints


def branch_seeds(robot: Robot, hints: np.ndarray, config: JointPathConfig) -> np.ndarray:
    """The branch choice's IK seeds: `padded_hints` rows, then `config.n_branch_seeds` random
    configurations (their own key); (H + n_branch_seeds, n_dof) [rad]."""
    rand = np.asarray(ik_core.random_seeds(robot, jax.random.key(config.seed + 1), config.n_branch_seeds), np.float64)
    return np.concatenate([hints, rand])


def select_branches(
    robot, path, q_start, q, pos, rot, good, hints, config: JointPathConfig, weights, own=None, bridge_step=0.1
):
    """Re-choose every waypoint's IK solution among several branches so that the whole path jumps least.

    Each pose is solved from the views' own solutions and `n_branch_seeds` random seeds at once
    (batched); the scan's solution is kept as one more candidate, so the result is never worse.
    Dynamic programming (Viterbi) then picks one candidate per waypoint minimizing
    sum_i ||q_i - q_{i-1}||^2 + 100 [max_j |q_ij - q_{i-1,j}| > max_joint_step] + 50 e_pos,i + 5 e_rot,i
      + w_exc [max_j |q_ij - q_{i-1,j}| > bridge_step] x_i
    ([m], [rad]) from q_start: a branch that runs into a joint limit later is avoided early, and a pose
    missed by a few millimetres is preferred to a reconfiguration (a jump the robot would make by a
    large detour). x_i [m] is how far the camera leaves the straight line between its two positions
    while the arm moves linearly in joint space from q_{i-1} to q_i (`chord_excursion`): a branch
    switch that would swing the camera away from the views is made where the arm can make it close
    by (w_exc = config.excursion_weight; 0 leaves it out). own (K, 7): one more seed per pose (its
    own, e.g. `view_interpolated_seeds`)."""
    K = len(q)
    dtype = robot.lower.dtype
    seeds = branch_seeds(robot, hints, config)
    m = padded_size(K)

    def padk(x):
        return np.concatenate([x, np.repeat(x[-1:], m - K, axis=0)])

    res = ik_core.solve_seeds(
        robot,
        jnp.asarray(padk(path.p_world), dtype),
        jnp.asarray(padk(path.R_world_cam), dtype),
        jnp.asarray(seeds, dtype),
        jnp.zeros((m, robot.n_dof), dtype),
        weights,
        config.retry_ik,
    )
    cq = np.concatenate([q[:, None], np.asarray(res.q, np.float64)[:K]], axis=1)  # (K, C, n)
    cok = np.concatenate([good[:, None], np.asarray(res.success)[:K]], axis=1)
    cpos = np.concatenate([pos[:, None], np.asarray(res.position_error, np.float64)[:K]], axis=1)
    crot = np.concatenate([rot[:, None], np.asarray(res.rotation_error, np.float64)[:K]], axis=1)
    if own is not None:
        p_pad, R_pad = jnp.asarray(padk(path.p_world), dtype), jnp.asarray(padk(path.R_world_cam), dtype)
        r1 = ik_core.solve(
            robot,
            p_pad,
            R_pad,
            jnp.asarray(padk(own), dtype),
            jnp.zeros((m, robot.n_dof), dtype),
            weights,
            config.retry_ik,
        )
        cq = np.concatenate([cq, np.asarray(r1.q, np.float64)[:K, None]], axis=1)
        cok = np.concatenate([cok, np.asarray(r1.success)[:K, None]], axis=1)
        cpos = np.concatenate([cpos, np.asarray(r1.position_error, np.float64)[:K, None]], axis=1)
        crot = np.concatenate([crot, np.asarray(r1.rotation_error, np.float64)[:K, None]], axis=1)

    unary = np.where(cok, 0.0, 50.0 * cpos + 5.0 * crot)
    pick = cheapest_branches(cq, unary, q_start, config)
    r = np.arange(K)
    # the excursions only add to bridged steps: a path without one is also the cheapest with them
    if config.excursion_weight > 0 and count_jumps(cq[r, pick], bridge_step) > 0:
        excursion = np.asarray(chord_excursion(robot, jnp.asarray(padk(cq), dtype)), np.float64)[: K - 1]
        pick = cheapest_branches(cq, unary, q_start, config, excursion, bridge_step)
    return cq[r, pick], cpos[r, pick], crot[r, pick], cok[r, pick]


def cheapest_branches(cq, unary, q_start, config: JointPathConfig, excursion=None, bridge_step=0.1) -> np.ndarray:
    """The Viterbi of `select_branches`: cq (K, C, n) [rad] candidates, unary (K, C) their costs,
    excursion (K - 1, C, C) [m] (`chord_excursion`; None: not priced) -> (K,) the chosen candidate
    of each waypoint, minimizing the sum of unary and step costs from q_start (n,)."""
    K, C = unary.shape

    def step_cost(i):  # from waypoint i - 1 (rows) to i (columns); i = 0 starts from q_start
        a = np.asarray(q_start)[None] if i == 0 else cq[i - 1]
        d = cq[i][None] - a[:, None]
        jump = np.abs(d).max(-1)
        cost = np.sum(d * d, -1) + 100.0 * (jump > config.max_joint_step)
        if excursion is not None and i > 0:
            cost = cost + config.excursion_weight * (jump > bridge_step) * excursion[i - 1]
        return cost

    cost = step_cost(0)[0] + unary[0]
    back = np.zeros((K, C), int)
    for i in range(1, K):
        total = cost[:, None] + step_cost(i)
        back[i] = np.argmin(total, axis=0)
        cost = total[back[i], np.arange(C)] + unary[i]
    pick = np.zeros(K, int)
    pick[-1] = int(np.argmin(cost))
    for i in range(K - 1, 0, -1):
        pick[i - 1] = back[i, pick[i]]
    return pick


_CHORD_T = (0.25, 0.5, 0.75)  # where along a step the camera's distance from its chord is taken


@jax.jit
def chord_excursion(robot: Robot, cq) -> jax.Array:
    """cq (K, C, n) [rad]: C candidate configurations per waypoint -> (K - 1, C, C) [m]: for the
    linear joint motion q(t) = (1 - t) a + t b from candidate a of waypoint i to candidate b of
    waypoint i + 1, the largest distance ||p(q(t)) - ((1 - t) p(a) + t p(b))|| of the camera from
    uniform motion along its chord, over t in _CHORD_T."""
    t = jnp.asarray(_CHORD_T, cq.dtype)[:, None]

    def one(ab):
        a, b = ab  # (C, n), (C, n)
        pa, pb = robot.camera_pose(a)[:, :3, 3], robot.camera_pose(b)[:, :3, 3]
        p = robot.camera_pose(a[:, None, None] + t * (b[None, :, None] - a[:, None, None]))[..., :3, 3]
        chord = pa[:, None, None] + t * (pb[None, :, None] - pa[:, None, None])
        return jnp.linalg.norm(p - chord, axis=-1).max(-1)

    return jax.lax.map(one, (cq[:-1], cq[1:]))


def false_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each maximal run of False in a (K,) bool array, in order."""
    edges = np.flatnonzero(np.diff(np.concatenate([[1], np.asarray(mask, bool).astype(np.int8), [1]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def count_jumps(q: np.ndarray, max_step: float) -> int:
    """Steps of q (K, n) [rad] larger than max_step in some joint: reconfigurations the path must bridge."""
    q = np.asarray(q, np.float64)
    return int((np.abs(np.diff(q, axis=0)).max(axis=1) > max_step).sum()) if len(q) > 1 else 0


def bridge_jumps(q: np.ndarray, max_step: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Insert configurations interpolated linearly in joint space wherever consecutive waypoints of
    q (K, n) [rad] differ by more than max_step in some joint, so that the robot's motion through a
    reconfiguration (an IK branch switch) is part of the path. Returns (q_bridged (K', n), original
    (K',) bool: True at the waypoints of q)."""
    q = np.asarray(q, np.float64)
    if q.ndim != 2 or len(q) == 0:
        raise ValueError(f"q must have shape (K, n_dof) with K >= 1, got {q.shape}")
    if not max_step > 0:
        raise ValueError(f"max_step must be > 0 rad, got {max_step}")
    out, orig = [q[:1]], [True]
    for a, b in zip(q[:-1], q[1:]):
        n = int(np.ceil(np.abs(b - a).max() / max_step))
        if n > 1:
            t = np.arange(1, n)[:, None] / n
            out.append(a + t * (b - a))
            orig += [False] * (n - 1)
        out.append(b[None])
        orig.append(True)
    return np.concatenate(out), np.asarray(orig)


__all__ = [
    "JointPath",
    "JointPathConfig",
    "branch_seeds",
    "bridge_jumps",
    "cheapest_branches",
    "chord_excursion",
    "count_jumps",
    "false_runs",
    "padded_hints",
    "solve_joint_path",
    "view_interpolated_seeds",
]
