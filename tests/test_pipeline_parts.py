"""Parts of the pipeline (osvp_jax.pipeline): finding the object in a frame, its region, the blend of
M_c with M_p, the padding of the executed path. The end-to-end runs are in test_pipeline_e2e.py."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from osvp_jax import world
from osvp_jax.frames import Frame, Intrinsics
from osvp_jax.pipeline import (
    PerceptionConfig,
    PerceptionError,
    current_surface,
    object_points,
    object_region,
    padded_length,
    surface_box,
    surface_sdf,
)
from osvp_jax.pipeline.perception import FreeSpaceCarving, ObservedPoints, largest_cluster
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


def test_an_object_seen_end_on_keeps_its_mirrored_region_but_a_wall_is_an_error():
    cam = np.eye(4)
    cam[:3, 3] = [0.0, -0.5, 0.1]
    t = np.linspace(0.0, 0.2, 50)  # a 20 cm rod pointing at the camera, 5 cm above the table
    rod = np.stack([0.01 * np.sin(30 * t), -0.1 + t, 0.05 + 0.0 * t], axis=1)
    region = object_region(rod, cam, PerceptionConfig())  # the mirror makes its box 0.4 + 2 x 0.04 m deep
    assert 2 * region.half_extent[1] == pytest.approx(0.4 + 2 * 0.04, abs=1e-6)
    wall = np.concatenate([rod, rod + [0.0, 0.3, 0.0]])  # visible points spanning 0.5 m
    with pytest.raises(PerceptionError, match="visible points span"):
        object_region(wall, cam, PerceptionConfig())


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


def _sphere_points(center, radius, n, seed=0):
    u = np.random.default_rng(seed).normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.asarray(center) + radius * u, u


def test_surface_sdf_matches_the_analytic_sphere_far_and_near():
    center = np.array([0.5, 0.0, 0.1])
    pts, nrm = _sphere_points(center, 0.06, 6000)
    phi = surface_sdf(pts, nrm, tau=0.004)
    exact = analytic_sdf.sphere(jnp.asarray(center), 0.06)
    dirs = _sphere_points(np.zeros(3), 1.0, 50, seed=1)[0]
    for r in (0.31, 0.1, 0.04):  # the camera's range, a collision sphere's, inside
        x = jnp.asarray(center + r * dirs)
        # point spacing on the sphere ~ 1.4 mm: the smooth nearest distance is within 2 mm of phi
        np.testing.assert_allclose(phi(x), exact(x), atol=2e-3)
    x = jnp.asarray(center + 0.31 * dirs)
    g = jax.vmap(jax.grad(lambda p: phi(p[None])[0]))(x)
    cos = np.sum(np.asarray(g) / np.linalg.norm(g, axis=1, keepdims=True) * dirs, axis=1)
    assert cos.min() > 0.9999  # grad phi points along the normal (Eq. 4)


def _naive_surface_phi(points, normals, tau, x):
    """The module docstring's formula with (N, P, 3) differences: an independent reference."""
    diff = x[:, None, :] - points[None]
    d = jnp.sqrt(jnp.sum(diff**2, axis=-1))
    w = jax.nn.softmax(-d / tau, axis=1)
    soft = jnp.sum(w * d, axis=1)
    dist = jnp.min(d, axis=1) + (soft - jax.lax.stop_gradient(soft))
    side = jnp.sum(w * jnp.einsum("pk,npk->np", normals, diff), axis=1)
    return jnp.where(side < 0, -dist, dist)


def test_surface_sdf_matches_the_direct_formula_and_float64_distances(x64):
    center = np.array([0.5, 0.0, 0.1])
    pts, nrm = _sphere_points(center, 0.06, 700)
    pts = np.concatenate([pts, np.full((100, 3), 1e3)])  # padding far away, as current_surface adds
    nrm = np.concatenate([nrm, np.tile([0.0, 0.0, 1.0], (100, 1))])
    dirs = _sphere_points(np.zeros(3), 1.0, 40, seed=3)[0]
    x = np.concatenate([center + r * dirs for r in (0.31, 0.07, 0.03)])  # outside, near, inside

    def ref(x):
        return _naive_surface_phi(jnp.asarray(pts), jnp.asarray(nrm), 0.004, x)

    phi32 = surface_sdf(pts, nrm, tau=0.004)  # float32 arrays, evaluated in float64 here
    phi64 = jax.tree_util.Partial(phi32.func, *(jnp.asarray(a, jnp.float64) for a in phi32.args))
    np.testing.assert_allclose(phi64(jnp.asarray(x)), ref(jnp.asarray(x)), atol=1e-6)
    g = jax.grad(lambda y: phi64(y).sum())(jnp.asarray(x))
    np.testing.assert_allclose(g, jax.grad(lambda y: ref(y).sum())(jnp.asarray(x)), atol=1e-4)
    # in float32 the distance is the float64 nearest distance to within 1 um
    nearest = np.linalg.norm(x[:, None] - pts[None], axis=-1).min(axis=1)
    np.testing.assert_allclose(np.abs(phi32(jnp.asarray(x, jnp.float32))), nearest, atol=1e-6)


