"""The SDF stage against analytic scenes (a sphere and a box, tests/sdf_scenes.py): accuracy of the
online map and the one-frame prior, closed meshes, autodiff vs finite differences, determinism,
bad frames and compilation counts."""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from osvp_jax import numerics
from osvp_jax import sdf as S
from osvp_jax.sdf import network as N
from osvp_jax.sdf import online as M
from osvp_jax.sdf import training as T
from tests import sdf_scenes as sc

CFG = S.cpu_preset()
EXTRA_STEPS = 250  # after the 10 frames, as while the robot waits at the last view


def _region(shape):
    return S.Region(tuple(np.asarray(shape.center, float)), (0.1, 0.1, 0.1))


def _scheduled(**changes) -> S.MapConfig:
    """CFG with these ScheduleConfig fields changed."""
    return dataclasses.replace(CFG, schedule=dataclasses.replace(CFG.schedule, **changes))


@pytest.fixture(scope="module", params=["sphere", "box"])
def online(request):
    shape = sc.Sphere() if request.param == "sphere" else sc.Box()
    frames = sc.views(shape, 10)
    om = S.OnlineMap(_region(shape), CFG, jax.random.key(1))
    infos = [om.update(f) for f in frames]
    om.train(EXTRA_STEPS)
    return shape, frames, om, infos


@pytest.fixture(scope="module")
def prior():
    shape = sc.Sphere()
    frame = sc.views(shape, 10)[0]
    return shape, frame, S.fit_prior(frame, CFG, jax.random.key(0))


def test_online_map_accuracy(online):
    shape, frames, om, infos = online
    assert all(i.used for i in infos) and infos[0].keyframe and 1 <= om.n_keyframes <= 10
    p, _ = sc.observed_surface(frames, stride=2)  # true surface points seen by the camera
    phi, grad = (np.asarray(a) for a in om.map.phi_and_grad(p))
    assert np.median(np.abs(phi)) <= 3e-3, f"median |phi| on the surface {np.median(np.abs(phi)) * 1e3:.2f} mm"
    n_true = shape.normal(p)
    angle = np.degrees(np.arccos(np.clip(np.sum(np.asarray(om.map.normals(p)) * n_true, -1), -1, 1)))
    # The true normal jumps at the box's edges, which a smooth field cannot follow: compare at
    # least 4 mm from an edge.
    angle = angle[shape.edge_distance(p) > 4e-3]
    assert np.median(angle) <= 10.0, f"median normal error {np.median(angle):.1f} deg"
    # Within 5 cm of the observed surface (1 cm inside to 5 cm outside): ||grad phi|| ~ 1.
    rng = np.random.default_rng(0)
    q = p + rng.uniform(-0.01, 0.05, len(p))[:, None] * n_true
    gnorm = np.linalg.norm(np.asarray(om.map.phi_and_grad(q)[1]), axis=-1)
    assert np.median(np.abs(gnorm - 1)) <= 0.1, f"median | ||grad|| - 1 | = {np.median(np.abs(gnorm - 1)):.3f}"
    # phi against the analytic SDF off the surface, same region (loose: a learned field).
    assert np.median(np.abs(np.asarray(om.map.phi(q)) - shape.sdf(q))) <= 5e-3


def test_prior_visible_surface_and_closed_mesh(prior):
    shape, frame, mp = prior
    p, _ = sc.observed_surface([frame])
    err = np.abs(np.asarray(mp.phi(p)))
    assert np.quantile(err, 0.9) <= 5e-3, f"90% of the visible surface within {np.quantile(err, 0.9) * 1e3:.2f} mm"
    # The closing prior: the centre (never seen) is inside; a point beyond the back is outside.
    c = np.asarray(shape.center)
    view = c - frame.T_world_cam[:3, 3]
    view /= np.linalg.norm(view)
    phi_c, phi_out = np.asarray(mp.phi(np.stack([c, c + 2.5 * shape.radius * view])))
    assert phi_c < -0.01 and phi_out > 0.0
    mesh = mp.mesh(voxel_size=0.004)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # Outside the region phi is at least the distance to the region box (free space), and straight
    # out from the sphere it continues the distance: a camera 0.3 m from the surface reads ~0.3 m.
    far = np.asarray(mp.region.hi) + np.array([0.05, 0.0, 0.0])
    assert float(mp.phi(far[None])[0]) >= 0.05 - 1e-6
    cam = c - (shape.radius + 0.3) * view
    assert abs(float(mp.phi(cam[None])[0]) - 0.3) < 0.01


