"""Batched replanning sharded across devices with JAX's own sharding (a 1-D `Mesh` and `shard_map`).

The B trajectories of a batched `ReplanState` are independent (the batched step is the single-path
step of Eqs. 11-12 `vmap`ped over B), so the batch axis is split over the devices of a 1-D mesh with
axis "batch" and each device runs the replanner's own jitted batched function on its B / n_devices
rows; the robot, the SDF and the params are replicated. Nothing is exchanged between devices inside
the loop (the compiled HLO has no collectives; `collectives(...)` counts them).

    mesh = batch_mesh()                                  # all of jax.devices(), or batch_mesh(devices)
    sharded = shard_state(replanner.init(q_paths, sdf, robot, params), mesh)   # q_paths (B, N, 7)
    sharded = run_sharded(replanner, sharded, sdf, robot, params, n_steps=200)
    state = unshard(sharded)                             # ReplanState of the B real paths

Padding: when B is not a multiple of the device count, `shard_state` appends copies of the last
trajectory up to the next multiple and records the number of real ones (`ShardedState.n_real`).
Rows never interact, so the copies do not change the real rows; `unshard`, the `StepInfo` of
`step_sharded` and the rejected-step check of `run_sharded` see only the real rows.

Why `shard_map` and not sharded inputs to plain `jit`: with jit's sharding propagation the compiled
loop all-gathers the batch before `lax.top_k` of the bounded collision queries (EnergyConfig.
sphere_queries) on every step (XLA's partitioner does not split TopK along a batch axis); under
`shard_map` every device computes on its own rows only. The same code runs on a one-device mesh.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from kinematics.model import Robot
from osvp_jax.replan.analytic_sdf import as_sdf
from osvp_jax.replan.energies import ReplanParams
from osvp_jax.replan.optimizer import Replanner, ReplanState, StepInfo

AXIS = "batch"
COLLECTIVES = ("all-gather", "all-reduce", "all-to-all", "collective-permute", "reduce-scatter", "collective-broadcast")


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis "batch" over `devices` (default: all of `jax.devices()`)."""
    devices = jax.devices() if devices is None else list(devices)
    if len(devices) == 0:
        raise ValueError("batch_mesh needs at least one device, got an empty list")
    if not all(isinstance(d, jax.Device) for d in devices):
        raise ValueError(f"devices must be jax.Device objects (e.g. from jax.devices()), got {devices!r}")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices must be distinct, got {devices!r}")
    return Mesh(np.asarray(devices, dtype=object), (AXIS,))


def _check_mesh(mesh) -> Mesh:
    if not isinstance(mesh, Mesh) or mesh.axis_names != (AXIS,):
        raise ValueError(f"mesh must be a 1-D jax.sharding.Mesh with axis '{AXIS}' (use batch_mesh()), got {mesh!r}")
    return mesh


@functools.partial(jax.tree_util.register_dataclass, data_fields=["state"], meta_fields=["n_real", "mesh"])
@dataclasses.dataclass(frozen=True)
class ShardedState:
    """state: a batched ReplanState of B_pad = n_real rounded up to a multiple of the mesh size rows,
    every leaf split on its leading axis over mesh axis "batch"; rows n_real.. are padding (copies of
    the last real trajectory). n_real and mesh are static (pytree metadata)."""

    state: ReplanState
    n_real: int
    mesh: Mesh

    @property
    def n_padded(self) -> int:
        return int(self.state.q.shape[0])


def _batch_sharding(mesh: Mesh, ndim: int) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(AXIS, *([None] * (ndim - 1))))


def shard_state(state: ReplanState, mesh: Mesh | None = None) -> ShardedState:
    """Place a batched ReplanState (from `replanner.init(q_paths (B, N, n), ...)`) on `mesh` (default
    `batch_mesh()`), its leading axis split over the devices; pads B up to a multiple of the device
    count with copies of the last trajectory (see the module doc)."""
    mesh = batch_mesh() if mesh is None else _check_mesh(mesh)
    if isinstance(state, ShardedState):
        raise ValueError("state is already a ShardedState; pass unshard(state) to re-shard it onto another mesh")
    if not isinstance(state, ReplanState) or jnp.ndim(state.q) != 3:
        shape = getattr(getattr(state, "q", None), "shape", None)
        raise ValueError(
            "state must be a batched ReplanState (replanner.init on q_paths of shape (B, N, n_dof)), got "
            f"{type(state).__name__} with q of shape {shape}"
        )
    n_real = int(state.q.shape[0])
    for leaf in jax.tree_util.tree_leaves(state):
        if jnp.ndim(leaf) == 0 or jnp.shape(leaf)[0] != n_real:
            raise ValueError(
                f"every leaf of state must have the batch size {n_real} as leading axis, got {jnp.shape(leaf)}"
            )
    n_dev = mesh.devices.size
    n_pad = -n_real % n_dev

    def place(leaf):
        leaf = jnp.asarray(leaf)
        if n_pad:
            leaf = jnp.concatenate([leaf, jnp.repeat(leaf[-1:], n_pad, axis=0)], axis=0)
        return jax.device_put(leaf, _batch_sharding(mesh, leaf.ndim))

    return ShardedState(jax.tree.map(place, state), n_real, mesh)


