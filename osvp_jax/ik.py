"""RelaxedIK-style inverse kinematics of the camera pose, batched and jitted (Sec. IV-C of the paper).

The objective is a weighted sum of groove-normalized error norms (Eq. 13, RelaxedIK's defaults) and
RelaxedIK's swamp loss on the joint limits:

    E(q) = w_p G(|p(q) - p*|) + w_o G(|e_o(q)|) + w_s G(|q - q_prev|) + w_lim sum_j S(q_j),

with e_o = (R(q) - R*) / sqrt(2) flattened (|e_o| = 2 sin(theta/2), theta the rotation error) or,
when the roll about the optical axis is free, e_o = z_c(q) - z*_c. It is minimized by damped
Gauss-Newton (Levenberg-Marquardt) steps in a `lax.fori_loop`: the residuals' Jacobian comes from
`jax.jacfwd` of the forward kinematics, each groove term is linearized as iteratively reweighted
least squares (weight G'(x)/x, which makes the step's gradient the exact gradient of E), the swamp
term adds its autodiff curvature, and every step is projected into the joint box (as RelaxedIK's
PANOC solver keeps its box constraints). A step is kept only if it lowers E. The swamp term biases
poses near the limits by millimetres, so the last quarter of the iterations drops it (`polish`) and
relies on the box alone.

This module is the IK core shared by the planner's reachability filter and `osvp_jax.path`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from kinematics import fk
from kinematics.model import Robot
from osvp_jax import losses, traced
from osvp_jax.numerics import safe_norm


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """Static IK settings (they set loop lengths and branches, so they are hashable)."""

    n_iters: int = 40  # LM iterations per solve
    free_roll: bool = False  # True: only the optical axis z_c is constrained, the roll is free
    polish: bool = True  # last quarter of the iterations without the swamp term (exact poses near limits)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IKWeights:
    """Weights, groove shape and success tolerances (arrays: changing them never recompiles).

    Defaults are RelaxedIK's: weights 10 (position) and 9 (orientation), groove c = 0.1, r = 10,
    p = 2 with A = -1, s = 0 (Eq. 13), swamp weight 0.1 per joint. The smoothness weight pulls toward
    the previous waypoint (0 disables it). Tolerances: 1 mm and 0.01 rad.
    """

    position: float | jax.Array = 10.0
    orientation: float | jax.Array = 9.0
    smoothness: float | jax.Array = 0.0
    limits: float | jax.Array = 0.1
    groove_c: float | jax.Array = 0.1
    groove_r: float | jax.Array = 10.0
    groove_p: float | jax.Array = 2.0
    tol_position: float | jax.Array = 1e-3  # [m]
    tol_rotation: float | jax.Array = 1e-2  # [rad]
    damping: float | jax.Array = 1e-3  # initial LM damping


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IKResult:
    """Solutions with their errors; leading axes as the targets (and seeds)."""

    q: jax.Array  # (..., n_dof) [rad], inside the joint limits
    position_error: jax.Array  # (...,) [m]
    rotation_error: jax.Array  # (...,) [rad] (axis angle only, when the roll is free)
    objective: jax.Array  # (...,) E(q)
    success: jax.Array  # (...,) bool: both errors within the tolerances


def _residual_blocks(robot: Robot, q, p_target, R_target, q_prev, free_roll: bool):
    R, p = fk.camera_transform(robot, q)
    e_p = p - p_target
    e_o = R[:, 2] - R_target[:, 2] if free_roll else (R - R_target).reshape(-1) / math.sqrt(2.0)
    return e_p, e_o, q - q_prev


def _objective_parts(robot, q, p_target, R_target, q_prev, w: IKWeights, free_roll: bool):
    blocks = _residual_blocks(robot, q, p_target, R_target, q_prev, free_roll)
    norms = jnp.stack([safe_norm(b) for b in blocks])
    weights = jnp.stack([jnp.asarray(w.position), jnp.asarray(w.orientation), jnp.asarray(w.smoothness)])
    g = losses.groove(norms, losses.GrooveParams(c=w.groove_c, r=w.groove_r, p=w.groove_p))
    lim = losses.swamp(q, robot.lower, robot.upper)
    return jnp.sum(weights * g) + w.limits * jnp.sum(lim), blocks, norms, weights


def _errors(robot, q, p_target, R_target, free_roll: bool):
    R, p = fk.camera_transform(robot, q)
    pos = jnp.linalg.norm(p - p_target)
    if free_roll:
        chord = jnp.linalg.norm(R[:, 2] - R_target[:, 2])
    else:
        chord = jnp.linalg.norm(R - R_target) / math.sqrt(2.0)
    return pos, 2.0 * jnp.arcsin(jnp.clip(0.5 * chord, 0.0, 1.0))


def _levenberg_marquardt(robot: Robot, p_target, R_target, q_prev, weights: IKWeights, config: IKConfig):
    """One target's solver as (init, step, finish): init(q_init) -> state, step(it, state) -> state
    (one damped Gauss-Newton step), finish(state) -> IKResult."""
    free_roll = config.free_roll
    c, r, pw = weights.groove_c, weights.groove_r, weights.groove_p
    dgroove = jax.vmap(jax.grad(lambda x: losses.groove(x, losses.GrooveParams(c=c, r=r, p=pw))))
    dswamp = jax.vmap(jax.grad(losses.swamp), in_axes=(0, 0, 0))
    d2swamp = jax.vmap(jax.grad(jax.grad(losses.swamp)), in_axes=(0, 0, 0))

    n_polish = config.n_iters // 4 if config.polish else 0

    def energy(q, w):
        return _objective_parts(robot, q, p_target, R_target, q_prev, w, free_roll)[0]

    def residuals(q):
        return jnp.concatenate(_residual_blocks(robot, q, p_target, R_target, q_prev, free_roll))

    sizes = (3, 3 if free_roll else 9, robot.n_dof)
    starts = np.cumsum((0,) + sizes)

    def init(q_init):
        return jnp.clip(q_init, robot.lower, robot.upper), jnp.asarray(weights.damping, q_init.dtype)

    def step(it, state):
        q, lam = state
        lam = jnp.where(it == config.n_iters - n_polish, weights.damping, lam)  # fresh start of the polish
        # the last quarter of the iterations polishes without the swamp term (the box still holds)
        w = dataclasses.replace(weights, limits=jnp.where(it < config.n_iters - n_polish, weights.limits, 0.0))
        e_cur, blocks, norms, wts = _objective_parts(robot, q, p_target, R_target, q_prev, w, free_roll)
        J = jax.jacfwd(residuals)(q)  # (m, n_dof), autodiff of the FK
        x = jnp.maximum(norms, 1e-9)
        h = wts * dgroove(x) / x  # IRLS weights G'(x)/x >= 0 for the default groove
        grad = w.limits * dswamp(q, robot.lower, robot.upper)
        H = jnp.diag(w.limits * jnp.maximum(d2swamp(q, robot.lower, robot.upper), 0.0))
        for k in range(3):
            Jk = J[starts[k] : starts[k + 1]]
            grad = grad + h[k] * Jk.T @ blocks[k]
            H = H + h[k] * Jk.T @ Jk
        A = H + lam * (jnp.diag(jnp.diag(H)) + 1e-6 * jnp.eye(robot.n_dof, dtype=q.dtype))
        dq = -jnp.linalg.solve(A, grad)
        q_new = jnp.clip(q + dq, robot.lower, robot.upper)
        e_new = energy(q_new, w)
        better = jnp.isfinite(e_new) & (e_new < e_cur)
        q = jnp.where(better, q_new, q)
        lam = jnp.where(better, jnp.maximum(lam / 3.0, 1e-7), jnp.minimum(lam * 4.0, 1e7))
        return q, lam

    def finish(state):
        q = state[0]
        e = energy(q, weights)
        pos, rot = _errors(robot, q, p_target, R_target, free_roll)
        ok = (pos <= weights.tol_position) & (rot <= weights.tol_rotation)
        return IKResult(q=q, position_error=pos, rotation_error=rot, objective=e, success=ok)

    return init, step, finish


def solve_single(robot: Robot, p_target, R_target, q_init, q_prev, weights: IKWeights, config: IKConfig) -> IKResult:
    """One IK solve (pure; batch it with vmap). p_target (3,) [m], R_target (3, 3), q_init, q_prev (n_dof,)."""
    init, step, finish = _levenberg_marquardt(robot, p_target, R_target, q_prev, weights, config)
    return finish(jax.lax.fori_loop(0, config.n_iters, step, init(q_init)))


def _solve_batched(robot, p_target, R_target, q_init, q_prev, weights, config, over_seeds: bool) -> IKResult:
    """vmap(solve_single) over the targets (B,) and, with over_seeds, over the seeds q_init (S, n_dof)
    shared by every target (leading axes (B, S)). The loop runs outside the vmap, which batches one
    step rather than the loop (the same arithmetic; vmap of a loop takes seconds to trace)."""

    def stage(k):
        def one(p, R, qp, x, it):
            parts = _levenberg_marquardt(robot, p, R, qp, weights, config)
            return parts[1](it, x) if k == 1 else parts[k](x)

        if over_seeds:
            one = jax.vmap(one, in_axes=(None, None, None, 0, None))
        return jax.vmap(one, in_axes=(0, 0, 0, None if over_seeds and k == 0 else 0, None))

    init, step, finish = (stage(k) for k in range(3))
    state = init(p_target, R_target, q_prev, q_init, 0)
    state = jax.lax.fori_loop(0, config.n_iters, lambda it, s: step(p_target, R_target, q_prev, s, it), state)
    return finish(p_target, R_target, q_prev, state, 0)


@traced.jit(static_argnames="config")
def solve(robot: Robot, p_target, R_target, q_init, q_prev, weights: IKWeights, config: IKConfig) -> IKResult:
    """Batched IK: p_target (B, 3), R_target (B, 3, 3), q_init and q_prev (B, n_dof) -> IKResult (B,)."""
    return _solve_batched(robot, p_target, R_target, q_init, q_prev, weights, config, over_seeds=False)


@traced.jit(static_argnames="config")
def solve_seeds(robot: Robot, p_target, R_target, seeds, q_prev, weights: IKWeights, config: IKConfig) -> IKResult:
    """Every target from every seed: p_target (B, 3), R_target (B, 3, 3), seeds (S, n_dof),
    q_prev (B, n_dof) -> IKResult with leading axes (B, S)."""
    return _solve_batched(robot, p_target, R_target, seeds, q_prev, weights, config, over_seeds=True)


def random_seeds(robot: Robot, key: jax.Array, n: int) -> jax.Array:
    """n IK seeds: robot.home first, then uniform in the joint limits (explicit PRNG key); (n, n_dof)."""
    if n < 1:
        raise ValueError(f"the number of IK seeds must be >= 1, got {n}")
    rand = jax.random.uniform(key, (n - 1, robot.n_dof), robot.lower.dtype, robot.lower, robot.upper)
    return jnp.concatenate([robot.home[None], rand], axis=0)


def pick_best(result: IKResult, usable: np.ndarray | None = None, q_ref=None) -> tuple[np.ndarray, np.ndarray]:
    """Per target (axis 0) the seed (axis 1) to keep: among successful (and `usable`) seeds the one
    closest to q_ref (n_dof,) or, without q_ref, the lowest objective; returns (index (B,), found (B,))."""
    ok = np.asarray(result.success)
    if usable is not None:
        ok = ok & usable
    if q_ref is None:
        score = np.asarray(result.objective, np.float64)
    else:
        score = np.linalg.norm(np.asarray(result.q) - np.asarray(q_ref), axis=-1)
    score = np.where(ok, score, np.inf)
    idx = np.argmin(score, axis=1)
    return idx, ok.any(axis=1)


__all__ = ["IKConfig", "IKResult", "IKWeights", "pick_best", "random_seeds", "solve", "solve_seeds", "solve_single"]
