"""Self-supervised SDF training from depth frames, as in iSDF (ref. [20]; Sections IV-B and IV-D).

Each step draws rays from a window of stored frames, places samples along them (stratified
free-space samples and samples around the measured depth), bounds |phi| at each sample (ray bound
and batch-distance bound), and takes one AdamW step on

    L = mean( free-space loss  [bound > t]:  max(ReLU(s phi - |b|), exp(-5 s phi) - 1)
            + truncation loss  [bound <= t]: w_trunc |phi - b|
            + eikonal loss     [|b| > d_eik]: w_eik | ||grad phi|| - 1 |
            + gradient loss    [optional]:    w_grad (1 - cos(grad phi, s (x - nearest surface point))) ),

b the signed bound and s = sign(b). For the prior (one frame, `closing` rays) the samples behind
the visible surface up to an assumed back surface are inside (b < 0), and extra samples spread
over the object region are labelled by projecting them into the frame.

Everything that sets shapes is in the static `SampleConfig`; loss weights, learning rate and step
counts are arrays or loop bounds, so changing them never recompiles.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from osvp_jax import traced
from osvp_jax.numerics import safe_norm
from osvp_jax.sdf.network import NetworkConfig, SDFParams, sdf

BIG = 1.0e3  # "no back surface" [m]


@dataclasses.dataclass(frozen=True)
class SampleConfig:
    """Sample counts per training step (static: they set shapes)."""

    n_recent: int = 2  # latest frames in the window
    n_keyframes: int = 3  # keyframes drawn per step in proportion to their loss
    rays_per_frame: int = 200  # rays drawn from each window frame
    n_stratified: int = 19  # stratified samples per ray in [t_near, t_far]
    n_surface: int = 8  # the depth itself + (n_surface - 1) samples from N(D, sigma)
    n_back: int = 0  # samples from N(back, sigma) around the assumed back surface (prior)
    n_region: int = 0  # samples uniform in the region, labelled by projection (prior, one frame)
    grad_loss: bool = False  # add the gradient (normal) loss

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name != "grad_loss" and (not isinstance(v, int) or v < 0):
                raise ValueError(f"SampleConfig.{f.name} must be a non-negative int, got {v!r}")
        if self.rays_per_frame < 1 or self.n_recent + self.n_keyframes < 1 or self.n_surface < 1:
            raise ValueError("SampleConfig needs rays_per_frame, n_surface and n_recent + n_keyframes >= 1")

    @property
    def window(self) -> int:
        return self.n_recent + self.n_keyframes

    @property
    def points_per_step(self) -> int:
        per_ray = self.n_stratified + self.n_surface + self.n_back
        return self.window * self.rays_per_frame * per_ray + self.n_region


class LossParams(NamedTuple):
    """Loss weights and sampling distances (arrays: sweeping them never recompiles)."""

    truncation: jax.Array  # t [m]: |b| <= t is the truncation region
    trunc_weight: jax.Array  # w_trunc
    eik_weight: jax.Array  # w_eik
    eik_apply_dist: jax.Array  # d_eik [m]: eikonal only where |b| > d_eik
    grad_weight: jax.Array  # w_grad (used when SampleConfig.grad_loss)
    surface_sigma: jax.Array  # sigma of the samples around the depth [m]
    behind: jax.Array  # stratified samples reach this far behind the (back) surface [m]


def loss_params(
    truncation=0.1,
    trunc_weight=30.0,
    eik_weight=0.27,
    eik_apply_dist=0.1,
    grad_weight=0.02,
    surface_sigma=0.1,
    behind=0.1,
    dtype=jnp.float32,
) -> LossParams:
    """iSDF's Franka-configuration values by default (references.md)."""
    vals = (truncation, trunc_weight, eik_weight, eik_apply_dist, grad_weight, surface_sigma, behind)
    return LossParams(*(jnp.asarray(v, dtype) for v in vals))


class RayStore(NamedTuple):
    """Rays of up to S frames, R rays each, padded (static shapes). Distances along the unit ray [m]."""

    origin: jax.Array  # (S, R, 3) camera centres, world
    direction: jax.Array  # (S, R, 3) unit directions, world
    depth: jax.Array  # (S, R) distance to the measured surface point
    back: jax.Array  # (S, R) distance to the assumed back surface (BIG: none)
    t_near: jax.Array  # (S, R) where the ray enters the object region
    t_far: jax.Array  # (S, R) last stratified sample
    count: jax.Array  # (S,) int, valid rays per frame (packed first)


