"""The online map M_c learned from the stream of frames (`OnlineMap`, Section IV-D), with `UpdateInfo`
(what one update did) and its device side: the replay window, the keyframe and step schedule and the
jitted update. It is the second use of the prior's training code path (`osvp_jax.sdf.prior`), without
the closing prior and the free-space samples around the silhouette: iSDF's multi-view mode with
keyframes and a replay window (the latest `n_recent` frames + `n_keyframes` keyframes drawn by their
loss).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from osvp_jax import traced
from osvp_jax.frames import Frame
from osvp_jax.sdf.maps import OPTIMIZER, MapConfig, SDFMap, cpu_preset, init_train_state
from osvp_jax.sdf.network import NetworkConfig, SDFParams, init_params
from osvp_jax.sdf.rays import RAY_COLUMNS, BadFrameError, frame_rays, host_rng
from osvp_jax.sdf.region import Region
from osvp_jax.sdf.training import (
    BIG,
    LossParams,
    ProjectionImage,
    RayStore,
    SampleConfig,
    TrainState,
    render_depth,
    train_steps,
)


def _dummy_image() -> ProjectionImage:
    z = jnp.zeros((1, 1), jnp.float32)
    return ProjectionImage(z, z, jnp.eye(3), jnp.zeros(3), jnp.ones(4), jnp.asarray(False))


class UpdateInfo(NamedTuple):
    used: bool  # False: the frame was skipped (with a warning)
    keyframe: bool
    steps: int  # training steps this update ran
    loss: float  # mean loss of the last step (NaN if skipped or no step ran)
    explained: float  # keyframe check: fraction of test rays whose rendered depth was within tolerance
    pending: int = 0  # steps owed after this update (carried over under MapConfig.schedule.max_steps_per_update)


class UpdateSchedule(NamedTuple):
    """The keyframe test's and the step schedule's numbers (arrays: changing them never recompiles)."""

    steps: jax.Array  # int32 [steps_keyframe, steps_frame, step budget per update, explained test rays needed]
    keyframe_tol: jax.Array  # () relative depth error counted as explained


def update_schedule(config: MapConfig, budget: int | None) -> UpdateSchedule:
    """The config's schedule with `budget` steps per update (None: no budget). The explained test rays
    needed for "no keyframe" are the least count with count / keyframe_rays >= keyframe_fraction."""
    s = config.schedule
    n = s.keyframe_rays
    needed = sum(k / n < s.keyframe_fraction for k in range(n + 1))
    steps = [s.steps_keyframe, s.steps_frame, 2**30 if budget is None else budget, needed]
    return UpdateSchedule(jnp.asarray(steps, jnp.int32), jnp.asarray(s.keyframe_tol, jnp.float32))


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
        jnp.full((n_slots, R), BIG, jnp.ones(()).dtype),  # typed like its neighbours (not weakly typed)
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


@traced.jit(static_argnames=("net_cfg", "cfg", "keyframe_rays", "optimizer"), donate_argnames=("replay",))
def _online_update(
    replay: _Replay,
    state: TrainState,
    params: SDFParams,
    frame,
    pending,
    schedule: UpdateSchedule,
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
    error, all of `MapConfig.schedule`), and takes `steps_keyframe` or `steps_frame` AdamW steps over
    the window (with `max_steps_per_update`, at most that many now; the rest stay `pending_steps` and
    run in the next updates, `train` or `catch_up`; 0: updates only store and test, `train` or
    `catch_up` train). Unusable frames are skipped with a warning and leave the map unchanged. `map`
    is the current SDFMap. With `warm_up` (default) the constructor compiles the update and the
    training loop, so that no update pays for compilation.

    The ray store stays on the device; an update is one jitted call (`_online_update`: keyframe test,
    slot choice, training) and one host sync, after the frame's rays are computed in NumPy.
    `submit(frame)` is the update without the sync: the caller goes on while the map trains.
    """

    def __init__(self, region: Region, config: MapConfig | None = None, key=None, warm_up: bool = True):
        if not isinstance(region, Region):
            raise TypeError(f"region must be a Region (e.g. the prior's .region), got {type(region).__name__}")
        self.config = cpu_preset() if config is None else config
        if self.config.samples.n_recent < 1:
            raise ValueError("OnlineMap needs config.samples.n_recent >= 1")
        budget = self.config.schedule.max_steps_per_update
        if budget is not None and (not isinstance(budget, int) or budget < 0):
            raise ValueError(f"MapConfig.schedule.max_steps_per_update must be None or an int >= 0, got {budget!r}")
        key = jax.random.key(0) if key is None else key
        self._key, k_init, k_updates, k_rays = jax.random.split(key, 4)
        self._rng = host_rng(k_rays)  # draws the stored rays of frames with more than rays_stored
        self.region = region
        c = self.config
        self.n_slots = c.samples.n_recent + c.schedule.max_keyframes
        params = traced.committed(init_params(c.network, k_init, region.center, region.half_extent))
        self._params = params  # committed, like the updates' outputs: a fresh map and a trained one share programs
        self._state = traced.committed(init_train_state(params, c, self.n_slots))
        self._replay = traced.committed(_empty_replay(self.n_slots, c, k_updates))
        self.n_frames = 0
        self._n_keyframes = 0
        self._pending = 0
        self._info = None  # the last update's numbers on the device, not yet read (see submit)
        self._lp = c.loss.params()
        self._schedule = update_schedule(c, budget)
        self._no_image = _dummy_image()
        if warm_up:
            self._warm_up()

    def _warm_up(self) -> None:
        """Compile the update (run with a step budget of 0 on a fresh replay window; its outputs are
        dropped) and train_steps (run for 0 steps) for the shapes they see. Consumes no PRNG key."""
        c = self.config
        fresh = _empty_replay(self.n_slots, c, jax.random.fold_in(self._replay.key, 0))
        frame = np.zeros((c.rays_stored, RAY_COLUMNS), np.float32)
        jax.block_until_ready(self._device_update(fresh, frame, 0, update_schedule(c, 0)))
        jax.block_until_ready(self._train_steps(0, self._key))

    @property
    def pending_steps(self) -> int:
        """Training steps owed to the frames so far and not yet run (see MapConfig.schedule.max_steps_per_update)."""
        self._sync()
        return self._pending

    @property
    def map(self) -> SDFMap:
        return SDFMap(self.config.network, self._params._replace(net=self._state.net), self.region)

    @property
    def n_keyframes(self) -> int:
        self._sync()
        return self._n_keyframes

    def update(self, frame: Frame) -> UpdateInfo:
        """Learn from one more frame (incremental). Returns UpdateInfo; skips bad frames with a warning."""
        if not self._submit(frame):
            return UpdateInfo(False, False, 0, float("nan"), float("nan"), self.pending_steps)
        return self._sync()

    def submit(self, frame: Frame) -> bool:
        """`update` without waiting for it: the update runs in the background (JAX's asynchronous
        dispatch) while the caller goes on, and the map's next use waits for it. Returns whether the
        frame was used (False: skipped with a warning)."""
        return self._submit(frame)

    def _submit(self, frame: Frame) -> bool:
        try:
            _, rays, _ = frame_rays(frame, self.region, self.config, self._rng, closing=False, image=False)
        except BadFrameError as err:
            warnings.warn(f"OnlineMap.update: skipped a frame: {err}", stacklevel=3)  # the caller of update or submit
            return False
        pending = self._pending if self._info is None else self._info[4].astype(jnp.int32)
        self._replay, self._state, self._info = self._device_update(self._replay, rays.packed, pending, self._schedule)
        self.n_frames += 1
        return True

    def _sync(self) -> UpdateInfo | None:
        """Wait for the last submitted update and read its numbers (None if there is none to read)."""
        if self._info is None:
            return None
        loss, is_kf, steps, n_explained, pending, n_kf = np.asarray(self._info).tolist()
        self._info = None
        self._pending, self._n_keyframes = int(pending), int(n_kf)
        explained = n_explained / self.config.schedule.keyframe_rays
        return UpdateInfo(True, bool(is_kf), int(steps), loss, explained, self._pending)

    def _device_update(self, replay: _Replay, frame: np.ndarray, pending, schedule: UpdateSchedule):
        c = self.config
        return _online_update(
            replay,
            self._state,
            self._params,
            frame,
            np.int32(pending) if isinstance(pending, int) else pending,
            schedule,
            self._lp,
            self._no_image,
            net_cfg=c.network,
            cfg=c.samples,
            keyframe_rays=c.schedule.keyframe_rays,
            optimizer=OPTIMIZER,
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
            optimizer=OPTIMIZER,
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
        self._sync()
        self._pending = max(self._pending - int(n_steps), 0)
        self._key, key = jax.random.split(self._key)
        self._state, loss = self._train_steps(int(n_steps), key)
        return float(loss)

    def catch_up(self) -> float:
        """Run the `pending_steps` now (e.g. when the robot stops); the loss of the last step (NaN if none)."""
        if self.pending_steps == 0:
            return float("nan")
        return self.train(self._pending)
