"""The replanner's solver: gradient descent in function space on a sliding window (Eqs. 11, 12).

As in optax, a solver is a pair of pure functions around an explicit NamedTuple state:

    replanner = make_replanner(ReplanConfig())          # static: window size, terms, flags
    state = replanner.init(q_path, sdf, robot, params)  # checks the input, (N, 7) or (B, N, 7)
    state, info = replanner.step(state, sdf, robot, params)   # one compiled call: one window step
    state = replanner.run(state, sdf, robot, params, n_steps) # many steps in one compiled loop

One step: cut the window at `state.start` out of the path (lax.dynamic_slice, static size w), take the
gradient of the total energy (Eq. 7) with respect to the window's waypoints by autodiff; where
|e_dist| < eps_pos, replace the orientation part of the gradient by its projection onto the nullspace
of J_p (Eq. 12, N = I - J_p^+ J_p from kinematics.jacobians on autodiff J_p); feed the gradient,
embedded in the whole path, to an optax transformation (default: gradient descent, lr = 0.001,
Eq. 11: q <- q - eta dE/dq); apply the update on the window only, clip to the joint limits and,
with a `joint_step_bound`, project the window onto steps within it between consecutive waypoints.
A step whose energy, gradient or result is not finite is not applied (the path keeps its last
finite values) and is counted in `state.n_rejected`. The window then moves on: `iters_per_window`
steps at a position, positions `stride` apart swept forward along the path, then again from its start.
`step_batched`/`run_batched` are the same calls `vmap`ped over B trajectories (one compilation).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from kinematics import check_q, fk, jacobians
from kinematics.model import Robot
from osvp_jax import traced
from osvp_jax.defaults import D_STAR
from osvp_jax.replan import window as win_ops
from osvp_jax.replan.analytic_sdf import as_sdf
from osvp_jax.replan.energies import (
    Context,
    EnergyConfig,
    ReplanParams,
    camera_errors,
    camera_frames,
    orientation,
    prepare,
    total_energy,
)


@dataclasses.dataclass(frozen=True)
class ReplanConfig:
    """Static settings (hashable; changing one recompiles). window: w waypoints optimized per step
    (the paper's 20); stride: waypoints the window moves between positions; iters_per_window: steps
    at one position; nullspace: Eq. (12) on/off; fix_endpoints: keep the path's first and last
    waypoint (the view poses) fixed; joint_step_bound [rad]: after each step, the window's waypoints
    are moved so that no joint steps further between consecutive waypoints (`window.bound_steps`),
    None: unbounded (the paper); energy: which terms and how many collision spheres are queried
    exactly per waypoint."""

    window: int = 20
    stride: int = 10
    iters_per_window: int = 50
    nullspace: bool = True
    fix_endpoints: bool = False
    joint_step_bound: float | None = None
    energy: EnergyConfig = EnergyConfig()

    def __post_init__(self):
        for name in ("window", "stride", "iters_per_window"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ReplanConfig.{name} must be a positive int, got {value!r}")
        b = self.joint_step_bound
        if b is not None and not (isinstance(b, (int, float)) and b > 0):
            raise ValueError(f"ReplanConfig.joint_step_bound must be None or > 0 rad, got {b!r}")
        k = self.energy.sphere_queries
        if k is not None and (not isinstance(k, int) or k < 1):
            raise ValueError(f"EnergyConfig.sphere_queries must be None or a positive int, got {k!r}")


class ReplanState(NamedTuple):
    """q: (N, n_dof) the path [rad]; opt_state: the optax state; iteration: steps taken; start: the
    window start of the next step; n_rejected: steps not applied because something was not finite."""

    q: jax.Array
    opt_state: Any
    iteration: jax.Array
    start: jax.Array
    n_rejected: jax.Array


class StepInfo(NamedTuple):
    """energy: total energy of the window before the step; parts: {term: unweighted value}; start: the
    window's start; n_nullspace: waypoints whose orientation was refined in the nullspace (Eq. 12);
    finite: whether the step was applied."""

    energy: jax.Array
    parts: dict
    start: jax.Array
    n_nullspace: jax.Array
    finite: jax.Array


def clip_per_waypoint(max_norm) -> optax.GradientTransformation:
    """Scale each waypoint's gradient (the rows of an (..., N, n_dof) update) to a norm of at most
    max_norm, independently: unlike optax.clip_by_global_norm, a long window is not slowed down by its
    length, and one steep waypoint does not hold back the others."""

    def update_fn(updates, state, params=None):
        del params

        def clip(g):
            norm = jnp.linalg.norm(g, axis=-1, keepdims=True)
            return g * jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-30))

        return jax.tree.map(clip, updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update_fn)


def gradient_descent(learning_rate: float = 1e-3, max_norm: float | None = None) -> optax.GradientTransformation:
    """Eq. (11), q <- q - eta dE/dq, as optax.sgd with eta kept in the state (inject_hyperparams), so a
    new eta (`init(..., learning_rate=...)`) does not recompile. max_norm [rad / eta]: clip each
    waypoint's gradient first (`clip_per_waypoint`), so that one step moves a waypoint by at most
    eta * max_norm even where a penalty is steep (a robot sphere deep below the table)."""
    if max_norm is None:
        tx = optax.inject_hyperparams(optax.sgd)(learning_rate=learning_rate)
    else:

        def clipped_sgd(learning_rate, max_norm):
            return optax.chain(clip_per_waypoint(max_norm), optax.sgd(learning_rate))

        tx = optax.inject_hyperparams(clipped_sgd)(learning_rate=learning_rate, max_norm=max_norm)
    # eta and max_norm live in the state, so the program depends only on whether it clips
    return traced.named(tx, f"osvp_jax.replan.gradient_descent(clipped={max_norm is not None})")


DEFAULT_OPTIMIZER = gradient_descent()


def window_gradient(q_path, start, sdf, robot: Robot, params: ReplanParams, config: ReplanConfig):
    """The descent direction of one window step, before the optimizer: dE/dq on the window (w, n)
    with the orientation part projected onto the nullspace of J_p where |e_dist| < eps_pos (Eq. 12).
    Returns (g (w, n), total energy, parts, nullspace mask (w,))."""
    ecfg = config.energy
    w = config.window
    win = win_ops.extract(q_path, start, w)
    ctx = Context(sdf, robot, params, ecfg)

    def energies(q_inner):
        window = prepare(win_ops.with_inner(win, q_inner), ctx)
        total, parts = total_energy(window, ctx)
        orient = params.weights.orient * parts["orient"] if "orient" in parts else jnp.zeros_like(total)
        return jnp.stack([total, orient]), (parts, window.kin.phi_cam - params.d_star)

    q_in = win.inner
    use_ns = config.nullspace and "orient" in ecfg.terms
    if use_ns and not ecfg.normal_gradient:
        # The normal is held fixed, so the orientation energy depends on q only through the camera
        # axis z_c(q): its gradient is one pullback through the camera's forward kinematics, with the
        # window's normals as constants, instead of a second pullback through the whole energy (the
        # SDF queries and every collision sphere).
        def energy_and_kin(q_inner):
            window = prepare(win_ops.with_inner(win, q_inner), ctx)
            total, parts = total_energy(window, ctx)
            return total, (parts, window.kin)

        total, pullback, (parts, kin) = jax.vjp(energy_and_kin, q_in, has_aux=True)
        (g_total,) = pullback(jnp.ones_like(total))

        def orient_energy(q_inner):
            p_cam, z_cam = camera_frames(robot, q_inner)
            window = win_ops.with_inner(win, q_inner)._replace(kin=kin._replace(p_cam=p_cam, z_cam=z_cam))
            return params.weights.orient * orientation(window, ctx)

        g_orient = jax.grad(orient_energy)(q_in)
        J_p = jax.vmap(jacobians.position_jacobian, (None, 0))(robot, q_in)
        N = jax.vmap(jacobians.nullspace_projector, (0, None))(J_p, params.damping)
        in_ns = jnp.abs(kin.phi_cam - params.d_star) < params.eps_pos
        projected = jnp.einsum("wij,wj->wi", N, g_orient)
        g = g_total + jnp.where(in_ns[:, None], projected - g_orient, 0.0)
        return g, total, parts, in_ns
    values, pullback, (parts, e_dist) = jax.vjp(energies, q_in, has_aux=True)
    if use_ns:
        (grads,) = jax.vmap(pullback)(jnp.eye(2, dtype=values.dtype))
        g_total, g_orient = grads[0], grads[1]
        J_p = jax.vmap(jacobians.position_jacobian, (None, 0))(robot, q_in)
        N = jax.vmap(jacobians.nullspace_projector, (0, None))(J_p, params.damping)
        in_ns = jnp.abs(e_dist) < params.eps_pos
        projected = jnp.einsum("wij,wj->wi", N, g_orient)
        g = g_total + jnp.where(in_ns[:, None], projected - g_orient, 0.0)
    else:
        (g,) = pullback(jnp.array([1.0, 0.0], values.dtype))
        in_ns = jnp.zeros((w,), bool)
    return g, values[0], parts, in_ns


def _make_step(config: ReplanConfig, optimizer: optax.GradientTransformation):
    w = config.window

    def step(state: ReplanState, sdf, robot: Robot, params: ReplanParams):
        q = state.q
        n_wp = q.shape[0]
        # a start outside [0, N - w] (set by a caller) is clamped as lax.dynamic_slice clamps the window,
        # so that the frozen and fix_endpoints masks (and StepInfo.start) name the waypoints it optimizes
        start = jnp.clip(state.start, 0, n_wp - w).astype(jnp.int32)
        g, energy, parts, in_ns = window_gradient(q, start, sdf, robot, params, config)
        index = start + jnp.arange(w)
        # waypoints flagged in params.frozen (default: none) are not moved
        active = ~jnp.take(jnp.asarray(params.frozen, bool), index, mode="fill", fill_value=False)
        if config.fix_endpoints:
            active = active & (index != 0) & (index != n_wp - 1)
        finite = jnp.isfinite(energy) & jnp.all(jnp.isfinite(g))
        g = jnp.where(finite & active[:, None], g, 0.0)
        updates, opt_new = optimizer.update(win_ops.embed(g, start, n_wp), state.opt_state, q)
        mask = win_ops.embed(active.astype(q.dtype), start, n_wp)
        q_new = jnp.clip(q + updates * mask[:, None], robot.lower, robot.upper)
        if config.joint_step_bound is not None:
            q_new = win_ops.bound_steps(q_new, start, w, active, config.joint_step_bound)
        finite = finite & jnp.all(jnp.isfinite(q_new))

        def keep(new, old):
            return jnp.where(finite, new, old)

        iteration = state.iteration + 1
        new_state = ReplanState(
            q=keep(q_new, q),
            opt_state=jax.tree.map(keep, opt_new, state.opt_state),
            iteration=iteration,
            start=win_ops.window_start(iteration, n_wp, w, config.stride, config.iters_per_window),
            n_rejected=state.n_rejected + (~finite).astype(jnp.int32),
        )
        info = StepInfo(energy, parts, start, jnp.sum(in_ns & active).astype(jnp.int32), finite)
        return new_state, info

    return step


def path_errors(q_path, sdf, robot: Robot, d_star=D_STAR):
    """e_dist (N,) [m] and e_orient (N,) of Eqs. (3) and (5) at every waypoint of q_path (N, n_dof)."""
    ctx = Context(sdf, robot, ReplanParams(d_star=d_star), EnergyConfig())
    e_dist, e_orient, _, _ = camera_errors(ctx, q_path)
    return e_dist, e_orient


path_errors_jit = traced.jit(path_errors)


class Replanner(NamedTuple):
    """A configured solver: `init`, `step`, `step_batched`, `run`, `run_batched` (see module doc);
    `errors(q_path, sdf, robot, d_star)` -> (e_dist, e_orient) per waypoint."""

    config: ReplanConfig
    optimizer: optax.GradientTransformation
    init: Callable
    step: Callable
    step_batched: Callable
    run: Callable
    run_batched: Callable
    errors: Callable


def _check_path(q_path, robot: Robot, config: ReplanConfig) -> np.ndarray:
    try:
        q = np.asarray(q_path, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"q_path must be an array of joint angles [rad], got {type(q_path).__name__}") from err
    if q.ndim not in (2, 3) or q.shape[-1] != robot.n_dof:
        raise ValueError(f"q_path must have shape (N, {robot.n_dof}) or (B, N, {robot.n_dof}), got {q.shape}")
    if q.shape[-2] < config.window:
        raise ValueError(
            f"the window ({config.window} waypoints) is longer than the path (q_path has {q.shape[-2]} "
            "waypoints); use a shorter ReplanConfig.window or a denser path"
        )
    check_q(robot, q, name="q_path")  # finite
    lo, hi = np.asarray(robot.lower, np.float64), np.asarray(robot.upper, np.float64)
    out = (q < lo - 1e-6) | (q > hi + 1e-6)
    if out.any():
        where = tuple(int(i) for i in np.argwhere(out)[0])
        j = where[-1]
        raise ValueError(
            f"q_path{list(where)} = {q[where]:.4f} rad is outside joint {j}'s limits [{lo[j]:.4f}, {hi[j]:.4f}]"
        )
    return np.clip(q, lo, hi)


CHECK_CHUNK = 65536  # points per SDF call of check_sdf: bounds its memory (a big network's activations)


def check_sdf(sdf, q_path, robot: Robot) -> None:
    """ValueError if phi does not map (N, 3) -> (N,) or is not finite at the path's camera positions
    and collision spheres (the points the replanner will query). The points are queried in chunks of
    `CHECK_CHUNK`, so that a batch of many paths does not need the network's activations for all of
    them at once."""
    q = jnp.asarray(q_path, robot.lower.dtype).reshape(-1, robot.n_dof)
    p = jax.vmap(fk.camera_position, (None, 0))(robot, q)
    c = jax.vmap(fk.sphere_centers, (None, 0))(robot, q).reshape(-1, 3)
    for name, x in (("camera positions", p), ("collision sphere centres", c)):
        parts = []
        for lo in range(0, x.shape[0], CHECK_CHUNK):
            xc = x[lo : lo + CHECK_CHUNK]
            try:
                phi = np.asarray(sdf(xc))
            except Exception as err:  # any failure of a user function, reported with context
                raise ValueError(f"sdf failed on {xc.shape[0]} points of shape (N, 3) ({name}): {err}") from err
            if phi.shape != (xc.shape[0],):
                raise ValueError(f"sdf must map points (N, 3) to values (N,); got {phi.shape} for {xc.shape} ({name})")
            parts.append(phi)
        phi = np.concatenate(parts)
        bad = ~np.isfinite(phi)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"sdf returned {phi[i]} at {np.asarray(x[i]).round(4).tolist()} ({name} of q_path)")


def make_replanner(config: ReplanConfig = ReplanConfig(), optimizer: optax.GradientTransformation | None = None):
    """Build the solver for a static `config` and an optax `optimizer` (default: gradient descent with
    lr 0.001, Eq. 11). Every call of the returned functions with new weights, params, SDF parameters,
    learning rate or paths of the same shape reuses one compilation."""
    if not isinstance(config, ReplanConfig):
        raise ValueError(f"config must be a ReplanConfig, got {type(config).__name__}")
    optimizer = DEFAULT_OPTIMIZER if optimizer is None else optimizer
    single = _make_step(config, optimizer)
    batched = jax.vmap(single, in_axes=(0, None, None, None))
    step_jit = jax.jit(single)
    step_batched_jit = jax.jit(batched)

    def loop(step_fn, kind: str):
        def run(state, sdf, robot, params, n_steps):
            return jax.lax.fori_loop(0, n_steps, lambda _, s: step_fn(s, sdf, robot, params)[0], state)

        return traced.jit(run, key=(kind, config, optimizer))

    run_jit, run_batched_jit = loop(single, "single"), loop(batched, "batched")

    def init(q_path, sdf, robot: Robot, params: ReplanParams = ReplanParams(), learning_rate=None) -> ReplanState:
        """Check q_path ((N, n) or (B, N, n) [rad], finite, within limits, N >= window) and the SDF, and
        start the solver there. `learning_rate` sets eta of an inject_hyperparams optimizer."""
        sdf = as_sdf(sdf)
        if config.energy.sphere_queries is not None and not float(params.bound_radius) < 100.0:
            raise ValueError(
                "EnergyConfig.sphere_queries prices far collision spheres at a lower bound on phi; set "
                "ReplanParams.bound_center and bound_radius [m] to a ball around the object (got "
                f"bound_radius={float(params.bound_radius)}), or use sphere_queries=None"
            )
        q = _check_path(q_path, robot, config)
        check_sdf(sdf, q, robot)
        q = jnp.asarray(q, robot.lower.dtype)
        batch = q.shape[:-2]
        opt_init = optimizer.init
        for _ in batch:
            opt_init = jax.vmap(opt_init)
        opt_state = opt_init(q)
        if learning_rate is not None:
            if not hasattr(opt_state, "hyperparams") or "learning_rate" not in opt_state.hyperparams:
                raise ValueError("learning_rate= needs an optax.inject_hyperparams optimizer with a learning_rate")
            hyper = dict(opt_state.hyperparams)
            hyper["learning_rate"] = jnp.broadcast_to(jnp.asarray(learning_rate, q.dtype), hyper["learning_rate"].shape)
            opt_state = opt_state._replace(hyperparams=hyper)
        zeros = jnp.zeros(batch, jnp.int32)
        return ReplanState(q=q, opt_state=opt_state, iteration=zeros, start=zeros, n_rejected=zeros)

    def step(state, sdf, robot, params=ReplanParams()):
        """One window step (single path): (state, StepInfo)."""
        return step_jit(state, as_sdf(sdf), robot, params)

    def step_batched(state, sdf, robot, params=ReplanParams()):
        """One window step on each of B paths at once (state batched on its leading axis)."""
        return step_batched_jit(state, as_sdf(sdf), robot, params)

    def _checked_run(fn, state, sdf, robot, params, n_steps):
        before = np.asarray(state.n_rejected)
        out = fn(state, as_sdf(sdf), robot, params, jnp.asarray(n_steps, jnp.int32))
        rejected = np.asarray(out.n_rejected) - before
        if rejected.any():
            raise ValueError(
                f"{int(rejected.sum())} replanning steps had a non-finite energy or gradient and were not "
                "applied: the SDF returned NaN or inf near the path (its value or gradient at a camera "
                "position or collision sphere), or a weight/param is not finite; the path was left at its "
                "last finite values"
            )
        return out

    def run(state, sdf, robot, params=ReplanParams(), n_steps: int = 1):
        """n_steps window steps in one compiled loop (n_steps is traced: no recompile per count)."""
        return _checked_run(run_jit, state, sdf, robot, params, n_steps)

    def run_batched(state, sdf, robot, params=ReplanParams(), n_steps: int = 1):
        """`run` on B paths at once."""
        return _checked_run(run_batched_jit, state, sdf, robot, params, n_steps)

    step.jitted, step_batched.jitted = step_jit, step_batched_jit  # exposed for compile-count checks
    run.jitted, run_batched.jitted = run_jit, run_batched_jit

    def errors(q_path, sdf, robot, d_star=D_STAR):
        return path_errors_jit(jnp.asarray(q_path, robot.lower.dtype), as_sdf(sdf), robot, d_star)

    return Replanner(config, optimizer, init, step, step_batched, run, run_batched, errors)
