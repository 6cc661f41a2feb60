"""The two uses of one training code path: the prior M_p from one frame (`fit_prior`, Section IV-B)
and the online map M_c from the stream of frames (`OnlineMap`, Section IV-D).

How the prior closes the shape behind the visible surface (one frame sees only the front):

1. *Object region.* phi = max(network, box SDF of the region): outside the region box phi > 0
   (free space), so the zero level set is bounded and marching cubes over a grid that covers the
   region returns a closed mesh. By default the region is the bounding box of the visible points
   and their mirror images (below), plus `region_margin`.
2. *Closing prior (mirror symmetry).* Each visible point p_i is mirrored through the plane
   perpendicular to the mean viewing direction a at the depth of the farthest visible point
   (t_max): the assumed back surface lies 2 (t_max - t_i) behind p_i along a (at least
   `min_thickness`). Along each ray, samples between the front and this back surface are inside
   (negative bound), samples beyond it outside again; both front and back points enter the
   batch-distance bound.
3. *Free space around the silhouette.* Samples spread over the region are projected into the
   frame: in front of the measured depth, or on a pixel without an object (or, with
   `invalid_is_free`, without a measurement) they are free; between front and back, inside.

The online map uses the same step without 2 and 3: iSDF's multi-view mode with keyframes and a
replay window (the latest `n_recent` frames + `n_keyframes` keyframes drawn by their loss).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from osvp_jax.frames import Frame, backproject
from osvp_jax.sdf import query
from osvp_jax.sdf.network import NetworkConfig, SDFParams, cpu_network, init_params, isdf_network
from osvp_jax.sdf.training import (
    BIG,
    LossParams,
    ProjectionImage,
    RayStore,
    SampleConfig,
    TrainState,
    init_state,
    loss_params,
    make_optimizer,
    render_depth,
    train_steps,
)

_OPTIMIZER = make_optimizer()  # one object: a static argument that never changes identity


class BadFrameError(ValueError):
    """A frame that cannot be used: no valid depth, a bad pose, or no measurement of the object."""


@dataclasses.dataclass(frozen=True)
class Region:
    """Axis-aligned object region in the world frame: centre and half extents [m]."""

    center: tuple[float, float, float]
    half_extent: tuple[float, float, float]

    def __post_init__(self):
        c, h = np.asarray(self.center, float), np.asarray(self.half_extent, float)
        if c.shape != (3,) or h.shape != (3,) or not (np.all(np.isfinite(c)) and np.all(np.isfinite(h))):
            raise ValueError(f"Region needs finite 3-vectors, got center={self.center}, half_extent={self.half_extent}")
        if np.any(h <= 0):
            raise ValueError(f"Region.half_extent must be positive, got {self.half_extent}")

    @classmethod
    def from_points(cls, p_world: np.ndarray, margin: float) -> Region:
        lo, hi = p_world.min(0) - margin, p_world.max(0) + margin
        return cls(tuple((lo + hi) / 2), tuple(np.maximum((hi - lo) / 2, 1e-3)))

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.center) - np.asarray(self.half_extent)

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.center) + np.asarray(self.half_extent)

    def contains(self, p: np.ndarray, tol: float = 0.0) -> np.ndarray:
        inside = (p >= self.lo - tol) & (p <= self.hi + tol)
        return inside[..., 0] & inside[..., 1] & inside[..., 2]  # faster than all(axis=-1) on (N, 3)


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """Network, samples and schedule of an SDF map. Hashable; the floats become arrays at call time."""

    network: NetworkConfig
    samples: SampleConfig
    rays_stored: int = 2048  # rays kept per frame (sets the ray store's shape)
    max_keyframes: int = 16
    steps_keyframe: int = 60  # steps after a new keyframe
    steps_frame: int = 10  # steps after an ordinary frame
    # Step budget of one OnlineMap.update: None runs every step a frame asks for at once (the frame's
    # steps_keyframe or steps_frame); n runs at most n and carries the rest over to the next updates
    # (and to OnlineMap.train / catch_up), so a keyframe's extra steps are spread over the frames after
    # it and every update's latency is bounded (iSDF trains continuously beside the stream instead).
    max_steps_per_update: int | None = None
    prior_steps: int = 300  # steps of fit_prior
    prior_rays: int = 200  # fit_prior: rays per step
    prior_back: int = 4  # fit_prior: samples per ray around the assumed back surface
    prior_region: int = 256  # fit_prior: samples per step spread over the region
    keyframe_rays: int = 400  # test rays of the keyframe check
    keyframe_tol: float = 0.12  # relative depth error counted as "explained"
    keyframe_fraction: float = 0.65  # keyframe if fewer than this fraction is explained
    min_object_rays: int = 20  # fewer object rays: the frame misses the object
    learning_rate: float = 4e-4
    weight_decay: float = 0.012
    truncation: float = 0.1
    trunc_weight: float = 30.0
    eik_weight: float = 0.27
    eik_apply_dist: float = 0.1
    grad_weight: float = 0.02
    surface_sigma: float = 0.1
    behind: float = 0.1
    region_margin: float = 0.03  # prior: around the visible + mirrored points [m]
    min_thickness: float = 0.02  # prior: least assumed depth of the object behind a visible point [m]
    invalid_is_free: bool = True  # prior: pixels without depth look through free space

    def loss_params(self, dtype=jnp.float32) -> LossParams:
        return loss_params(
            self.truncation,
            self.trunc_weight,
            self.eik_weight,
            self.eik_apply_dist,
            self.grad_weight,
            self.surface_sigma,
            self.behind,
            dtype,
        )


def isdf_preset() -> MapConfig:
    """iSDF's Franka configuration: 6 x 256 network, 5-frame window x 200 rays x 27 samples."""
    return MapConfig(network=isdf_network(), samples=SampleConfig(), prior_steps=200)