def unshard(sharded: ShardedState) -> ReplanState:
    """The ReplanState of the n_real real trajectories (padding dropped), gathered on one device."""
    if not isinstance(sharded, ShardedState):
        raise ValueError(f"sharded must be a ShardedState (from shard_state), got {type(sharded).__name__}")
    return _real_rows(sharded.state, sharded.n_real, sharded.mesh.devices.flat[0])


def _real_rows(tree, n_real: int, device):
    return jax.tree.map(lambda a: jax.device_put(a[:n_real], device), tree)


@functools.lru_cache(maxsize=64)
def sharded_functions(replanner: Replanner, mesh: Mesh):
    """(step, run): the replanner's jitted `step_batched` and `run_batched` under `shard_map` over
    `mesh`, themselves jitted: step(state, sdf, robot, params) -> (state, info),
    run(state, sdf, robot, params, n_steps) -> state, on padded batched states sharded as
    `shard_state` places them. Cached per (replanner, mesh); exposed for `.lower()` and compile counts."""
    batch, rep = PartitionSpec(AXIS), PartitionSpec()
    # check_vma=False: the body uses no collectives, and its vjp seeds cotangents with unvarying
    # constants (jnp.eye), which the varying-manual-axes type check would reject.
    shard = functools.partial(jax.shard_map, mesh=mesh, check_vma=False)
    step = shard(replanner.step_batched.jitted, in_specs=(batch, rep, rep, rep), out_specs=(batch, batch))
    run = shard(replanner.run_batched.jitted, in_specs=(batch, rep, rep, rep, rep), out_specs=batch)
    return jax.jit(step), jax.jit(run)


def _check_call(replanner, sharded):
    if not isinstance(replanner, Replanner):
        raise ValueError(f"replanner must be a Replanner (from make_replanner), got {type(replanner).__name__}")
    if not isinstance(sharded, ShardedState):
        raise ValueError(
            f"state must be a ShardedState: place the batched ReplanState with shard_state(state, mesh) first, "
            f"got {type(sharded).__name__}"
        )


def _replicated(mesh: Mesh, tree):
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def step_sharded(
    replanner: Replanner, state: ShardedState, sdf, robot: Robot, params: ReplanParams = ReplanParams()
) -> tuple[ShardedState, StepInfo]:
    """One window step on every trajectory of a ShardedState, each device on its own rows.
    Returns (ShardedState, StepInfo of the n_real real trajectories, on one device)."""
    _check_call(replanner, state)
    step, _ = sharded_functions(replanner, state.mesh)
    sdf, robot, params = _replicated(state.mesh, (as_sdf(sdf), robot, params))
    new, info = step(state.state, sdf, robot, params)
    return ShardedState(new, state.n_real, state.mesh), _real_rows(info, state.n_real, state.mesh.devices.flat[0])


def run_sharded(
    replanner: Replanner,
    state: ShardedState,
    sdf,
    robot: Robot,
    params: ReplanParams = ReplanParams(),
    n_steps: int = 1,
) -> ShardedState:
    """`replanner.run_batched` (n_steps window steps in one compiled loop; n_steps traced) on a
    ShardedState; raises ValueError, as run_batched does, if a step of a real trajectory was rejected
    (non-finite energy, gradient or result)."""
    _check_call(replanner, state)
    _, run = sharded_functions(replanner, state.mesh)
    before = np.asarray(state.state.n_rejected)[: state.n_real]
    sdf, robot, params, n = _replicated(state.mesh, (as_sdf(sdf), robot, params, jnp.asarray(n_steps, jnp.int32)))
    out = ShardedState(run(state.state, sdf, robot, params, n), state.n_real, state.mesh)
    rejected = np.asarray(out.state.n_rejected)[: state.n_real] - before
    if rejected.any():
        raise ValueError(
            f"{int(rejected.sum())} replanning steps (on {int((rejected > 0).sum())} of {state.n_real} "
            "trajectories) had a non-finite energy or gradient and were not applied: the SDF returned NaN or "
            "inf near the path, or a weight/param is not finite; those paths were left at their last finite values"
        )
    return out


def collectives(compiled_text: str) -> dict[str, int]:
    """Count cross-device collectives ({op: count}) in the text of a compiled HLO module
    (`jax.jit(f).lower(...).compile().as_text()`)."""
    return {op: len(re.findall(rf"\b{op}(?:-start)?\(", compiled_text)) for op in COLLECTIVES}
