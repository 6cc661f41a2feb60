"""The SDF stage: neural signed distance fields learned from depth frames, iSDF-style (ref. [20]).

`fit_prior(frame)` gives the geometric prior M_p from one frame (Section IV-B); `OnlineMap.update`
learns M_c from the stream of frames (Section IV-D). Both return an `SDFMap` with phi, grad phi and
normal queries (Eqs. (3)-(5)), `as_function()` for jitted consumers, a marching-cubes mesh and a
voxelization. This stage reads the world only through `osvp_jax.frames.Frame`.
"""

from osvp_jax.sdf.maps import (
    LossConfig,
    MapConfig,
    OptimizerConfig,
    PriorFitConfig,
    ScheduleConfig,
    SDFMap,
    cpu_preset,
    isdf_preset,
)
from osvp_jax.sdf.mesh import VoxelGrid, extract_mesh, observed_part, phi_at, voxelize
from osvp_jax.sdf.network import NetworkConfig, SDFParams, cpu_network, init_params, isdf_network, sdf
from osvp_jax.sdf.online import OnlineMap, UpdateInfo
from osvp_jax.sdf.prior import fit_prior, prior_samples
from osvp_jax.sdf.query import as_function, sdf_apply, sdf_normals, sdf_values, sdf_values_and_grads
from osvp_jax.sdf.rays import BadFrameError, FrameRays, check_frame, frame_rays, host_rng
from osvp_jax.sdf.region import Region
from osvp_jax.sdf.training import LossParams, SampleConfig

__all__ = [
    "BadFrameError",
    "FrameRays",
    "LossConfig",
    "LossParams",
    "MapConfig",
    "NetworkConfig",
    "OnlineMap",
    "OptimizerConfig",
    "PriorFitConfig",
    "Region",
    "SDFMap",
    "SDFParams",
    "SampleConfig",
    "ScheduleConfig",
    "UpdateInfo",
    "VoxelGrid",
    "as_function",
    "check_frame",
    "cpu_network",
    "cpu_preset",
    "extract_mesh",
    "fit_prior",
    "frame_rays",
    "host_rng",
    "init_params",
    "isdf_network",
    "isdf_preset",
    "observed_part",
    "phi_at",
    "prior_samples",
    "sdf",
    "sdf_apply",
    "sdf_normals",
    "sdf_values",
    "sdf_values_and_grads",
    "voxelize",
]