def cpu_preset() -> MapConfig:
    """The CPU preset: 4 x 64 network and object-scale sampling (benchmarks/README.md has the numbers)."""
    return MapConfig(
        network=cpu_network(),
        samples=SampleConfig(n_recent=2, n_keyframes=2, rays_per_frame=64, n_stratified=6, n_surface=6),
        steps_keyframe=12,
        steps_frame=6,
        prior_steps=250,
        prior_rays=128,
        learning_rate=1e-3,
        weight_decay=1e-4,
        truncation=0.03,
        trunc_weight=30.0,
        eik_weight=0.3,
        eik_apply_dist=0.0,
        surface_sigma=0.015,
        behind=0.03,
    )


def prior_samples(config: MapConfig) -> SampleConfig:
    """The one-frame variant of the config's samples: one window slot, back-surface and region samples."""
    return dataclasses.replace(
        config.samples,
        n_recent=1,
        n_keyframes=0,
        rays_per_frame=config.prior_rays,
        n_back=config.prior_back,
        n_region=config.prior_region,
    )


_RAY_COLUMNS = 10  # origin (3), direction (3), depth, back, t_near, t_far


class FrameRays(NamedTuple):
    """A frame's stored rays, padded to rays_stored, as one (R, 10) float32 array (one host -> device copy)."""

    packed: np.ndarray

    origin = property(lambda self: self.packed[:, 0:3])
    direction = property(lambda self: self.packed[:, 3:6])
    depth = property(lambda self: self.packed[:, 6])
    back = property(lambda self: self.packed[:, 7])
    t_near = property(lambda self: self.packed[:, 8])
    t_far = property(lambda self: self.packed[:, 9])


