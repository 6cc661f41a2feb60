"""Energy terms of the replanner (Sec. IV-D, Eqs. 7-10, 13) and their weighted composition.

Each term is a pure function `term(window, ctx) -> scalar` of one trajectory window and a context. A
term is written per waypoint (or per finite-difference stencil) and then reduced by a sum over the
waypoints (the integral over t with unit waypoint spacing). Batching is `vmap` at the call site.

The window is the w optimized waypoints plus two fixed neighbours on each side (`Window.q`, (w+4, n)),
so that the tension and curvature stencils that touch the window see the fixed path around it and the
path stays continuous at the window's edges. Neighbours beyond the path's ends are masked out.

Terms (names are the keys of `Weights`):
  ten      sum_k ||q_{k+1} - q_k||^2                              (Eq. 8, tension)
  curv     sum_k ||q_{k+1} - 2 q_k + q_{k-1}||^2                  (Eq. 8, curvature)
  dist     sum_i G(phi(p(q_i)) - d*; groove_dist)                 (Eqs. 3, 9, 13)
  orient   sum_i G(1 - z_c(q_i) . (-n(p(q_i))); groove_orient)    (Eqs. 4, 5, 10, 13)
  collision sum_i sum_s softexp(-(phi(c_s(q_i)) - r_s) / tau)      (Sec. IV-D d, object)
  table    sum_i sum_s softexp(-(c_s,z(q_i) - r_s - h) / tau)      (Sec. IV-D d, table plane z = h)
  limits   sum_i sum_j swamp(q_ij)                                (Sec. IV-D e)
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from kinematics import fk
from kinematics.model import Robot
from osvp_jax.defaults import D_STAR, TABLE_HEIGHT
from osvp_jax.losses import GrooveParams, SwampParams, groove, soft_exp, swamp
from osvp_jax.numerics import safe_norm, safe_normalize

N_NEIGHBOURS = 2  # fixed waypoints on each side of the window that enter the finite differences


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
    """lambda_k of Eq. (7). Paper defaults {ten, curv, dist, orient} = {3.0, 1.5, 7.5, 8.5} (Sec. V);
    limits 0.1 per joint as in RelaxedIK."""

    ten: float | jax.Array = 3.0
    curv: float | jax.Array = 1.5
    dist: float | jax.Array = 7.5
    orient: float | jax.Array = 8.5
    collision: float | jax.Array = 1.0
    table: float | jax.Array = 1.0
    limits: float | jax.Array = 0.1


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ReplanParams:
    """Everything numeric the energies and the step read: arrays (or Python floats), never static.

    d_star [m] desired standoff (Eq. 3); tau [m] collision decay length; table_height [m] the table
    plane z = h; eps_pos [m] the |e_dist| below which orientation is refined in the nullspace of J_p
    (Eq. 12); damping of that projector's pseudo-inverse; bound_center/bound_radius [m] a ball that
    contains the object, used (with the 1-Lipschitz bound phi(x) >= phi(p_cam) - ||x - p_cam||) to
    skip exact SDF queries at far collision spheres; frozen (N,) bool marks waypoints the optimizer
    must not move (e.g. a
    reconfiguration between IK branches; the default (1,) False freezes none).
    """

    weights: Weights = Weights()
    d_star: float | jax.Array = D_STAR
    groove_dist: GrooveParams = GrooveParams()
    groove_orient: GrooveParams = GrooveParams()
    swamp: SwampParams = SwampParams()
    tau: float | jax.Array = 0.01
    table_height: float | jax.Array = TABLE_HEIGHT
    eps_pos: float | jax.Array = 0.002
    damping: float | jax.Array = 1e-3
    bound_center: jax.Array = dataclasses.field(default_factory=lambda: np.zeros(3, np.float32))
    bound_radius: float | jax.Array = 1e3
    frozen: jax.Array = dataclasses.field(default_factory=lambda: np.zeros((1,), bool))

    def replace(self, **changes) -> ReplanParams:
        return dataclasses.replace(self, **changes)

    def with_weights(self, **changes) -> ReplanParams:
        return dataclasses.replace(self, weights=dataclasses.replace(self.weights, **changes))


@dataclasses.dataclass(frozen=True)
class EnergyConfig:
    """Static choices of the energy (hashable): which terms are on; how many exact SDF queries a
    window spends on collision spheres (None: all w x S; k: the k (waypoint, sphere) pairs with the
    smallest lower bound on phi - r, the rest priced at that bound, which needs
    `ReplanParams.bound_center/bound_radius`, a ball around the object, to be informative for the
    links far from the camera); normal_gradient: differentiate n(p(q)) too (True, the gradient of
    the energy as written) or hold n fixed as in the paper's chain rule grad chi_orient = J_z^T n
    (Sec. IV-D 2 a; no second derivatives of the SDF); which links the table term skips (link0's
    spheres reach below the base plane)."""

    terms: tuple[str, ...] = ("ten", "curv", "dist", "orient", "collision", "table", "limits")
    sphere_queries: int | None = None
    normal_gradient: bool = True
    table_skip_links: tuple[int, ...] = (0,)


class Window(NamedTuple):
    """q: (w + 4, n_dof) the window with N_NEIGHBOURS fixed waypoints on each side [rad];
    valid: (w + 4,) bool, False where a neighbour falls beyond the path's ends.

    `kin` optionally carries the forward kinematics of the w inner waypoints (see `prepare`), computed
    once per window and shared by the terms; a term computes it itself when it is None."""

    q: jax.Array
    valid: jax.Array
    kin: WindowKinematics | None = None

    @property
    def inner(self) -> jax.Array:
        """The w optimized waypoints, (w, n_dof)."""
        return self.q[N_NEIGHBOURS : self.q.shape[0] - N_NEIGHBOURS]


class WindowKinematics(NamedTuple):
    """Per inner waypoint: camera position p (w, 3) [m], axis z_c (w, 3), phi(p) (w,) [m], grad phi(p)
    (w, 3), collision sphere centres (w, S, 3) [m]; all functions of the window's q."""

    p_cam: jax.Array
    z_cam: jax.Array
    phi_cam: jax.Array
    grad_cam: jax.Array
    centers: jax.Array