def test_surface_sdf_is_negative_only_inside_the_points_box_and_not_deeper_than_its_half_side():
    """A thin leaf (a 10 x 10 cm patch at y = 0 whose normals face -y) in a loose region box: a point
    20 cm on its +y side is behind the leaf, but outside the leaf's own box, so it is outside; in the
    region box it would count as 20 cm deep. A cube of side 10 cm is negative at its centre (5 cm
    deep), and a box no point of which lies deeper than 5 cm is never more negative."""
    g = np.linspace(-0.05, 0.05, 41)
    leaf = np.stack([np.repeat(g, 41), np.zeros(41 * 41), np.tile(g, 41) + 0.1], axis=1) + [0.5, 0.0, 0.0]
    leaf_n = np.tile([0.0, -1.0, 0.0], (len(leaf), 1))
    region = (np.array([0.2, -0.3, -0.2]), np.array([0.8, 0.3, 0.4]))
    behind = jnp.array([[0.5, 0.2, 0.1]])
    assert float(surface_sdf(leaf, leaf_n, box=region)(behind)[0]) < -0.19  # the loose box: "deep inside"
    box = surface_box(np.concatenate([leaf, np.full((5, 3), 1e3)]), *region, margin=0.01)
    np.testing.assert_allclose(box[0], [0.44, -0.01, 0.04], atol=1e-9)  # the padding far away is ignored
    np.testing.assert_allclose(box[1], [0.56, 0.01, 0.16], atol=1e-9)
    np.testing.assert_allclose(surface_sdf(leaf, leaf_n, box=box)(behind), 0.2, atol=1e-6)
    cube = np.concatenate(
        [
            np.roll(np.stack([np.repeat(g, 41), np.tile(g, 41), np.full(41 * 41, s * 0.05)], 1), k, 1)
            for k in range(3)
            for s in (-1.0, 1.0)
        ]
    )
    cube_n = np.concatenate(
        [np.roll(np.tile([0.0, 0.0, s], (41 * 41, 1)), k, 1) for k in range(3) for s in (-1.0, 1.0)]
    )
    phi = surface_sdf(cube, cube_n, box=surface_box(cube, -np.ones(3), np.ones(3), margin=0.0))
    np.testing.assert_allclose(phi(jnp.zeros((1, 3))), -0.05, atol=1e-6)
    tight = surface_sdf(cube, cube_n, box=(-np.full(3, 0.05), np.array([0.05, 0.05, 0.02])))  # deepest: 3.5 cm
    assert float(tight(jnp.zeros((1, 3)))[0]) > 0.0


def test_current_surface_prefers_observed_points_over_the_prior():
    center = np.zeros(3)
    prior, prior_n = _sphere_points(center, 0.04, 2000)  # M_p: too small
    true, true_n = _sphere_points(center, 0.05, 4000, seed=2)
    seen = true[:, 0] > 0.2 * 0.05  # the +x side has been observed
    pts, nrm, n_obs, n_prior = current_surface(true[seen], true_n[seen], prior, prior_n, 0.02, 4096)
    assert pts.shape == nrm.shape == (4096, 3) and n_obs + n_prior <= 4096
    phi = surface_sdf(pts, nrm)
    seen_side = jnp.array([[0.3, 0.0, 0.0]])
    unseen_side = jnp.array([[-0.3, 0.0, 0.0]])
    np.testing.assert_allclose(phi(seen_side), 0.25, atol=2e-3)  # the observed surface
    np.testing.assert_allclose(phi(unseen_side), 0.26, atol=2e-3)  # the prior's
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda x: phi(x).sum())(seen_side))))