def check_frame(frame: Frame, name: str = "frame") -> None:
    """Raise BadFrameError naming what is wrong with `frame`."""
    if not isinstance(frame, Frame):
        raise BadFrameError(f"{name} must be an osvp_jax.frames.Frame, got {type(frame).__name__}")
    T = np.asarray(frame.T_world_cam, float)
    if not np.all(np.isfinite(T)):
        raise BadFrameError(f"{name}.T_world_cam has non-finite entries")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1) > 1e-3:
        raise BadFrameError(f"{name}.T_world_cam's rotation is not orthonormal")
    valid = frame.valid()
    if not valid.any():
        raise BadFrameError(f"{name}.depth has no valid pixel (all {valid.size} are 0, negative, NaN or inf)")


def _ray_box(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    t1, t2 = (lo - o) * inv, (hi - o) * inv
    enter, leave = np.minimum(t1, t2), np.maximum(t1, t2)
    enter = np.maximum(np.maximum(enter[:, 0], enter[:, 1]), enter[:, 2])  # faster than max(-1) on (N, 3)
    return np.maximum(enter, 0.0), np.minimum(np.minimum(leave[:, 0], leave[:, 1]), leave[:, 2])


def host_rng(key) -> np.random.Generator:
    """A NumPy generator seeded by a JAX PRNG key (typed or raw uint32): host-side draws, no device call."""
    data = jax.random.key_data(key) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.random.default_rng(np.asarray(data, np.uint32).ravel().tolist())


def frame_rays(
    frame: Frame,
    region: Region | None,
    config: MapConfig,
    rng: np.random.Generator,
    closing: bool,
    name="frame",
    image: bool = True,
):
    """Rays of `frame` that pass through the object region, at most `config.rays_stored` of them
    (a uniform draw by `rng` when more hit it).

    With `closing`, the assumed back surface of the prior (mirror through the farthest visible
    depth along the mean viewing direction) is attached to each object ray. Returns the region
    actually used (estimated from the points when `region` is None), the FrameRays and the
    projection image (None unless `image`: only the prior labels samples by projection).
    """
    check_frame(frame, name)
    p, d = backproject(frame)
    T = np.asarray(frame.T_world_cam, float)
    o = np.broadcast_to(T[:3, 3], p.shape)
    D = np.sqrt(np.einsum("ij,ij->i", p - o, p - o))
    is_obj = np.ones(len(p), bool) if region is None else region.contains(p, 1e-6)
    n_obj = int(is_obj.sum())
    if n_obj < config.min_object_rays:
        raise BadFrameError(
            f"{name} misses the object: {n_obj} of {len(p)} valid pixels hit the object region "
            f"(need {config.min_object_rays})"
        )
    back = np.full(len(p), BIG)
    back_pts = np.zeros((0, 3))
    if closing:
        a = d[is_obj].mean(0)
        a /= np.linalg.norm(a)
        t = (p[is_obj] - o[is_obj]) @ a
        t_max = np.quantile(t, 0.98)
        thick = np.maximum(2.0 * (t_max - t), config.min_thickness)
        back[is_obj] = D[is_obj] + thick / np.maximum(d[is_obj] @ a, 0.2)
        back_pts = o[is_obj] + back[is_obj, None] * d[is_obj]
    if region is None:
        region = Region.from_points(np.concatenate([p[is_obj], back_pts]), config.region_margin)
        is_obj = region.contains(p, 1e-6)
    t0, t1 = _ray_box(o, d, region.lo, region.hi)
    keep = np.flatnonzero((t1 > t0) & (t0 < D))
    if len(keep) > config.rays_stored:
        keep = keep[np.sort(rng.choice(len(keep), config.rays_stored, replace=False))]
    Dk, bk, t0k = D[keep], back[keep], t0[keep]
    t_far = np.maximum(np.minimum(np.where(bk < 0.5 * BIG, bk, Dk) + config.behind, t1[keep]), t0k)
    packed = np.zeros((config.rays_stored, _RAY_COLUMNS), np.float32)
    packed[:, 6:8] = (1.0, BIG)  # padding: depth 1, no back surface, empty [t_near, t_far]
    packed[: len(keep)] = np.column_stack([o[keep], d[keep], Dk, bk, t0k, t_far])
    rays = FrameRays(packed)
    if not image:
        return region, rays, None
    # Projection image (prior): front and back z-depth per pixel; background surfaces have no inside.
    K = frame.intrinsics
    depth_z = np.where(frame.valid(), np.asarray(frame.depth, np.float64), 0.0)
    back_z = depth_z.copy()
    if closing:
        v_idx, u_idx = np.nonzero(frame.valid())
        obj_pix = region.contains(p, 1e-6) & (back < 0.5 * BIG)
        bz = ((o + back[:, None] * d - T[:3, 3]) @ T[:3, :3])[:, 2]
        back_z[v_idx[obj_pix], u_idx[obj_pix]] = bz[obj_pix]
    img = ProjectionImage(
        jnp.asarray(depth_z, jnp.float32),
        jnp.asarray(back_z, jnp.float32),
        jnp.asarray(T[:3, :3], jnp.float32),
        jnp.asarray(T[:3, 3], jnp.float32),
        jnp.asarray([K.fx, K.fy, K.cx, K.cy], jnp.float32),
        jnp.asarray(bool(config.invalid_is_free)),
    )
    return region, rays, img


def _dummy_image() -> ProjectionImage:
    z = jnp.zeros((1, 1), jnp.float32)
    return ProjectionImage(z, z, jnp.eye(3), jnp.zeros(3), jnp.ones(4), jnp.asarray(False))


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


def fit_prior(frame: Frame, config: MapConfig | None = None, key=None, region: Region | None = None) -> SDFMap:
    """M_p: the SDF of the object predicted from one depth frame (Section IV-B).

    Args:
      frame: the initial frame (depth [m], intrinsics, T_world_cam).
      config: a MapConfig (default `cpu_preset()`); `prior_steps` AdamW steps are taken.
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
    state = _init_state(params, config, 1)
    store = _store([rays], config.rays_stored)
    state, loss = train_steps(
        state,
        params,
        store,
        jnp.zeros((1,), jnp.int32),
        jnp.ones((1,), bool),
        img,
        config.loss_params(),
        config.prior_steps,
        k_train,
        net_cfg=config.network,
        cfg=samples,
        optimizer=_OPTIMIZER,
    )
    if not np.isfinite(float(loss)):
        warnings.warn("fit_prior: training steps were rejected (non-finite loss); the prior may be poor")
    return SDFMap(config.network, params._replace(net=state.net), region)


def _init_state(params, config: MapConfig, n_slots: int):
    state = init_state(params, _OPTIMIZER, n_slots)
    hp = state.opt_state.hyperparams
    hp["learning_rate"] = jnp.asarray(config.learning_rate, jnp.float32)
    hp["weight_decay"] = jnp.asarray(config.weight_decay, jnp.float32)
    return state


class UpdateInfo(NamedTuple):
    used: bool  # False: the frame was skipped (with a warning)
    keyframe: bool
    steps: int  # training steps this update ran
    loss: float  # mean loss of the last step (NaN if skipped or no step ran)
    explained: float  # keyframe check: fraction of test rays whose rendered depth was within tolerance
    pending: int = 0  # steps owed after this update (carried over under MapConfig.max_steps_per_update)


class _Schedule(NamedTuple):
    """The keyframe test's and the step schedule's numbers (arrays: changing them never recompiles)."""

    steps: jax.Array  # int32 [steps_keyframe, steps_frame, step budget per update, explained test rays needed]
    keyframe_tol: jax.Array  # () relative depth error counted as explained


def _schedule(config: MapConfig, budget: int | None) -> _Schedule:
    """The config's schedule with `budget` steps per update (None: no budget). The explained test rays
    needed for "no keyframe" are the least count with count / keyframe_rays >= keyframe_fraction."""
    n = config.keyframe_rays
    needed = sum(k / n < config.keyframe_fraction for k in range(n + 1))
    steps = [config.steps_keyframe, config.steps_frame, 2**30 if budget is None else budget, needed]
    return _Schedule(jnp.asarray(steps, jnp.int32), jnp.asarray(config.keyframe_tol, jnp.float32))


class _Replay(NamedTuple):
    """OnlineMap's replay window, resident on the device and donated to each update."""

    store: RayStore  # (slots, rays_stored): the latest n_recent frames, then the keyframes
    recent: jax.Array  # (n_recent,) int32 slots of the latest frames, newest last (repeated while fewer)
    keyframe_mask: jax.Array  # (slots,) bool
    n_keyframes: jax.Array  # () int32
    n_frames: jax.Array  # () int32 frames stored so far
    key: jax.Array  # PRNG key of the updates (keyframe test and training)


def _empty_replay(n_slots: int, config: MapConfig, key) -> _Replay:
    R, n_recent = config.rays_stored, config.samples.n_recent
    store = RayStore(
        jnp.zeros((n_slots, R, 3)),
        jnp.zeros((n_slots, R, 3)),
        jnp.ones((n_slots, R)),
        jnp.full((n_slots, R), BIG),
        jnp.zeros((n_slots, R)),
        jnp.zeros((n_slots, R)),
        jnp.zeros((n_slots,), jnp.int32),
    )
    return _Replay(
        store,
        jnp.zeros((n_recent,), jnp.int32),
        jnp.zeros((n_slots,), bool),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
        key,
    )


def _recent_slots(n_frames, n_recent: int):
    """The window's recent slots after `n_frames` frames (frame i in slot i % n_recent): the latest
    min(n_frames, n_recent) slots, oldest first, repeated cyclically so that the newest comes last."""
    n = jnp.minimum(n_frames, n_recent)
    p = jnp.arange(n_recent, dtype=jnp.int32)
    return ((n_frames - n + (p - n_recent) % n) % n_recent).astype(jnp.int32)


def _write(store: RayStore, slot, rays, count) -> RayStore:
    return RayStore(*(a.at[slot].set(r) for a, r in zip(store[:-1], rays)), store.count.at[slot].set(count))


@functools.partial(
    jax.jit, static_argnames=("net_cfg", "cfg", "keyframe_rays", "optimizer"), donate_argnames=("replay",)
)
def _online_update(
    replay: _Replay,
    state: TrainState,
    params: SDFParams,
    frame,
    pending,
    schedule: _Schedule,
    lp: LossParams,
    img: ProjectionImage,
    *,
    net_cfg: NetworkConfig,
    cfg: SampleConfig,
    keyframe_rays: int,
    optimizer,
):
    """OnlineMap.update's device part in one call: store the frame's rays (`frame`, packed (R, 10)), the
    keyframe test, the keyframe's slot and the training steps (`pending` steps owed before the frame).

    Returns the new replay window and state and, as one float32 array (one host sync), [loss of the last
    step, keyframe, steps run, test rays explained, steps pending, keyframes stored].
    """
    n_recent = cfg.n_recent
    steps_keyframe, steps_frame, budget, needed = schedule.steps
    o, d = frame[:, 0:3], frame[:, 3:6]
    D, back, t0, t1 = (frame[:, i] for i in range(6, 10))
    n = jnp.sum(t1 > t0).astype(jnp.int32)
    key, k_check, k_train = jax.random.split(replay.key, 3)
    # Keyframe test: how many test rays have a sphere-traced depth within keyframe_tol (0 before the
    # first keyframe); fewer than needed (count / keyframe_rays < keyframe_fraction): a keyframe.
    idx = jax.random.randint(k_check, (keyframe_rays,), 0, n)
    t = render_depth(params._replace(net=state.net), o[idx], d[idx], t0[idx], t1[idx], net_cfg=net_cfg)
    n_explained = jnp.sum(jnp.abs(t - D[idx]) / D[idx] < schedule.keyframe_tol) * (replay.n_keyframes > 0)
    is_kf = n_explained < needed
    # A new keyframe takes the next free slot, else replaces the best-explained (lowest loss) but the first.
    slots = jnp.arange(replay.keyframe_mask.shape[0])
    fl, n_kf = state.frame_loss, replay.n_keyframes
    replaceable = replay.keyframe_mask & (slots > n_recent)
    has_free = n_kf < slots.shape[0] - n_recent  # max_keyframes
    kslot = jnp.where(has_free, n_recent + n_kf, jnp.argmin(jnp.where(replaceable, fl, jnp.inf)))
    keep_kf = is_kf & (has_free | jnp.any(replaceable))
    rays, slot = (o, d, D, back, t0, t1), replay.n_frames % n_recent
    store = _write(replay.store, slot, rays, n)
    store = _write(store, jnp.where(keep_kf, kslot, slot), rays, n)  # no keyframe: slot again
    state = state._replace(frame_loss=jnp.where(keep_kf, fl.at[kslot].set(jnp.maximum(fl.max(), 1.0)), fl))
    kf_mask = replay.keyframe_mask | (keep_kf & (slots == kslot))
    n_kf = (n_kf + (keep_kf & has_free)).astype(jnp.int32)
    n_frames = replay.n_frames + 1
    recent = _recent_slots(n_frames, n_recent)
    # Training: the frame's steps plus those pending, at most the budget.
    owed = pending + jnp.where(is_kf, steps_keyframe, steps_frame)
    steps = jnp.minimum(owed, budget)
    state, loss = train_steps(
        state, params, store, recent, kf_mask, img, lp, steps, k_train, net_cfg=net_cfg, cfg=cfg, optimizer=optimizer
    )
    info = jnp.stack([jnp.asarray(v, jnp.float32) for v in (loss, is_kf, steps, n_explained, owed - steps, n_kf)])
    return _Replay(store, recent, kf_mask, n_kf, n_frames, key), state, info


class OnlineMap:
    """M_c: iSDF's multi-view map learned online from a stream of frames (Section IV-D).

    `update(frame)` stores the frame's rays, decides whether it is a keyframe (fewer than
    `keyframe_fraction` of `keyframe_rays` test rays rendered within `keyframe_tol` relative depth
    error), and takes `steps_keyframe` or `steps_frame` AdamW steps over the window (with
    `MapConfig.max_steps_per_update`, at most that many now; the rest stay `pending_steps` and run in
    the next updates, `train` or `catch_up`). Unusable frames are skipped with a warning and leave the
    map unchanged. `map` is the current SDFMap. With `warm_up` (default) the constructor compiles the
    update and the training loop, so that no update pays for compilation.

    The ray store stays on the device; an update is one jitted call (`_online_update`: keyframe test,
    slot choice, training) and one host sync, after the frame's rays are computed in NumPy.
    """

    def __init__(self, region: Region, config: MapConfig | None = None, key=None, warm_up: bool = True):
        if not isinstance(region, Region):
            raise TypeError(f"region must be a Region (e.g. the prior's .region), got {type(region).__name__}")
        self.config = cpu_preset() if config is None else config
        if self.config.samples.n_recent < 1:
            raise ValueError("OnlineMap needs config.samples.n_recent >= 1")
        budget = self.config.max_steps_per_update
        if budget is not None and (not isinstance(budget, int) or budget < 1):
            raise ValueError(f"MapConfig.max_steps_per_update must be None or a positive int, got {budget!r}")
        key = jax.random.key(0) if key is None else key
        self._key, k_init, k_updates, k_rays = jax.random.split(key, 4)
        self._rng = host_rng(k_rays)  # draws the stored rays of frames with more than rays_stored
        self.region = region
        c = self.config
        self.n_slots = c.samples.n_recent + c.max_keyframes
        params = init_params(c.network, k_init, region.center, region.half_extent)
        self._params = params
        self._state = _init_state(params, c, self.n_slots)
        self._replay = _empty_replay(self.n_slots, c, k_updates)
        self.n_frames = 0
        self._n_keyframes = 0
        self._pending = 0
        self._lp = c.loss_params()
        self._schedule = _schedule(c, budget)
        self._no_image = _dummy_image()
        if warm_up:
            self._warm_up()

    def _warm_up(self) -> None:
        """Compile the update (run with a step budget of 0 on a fresh replay window; its outputs are
        dropped) and train_steps (run for 0 steps) for the shapes they see. Consumes no PRNG key."""
        c = self.config
        fresh = _empty_replay(self.n_slots, c, jax.random.fold_in(self._replay.key, 0))
        frame = np.zeros((c.rays_stored, _RAY_COLUMNS), np.float32)
        jax.block_until_ready(self._device_update(fresh, frame, 0, _schedule(c, 0)))
        jax.block_until_ready(self._train_steps(0, self._key))

    @property
    def pending_steps(self) -> int:
        """Training steps owed to the frames so far and not yet run (see MapConfig.max_steps_per_update)."""
        return self._pending

    @property
    def map(self) -> SDFMap:
        return SDFMap(self.config.network, self._params._replace(net=self._state.net), self.region)

    @property
    def n_keyframes(self) -> int:
        return self._n_keyframes

    def update(self, frame: Frame) -> UpdateInfo:
        """Learn from one more frame (incremental). Returns UpdateInfo; skips bad frames with a warning."""
        c = self.config
        try:
            _, rays, _ = frame_rays(frame, self.region, c, self._rng, closing=False, image=False)
        except BadFrameError as err:
            warnings.warn(f"OnlineMap.update: skipped a frame: {err}", stacklevel=2)
            return UpdateInfo(False, False, 0, float("nan"), float("nan"), self._pending)
        self._replay, self._state, info = self._device_update(self._replay, rays.packed, self._pending, self._schedule)
        loss, is_kf, steps, n_explained, pending, n_kf = np.asarray(info).tolist()
        self.n_frames += 1
        self._pending, self._n_keyframes = int(pending), int(n_kf)
        return UpdateInfo(True, bool(is_kf), int(steps), loss, n_explained / c.keyframe_rays, self._pending)

    def _device_update(self, replay: _Replay, frame: np.ndarray, pending: int, schedule: _Schedule):
        c = self.config
        return _online_update(
            replay,
            self._state,
            self._params,
            frame,
            np.int32(pending),
            schedule,
            self._lp,
            self._no_image,
            net_cfg=c.network,
            cfg=c.samples,
            keyframe_rays=c.keyframe_rays,
            optimizer=_OPTIMIZER,
        )

    def _train_steps(self, n_steps: int, key):
        c, r = self.config, self._replay
        return train_steps(
            self._state,
            self._params,
            r.store,
            r.recent,
            r.keyframe_mask,
            self._no_image,
            self._lp,
            n_steps,
            key,
            net_cfg=c.network,
            cfg=c.samples,
            optimizer=_OPTIMIZER,
        )

    def train(self, n_steps: int) -> float:
        """Extra steps over the stored frames without a new one (e.g. while the robot waits).

        They count against `pending_steps`. Returns the mean loss of the last step. Raises ValueError
        before the first frame.
        """
        if self.n_frames == 0:
            raise ValueError("OnlineMap.train: no frame yet; call update(frame) first")
        if int(n_steps) < 0:
            raise ValueError(f"n_steps must be >= 0, got {n_steps}")
        self._pending = max(self._pending - int(n_steps), 0)
        self._key, key = jax.random.split(self._key)
        self._state, loss = self._train_steps(int(n_steps), key)
        return float(loss)

    def catch_up(self) -> float:
        """Run the `pending_steps` now (e.g. when the robot stops); the loss of the last step (NaN if none)."""
        if self._pending == 0:
            return float("nan")
        return self.train(self._pending)