def test_voxelization_matches_mesh(prior):
    _, _, mp = prior
    vox = mp.voxelize(voxel_size=0.004)
    mesh = mp.mesh(voxel_size=0.004)
    vol_vox = vox.occupancy.sum() * vox.voxel_size**3
    assert abs(vol_vox - mesh.volume) / mesh.volume < 0.1
    np.testing.assert_allclose(
        np.linalg.norm(vox.surface_points - vox.centers(vox.surface_index), axis=-1).max(),
        0.0,
        atol=np.sqrt(3) * vox.voxel_size,
    )
    # Surface points lie on phi = 0 (one projection step) and their normals are unit vectors.
    assert np.median(np.abs(np.asarray(mp.phi(vox.surface_points)))) < 2e-4
    np.testing.assert_allclose(np.linalg.norm(vox.surface_normals, axis=-1), 1.0, atol=1e-5)
    # Mesh vertices lie on phi = 0 to within the marching-cubes interpolation error.
    assert np.median(np.abs(np.asarray(mp.phi(mesh.vertices)))) < 1e-3


def test_observed_part_keeps_the_faces_near_observed_points():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    # observe the upper cap z >= 0.05 (a spherical cap of height h = 0.05: area 2 pi r h, a quarter)
    seen = sphere.vertices[sphere.vertices[:, 2] >= 0.05]
    r = sphere.edges_unique_length.max()  # every face centroid of the cap lies within r of a cap vertex
    part = S.observed_part(sphere, seen, radius=r)
    assert part.triangles_center[:, 2].min() > 0.05 - r  # nothing below the rim's band
    # the cap plus a band of width <= r below its rim (2 pi R r of the sphere's 4 pi R^2)
    assert 0.25 - 0.005 < part.area / sphere.area < 0.25 + r / 0.2 + 0.005
    assert len(S.observed_part(sphere, np.zeros((0, 3)), radius=0.01).faces) == 0
    with pytest.raises(ValueError, match="radius"):
        S.observed_part(sphere, seen, radius=0.0)


def test_isdf_network_matches_numpy_forward(x64):
    cfg = S.isdf_network()
    params = S.init_params(cfg, jax.random.key(3), (0.1, 0.2, 0.3), (1.0, 1.0, 1.0), dtype=jnp.float64)
    net = jax.tree_util.tree_map(np.asarray, params.net)
    x = np.random.default_rng(1).uniform(-0.3, 0.3, (16, 3)) + np.array([0.1, 0.2, 0.3])
    # Independent forward pass: embedding, 3 layers, skip concat, 3 layers, output * 0.14.
    u = (x - np.array([0.1, 0.2, 0.3])) * cfg.input_scale
    proj = u @ N.EMBED_DIRECTIONS.T
    e = np.concatenate([u] + [np.sin(2.0**k * proj) for k in range(cfg.max_freq_log2 + 1)], axis=-1)
    assert e.shape[-1] == cfg.embedding_size == 3 + 21 * 9
    h = e
    for i in range(6):
        if i == 3:
            h = np.concatenate([h, e], -1)
        z = h @ net[f"Dense_{i}"]["kernel"] + net[f"Dense_{i}"]["bias"]
        h = np.logaddexp(0.0, 100.0 * z) / 100.0
    ref = 0.14 * (h @ net["Dense_6"]["kernel"] + net["Dense_6"]["bias"])[:, 0]
    got = np.asarray(N.network_sdf(cfg, params, jnp.asarray(x)))
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    assert net["Dense_3"]["kernel"].shape == (256 + cfg.embedding_size, 256)
    # Embedding directions: 21 unit vectors, no two parallel.
    d = N.EMBED_DIRECTIONS
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.abs(d @ d.T - np.eye(21)).max() < 0.96