def test_surface_sdf_does_not_recompile_for_new_points():
    f = jax.jit(lambda s, x: s(x))
    x = jnp.ones((4, 3))
    for seed in range(3):
        pts, nrm = _sphere_points(np.zeros(3), 0.05, 64, seed)
        f(surface_sdf(pts, nrm), x)
    assert f._cache_size() == 1


def test_observed_points_are_thinned_per_voxel(box_scene):
    T = world.default_view(box_scene)
    frame, _ = world.render_with_mask(box_scene, T, Intrinsics.realsense_d435(96, 72))
    region = object_region(object_points(frame, PerceptionConfig()), T, PerceptionConfig())
    obs = ObservedPoints(region, PerceptionConfig(observed_voxel=0.01))
    n_new = obs.add(frame)
    assert n_new == len(obs) > 0
    assert obs.add(frame) == 0  # the same frame again adds no voxel
    keys = np.floor(np.asarray(obs._points) / 0.01).astype(int)
    assert len({tuple(k) for k in keys}) == len(obs)  # one point per voxel
    assert obs.points().shape == (len(obs), 3) and len(obs.cloud()) > len(obs)


@pytest.mark.parametrize("n", [20, 21, 255, 256, 300])
def test_padded_length_covers_every_window(n):
    m = padded_length(n, window=20, stride=10)
    assert m % 256 == 0 and m >= n
    assert max(range(0, n, 10)) + 20 <= m


def test_point_normals_are_outward_on_a_sphere():
    from osvp_jax.pipeline.perception import point_normals

    pts, u = _sphere_points(np.zeros(3), 0.05, 3000)
    seen = u[:, 0] > 0.3  # the half a camera on +x sees
    n = point_normals(pts[seen], np.array([0.4, 0.0, 0.0]))
    assert np.sum(n * u[seen], axis=1).min() > 0.95


def test_free_space_carving_drops_only_points_the_rays_passed():
    # a camera at (0, 0, 1) looking down (-z) at a wall 1 m away; the left half of the image invalid
    k = Intrinsics.realsense_d435(64, 48)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, 1.0]
    depth = np.ones((48, 64), np.float32)
    depth[:, :32] = 0.0
    frame = Frame(depth=depth, intrinsics=k, T_world_cam=T)
    x_right = 0.05  # image right half (u > cx): x_cam > 0, i.e. world x > 0
    pts = np.array(
        [
            [x_right, 0.0, 0.5],  # 0.5 m in front of the wall: carved
            [x_right, 0.0, 0.01],  # 0.99 m deep, within the 1.5 cm margin of the 1 m wall: kept
            [x_right, 0.0, -0.2],  # behind the wall: kept
            [-x_right, 0.0, 0.5],  # in front of an invalid pixel: kept (no measurement)
            [5.0, 0.0, 0.5],  # outside the image: kept
            [x_right, 0.0, 2.0],  # behind the camera: kept
        ]
    )
    carving = FreeSpaceCarving(pts, margin=0.015)
    assert carving.add(frame) == 1
    np.testing.assert_array_equal(carving.free, [True, False, False, False, False, False])
    assert carving.add(frame) == 0 and carving.free.sum() == 1  # counted once


def test_free_space_carving_drops_prior_points_on_the_table_the_frame_saw():
    # a camera 0.5 m above the table (z = 0) looking down; a box 0.1 m tall fills the image's left half
    k = Intrinsics.realsense_d435(64, 48)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, 0.5]
    depth = np.full((48, 64), 0.5, np.float32)
    depth[:, :32] = 0.4
    frame = Frame(depth=depth, intrinsics=k, T_world_cam=T)
    x = 0.05  # image right half (u > cx): world x > 0, the table
    pts = np.array(
        [
            [x, 0.0, 0.0],  # on the table top where the table was seen: carved with the table rule only
            [x, 0.0, 0.01],  # 1 cm above it, within the margin: carved with the table rule only
            [x, 0.0, 0.05],  # 5 cm above it: carved by either rule (the ray passed it)
            [x, 0.0, -0.03],  # 3 cm below the table top, past the margin: kept
            [-x, 0.0, 0.1],  # on the box's top: kept
            [-x, 0.0, 0.0],  # the box's base, hidden under it: kept
        ]
    )
    plain = FreeSpaceCarving(pts, margin=0.015)
    plain.add(frame)
    np.testing.assert_array_equal(plain.free, [False, False, True, False, False, False])
    table = FreeSpaceCarving(pts, margin=0.015, table_height=0.0)
    assert table.add(frame) == 3
    np.testing.assert_array_equal(table.free, [True, True, True, False, False, False])
    lowered = FreeSpaceCarving(pts, margin=0.015, table_height=-0.1)  # the table 10 cm lower: no ray ends on it
    lowered.add(frame)
    np.testing.assert_array_equal(lowered.free, plain.free)