class Context(NamedTuple):
    """What a term reads besides the window: the SDF phi (N, 3) -> (N,), the robot, the numbers, the
    static energy config."""

    sdf: Callable[[jax.Array], jax.Array]
    robot: Robot
    params: ReplanParams
    config: EnergyConfig


Term = Callable[[Window, Context], jax.Array]


# ---- per-waypoint geometry -------------------------------------------------------------------------


def camera_frames(robot: Robot, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Camera positions p (w, 3) [m] and optical axes z_c (w, 3) (Eq. 2) for waypoints q (w, n)."""
    R, p = jax.vmap(fk.camera_transform, (None, 0))(robot, q)
    return p, R[..., 2]


def sdf_value_and_grad(sdf, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """phi(x) (N,) and grad phi(x) (N, 3) in one fused forward/backward pass (phi is pointwise, so
    the gradient of sum phi is the per-point gradient)."""
    phi, pullback = jax.vjp(sdf, x)
    (grad,) = pullback(jnp.ones_like(phi))
    return phi, grad


def _check_sdf_tangents(sdf_dot) -> None:
    if not all(isinstance(t, SymbolicZero) for t in jax.tree_util.tree_leaves(sdf_dot)):
        raise ValueError(
            "the replanner's SDF queries are differentiated with respect to the points only, not the SDF's "
            "parameters (sdf_query reuses grad phi as the derivative of phi); differentiate sdf(x) directly"
        )


@jax.custom_jvp
def _query_first_order(sdf, x):
    return sdf_value_and_grad(sdf, x)


@functools.partial(_query_first_order.defjvp, symbolic_zeros=True)
def _query_first_order_jvp(primals, tangents):
    sdf, x = primals
    sdf_dot, x_dot = tangents
    _check_sdf_tangents(sdf_dot)
    phi, grad = sdf_value_and_grad(sdf, x)
    if isinstance(x_dot, SymbolicZero):
        return (phi, grad), (jnp.zeros_like(phi), jnp.zeros_like(grad))
    # d phi = grad phi . dx (the gradient already computed); grad phi held fixed (no Hessian).
    return (phi, grad), (jnp.sum(grad * x_dot, axis=-1), jnp.zeros_like(grad))


@jax.custom_jvp
def _query_second_order(sdf, x):
    return sdf_value_and_grad(sdf, x)


@functools.partial(_query_second_order.defjvp, symbolic_zeros=True)
def _query_second_order_jvp(primals, tangents):
    sdf, x = primals
    sdf_dot, x_dot = tangents
    _check_sdf_tangents(sdf_dot)
    if isinstance(x_dot, SymbolicZero):
        phi, grad = sdf_value_and_grad(sdf, x)
        return (phi, grad), (jnp.zeros_like(phi), jnp.zeros_like(grad))
    # Forward-over-reverse: grad phi and its directional derivative H dx in one pass; d phi = grad . dx.
    (phi, grad), (_, grad_dot) = jax.jvp(lambda y: sdf_value_and_grad(sdf, y), (x,), (x_dot,))
    return (phi, grad), (jnp.sum(grad * x_dot, axis=-1), grad_dot)


def sdf_query(sdf, x: jax.Array, hessian: bool = True) -> tuple[jax.Array, jax.Array]:
    """phi(x) (N,) and grad phi(x) (N, 3) for the energies, with derivatives that reuse them.

    Differentiating phi(p(q)) by plain autodiff runs the SDF's backward pass again for every
    cotangent (and the replanner's step pulls back two: the total and the orientation energy). Here
    the derivative of phi is the gradient already computed, d phi = grad phi . dx, so the network runs
    one forward and one backward pass per point however often the result is differentiated.
    `hessian`: the derivative of grad phi is H dx (forward-over-reverse: needed when the normal's
    dependence on q is differentiated, `EnergyConfig.normal_gradient`), else grad phi is held fixed
    (zero derivative). Not differentiable with respect to the SDF's parameters (a clear error)."""
    return (_query_second_order if hessian else _query_first_order)(sdf, x)


def kinematics_of(q: jax.Array, sdf, robot: Robot, hessian: bool = True) -> WindowKinematics:
    """One forward-kinematics pass over waypoints q (w, n): every link's frame once, from which the
    camera (Eq. 1, 2) and the collision sphere centres follow, plus phi and grad phi at the cameras
    (one SDF query, `sdf_query`; `hessian`: differentiate grad phi too, else it is held fixed)."""
    # Both walk the same chain: under jit, XLA's common-subexpression elimination makes it one pass.
    R_cam, p_cam = jax.vmap(fk.camera_transform, (None, 0))(robot, q)
    z_cam = R_cam[..., 2]
    centers = jax.vmap(fk.sphere_centers, (None, 0))(robot, q)
    phi, grad = sdf_query(sdf, p_cam, hessian)
    return WindowKinematics(p_cam, z_cam, phi, grad, centers)


def prepare(window: Window, ctx: Context) -> Window:
    """The window with its kinematics (`Window.kin`) computed once for all terms."""
    return window._replace(kin=kinematics_of(window.inner, ctx.sdf, ctx.robot, ctx.config.normal_gradient))


def _kin(window: Window, ctx: Context) -> WindowKinematics:
    return window.kin if window.kin is not None else prepare(window, ctx).kin


def camera_errors(ctx: Context, q: jax.Array, kin: WindowKinematics | None = None):
    """Per waypoint: e_dist = phi(p(q)) - d* (Eq. 3) and e_orient = 1 - z_c . (-n) (Eqs. 4, 5), with
    n = grad phi / ||grad phi|| (NaN-safe). Returns (e_dist (w,), e_orient (w,), phi (w,), p (w, 3))."""
    if kin is None:
        p, z = camera_frames(ctx.robot, q)
        phi, grad = sdf_query(ctx.sdf, p, ctx.config.normal_gradient)
    else:
        p, z, phi, grad = kin.p_cam, kin.z_cam, kin.phi_cam, kin.grad_cam
    n = safe_normalize(grad)
    if not ctx.config.normal_gradient:
        n = jax.lax.stop_gradient(n)
    e_orient = 1.0 + jnp.sum(z * n, axis=-1)
    return phi - ctx.params.d_star, e_orient, phi, p


# ---- the terms ---------------------------------------------------------------------------------------


def tension(window: Window, ctx: Context) -> jax.Array:
    """Eq. (8), first part: sum over the segments touching the window of ||q_{k+1} - q_k||^2 [rad^2]."""
    dq = window.q[1:] - window.q[:-1]
    ok = window.valid[1:] & window.valid[:-1]
    per_segment = jnp.sum(jnp.square(dq), axis=-1)
    return jnp.sum(jnp.where(ok, per_segment, 0.0)[1:-1])  # the outermost segments are constant


def curvature(window: Window, ctx: Context) -> jax.Array:
    """Eq. (8), second part: sum over the stencils touching the window of ||q_{k+1} - 2 q_k + q_{k-1}||^2."""
    ddq = window.q[2:] - 2.0 * window.q[1:-1] + window.q[:-2]
    ok = window.valid[2:] & window.valid[1:-1] & window.valid[:-2]
    return jnp.sum(jnp.where(ok, jnp.sum(jnp.square(ddq), axis=-1), 0.0))


def distance(window: Window, ctx: Context) -> jax.Array:
    """Eqs. (3), (9), (13): sum_i G(phi(p(q_i)) - d*) over the window's waypoints."""
    e_dist, _, _, _ = camera_errors(ctx, window.inner, _kin(window, ctx))
    return jnp.sum(groove(e_dist, ctx.params.groove_dist))


def orientation(window: Window, ctx: Context) -> jax.Array:
    """Eqs. (5), (10), (13): sum_i G(1 - z_c(q_i) . (-n(p(q_i)))). By default the normal's dependence
    on q (the SDF's Hessian) is differentiated too, so the gradient is that of the energy as written;
    `EnergyConfig.normal_gradient = False` holds n fixed (the paper's J_z^T n)."""
    _, e_orient, _, _ = camera_errors(ctx, window.inner, _kin(window, ctx))
    return jnp.sum(groove(e_orient, ctx.params.groove_orient))


def _sphere_lower_bounds(ctx: Context, centers, radii, phi_cam, p_cam):
    """Lower bounds on phi(c) - r per sphere, (w, S): max of the Lipschitz bound from the camera's
    SDF value and the distance to the object's bounding ball."""
    lip = phi_cam[:, None] - safe_norm(centers - p_cam[:, None, :]) - radii
    ball = safe_norm(centers - ctx.params.bound_center) - ctx.params.bound_radius - radii
    return jnp.maximum(lip, ball)


def collision(window: Window, ctx: Context) -> jax.Array:
    """Sec. IV-D d: sum_i sum_s exp(-(phi(c_s(q_i)) - r_s) / tau) over the collision spheres, radius
    aware (overflow-free exponential). With `sphere_queries = k` the SDF is queried exactly only at
    the k (waypoint, sphere) pairs of the window with the smallest lower bound on phi - r; the others
    are priced at their bound (an upper bound on their penalty, e^-(bound/tau), negligible when far)."""
    robot, tau = ctx.robot, ctx.params.tau
    kin = _kin(window, ctx)
    centers = kin.centers  # (w, S, 3)
    radii = robot.sphere_radii
    w, S = centers.shape[:2]
    k = ctx.config.sphere_queries
    if k is None or k >= w * S:
        phi = sdf_query(ctx.sdf, centers.reshape(-1, 3), False)[0].reshape(w, S)
        return jnp.sum(soft_exp(-(phi - radii) / tau))
    bound = _sphere_lower_bounds(ctx, centers, radii, kin.phi_cam, kin.p_cam).reshape(-1)
    _, idx = jax.lax.top_k(-jax.lax.stop_gradient(bound), k)  # (k,) over all waypoints and spheres
    radii_flat = jnp.tile(radii, w)
    phi_near = sdf_query(ctx.sdf, centers.reshape(-1, 3)[idx], False)[0] - radii_flat[idx]
    chosen = jnp.zeros((w * S,), bool).at[idx].set(True)
    far = jnp.where(chosen, 0.0, soft_exp(-bound / tau))
    return jnp.sum(soft_exp(-phi_near / tau)) + jnp.sum(far)


def table(window: Window, ctx: Context) -> jax.Array:
    """Sec. IV-D d against the table plane z = table_height: sum softexp(-(z_s - r_s - h) / tau) over
    the spheres not on `table_skip_links` (link0's spheres reach below the base plane)."""
    robot = ctx.robot
    keep = np.array([link not in ctx.config.table_skip_links for link in robot.sphere_link])
    centers = _kin(window, ctx).centers[:, keep]
    clearance = centers[..., 2] - robot.sphere_radii[keep] - ctx.params.table_height
    return jnp.sum(soft_exp(-clearance / ctx.params.tau))


def joint_limits(window: Window, ctx: Context) -> jax.Array:
    """Sec. IV-D e: sum_i sum_j swamp(q_ij; l_j, u_j) (RelaxedIK's swamp loss)."""
    r = ctx.robot
    return jnp.sum(swamp(window.inner, r.lower, r.upper, ctx.params.swamp))


TERMS: dict[str, Term] = {
    "ten": tension,
    "curv": curvature,
    "dist": distance,
    "orient": orientation,
    "collision": collision,
    "table": table,
    "limits": joint_limits,
}


def named_energy(entries):
    """Compose terms like optax.named_chain: `entries` is a sequence of (name, term, weight); returns
    energy(window, ctx) -> (total, parts), total = sum_k weight_k E_k (Eq. 7), parts = {name: E_k}
    (unweighted), so every term can be logged (value_and_grad(..., has_aux=True))."""
    entries = tuple(entries)
    names = [n for n, _, _ in entries]
    if len(set(names)) != len(names):
        raise ValueError(f"energy term names must be unique, got {names}")

    def energy(window: Window, ctx: Context):
        if window.kin is None:
            window = prepare(window, ctx)
        parts = {name: term(window, ctx) for name, term, _ in entries}
        total = sum(weight * parts[name] for name, _, weight in entries)
        return total, parts

    return energy


def total_energy(window: Window, ctx: Context):
    """Eq. (7) with the terms `ctx.config.terms` weighted by `ctx.params.weights`: (total, parts)."""
    unknown = [t for t in ctx.config.terms if t not in TERMS]
    if unknown:
        raise ValueError(f"unknown energy terms {unknown}; known: {sorted(TERMS)}")
    entries = [(t, TERMS[t], getattr(ctx.params.weights, t)) for t in ctx.config.terms]
    return named_energy(entries)(window, ctx)


__all__ = [
    "Context",
    "EnergyConfig",
    "N_NEIGHBOURS",
    "ReplanParams",
    "TERMS",
    "Term",
    "Weights",
    "Window",
    "WindowKinematics",
    "kinematics_of",
    "prepare",
    "camera_errors",
    "camera_frames",
    "collision",
    "curvature",
    "distance",
    "joint_limits",
    "named_energy",
    "orientation",
    "sdf_query",
    "sdf_value_and_grad",
    "table",
    "tension",
    "total_energy",
]