def test_input_gradients_match_finite_differences(x64):
    cfg = CFG.network
    params = S.init_params(cfg, jax.random.key(5), (0.5, 0.0, 0.1), (0.1, 0.1, 0.1), dtype=jnp.float64)
    x = np.random.default_rng(2).uniform(-0.08, 0.08, (12, 3)) + np.array([0.5, 0.0, 0.1])
    phi, g = S.sdf_values_and_grads(cfg, params, jnp.asarray(x))
    h = 1e-6
    fd = np.stack(
        [
            (
                np.asarray(S.sdf_values(cfg, params, jnp.asarray(x + h * e)))
                - np.asarray(S.sdf_values(cfg, params, jnp.asarray(x - h * e)))
            )
            / (2 * h)
            for e in np.eye(3)
        ],
        -1,
    )
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-6, atol=1e-8)
    # Also outside the region (phi = box distance + network at the nearest box point), where the
    # network's part is clipped to >= 0: points chosen where it is positive and where it is clipped.
    xo = np.array([[0.75, 0.01, 0.12], [0.5, -0.3, 0.1], [0.7, 0.2, 0.3]])
    phi_o, go = S.sdf_values_and_grads(cfg, params, jnp.asarray(xo))
    fd = np.stack(
        [
            (
                np.asarray(S.sdf_values(cfg, params, jnp.asarray(xo + h * e)))
                - np.asarray(S.sdf_values(cfg, params, jnp.asarray(xo - h * e)))
            )
            / (2 * h)
            for e in np.eye(3)
        ],
        -1,
    )
    np.testing.assert_allclose(np.asarray(go), fd, rtol=1e-6, atol=1e-8)
    # On the box surface the inside and outside formulas agree (continuity).
    xb = np.array([[0.6, 0.02, 0.13]])  # on the face x = center + 0.1
    eps = np.array([[1e-9, 0, 0]])
    a, b = (float(S.sdf_values(cfg, params, jnp.asarray(xb + s * eps))[0]) for s in (-1, 1))
    assert abs(a - b) < 1e-8


def test_normals_are_safe_where_gradient_vanishes(x64):
    cfg = CFG.network
    params = S.init_params(cfg, jax.random.key(0), (0, 0, 0), (1.0, 1.0, 1.0), dtype=jnp.float64)
    zero_out = jax.tree_util.tree_map(jnp.zeros_like, params.net["Dense_4"])
    flat = params._replace(net={**params.net, "Dense_4": zero_out})  # phi = const inside: grad = 0
    x = jnp.asarray(np.random.default_rng(0).uniform(-0.5, 0.5, (5, 3)))
    n = S.sdf_normals(cfg, flat, x)
    np.testing.assert_array_equal(np.asarray(n), 0.0)
    # The normal's own derivative stays finite there (double-where), e.g. for an orientation cost.
    dn = jax.jacfwd(lambda y: S.sdf_normals(cfg, flat, y[None])[0])(x[0])
    assert np.all(np.isfinite(np.asarray(dn)))
    v = jnp.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(np.asarray(numerics.safe_normalize(v)), [[0.6, 0.8, 0], [0, 0, 0]])


def test_same_key_same_parameters_and_different_key_differs():
    frame = sc.views(sc.Box(), 10)[1]
    cfg = dataclasses.replace(CFG, prior=dataclasses.replace(CFG.prior, steps=15))
    a, b = (S.fit_prior(frame, cfg, jax.random.key(7)) for _ in range(2))
    c = S.fit_prior(frame, cfg, jax.random.key(8))
    la, lb, lc = (jax.tree_util.tree_leaves(m.params) for m in (a, b, c))
    assert all(np.array_equal(x, y) for x, y in zip(la, lb))
    assert max(float(jnp.abs(x - y).max()) for x, y in zip(la, lc)) > 1e-4