def test_configs_name_the_bad_field():
    from osvp_jax.path import BridgeConfig
    from osvp_jax.pipeline import PipelineConfig

    with pytest.raises(ValueError, match="reconstruction_radius"):
        PipelineConfig(reconstruction_radius=0.0)
    with pytest.raises(ValueError, match="look_weight"):
        BridgeConfig(look_weight=-1.0)
    with pytest.raises(ValueError, match="n_steps"):
        BridgeConfig(n_steps=0)
    with pytest.raises(ValueError, match="join"):
        PipelineConfig(join="spline")
    with pytest.raises(ValueError, match="capture"):
        PipelineConfig(capture="sometimes")
    from osvp_jax.pipeline import ExecutionConfig

    with pytest.raises(ValueError, match="safety_rounds"):
        ExecutionConfig(safety_rounds=-1)
    with pytest.raises(ValueError, match="max_waypoint_step"):
        ExecutionConfig(max_waypoint_step=0.0)
    assert ExecutionConfig.paper().replan.window == 20 and ExecutionConfig().replan.window > 20
    for name in ("interpolation_step", "pose_spacing"):
        with pytest.raises(ValueError, match=name):
            ExecutionConfig(**{name: -0.01})
        assert getattr(ExecutionConfig(**{name: None}), name) is None


def _camera_steps(robot, q):
    return np.linalg.norm(np.diff(np.asarray(robot.camera_pose(q))[:, :3, 3], axis=0), axis=1)


def test_joint_line_passes_through_the_joint_space_line_in_short_steps():
    from osvp_jax.pipeline.execute import joint_line

    a, b = np.zeros(7), np.array([0.3, -0.12, 0.0, 0.05, 0.0, 0.0, 0.21])
    line = joint_line(a, b, 0.05)
    assert line.shape == (6, 7)  # ceil(0.3 / 0.05)
    np.testing.assert_allclose(line[-1], b)
    steps = np.abs(np.diff(np.concatenate([a[None], line]), axis=0))
    assert steps.max() <= 0.05 + 1e-12
    moving = b != a
    fractions = (line[:, moving] - a[moving]) / (b - a)[moving]  # on the line: one fraction per pose
    np.testing.assert_allclose(fractions, np.repeat(np.arange(1, 7)[:, None] / 6, moving.sum(), axis=1), atol=1e-12)
    np.testing.assert_array_equal(line[:, ~moving], np.broadcast_to(a[~moving], (6, (~moving).sum())))
    assert joint_line(a, a + 0.01, 0.05).shape == (1, 7) and joint_line(a, b, None).shape == (1, 7)


class _NoMap:
    """The online map's interface for execute_path without replanning: every frame is skipped."""

    def __init__(self, center):
        from osvp_jax.sdf import Region

        self.region = Region(np.asarray(center, np.float64), np.full(3, 0.1))
        self.frames = 0

    def submit(self, frame) -> bool:
        """OnlineMap.submit: whether the frame was used."""
        self.frames += 1
        return False


