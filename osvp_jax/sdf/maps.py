"""The SDF map's configuration and the trained map: `MapConfig` (network, samples and ray store, with
the sub-configs `ScheduleConfig` of the online map, `PriorFitConfig` of the prior, `OptimizerConfig`
and `LossConfig` of both), its presets `isdf_preset` and `cpu_preset`, the one AdamW optimizer both
trainings share (`OPTIMIZER`, a static argument that never changes identity) with `init_train_state`
(a train state with the config's learning rate and weight decay), and `SDFMap`, the result of
`fit_prior` and `OnlineMap`: phi, grad phi and normal queries, a mesh and a voxelization.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from osvp_jax import traced
from osvp_jax.sdf import query
from osvp_jax.sdf.network import NetworkConfig, SDFParams, cpu_network, isdf_network
from osvp_jax.sdf.region import Region
from osvp_jax.sdf.training import LossParams, SampleConfig, init_state, loss_params, make_optimizer

OPTIMIZER = traced.named(make_optimizer(), "osvp_jax.sdf.maps.OPTIMIZER")  # one object: a static argument


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """iSDF's loss terms (osvp_jax.sdf.training); `params(dtype)` gives them as the arrays of LossParams."""

    truncation: float = 0.1  # t [m]: |bound| <= t is the truncation region
    trunc_weight: float = 30.0  # w_trunc of the truncation loss
    eik_weight: float = 0.27  # w_eik of the eikonal loss
    eik_apply_dist: float = 0.1  # d_eik [m]: eikonal loss only where |bound| > d_eik
    grad_weight: float = 0.02  # w_grad of the gradient loss (used when SampleConfig.grad_loss)
    surface_sigma: float = 0.1  # [m] sigma of the samples around the measured depth
    behind: float = 0.1  # [m] stratified samples reach this far behind the (back) surface

    def params(self, dtype=jnp.float32) -> LossParams:
        return loss_params(**dataclasses.asdict(self), dtype=dtype)


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """AdamW's hyperparameters (set on the shared OPTIMIZER's state by `init_train_state`)."""

    learning_rate: float = 4e-4  # AdamW step size
    weight_decay: float = 0.012  # AdamW decoupled weight decay


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    """The online map's training schedule and keyframes (OnlineMap.update)."""

    max_keyframes: int = 16  # keyframe slots of the replay window
    steps_keyframe: int = 60  # steps after a new keyframe
    steps_frame: int = 10  # steps after an ordinary frame
    max_steps_per_update: int | None = None  # steps per update at most, the rest carried over; None: no limit
    keyframe_rays: int = 400  # test rays of the keyframe check
    keyframe_tol: float = 0.12  # relative depth error counted as "explained"
    keyframe_fraction: float = 0.65  # keyframe if fewer than this fraction is explained
    min_object_rays: int = 20  # fewer object rays: the frame misses the object (prior and online)


@dataclasses.dataclass(frozen=True)
class PriorFitConfig:
    """fit_prior's steps, samples and the closing of the shape behind the visible surface."""

    steps: int = 300  # AdamW steps of fit_prior
    rays: int = 200  # rays per step
    back: int = 4  # samples per ray around the assumed back surface
    region: int = 256  # samples per step spread over the region
    region_margin: float = 0.03  # [m] the prior's region: around the visible and mirrored points
    min_thickness: float = 0.02  # [m] least assumed depth of the object behind a visible point
    invalid_is_free: bool = True  # pixels without depth look through free space


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """Network, samples, ray store, online schedule, prior fit, optimizer and loss of an SDF map.
    Hashable; the floats become arrays at call time."""

    network: NetworkConfig
    samples: SampleConfig
    rays_stored: int = 2048  # rays kept per frame (sets the ray store's shape)
    schedule: ScheduleConfig = ScheduleConfig()
    prior: PriorFitConfig = PriorFitConfig()
    optimizer: OptimizerConfig = OptimizerConfig()
    loss: LossConfig = LossConfig()


def isdf_preset() -> MapConfig:
    """iSDF's Franka configuration: 6 x 256 network, 5-frame window x 200 rays x 27 samples."""
    return MapConfig(network=isdf_network(), samples=SampleConfig(), prior=PriorFitConfig(steps=200))


def cpu_preset() -> MapConfig:
    """The CPU preset: 4 x 64 network and object-scale sampling (benchmarks/README.md has the numbers)."""
    return MapConfig(
        network=cpu_network(),
        samples=SampleConfig(n_recent=2, n_keyframes=2, rays_per_frame=64, n_stratified=6, n_surface=6),
        schedule=ScheduleConfig(steps_keyframe=12, steps_frame=6),
        prior=PriorFitConfig(steps=250, rays=128),
        optimizer=OptimizerConfig(learning_rate=1e-3, weight_decay=1e-4),
        loss=LossConfig(
            truncation=0.03,
            trunc_weight=30.0,
            eik_weight=0.3,
            eik_apply_dist=0.0,
            surface_sigma=0.015,
            behind=0.03,
        ),
    )


def init_train_state(params, config: MapConfig, n_slots: int):
    state = init_state(params, OPTIMIZER, n_slots)
    hp = state.opt_state.hyperparams
    hp["learning_rate"] = jnp.asarray(config.optimizer.learning_rate, jnp.float32)
    hp["weight_decay"] = jnp.asarray(config.optimizer.weight_decay, jnp.float32)
    return state


@dataclasses.dataclass(frozen=True)
class SDFMap:
    """A trained SDF: the static architecture and the parameters (weights + region), with queries."""

    network: NetworkConfig
    params: SDFParams
    region: Region

    def _points(self, p_world) -> jax.Array:
        p = jnp.asarray(p_world, self.params.center.dtype)
        if p.ndim == 0 or p.shape[-1] != 3:
            raise ValueError(f"p_world must have shape (..., 3) [m], got {tuple(p.shape)}")
        return p

    def phi(self, p_world) -> jax.Array:
        """phi at points (..., 3) [m] (jitted, batched)."""
        return query.sdf_values(self.network, self.params, self._points(p_world))

    def phi_and_grad(self, p_world):
        """phi (...,) and grad phi (..., 3) by autodiff."""
        return query.sdf_values_and_grads(self.network, self.params, self._points(p_world))

    def normals(self, p_world) -> jax.Array:
        """Unit normals grad phi / ||grad phi|| (Eq. (4)); zero where the gradient vanishes."""
        return query.sdf_normals(self.network, self.params, self._points(p_world))

    def as_function(self) -> jax.tree_util.Partial:
        """The pure, jit-able sdf_fn(p_world (N, 3)) -> (N,); pass it into jitted code as an argument."""
        return query.as_function(self.network, self.params)

    def mesh(self, voxel_size: float = 0.004):
        """Marching-cubes mesh of the zero level set over the region (trimesh.Trimesh)."""
        from osvp_jax.sdf.mesh import extract_mesh

        return extract_mesh(self, voxel_size)

    def voxelize(self, voxel_size: float = 0.005):
        """Occupancy grid and surface points with normals (osvp_jax.sdf.mesh.VoxelGrid)."""
        from osvp_jax.sdf.mesh import voxelize

        return voxelize(self, voxel_size)

    def params_finite(self) -> bool:
        return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(self.params))
