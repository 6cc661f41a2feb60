"""The geometric prior M_p from one frame (`fit_prior`, Section IV-B), with `prior_samples` (the
one-frame variant of a MapConfig's samples) and the ray store it trains on. It is one of the two
uses of one training code path; the other is the online map M_c (`osvp_jax.sdf.online`).

How the prior closes the shape behind the visible surface (one frame sees only the front):

1. *Object region.* phi = max(network, box SDF of the region): outside the region box phi > 0
   (free space), so the zero level set is bounded and marching cubes over a grid that covers the
   region returns a closed mesh. By default the region is the bounding box of the visible points
   and their mirror images (below), plus `MapConfig.prior.region_margin`.
2. *Closing prior (mirror symmetry).* Each visible point p_i is mirrored through the plane
   perpendicular to the mean viewing direction a at the depth of the farthest visible point
   (t_max): the assumed back surface lies 2 (t_max - t_i) behind p_i along a (at least
   `prior.min_thickness`). Along each ray, samples between the front and this back surface are inside
   (negative bound), samples beyond it outside again; both front and back points enter the
   batch-distance bound.
3. *Free space around the silhouette.* Samples spread over the region are projected into the
   frame: in front of the measured depth, or on a pixel without an object (or, with
   `prior.invalid_is_free`, without a measurement) they are free; between front and back, inside.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from osvp_jax.frames import Frame
from osvp_jax.sdf.maps import OPTIMIZER, MapConfig, SDFMap, cpu_preset, init_train_state
from osvp_jax.sdf.network import init_params
from osvp_jax.sdf.rays import FrameRays, frame_rays, host_rng
from osvp_jax.sdf.region import Region
from osvp_jax.sdf.training import BIG, RayStore, SampleConfig, train_steps


def prior_samples(config: MapConfig) -> SampleConfig:
    """The one-frame variant of the config's samples: one window slot, back-surface and region samples."""
    return dataclasses.replace(
        config.samples,
        n_recent=1,
        n_keyframes=0,
        rays_per_frame=config.prior.rays,
        n_back=config.prior.back,
        n_region=config.prior.region,
    )


def _store(rays_list: list[FrameRays], R: int) -> RayStore:
    def stack(field, fill):
        arrs = [getattr(r, field) for r in rays_list]
        return jnp.asarray(np.stack(arrs)) if arrs else jnp.full((0, R), fill)

    return RayStore(
        stack("origin", 0.0),
        stack("direction", 0.0),
        stack("depth", 1.0),
        stack("back", BIG),
        stack("t_near", 0.0),
        stack("t_far", 0.0),
        jnp.asarray([_n_rays(r) for r in rays_list], jnp.int32),
    )


def _n_rays(r: FrameRays) -> int:
    return int(np.count_nonzero(r.t_far > r.t_near))


def fit_prior(frame: Frame, config: MapConfig | None = None, key=None, region: Region | None = None) -> SDFMap:
    """M_p: the SDF of the object predicted from one depth frame (Section IV-B).

    Args:
      frame: the initial frame (depth [m], intrinsics, T_world_cam).
      config: a MapConfig (default `cpu_preset()`); `config.prior.steps` AdamW steps are taken.
      key: PRNG key (default key 0); same key and frame give the same parameters.
      region: the object region; None estimates it from the frame (all valid pixels are the object).
    Raises BadFrameError for an unusable frame (no valid depth, bad pose, object missed).
    """
    config = cpu_preset() if config is None else config
    key = jax.random.key(0) if key is None else key
    k_rays, k_init, k_train = jax.random.split(key, 3)
    region, rays, img = frame_rays(frame, region, config, host_rng(k_rays), closing=True)
    params = init_params(config.network, k_init, region.center, region.half_extent)
    samples = prior_samples(config)
    state = init_train_state(params, config, 1)
    store = _store([rays], config.rays_stored)
    state, loss = train_steps(
        state,
        params,
        store,
        jnp.zeros((1,), jnp.int32),
        jnp.ones((1,), bool),
        img,
        config.loss.params(),
        config.prior.steps,
        k_train,
        net_cfg=config.network,
        cfg=samples,
        optimizer=OPTIMIZER,
    )
    if not np.isfinite(float(loss)):
        warnings.warn("fit_prior: training steps were rejected (non-finite loss); the prior may be poor")
    return SDFMap(config.network, params._replace(net=state.net), region)