def test_execution_moves_through_a_long_step_and_measures_it(robot):
    from osvp_jax.pipeline import ExecutionConfig
    from osvp_jax.pipeline.execute import execute_path

    q = np.asarray(robot.home, np.float64) + np.linspace(0.0, 0.1, 12)[:, None] * np.eye(7)[0]
    q[7:, 0] += 0.4  # a 0.41 rad step of the base between waypoints 6 and 7: the camera swings ~20 cm
    poses_seen = []

    def capture(q_i, time):
        T = np.asarray(robot.camera_pose(np.asarray(q_i)), np.float64)
        poses_seen.append(T)
        return Frame(np.zeros((2, 2), np.float32), Intrinsics(1.0, 1.0, 1.0, 1.0, 2, 2), T, time)

    region_map = _NoMap(np.asarray(robot.camera_pose(q[0]))[:3, 3])
    observed = ObservedPoints(region_map.region, PerceptionConfig())

    def run(step, spacing=None):
        return execute_path(
            q,
            robot,
            capture,
            region_map,
            observed,
            (np.zeros((4, 3)), np.tile([0.0, 0.0, 1.0], (4, 1))),
            ExecutionConfig(interpolation_step=step, pose_spacing=spacing),
            d_star=0.25,
            replan=False,
        )

    ex = run(0.05)
    assert len(ex.q) == 12 + 9 - 1  # the long step in ceil(0.409 / 0.05) = 9 steps, the other ten as they are
    assert np.abs(np.diff(ex.q, axis=0)).max() <= 0.05 + 1e-9
    # at a pose spacing of 1 cm the swing (~20 cm of camera travel) is cut into ~1 cm pieces instead
    even = run(0.05, 0.01)
    steps = np.linalg.norm(np.diff(even.T_world_cam[:, :3, 3], axis=0), axis=1)
    swing = np.linalg.norm(np.diff(ex.T_world_cam[6:16, :3, 3], axis=0), axis=1).sum()
    assert 0.15 < swing < 0.3 and len(even.q) == 11 + int(np.ceil(swing / 0.01))
    assert steps.max() <= 0.0105 and np.abs(np.diff(even.q, axis=0)).max() <= 0.05
    for wp in q:  # every waypoint is executed, in order
        assert np.min(np.abs(ex.q - wp).max(1)) < 1e-12
    # poses_along: the same poses from the joint path alone, and a recorded path comes back as it is
    from osvp_jax.pipeline.execute import poses_along

    cfg = ExecutionConfig(interpolation_step=0.05, pose_spacing=0.01)
    q_a, T_a, i_a = poses_along(robot, q, cfg)
    np.testing.assert_array_equal(q_a, even.q)
    np.testing.assert_array_equal(i_a, even.waypoint_index)
    np.testing.assert_allclose(T_a, even.T_world_cam, atol=1e-6)
    assert len(poses_along(robot, even.q, cfg)[0]) == len(even.q)
    # each executed pose knows its waypoint: 0, 1..6, the swing's 9 poses on the way to 7, then 8..11
    assert ex.waypoint_index.tolist() == list(range(7)) + [7] * 9 + list(range(8, 12))
    np.testing.assert_array_equal(ex.q[[np.flatnonzero(ex.waypoint_index == i)[-1] for i in range(12)]], q)
    np.testing.assert_allclose(ex.T_world_cam, np.asarray(robot.camera_pose(ex.q)), atol=1e-5)
    # frames every capture_spacing along the swing (it is ~20 cm: at least two there), the last at the end
    assert ex.n_frames >= 3 and np.allclose(ex.frame_T_world_cam[-1], ex.T_world_cam[-1], atol=1e-5)
    assert set(ex.frame_index) <= set(range(1, 12))
    waypoints_only = run(None)
    assert len(waypoints_only.q) == 12 and waypoints_only.n_frames < ex.n_frames


