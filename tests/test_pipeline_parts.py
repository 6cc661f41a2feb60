"""Parts of the pipeline (osvp_jax.pipeline): finding the object in a frame, its region, the blend of
M_c with M_p, the padding of the executed path. The end-to-end runs are in test_pipeline_e2e.py."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from osvp_jax import world
from osvp_jax.frames import Intrinsics
from osvp_jax.pipeline import PerceptionConfig, PerceptionError, blend_weights, blended_sdf, object_points
from osvp_jax.pipeline import object_region, padded_length
from osvp_jax.pipeline.perception import ObservedPoints, largest_cluster
from osvp_jax.replan import analytic_sdf


@pytest.fixture(scope="module")
def box_scene():
    return world.make_scene("box")


def test_object_points_match_the_true_mask(box_scene, robot):
    q = np.array([0.0, -0.37, 0.0, -2.35, 0.0, 2.07, 1.03])  # camera above the object
    frame, mask = world.render_with_mask(box_scene, q, Intrinsics.realsense_d435(96, 72))
    spheres = (np.asarray(robot.sphere_centers(q)), np.asarray(robot.sphere_radii))
    pts = object_points(frame, PerceptionConfig(), spheres)
    gt = world.GroundTruth.from_scene(box_scene)
    # every point found lies on the object, and almost every object pixel is found
    assert np.abs(gt.sdf(pts)).max() < 2e-3
    assert len(pts) >= 0.95 * mask.sum()


def test_region_contains_the_object_seen_from_the_side(box_scene):
    T = world.default_view(box_scene, distance=0.45, elevation_deg=30.0, azimuth_deg=180.0)
    frame, _ = world.render_with_mask(box_scene, T, Intrinsics.realsense_d435(96, 72))
    pts = object_points(frame, PerceptionConfig())
    region = object_region(pts, frame.T_world_cam, PerceptionConfig())
    verts = box_scene.object_mesh_world.vertices
    above = verts[verts[:, 2] > 0.01]  # the region starts just above the table
    assert region.contains(above, tol=1e-6).all()
    assert np.all(np.asarray(region.half_extent) < 0.2)


def test_no_object_is_an_error(box_scene):
    T = world.look_at([0.2, 0.6, 0.3], [0.2, 1.2, 0.0])  # looking at the empty table
    frame, _ = world.render_with_mask(box_scene, T, Intrinsics.realsense_d435(64, 48))
    with pytest.raises(PerceptionError, match="no object above the table"):
        object_points(frame, PerceptionConfig())


def test_largest_cluster_separates_two_blobs():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 0.005, (200, 3))
    b = rng.normal(0, 0.005, (50, 3)) + [0.2, 0, 0]
    out = largest_cluster(np.concatenate([a, b]), 0.02)
    assert len(out) == 200 and np.abs(out[:, 0]).max() < 0.05


def test_blend_trusts_the_online_map_where_it_has_observed():
    center = jnp.array([0.5, 0.0, 0.1])
    phi_c = analytic_sdf.sphere(center, 0.05)  # M_c: the true sphere
    phi_p = analytic_sdf.sphere(center, 0.04)  # M_p: too small
    # observed: the +x half of the sphere only
    u = np.random.default_rng(1).normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    obs = np.asarray(center) + 0.05 * u[u[:, 0] > 0.2]
    sdf = blended_sdf(phi_c, phi_p, obs, sigma=0.02)
    x_seen = center + jnp.array([[0.3, 0.0, 0.0]])  # 0.25 m off the observed side
    x_unseen = center + jnp.array([[-0.3, 0.0, 0.0]])  # 0.25 m off the unobserved side
    w = blend_weights(phi_c, obs, 0.02, jnp.concatenate([x_seen, x_unseen]))
    assert float(w[0]) > 0.99 and float(w[1]) < 1e-3
    np.testing.assert_allclose(sdf(x_seen), phi_c(x_seen), atol=1e-4)
    np.testing.assert_allclose(sdf(x_unseen), phi_p(x_unseen), atol=1e-4)
    # nothing observed yet: the prior alone, with finite gradients
    far = np.full((16, 3), 1e3)
    g = jax.grad(lambda x: blended_sdf(phi_c, phi_p, far, 0.02)(x).sum())(x_seen)
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(blended_sdf(phi_c, phi_p, far, 0.02)(x_seen), phi_p(x_seen), atol=1e-6)


def test_blend_does_not_recompile_for_new_points():
    phi = analytic_sdf.sphere(jnp.zeros(3), 0.05)
    f = jax.jit(lambda s, x: s(x))
    x = jnp.ones((4, 3))
    for seed in range(3):
        obs = np.random.default_rng(seed).normal(size=(64, 3))
        f(blended_sdf(phi, phi, obs, 0.02), x)
    assert f._cache_size() == 1


def test_observed_points_are_thinned_per_voxel(box_scene):
    T = world.default_view(box_scene)
    frame, _ = world.render_with_mask(box_scene, T, Intrinsics.realsense_d435(96, 72))
    region = object_region(object_points(frame, PerceptionConfig()), T, PerceptionConfig())
    obs = ObservedPoints(region, PerceptionConfig(observed_voxel=0.01, max_observed=64))
    n_new = obs.add(frame)
    assert n_new == len(obs) > 0
    assert obs.add(frame) == 0  # the same frame again adds no voxel
    padded = obs.padded()
    assert padded.shape == (64, 3)
    keys = np.floor(np.asarray(obs._points) / 0.01).astype(int)
    assert len({tuple(k) for k in keys}) == len(obs)  # one point per voxel
    assert np.all(padded[: min(64, len(obs))] < 10.0)  # real points first, padding far away


@pytest.mark.parametrize("n", [20, 21, 255, 256, 300])
def test_padded_length_covers_every_window(n):
    m = padded_length(n, window=20, stride=10)
    assert m % 256 == 0 and m >= n
    assert max(range(0, n, 10)) + 20 <= m
