"""Reconfiguration bridges that keep the camera on the object (an extension of Sec. IV-C).

Where the IK has to switch branches between two waypoints, `bridge_jumps` joins the two
configurations by linear interpolation in joint space. The camera then sweeps wherever the arm
happens to take it: measured on the Table I objects (seed 0), past the robot's base and below the
table top, looking away from the object, and these few bridges gave 60-85% of the path's MOE.

`look_at_bridges` reshapes each bridge's inner configurations, endpoints fixed, by gradient descent
(optax Adam, one jitted scan for all bridges at once) on

    E = n sum_i ||q_i - q_{i-1}||^2                       smoothness (n inner waypoints; the
                                                            minimiser of this term alone is the
                                                            linear bridge)
      + w_look sum_i (1 - z_c(q_i) . u_i)                 u_i: unit vector from the camera to its
                                                            target: the nearest of the given surface
                                                            points (the prior's), else the centre c
      + w_pen sum_i [relu(z_min - p_z)^2 + relu(r_min - ||p - c||)^2 + joint-limit margins^2]
      + w_d sum_i (||t_i - p_i|| - d*)^2                  t_i: the camera's target (u_i's end)

so the camera looks at the object (at its centre, or along the estimated surface normal, which is
what Eq. 5 and the MOE measure) while the arm reconfigures, stays above the table and off the
object; with w_d > 0 (surface points given) it also holds the standoff d*, so a reconfiguration
sweeps the camera along the object at d* instead of away from it (Eq. 3's e_dist). w_d acts on the
bridges that turn some joint by at least `hold_min_travel` between their ends (the branch switches
proper); the others, mostly one or two waypoints where an IK step exceeds `max_step`, are shaped
without it and look at the centre, since holding d* there would add a spike. The held bridges may
weigh the look term more (`held_look_weight`): where the joint limits keep one from d*, w_d alone
would turn the camera away from the object. Every Adam step is projected onto the joint limits.
Afterwards, steps larger than `max_step` are split again by linear interpolation.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from kinematics.model import Robot
from osvp_jax.path.joint_path import bridge_jumps, false_runs


@dataclasses.dataclass(frozen=True)
class BridgeConfig:
    """Weights and steps of the bridge optimization."""

    look_weight: float = 10.0  # w_look, against the smoothness term
    penalty_weight: float = 1e3  # w_pen [1/m^2, 1/rad^2]
    min_height: float = 0.05  # [m] above the table: the lowest camera position
    min_center_distance: float = 0.15  # [m] r_min, the camera's closest approach to the centre
    limit_margin: float = 0.05  # [rad] inside the joint limits
    learning_rate: float = 0.02  # [rad] Adam step size
    n_steps: int = 1000
    n_targets: int = 1024  # surface points the look-at targets are drawn from (a static shape)
    standoff_weight: float = 0.0  # w_d [1/m^2]: pull to d* from the target surface point; 0: off
    hold_min_travel: float = 0.0  # [rad] w_d acts only on bridges that turn some joint at least this far
    held_look_weight: float | None = None  # w_look on the bridges that w_d holds; None: look_weight

    def __post_init__(self):
        for name in (
            "look_weight",
            "penalty_weight",
            "standoff_weight",
            "hold_min_travel",
            "min_height",
            "min_center_distance",
            "limit_margin",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"BridgeConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.held_look_weight is not None and not self.held_look_weight >= 0:
            raise ValueError(f"BridgeConfig.held_look_weight must be >= 0 or None, got {self.held_look_weight}")
        if not (self.learning_rate > 0 and isinstance(self.n_steps, int) and self.n_steps >= 1):
            raise ValueError(
                f"BridgeConfig needs learning_rate > 0 and an int n_steps >= 1, got "
                f"{self.learning_rate}, {self.n_steps}"
            )


def _energy(inner, mask, q_a, q_b, robot: Robot, center, targets, z_min, d_star, config: BridgeConfig):
    """E of one bridge: inner (L, n) padded with q_b where mask is False; targets (M, 3): each camera
    looks at its nearest target (the choice itself is not differentiated)."""
    Q = jnp.concatenate([q_a[None], inner, q_b[None]])
    n = jnp.maximum(mask.sum(), 1)
    smooth = n * jnp.sum((Q[1:] - Q[:-1]) ** 2)
    T = robot.camera_pose(inner)
    p, z = T[:, :3, 3], T[:, :3, 2]
    nearest = jnp.argmin(jnp.sum((p[:, None] - jax.lax.stop_gradient(targets)[None]) ** 2, -1), axis=1)
    v = targets[nearest] - p
    reach = jnp.linalg.norm(v, axis=-1)
    look = 1.0 - jnp.sum(z * v, -1) / jnp.maximum(reach, 1e-6)
    dist = jnp.linalg.norm(center - p, axis=-1)
    m = config.limit_margin
    limits = jnp.sum(jax.nn.relu(robot.lower + m - inner) ** 2 + jax.nn.relu(inner - robot.upper + m) ** 2, -1)
    pen = jax.nn.relu(z_min - p[:, 2]) ** 2 + jax.nn.relu(config.min_center_distance - dist) ** 2 + limits
    per_waypoint = config.look_weight * look + config.penalty_weight * pen
    if config.standoff_weight > 0:  # a static choice: off, the term costs nothing
        per_waypoint = per_waypoint + config.standoff_weight * (reach - d_star) ** 2
    return smooth + jnp.sum(mask * per_waypoint)


@functools.partial(jax.jit, static_argnames="config")
def _optimize(inner, mask, q_a, q_b, robot: Robot, center, targets, z_min, d_star, config: BridgeConfig):
    """All bridges (B, L, n) at once, by Adam steps projected onto the joint limits; padded entries
    stay at q_b (their gradient is masked)."""
    tx = optax.adam(config.learning_rate)
    grad = jax.vmap(jax.grad(_energy), in_axes=(0, 0, 0, 0, None, None, None, None, None, None))

    def step(carry, _):
        x, state = carry
        g = grad(x, mask, q_a, q_b, robot, center, targets, z_min, d_star, config) * mask[..., None]
        updates, state = tx.update(g, state, x)
        x = jnp.clip(optax.apply_updates(x, updates), robot.lower, robot.upper)  # projected: within the limits
        return (x, state), None

    (x, _), _ = jax.lax.scan(step, (inner, tx.init(inner)), None, length=config.n_steps)
    return x


def _targets(center, surface_points, n: int) -> np.ndarray:
    """Look-at targets: (n, 3), n of the surface points (evenly strided, or repeated to fill), or the
    centre alone (1, 3). Two static shapes, so at most two compilations."""
    if surface_points is None:
        return np.asarray(center, np.float64).reshape(1, 3)
    pts = np.asarray(surface_points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts) or not np.isfinite(pts).all():
        raise ValueError(f"surface_points must be finite with shape (M, 3), M >= 1, got {pts.shape}")
    index = np.linspace(0, len(pts) - 1, n).round().astype(int) if len(pts) > n else np.arange(n) % len(pts)
    return pts[index]


def _optimize_runs(robot: Robot, q, runs, center, table_height, config: BridgeConfig, surface_points, d_star):
    """`_optimize` on the bridges q[s:e] of runs [(s, e)], padded to powers of two (at least 16
    waypoints) so that few shapes compile; returns each bridge's reshaped inner waypoints (e - s, n)."""
    dtype = robot.lower.dtype
    L = max(16, 1 << (max(e - s for s, e in runs) - 1).bit_length())
    B = 1 << (len(runs) - 1).bit_length()
    inner = np.zeros((B, L, q.shape[1]))
    mask = np.zeros((B, L), bool)
    q_a, q_b = np.zeros((B, q.shape[1])), np.zeros((B, q.shape[1]))
    for b in range(B):
        s, e = runs[min(b, len(runs) - 1)]
        q_a[b], q_b[b] = q[s - 1], q[e]
        inner[b] = q[e]
        inner[b, : e - s] = q[s:e]
        mask[b, : e - s] = b < len(runs)
    out = np.asarray(
        _optimize(
            jnp.asarray(inner, dtype),
            jnp.asarray(mask, dtype),
            jnp.asarray(q_a, dtype),
            jnp.asarray(q_b, dtype),
            robot,
            jnp.asarray(center, dtype),
            jnp.asarray(_targets(center, surface_points, config.n_targets), dtype),
            jnp.asarray(table_height + config.min_height, dtype),
            jnp.asarray(d_star or 0.0, dtype),
            config,
        ),
        np.float64,
    )
    return [out[b, : e - s] for b, (s, e) in enumerate(runs)]