def test_a_chunk_in_contact_with_the_map_is_never_executed(robot):
    """A path that sweeps the hand through a 6 cm ball: the executor checks each chunk before it runs
    (its predicted clearance from the surface estimate, here the ball's points), replans one that
    fails with the collision terms raised, and stops the robot before a chunk it cannot fix."""
    from osvp_jax.pipeline import ExecutionConfig
    from osvp_jax.pipeline.execute import check_chunk, execute_path
    from osvp_jax.replan import EnergyConfig, ReplanConfig

    q = np.asarray(robot.home, np.float64) + np.linspace(0.0, 1.2, 40)[:, None] * np.eye(7)[0]  # the base turns
    last = int(np.argmax(robot.sphere_link))  # a sphere of the hand: the ball sits on it at waypoint 30
    center, radius = np.asarray(robot.sphere_centers(q[30]))[last], 0.06
    pts, nrm = _sphere_points(center, radius, 800)
    cfg = ExecutionConfig(
        replan=ReplanConfig(
            window=10, stride=5, iters_per_window=5, energy=EnergyConfig(sphere_queries=16, normal_gradient=False)
        ),
    )
    sdf = analytic_sdf.sphere(center, radius)
    # the check itself: the chunk through the ball fails, one far from it passes
    assert "collision sphere" in check_chunk(robot, q[25], q[26:35], q[26:35], sdf, 0.0, cfg)
    assert check_chunk(robot, q[0], q[1:5], q[1:5], sdf, 0.0, cfg) == ""
    assert "outside its limits" in check_chunk(robot, q[0], q[1:5], q[1:5] + [0, 0, 0, 5.0, 0, 0, 0], sdf, 0.0, cfg)
    assert "joint step" in check_chunk(robot, q[0], q[1:5] + 0.5, q[1:5] + 0.5, sdf, 0.0, cfg)
    assert check_chunk(robot, q[0], q[1:5] + 0.5, q[1:5] + 0.5, sdf, 0.0, cfg, continuity=False) == ""

    def capture(q_i, time):
        T = np.asarray(robot.camera_pose(np.asarray(q_i)), np.float64)
        return Frame(np.zeros((2, 2), np.float32), Intrinsics(1.0, 1.0, 1.0, 1.0, 2, 2), T, time)

    def run(safety_rounds):
        region_map = _NoMap(center)
        observed = ObservedPoints(region_map.region, PerceptionConfig())
        config = dataclasses.replace(cfg, safety_rounds=safety_rounds)
        return execute_path(q, robot, capture, region_map, observed, (pts, nrm), config, d_star=0.25, replan=True)

    def least_clearance(ex):
        phi = np.asarray(sdf(jnp.asarray(robot.sphere_centers(ex.q)).reshape(-1, 3))).reshape(len(ex.q), -1)
        return (phi - np.asarray(robot.sphere_radii)).min()

    fixed = run(1)  # the round with the collision terms x10 takes the hand around the ball
    assert fixed.n_chunks_rejected >= 1 and least_clearance(fixed) > 0.0
    stopped = run(0)  # no such round: the chunk through the ball is not executed, the robot stops before it
    assert stopped.stopped.startswith("stopped before waypoint") and stopped.n_chunks_rejected == 1
    assert stopped.waypoint_index.max() < len(q) - 1 and least_clearance(stopped) > 0.0  # the path so far, clear


def _wrist_turn(robot, joint_step_bound):
    """Execute 12 waypoints whose wrist turns 0.8 rad between waypoints 5 and 6, far from any surface,
    replanned with windows of 10 and the given `ReplanConfig.joint_step_bound`."""
    from osvp_jax.pipeline import ExecutionConfig
    from osvp_jax.pipeline.execute import execute_path
    from osvp_jax.replan import EnergyConfig, ReplanConfig

    q = np.asarray(robot.home, np.float64) + np.linspace(0.0, 0.3, 12)[:, None] * np.eye(7)[0]
    q[6:, 6] += 0.8
    center = np.asarray(robot.camera_pose(q[0]))[:3, 3] + [0.0, 0.0, -0.6]  # 60 cm below the camera
    pts, nrm = _sphere_points(center, 0.03, 400)
    cfg = ExecutionConfig(
        replan=ReplanConfig(
            window=10,
            stride=5,
            iters_per_window=2,
            joint_step_bound=joint_step_bound,
            energy=EnergyConfig(sphere_queries=16, normal_gradient=False),
        ),
        safety_rounds=1,
    )

    def capture(q_i, time):
        T = np.asarray(robot.camera_pose(np.asarray(q_i)), np.float64)
        return Frame(np.zeros((2, 2), np.float32), Intrinsics(1.0, 1.0, 1.0, 1.0, 2, 2), T, time)

    region_map = _NoMap(center)
    observed = ObservedPoints(region_map.region, PerceptionConfig())
    ex = execute_path(q, robot, capture, region_map, observed, (pts, nrm), cfg, d_star=0.25, replan=True)
    assert ex.stopped == "" and ex.waypoint_index[-1] == len(q) - 1
    return ex, cfg


def test_a_chunk_failing_only_continuity_runs_as_a_checked_joint_space_move(robot):
    """Without a joint step bound the replanner keeps the turn: the chunk fails the continuity check
    (and still does after its safety round), passes every other check, so the robot does not stop but
    moves through the step in pieces of at most `interpolation_step`."""
    ex, cfg = _wrist_turn(robot, None)
    assert any("joint-space move" in m for m in ex.messages) and ex.n_chunks_rejected == 1
    assert np.abs(np.diff(ex.q, axis=0)).max() <= cfg.interpolation_step + 1e-9  # the step, in pieces