class ProjectionImage(NamedTuple):
    """One frame as images, for labelling region samples by projection (prior only)."""

    depth_z: jax.Array  # (H, W) front z-depth [m], 0 where no surface
    back_z: jax.Array  # (H, W) back z-depth [m]
    R_world_cam: jax.Array  # (3, 3)
    p_world_cam: jax.Array  # (3,)
    fx_fy_cx_cy: jax.Array  # (4,)
    free_if_invalid: jax.Array  # () bool: pixels without depth see free space


class TrainState(NamedTuple):
    net: dict
    opt_state: optax.OptState
    frame_loss: jax.Array  # (S,) latest mean loss of each stored frame (for keyframe draws)


def make_optimizer(learning_rate=4e-4, weight_decay=0.012) -> optax.GradientTransformation:
    """AdamW with iSDF's Franka settings; hyperparameters live in the state (sweeps do not recompile)."""
    return optax.inject_hyperparams(optax.adamw)(learning_rate=learning_rate, weight_decay=weight_decay)


def init_state(params: SDFParams, optimizer: optax.GradientTransformation, n_slots: int) -> TrainState:
    dtype = params.center.dtype
    return TrainState(params.net, optimizer.init(params.net), jnp.ones((n_slots,), dtype))


def signed_ray_bound(z, depth, back):
    """Signed bound on phi from the ray: D - z before the surface; inside (negative) up to the back."""
    inside = -jnp.minimum(z - depth, back - z)
    return jnp.where(z < depth, depth - z, jnp.where(z <= back, inside, z - back))


def _sample_window(key, store: RayStore, frame_loss, recent, keyframe_mask, cfg: SampleConfig):
    """Slots of one window: the recent ones and keyframes drawn in proportion to their loss."""
    slots = [recent]
    if cfg.n_keyframes:
        w = jnp.where(keyframe_mask & (store.count > 0), jnp.maximum(frame_loss, 1e-6), 0.0)
        has_kf = jnp.sum(w) > 0
        fallback = jnp.where(store.count > 0, 1.0, 0.0)
        p = jnp.where(has_kf, w, fallback)
        p = p / jnp.maximum(jnp.sum(p), 1e-12)
        slots.append(jax.random.choice(key, store.count.shape[0], (cfg.n_keyframes,), p=p))
    return jnp.concatenate(slots)


def _samples(key, store: RayStore, slots, lp: LossParams, cfg: SampleConfig):
    """Points (N, 3), signed ray bounds (N,), sample mask (N,), slot of each sample (N,), surface points."""
    W, R = slots.shape[0], cfg.rays_per_frame
    k_ray, k_strat, k_surf, k_back = jax.random.split(key, 4)
    count = store.count[slots]  # (W,)
    u = jax.random.uniform(k_ray, (W, R))
    idx = jnp.minimum((u * count[:, None]).astype(jnp.int32), jnp.maximum(count[:, None] - 1, 0))

    def take(a):
        return a[slots[:, None], idx]

    o, d = take(store.origin), take(store.direction)  # (W, R, 3)
    D, back, t0, t1 = take(store.depth), take(store.back), take(store.t_near), take(store.t_far)
    ray_ok = jnp.broadcast_to((count > 0)[:, None], (W, R))
    dtype = o.dtype
    zs = []
    if cfg.n_stratified:
        n = cfg.n_stratified
        edges = jnp.arange(n, dtype=dtype) / n
        jitter = jax.random.uniform(k_strat, (W, R, n), dtype) / n
        zs.append(t0[..., None] + (edges + jitter) * (t1 - t0)[..., None])
    noise = jax.random.normal(k_surf, (W, R, cfg.n_surface), dtype).at[..., 0].set(0.0)
    zs.append(D[..., None] + lp.surface_sigma * noise)
    if cfg.n_back:
        zs.append(back[..., None] + lp.surface_sigma * jax.random.normal(k_back, (W, R, cfg.n_back), dtype))
    z = jnp.maximum(jnp.concatenate(zs, axis=-1), 0.0)  # (W, R, P)
    x = o[..., None, :] + z[..., None] * d[..., None, :]
    rb = signed_ray_bound(z, D[..., None], back[..., None])
    P = z.shape[-1]
    mask = jnp.broadcast_to(ray_ok[..., None], (W, R, P))
    slot = jnp.broadcast_to(slots[:, None, None], (W, R, P))
    surf = [o + D[..., None] * d]
    surf_ok = [ray_ok]
    if cfg.n_back:
        has_back = back < 0.5 * BIG
        surf.append(o + jnp.where(has_back, back, D)[..., None] * d)
        surf_ok.append(ray_ok & has_back)
    surf = jnp.concatenate([s.reshape(-1, 3) for s in surf])
    surf_ok = jnp.concatenate([s.reshape(-1) for s in surf_ok])
    return x.reshape(-1, 3), rb.reshape(-1), mask.reshape(-1), slot.reshape(-1), surf, surf_ok