def look_at_bridges(
    robot: Robot,
    q: np.ndarray,
    original: np.ndarray,
    center,
    table_height: float,
    max_step: float = 0.1,
    config: BridgeConfig = BridgeConfig(),
    surface_points=None,
    d_star: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Reshape the bridges of `bridge_jumps`' output (q (K, n) [rad], original (K,) bool) so that
    the camera keeps looking at the nearest of `surface_points` (M, 3) [m] (the prior's surface), or
    at `center` (3,) [m] without them; returns (q', original') like `bridge_jumps`, with the
    waypoints of the input path unchanged and more bridge waypoints where the steps grew. d_star [m]:
    the standoff that `config.standoff_weight` > 0 holds on the bridges turning a joint by at least
    `config.hold_min_travel` [rad] (then surface_points are needed)."""
    q = np.asarray(q, np.float64)
    original = np.asarray(original, bool)
    if q.ndim != 2 or original.shape != (len(q),):
        raise ValueError(f"q must be (K, n_dof) with original (K,), got {q.shape} and {original.shape}")
    if config.standoff_weight > 0 and (surface_points is None or d_star is None or not d_star > 0):
        raise ValueError(
            f"BridgeConfig.standoff_weight={config.standoff_weight} needs surface_points and d_star > 0 m, got "
            f"{'no' if surface_points is None else len(surface_points)} points and d_star={d_star}"
        )
    runs = [(s, e) for s, e in false_runs(original) if s > 0 and e < len(q)]  # inserted waypoints
    if not runs:
        return q, original
    # held bridges look at the nearest surface point at d*; the others keep the energy without w_d,
    # looking at the centre (the given surface points only where nothing is held)
    travel = np.array([np.abs(q[e] - q[s - 1]).max() for s, e in runs])
    held = travel >= config.hold_min_travel if config.standoff_weight > 0 else np.zeros(len(runs), bool)
    free = dataclasses.replace(config, standoff_weight=0.0, hold_min_travel=0.0, held_look_weight=None)
    held_look = config.look_weight if config.held_look_weight is None else config.held_look_weight
    held_config = dataclasses.replace(config, look_weight=held_look, held_look_weight=None)
    groups = (
        (held, held_config, surface_points),
        (~held, free, surface_points if config.standoff_weight == 0 else None),
    )
    out = [None] * len(runs)
    for group, group_config, points in groups:
        index = np.flatnonzero(group)
        if len(index):
            shaped = _optimize_runs(
                robot, q, [runs[i] for i in index], center, table_height, group_config, points, d_star
            )
            for i, x in zip(index, shaped):
                out[i] = x
    pieces, flags, prev = [], [], 0
    for b, (s, e) in enumerate(runs):
        pieces.append(q[prev:s])
        flags.append(original[prev:s])
        seg, _ = bridge_jumps(np.concatenate([q[s - 1 : s], out[b], q[e : e + 1]]), max_step)
        pieces.append(seg[1:-1])
        flags.append(np.zeros(len(seg) - 2, bool))
        prev = e
    pieces.append(q[prev:])
    flags.append(original[prev:])
    return np.concatenate(pieces), np.concatenate(flags)


__all__ = ["BridgeConfig", "look_at_bridges"]
