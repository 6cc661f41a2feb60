"""Optimization-based replanner under visibility constraints (Sections III and IV-D, Eqs. 3-13).

Reshapes a joint-space path q (N, 7) so that the eye-in-hand camera keeps the standoff d* from the
surface of phi (Eq. 3) and looks along the surface normal (Eq. 5), smoothly (Eq. 8), without
collisions, inside the joint limits; a sliding window of w waypoints is optimized per compiled step,
vmappable over a batch of paths. The SDF phi: (N, 3) -> (N,) is an argument: analytic
(`analytic_sdf`), a mesh SDF or a network (`jax.tree_util.Partial(apply_fn, params)`).
"""

from osvp_jax.losses import GrooveParams, SwampParams, groove_derivative, swamp
from osvp_jax.losses import groove as groove_fn
from osvp_jax.replan import analytic_sdf, energies, optimizer, sharding, window
from osvp_jax.replan.analytic_sdf import as_sdf
from osvp_jax.replan.energies import (
    TERMS,
    Context,
    EnergyConfig,
    ReplanParams,
    Weights,
    Window,
    camera_errors,
    named_energy,
    total_energy,
)
from osvp_jax.replan.optimizer import (
    ReplanConfig,
    Replanner,
    ReplanState,
    StepInfo,
    check_sdf,
    gradient_descent,
    make_replanner,
    path_errors,
    window_gradient,
)
from osvp_jax.replan.sharding import ShardedState, batch_mesh, run_sharded, shard_state, step_sharded, unshard

__all__ = [
    "TERMS",
    "Context",
    "EnergyConfig",
    "GrooveParams",
    "ReplanConfig",
    "ReplanParams",
    "ReplanState",
    "Replanner",
    "ShardedState",
    "StepInfo",
    "SwampParams",
    "Weights",
    "Window",
    "analytic_sdf",
    "as_sdf",
    "batch_mesh",
    "camera_errors",
    "check_sdf",
    "energies",
    "gradient_descent",
    "groove_derivative",
    "groove_fn",
    "make_replanner",
    "named_energy",
    "optimizer",
    "path_errors",
    "run_sharded",
    "shard_state",
    "sharding",
    "step_sharded",
    "swamp",
    "total_energy",
    "unshard",
    "window",
    "window_gradient",
]