def _region_samples(key, params: SDFParams, img: ProjectionImage, n: int):
    """n points uniform in the region and their labels from the frame: +1 free, -1 inside."""
    dtype = params.center.dtype
    x = params.center + params.half_extent * jax.random.uniform(key, (n, 3), dtype, -1.0, 1.0)
    p_cam = (x - img.p_world_cam) @ img.R_world_cam
    fx, fy, cx, cy = img.fx_fy_cx_cy
    zc = p_cam[:, 2]
    z_safe = jnp.where(zc > 1e-6, zc, 1.0)
    H, W = img.depth_z.shape
    u = jnp.round(fx * p_cam[:, 0] / z_safe + cx).astype(jnp.int32)
    v = jnp.round(fy * p_cam[:, 1] / z_safe + cy).astype(jnp.int32)
    in_img = (zc > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    uc, vc = jnp.clip(u, 0, W - 1), jnp.clip(v, 0, H - 1)
    Dz, Bz = img.depth_z[vc, uc], img.back_z[vc, uc]
    has = in_img & (Dz > 0)
    inside = has & (zc >= Dz) & (zc <= Bz)
    known = has | img.free_if_invalid | ~in_img
    label = jnp.where(inside, -1.0, 1.0).astype(dtype)
    return x, label, known


def _nearest(x, surf, surf_ok):
    """Distance from each x to the nearest valid surface point of the batch, and the offset to it."""
    d2 = jnp.sum((x[:, None, :] - surf[None]) ** 2, axis=-1)
    d2 = jnp.where(surf_ok[None], d2, jnp.inf)
    j = jnp.argmin(d2, axis=1)
    dmin2 = jnp.take_along_axis(d2, j[:, None], 1)[:, 0]
    dist = jnp.sqrt(jnp.where(jnp.isfinite(dmin2), dmin2, BIG**2))
    return dist, x - surf[j]


def sdf_losses(phi, grad, b, mask, lp: LossParams, offset=None, cfg: SampleConfig | None = None):
    """Per-sample iSDF losses (unreduced) from phi, grad phi, signed bounds b and the sample mask."""
    s = jnp.where(b < 0, -1.0, 1.0).astype(phi.dtype)
    ab = jnp.abs(b)
    free = ab > lp.truncation
    free_loss = jnp.maximum(jax.nn.relu(s * phi - ab), jnp.exp(jnp.minimum(-5.0 * s * phi, 20.0)) - 1.0)
    trunc_loss = lp.trunc_weight * jnp.abs(phi - b)
    loss = jnp.where(free, free_loss, trunc_loss)
    gsq = jnp.sum(grad * grad, axis=-1)
    gnorm = safe_norm(grad)
    loss = loss + jnp.where(ab > lp.eik_apply_dist, lp.eik_weight * jnp.abs(gnorm - 1.0), 0.0)
    if cfg is not None and cfg.grad_loss and offset is not None:
        osq = jnp.sum(offset * offset, axis=-1)
        ok = (osq > 1e-12) & (gsq > 1e-12)
        cos = jnp.sum(grad * offset, -1) / jnp.where(ok, jnp.sqrt(osq * gsq), 1.0)
        loss = loss + jnp.where(ok, lp.grad_weight * (1.0 - s * cos), 0.0)
    return jnp.where(mask, loss, 0.0)


def _batch(key, params: SDFParams, store, slots, img, lp, cfg):
    k_s, k_r = jax.random.split(key)
    x, rb, mask, slot, surf, surf_ok = _samples(k_s, store, slots, lp, cfg)
    if cfg.n_region:
        xr, label, known = _region_samples(k_r, params, img, cfg.n_region)
        x = jnp.concatenate([x, xr])
        rb = jnp.concatenate([rb, label * BIG])
        mask = jnp.concatenate([mask, known])
        slot = jnp.concatenate([slot, jnp.full((cfg.n_region,), slots[0])])
    dist, offset = _nearest(x, surf, surf_ok)
    b = jnp.where(rb < 0, -1.0, 1.0) * jnp.minimum(jnp.abs(rb), dist)
    return x, b, mask, slot, offset


def _per_sample(net, params, net_cfg, x, b, mask, offset, lp, cfg):
    p = params._replace(net=net)

    def phi_fn(xx):
        return sdf(net_cfg, p, xx)

    phi, vjp = jax.vjp(phi_fn, x)
    (grad,) = vjp(jnp.ones_like(phi))
    return sdf_losses(phi, grad, b, mask, lp, offset, cfg)


def _step(carry, key, params, store, recent, kf_mask, img, lp, net_cfg, cfg, optimizer):
    state = carry
    k_w, k_b = jax.random.split(key)
    slots = _sample_window(k_w, store, state.frame_loss, recent, kf_mask, cfg)
    x, b, mask, slot, offset = _batch(k_b, params._replace(net=state.net), store, slots, img, lp, cfg)
    n = jnp.maximum(jnp.sum(mask), 1)

    def total(net):
        per = _per_sample(net, params, net_cfg, x, b, mask, offset, lp, cfg)
        return jnp.sum(per) / n, per

    (loss, per), g = jax.value_and_grad(total, has_aux=True)(state.net)
    updates, opt_state = optimizer.update(g, state.opt_state, state.net)
    new_net = optax.apply_updates(state.net, updates)
    ok = jnp.isfinite(loss) & jnp.all(
        jnp.array([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(new_net)])
    )

    def keep(new, old):
        return jax.tree_util.tree_map(lambda a, c: jnp.where(ok, a, c), new, old)

    S = state.frame_loss.shape[0]
    seg_sum = jax.ops.segment_sum(per, slot, num_segments=S)
    seg_n = jax.ops.segment_sum(mask.astype(per.dtype), slot, num_segments=S)
    frame_loss = jnp.where((seg_n > 0) & ok, seg_sum / jnp.maximum(seg_n, 1.0), state.frame_loss)
    new_state = TrainState(keep(new_net, state.net), keep(opt_state, state.opt_state), frame_loss)
    return new_state, jnp.where(ok, loss, jnp.nan)


@traced.jit(static_argnames=("net_cfg", "cfg", "optimizer"))
def train_steps(
    state: TrainState,
    params: SDFParams,
    store: RayStore,
    recent,
    keyframe_mask,
    img: ProjectionImage,
    lp: LossParams,
    n_steps,
    key,
    *,
    net_cfg: NetworkConfig,
    cfg: SampleConfig,
    optimizer: optax.GradientTransformation,
):
    """`n_steps` AdamW steps (a traced loop bound: any count, one compilation).

    Returns the new TrainState and the mean loss of the last step (NaN if every step was rejected:
    a step whose loss or new weights are not finite is not applied).
    """

    def body(i, carry):
        st, _ = carry
        return _step(
            st, jax.random.fold_in(key, i), params, store, recent, keyframe_mask, img, lp, net_cfg, cfg, optimizer
        )

    init = (state, jnp.asarray(jnp.nan, params.center.dtype))
    return jax.lax.fori_loop(0, n_steps, body, init)


@functools.partial(jax.jit, static_argnames=("net_cfg", "n_iter"))
def render_depth(params: SDFParams, origin, direction, t_near, t_far, *, net_cfg: NetworkConfig, n_iter: int = 32):
    """Sphere-traced distance along unit rays (N, 3) from t_near, clipped to [t_near, t_far] [m]."""

    def body(_, t):
        return jnp.clip(t + sdf(net_cfg, params, origin + t[:, None] * direction), t_near, t_far)

    return jax.lax.fori_loop(0, n_iter, body, t_near)