def test_bad_frames_are_rejected_or_skipped():
    shape = sc.Sphere()
    good = sc.views(shape, 10)
    nan = dataclasses.replace(good[1], depth=np.full_like(good[1].depth, np.nan))
    with pytest.raises(S.BadFrameError, match="depth has no valid pixel"):
        S.fit_prior(nan, CFG)
    bad_pose = dataclasses.replace(good[1], T_world_cam=np.full((4, 4), np.nan))
    with pytest.raises(S.BadFrameError, match="T_world_cam"):
        S.fit_prior(bad_pose, CFG)
    om = S.OnlineMap(_region(shape), CFG, jax.random.key(0))
    om.update(good[0])
    before = jax.tree_util.tree_leaves(om.map.params)
    for bad in (nan, dataclasses.replace(good[1], depth=np.zeros_like(good[1].depth))):
        with pytest.warns(UserWarning, match="skipped a frame"):
            info = om.update(bad)
        assert not info.used
    far = S.OnlineMap(S.Region((2.0, 2.0, 2.0), (0.1, 0.1, 0.1)), CFG)  # the object is not in this region
    with pytest.warns(UserWarning, match="misses the object"):
        assert not far.update(good[0]).used
    assert all(np.array_equal(x, y) for x, y in zip(before, jax.tree_util.tree_leaves(om.map.params)))
    # Partly invalid depth (NaN, inf, negative) is used and leaves the parameters finite.
    d = good[2].depth.copy()
    d[::2] = np.nan
    d[1::4] = np.inf
    d[3::8] = -1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert om.update(dataclasses.replace(good[2], depth=d)).used
    assert om.map.params_finite()
    # One valid pixel: too few for a prior (a BadFrameError that says so); an update uses or skips it, never NaN.
    one = np.full_like(d, np.nan)
    one[d.shape[0] // 2, d.shape[1] // 2] = good[2].depth[d.shape[0] // 2, d.shape[1] // 2]
    one_pixel = dataclasses.replace(good[2], depth=one)
    with pytest.raises(S.BadFrameError, match=r"1 of 1 valid pixels .* \(need \d+\)"):
        S.fit_prior(one_pixel, CFG)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        om.update(one_pixel)
    assert om.map.params_finite()
    with pytest.raises(ValueError, match=r"p_world must have shape \(\.\.\., 3\)"):
        om.map.phi(np.zeros((4, 2)))
    with pytest.raises(TypeError, match="Region"):
        S.OnlineMap((0, 0, 0), CFG)
    with pytest.raises(S.BadFrameError, match="Frame"):
        S.fit_prior(np.zeros((60, 80)), CFG)


def test_a_nonfinite_step_is_not_applied():
    """A poisoned batch (NaN ray origins) gives a NaN loss; the step is dropped, weights stay finite."""
    shape = sc.Sphere()
    om = S.OnlineMap(_region(shape), CFG, jax.random.key(0))
    om.update(sc.views(shape, 10)[0])
    before = jax.tree_util.tree_leaves(om.map.params)
    store = om._replay.store  # poisoned on the device: bypasses the frame checks on purpose
    om._replay = om._replay._replace(store=store._replace(origin=jnp.full_like(store.origin, jnp.nan)))
    assert np.isnan(om.train(3))
    after = jax.tree_util.tree_leaves(om.map.params)
    assert all(np.array_equal(x, y) for x, y in zip(before, after))


def test_sweeping_weights_and_parameters_does_not_recompile():
    shape = sc.Sphere()
    om = S.OnlineMap(_region(shape), CFG, jax.random.key(0))
    om.update(sc.views(shape, 10)[0])
    n0 = T.train_steps._cache_size(), M._online_update._cache_size()
    for i, w in enumerate((0.1, 0.5)):
        om._lp = dataclasses.replace(CFG.loss, eik_weight=w, truncation=0.02 + w / 10).params()
        om._state.opt_state.hyperparams["learning_rate"] = jnp.asarray(w * 1e-3, jnp.float32)
        om.train(2)
        om.update(sc.views(shape, 10)[i + 1])
    budgeted = S.OnlineMap(_region(shape), _scheduled(max_steps_per_update=3, keyframe_tol=0.2))
    assert budgeted.update(sc.views(shape, 10)[0]).steps == 3  # another schedule: same compilation
    assert (T.train_steps._cache_size(), M._online_update._cache_size()) == n0

    @jax.jit
    def consumer(sdf_fn, x):
        return jnp.sum(jnp.exp(-sdf_fn(x) / 0.05))  # the collision term's shape

    x = jnp.zeros((7, 3)) + jnp.asarray(shape.center)
    values = [float(consumer(m.as_function(), x)) for m in (om.map, S.OnlineMap(_region(shape), CFG).map)]
    assert consumer._cache_size() == 1 and values[0] != values[1]
    np.testing.assert_allclose(values[0], float(jnp.sum(jnp.exp(-om.map.phi(x) / 0.05))), rtol=1e-6)


def test_step_budget_carries_keyframe_steps_over():
    """MapConfig.schedule.max_steps_per_update: no update runs more than the budget; the steps a frame
    asks for and does not get are carried over (pending) and run by later updates, train() or catch_up()."""
    shape = sc.Sphere()
    frames = sc.views(shape, 4, 40, 30)
    budget = CFG.schedule.steps_frame  # an ordinary frame's steps: a keyframe's extra steps stay pending
    cfg = _scheduled(max_steps_per_update=budget)
    om = S.OnlineMap(_region(shape), cfg, jax.random.key(0))
    owed = ran = n_kf = 0
    for f in frames:
        info = om.update(f)
        owed += CFG.schedule.steps_keyframe if info.keyframe else CFG.schedule.steps_frame
        ran += info.steps
        n_kf += info.keyframe
        assert info.steps == budget and info.pending == om.pending_steps == owed - ran
    # Each keyframe (the first frame is one) leaves its steps beyond the budget pending.
    extra = n_kf * (CFG.schedule.steps_keyframe - CFG.schedule.steps_frame)
    assert n_kf >= 1 and om.pending_steps == extra > 2
    om.train(2)
    assert om.pending_steps == extra - 2
    assert np.isfinite(om.catch_up()) and om.pending_steps == 0 and np.isnan(om.catch_up())
    assert om.map.params_finite()
    # Without a budget nothing is ever pending (the default, unchanged behaviour).
    plain = S.OnlineMap(_region(shape), CFG, jax.random.key(0), warm_up=False)
    info = plain.update(frames[0])
    assert info.steps == CFG.schedule.steps_keyframe and info.pending == plain.pending_steps == 0
    # A budget of 0: the updates store and test frames without a step; catch_up() runs all they owe.
    deferred = S.OnlineMap(_region(shape), _scheduled(max_steps_per_update=0), jax.random.key(0))
    infos = [deferred.update(f) for f in frames[:2]]
    owed = sum(CFG.schedule.steps_keyframe if i.keyframe else CFG.schedule.steps_frame for i in infos)
    assert [i.steps for i in infos] == [0, 0] and deferred.pending_steps == owed
    np.testing.assert_array_equal(  # no step taken: still the initial network
        np.asarray(deferred.map.phi(jnp.zeros((3, 3)))),
        np.asarray(S.OnlineMap(_region(shape), cfg, jax.random.key(0), warm_up=False).map.phi(jnp.zeros((3, 3)))),
    )
    assert np.isfinite(deferred.catch_up()) and deferred.pending_steps == 0
    with pytest.raises(ValueError, match="max_steps_per_update"):
        S.OnlineMap(_region(shape), _scheduled(max_steps_per_update=-1))


def test_submitted_frames_train_the_map_as_updates_do():
    """OnlineMap.submit (no wait; the steps owed pass from one update to the next on the device) gives
    the map and the step count of update, bit for bit, under a budget that carries steps over."""
    shape = sc.Sphere()
    frames = sc.views(shape, 3, 40, 30)
    cfg = _scheduled(max_steps_per_update=CFG.schedule.steps_frame)
    waited, streamed = (S.OnlineMap(_region(shape), cfg, jax.random.key(0)) for _ in range(2))
    infos = [waited.update(f) for f in frames]
    assert all(streamed.submit(f) for f in frames)
    assert streamed.pending_steps == waited.pending_steps == infos[-1].pending > 0
    assert streamed.n_keyframes == waited.n_keyframes and streamed.n_frames == 3
    x = jnp.asarray(shape.center) + jnp.linspace(-0.1, 0.1, 30).reshape(10, 3)
    assert np.asarray(streamed.map.phi(x)).tobytes() == np.asarray(waited.map.phi(x)).tobytes()


def test_keyframes_beyond_max_replace_all_but_the_first():
    """With every frame a keyframe and 2 keyframe slots: the first keyframe stays, later ones take the
    second slot; a map taken before an update stays usable (the update donates only the ray store)."""
    shape = sc.Sphere()
    frames = sc.views(shape, 4, 40, 30)
    cfg = _scheduled(max_keyframes=2, keyframe_fraction=1.01, steps_keyframe=1, steps_frame=1)
    om = S.OnlineMap(_region(shape), cfg, jax.random.key(0))
    first_slot = cfg.samples.n_recent
    om.update(frames[0])
    first = np.asarray(om._replay.store.direction[first_slot])
    before = om.map
    infos = [om.update(f) for f in frames[1:]]
    assert all(i.keyframe for i in infos) and om.n_keyframes == 2
    np.testing.assert_array_equal(np.asarray(om._replay.store.direction[first_slot]), first)
    assert np.asarray(om._replay.keyframe_mask).sum() == 2
    assert np.isfinite(np.asarray(before.phi(np.zeros((2, 3))))).all()