def test_the_joint_step_bound_spreads_a_turn_over_the_waypoints_before_it_is_executed(robot):
    """With joint_step_bound = 0.1 rad the first replanning of the window spreads the 0.8 rad turn
    over the waypoints around it: no chunk fails its check, and no step between the executed
    waypoints exceeds the bound."""
    ex, _ = _wrist_turn(robot, 0.1)
    assert ex.n_chunks_rejected == 0 and not any("joint-space move" in m for m in ex.messages)
    at_waypoints = np.flatnonzero(np.diff(ex.waypoint_index, append=-1) != 0)  # the last pose towards each
    assert np.abs(np.diff(ex.q[at_waypoints], axis=0)).max() <= 0.1 + 1e-6
    assert abs(ex.q[-1, 6] - ex.q[0, 6]) > 0.7  # the turn itself is kept


class _RevealedSurface:
    """ObservedPoints' interface: nothing observed until the first frame, then a sphere's surface."""

    def __init__(self, points, normals):
        self.seen, self.pts, self.nrm = False, points, normals

    def add(self, frame):
        self.seen = True
        return 1

    def points(self):
        return self.pts if self.seen else np.zeros((0, 3))

    def normals(self):
        return self.nrm if self.seen else np.zeros((0, 3))


class _AllUsed(_NoMap):
    def submit(self, frame) -> bool:
        return True


def test_replanning_over_a_horizon_corrects_the_path_ahead_before_the_camera_gets_there(robot):
    """The camera sweeps past a ball that the prior puts 13 cm too small: the first frame shows the
    real surface, 13 cm inside d* along most of the path. A sliding window of 20 (the paper's) starts
    on a waypoint two chunks before it is executed, too late for steps of bounded size; a horizon of
    60 starts six chunks before and has the waypoints at d* when the camera reaches them."""
    from osvp_jax.pipeline import ExecutionConfig
    from osvp_jax.pipeline.execute import execute_path
    from osvp_jax.replan import EnergyConfig, ReplanConfig

    q = np.asarray(robot.home, np.float64) + np.linspace(-0.4, 0.4, 80)[:, None] * np.eye(7)[0]
    T = np.asarray(robot.camera_pose(q[40]))
    center = T[:3, 3] + 0.30 * T[:3, 2]  # the prior's ball (r = 5 cm) is at d* = 25 cm from the middle pose
    prior = _sphere_points(center, 0.05, 1500)
    real = _sphere_points(center, 0.18, 1500, seed=1)

    def capture(q_i, time):
        T_i = np.asarray(robot.camera_pose(np.asarray(q_i)), np.float64)
        return Frame(np.zeros((2, 2), np.float32), Intrinsics(1.0, 1.0, 1.0, 1.0, 2, 2), T_i, time)

    def run(window, q=q):
        rc = ReplanConfig(
            window=window, stride=10, iters_per_window=40, energy=EnergyConfig(sphere_queries=8, normal_gradient=False)
        )
        cfg = ExecutionConfig(replan=rc, surface_size=2048, max_gradient_norm=3.0)
        region_map = _AllUsed(center)
        ex = execute_path(q, robot, capture, region_map, _RevealedSurface(*real), prior, cfg, d_star=0.25)
        assert not ex.stopped
        return np.abs(ex.e_dist_model)  # per waypoint, predicted when it was executed

    ahead = slice(40, 80)  # the waypoints 4 chunks or more after the first frame
    e_window, e_horizon = run(20)[ahead], run(60)[ahead]
    assert e_horizon.max() < 0.005 < 0.01 < e_window.mean()  # measured: 0.0 mm; 20-30 mm per chunk
    # compilations do not grow with the number of chunks: a path of 16 chunks (same 256-waypoint
    # bucket, same motion per chunk) reuses every program the 8-chunk run compiled
    from osvp_jax.compile_cache import CompileLog

    longer = np.asarray(robot.home, np.float64) + np.linspace(-0.4, -0.4 + 159 * 0.8 / 79, 160)[:, None] * np.eye(7)[0]
    with CompileLog() as log:
        run(60, longer)
    assert log.compiles == 0, log.functions
