"""The simulated world: objects, scene layout, ray-cast camera against analytic shapes, ground truth.

Independent truths: analytic ray-sphere / ray-box (slab) intersections and signed distances,
brute-force closest points over all triangles (trimesh.triangles.closest_point), the generalised
winding number for inside/outside, MuJoCo's own site pose for the camera.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from osvp_jax import metrics, world
from osvp_jax.frames import Intrinsics, backproject
from tests.conftest import shared_path

SMALL = Intrinsics.realsense_d435(96, 72)  # small images keep the tests fast


@pytest.fixture(scope="module")
def sphere_scene():
    return world.make_scene("sphere")  # radius 0.06 m, centre (0.55, 0, 0.06)


@pytest.fixture(scope="module")
def box_scene():
    return world.make_scene("box")  # 0.12 x 0.08 x 0.06 m, centre (0.55, 0, 0.03)


@pytest.fixture(scope="module")
def duck_scene():
    return world.make_scene("toy_duck")


def _rays(frame):
    """World origin and unit ray directions of every pixel, (H*W, 3), and the camera-frame z of each."""
    d = frame.intrinsics.pixel_directions().reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    T = frame.T_world_cam
    return T[:3, 3], d @ T[:3, :3].T, d[:, 2]


# ---------------------------------------------------------------------------------------------- objects


@pytest.mark.parametrize("name,size", [("toy_duck", 0.14), ("potted_plant", 0.3), ("mug", 0.12), ("box", 0.25)])
def test_object_has_requested_size_and_stands_on_the_table(name, size):
    obj = world.load_object(name, size_m=size)
    assert obj.size == pytest.approx(size, abs=1e-12)
    lo, hi = obj.mesh.bounds
    assert lo[2] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose((lo[:2] + hi[:2]) / 2, 0.0, atol=1e-12)
    config = world.SceneConfig(table_height=0.12, object_xy=(0.5, -0.1))
    scene = world.make_scene(obj, config)
    lo_w, hi_w = scene.object_mesh_world.bounds
    assert lo_w[2] == pytest.approx(0.12, abs=1e-12)  # lowest point at the table height
    np.testing.assert_allclose((lo_w[:2] + hi_w[:2]) / 2, (0.5, -0.1), atol=1e-12)
    top = scene.model.geom_pos[scene.table_geom][2] + scene.model.geom_size[scene.table_geom][2]
    assert top == pytest.approx(0.12, abs=1e-12)  # the table top is where the object stands


def test_up_axis_is_rotated_onto_z():
    raw = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    np.testing.assert_allclose(world.load_object(raw, up="y").extents, (0.1, 0.3, 0.2), atol=1e-12)
    np.testing.assert_allclose(world.load_object(raw, up="x").extents, (0.3, 0.2, 0.1), atol=1e-12)
    np.testing.assert_allclose(world.load_object(raw, up="z", size_m=0.15).extents, (0.05, 0.1, 0.15), atol=1e-12)


def test_builtin_objects_are_closed_single_bodies_with_their_topology():
    for name in ("toy_duck", "potted_plant", "mug"):
        mesh = world.load_object(name).mesh
        assert mesh.is_watertight and mesh.body_count == 1 and mesh.volume > 0, name
    assert world.load_object("toy_duck").mesh.euler_number == 2  # a sphere-like body
    assert world.load_object("mug").mesh.euler_number == 0  # the handle makes a through-hole (genus 1)


def test_plant_leaves_are_thin():
    gt = world.GroundTruth(world.load_object("potted_plant").mesh)
    p, n = gt.surface_samples(4000, seed=3)
    assert np.mean(gt.sdf(p - 0.0003 * n) < 0) > 0.99  # just below the surface is inside
    through = np.mean(gt.sdf(p - 0.003 * n) > 0)  # 3 mm in: out through the other side of a leaf
    assert through > 0.4, through


def test_duplicate_vertices_are_merged():
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    split = trimesh.Trimesh(box.triangles.reshape(-1, 3), np.arange(36).reshape(12, 3), process=False)
    assert not split.is_watertight
    obj = world.load_object(split)
    assert obj.closed and len(obj.mesh.vertices) == 8
    inverted = trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)  # inward normals
    obj = world.load_object(inverted)
    assert obj.mesh.volume == pytest.approx(1e-3, rel=1e-9)
    assert world.GroundTruth(obj.mesh).sdf(np.array([0.0, 0.0, 0.05])) == pytest.approx(-0.05, abs=1e-12)


def test_overlapping_closed_shells_are_fused():
    a = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    b = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    b.apply_translation((0.05, 0.0, 0.0))  # overlaps a by half
    obj = world.load_object(trimesh.util.concatenate([a, b]))
    assert obj.closed and obj.mesh.body_count == 1
    # The union's volume, not the sum (manifold3d works in float32: vertices round by ~1e-8 m).
    assert obj.mesh.volume == pytest.approx(1.5e-3, rel=1e-6)
    # Inside the overlap, 0.05 m from the union's top face; the original inner faces are gone.
    centre = obj.mesh.bounds.mean(axis=0)
    assert world.GroundTruth(obj.mesh).sdf(centre) == pytest.approx(-0.05, abs=1e-7)


def test_bad_input_gives_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="empty"):
        world.load_object(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)))
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 1]], float)
    with pytest.raises(ValueError, match="not finite"):
        world.load_object(trimesh.Trimesh(v, [[0, 1, 2], [0, 1, 3]], process=False))
    with pytest.raises(ValueError, match="zero size"):
        world.load_object(trimesh.Trimesh(np.ones((3, 3)), [[0, 1, 2]], process=False))
    with pytest.raises(ValueError, match="size_m must be a positive"):
        world.load_object("box", size_m=0.0)
    bad = tmp_path / "garbage.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x00\x01")
    with pytest.raises(ValueError, match="garbage.ply"):
        world.load_object(bad)
    with pytest.raises(ValueError, match="no such mesh file"):
        world.load_object(tmp_path / "missing.obj")
    with pytest.raises(ValueError, match="too large for the workspace"):
        world.make_scene(world.load_object("box", size_m=0.9))
    with pytest.raises(ValueError, match="MuJoCo could not compile.*at least 4 vertices"):
        world.make_scene(trimesh.Trimesh([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], [[0, 1, 2]], process=False))
    with pytest.raises(ValueError, match="unknown object 'teapot'"):
        world.load_object("teapot")


# ----------------------------------------------------------------------------------------------- camera


def test_sphere_depth_equals_analytic(sphere_scene):
    c, r = np.array([0.55, 0.0, 0.06]), 0.06
    for eye in ([0.25, -0.2, 0.3], [0.9, 0.15, 0.1], [0.55, 0.0, 0.5]):
        frame = world.render(sphere_scene, world.look_at(eye, c), SMALL, config=world.CameraConfig(see_table=False))
        o, u, dz = _rays(frame)
        b = u @ (c - o)
        disc = b**2 - (np.sum((o - c) ** 2) - r**2)
        hit = disc > (0.3 * r) ** 2  # away from the silhouette (grazing rays magnify facet error)
        t = b - np.sqrt(np.where(hit, disc, 0.0))
        depth = frame.depth.ravel()
        assert hit.sum() > 200
        np.testing.assert_allclose(depth[hit], (t * dz)[hit], atol=1e-3)
        assert np.all(depth[disc < 0] == 0)  # rays that miss the sphere measure nothing (no table)


def _slab(o, u, lo, hi):
    """Entry distance of rays o + t u into the box [lo, hi], inf where they miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / u, (hi - o) / u
    t_in, t_out = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
    return np.where((t_out >= t_in) & (t_in > 0), t_in, np.inf)


def test_box_and_table_depth_equal_analytic(box_scene):
    lo, hi = np.array([0.49, -0.04, 0.0]), np.array([0.61, 0.04, 0.06])
    table_lo, table_hi = np.array([-0.4, -0.7, -0.05]), np.array([1.0, 0.7, 0.0])
    for eye in ([0.3, -0.25, 0.35], [0.55, 0.0, 0.45], [0.85, 0.3, 0.2]):
        frame = world.render(box_scene, world.look_at(eye, [0.55, 0, 0.03]), SMALL)
        o, u, dz = _rays(frame)
        t = np.minimum(_slab(o, u, lo, hi), _slab(o, u, table_lo, table_hi))
        depth = frame.depth.ravel()
        ok = np.isfinite(t)
        assert ok.mean() > 0.5
        np.testing.assert_allclose(depth[ok], (t * dz)[ok], atol=1e-3)
        assert np.all(depth[~ok] == 0)  # past the table's edge: no measurement


def test_backprojected_points_lie_on_the_surface(duck_scene):
    gt = world.GroundTruth.from_scene(duck_scene)
    config = world.CameraConfig(see_table=False)
    for az in (180.0, 60.0, -70.0):
        frame = world.render(duck_scene, world.default_view(duck_scene, 0.35, 30.0, az), SMALL, config=config)
        points, rays = backproject(frame)
        assert len(points) > 300
        assert np.abs(gt.sdf(points)).max() < 1e-3
        np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
        away = np.einsum("ij,ij->i", points - frame.T_world_cam[:3, 3], rays)
        assert np.all(away > 0)
        np.testing.assert_allclose(away, np.linalg.norm(points - frame.T_world_cam[:3, 3], axis=1), rtol=1e-9)


def test_object_mask_marks_the_pixels_on_the_object(duck_scene):
    gt = world.GroundTruth.from_scene(duck_scene)
    frame, mask = world.render_with_mask(duck_scene, world.default_view(duck_scene, 0.3), SMALL)
    points, _ = backproject(frame)
    on_object = np.abs(gt.sdf(points)) < 1e-3
    assert mask.sum() > 300 and (~mask & frame.valid()).sum() > 300  # duck and table both in view
    np.testing.assert_array_equal(mask[frame.valid()], on_object)


def test_camera_pose_comes_from_fk_and_matches_mujoco(duck_scene):
    q = np.array([0.3, -0.2, 0.1, -2.2, 0.05, 2.0, 0.6])
    frame = world.render(duck_scene, q, SMALL)
    np.testing.assert_allclose(frame.T_world_cam, duck_scene.site_pose("camera"), atol=1e-5)
    np.testing.assert_allclose(duck_scene.data.qpos[:7], q)


def test_robot_occludes_when_in_view(duck_scene):
    T = world.look_at([1.2, 0.3, 0.6], [0.1, 0.0, 0.4])  # a camera looking back at the robot
    q = np.asarray(duck_scene.robot.home)
    without = world.render(duck_scene, T, SMALL).depth
    spheres = world.render(duck_scene, T, SMALL, q=q).depth
    closer = (spheres > 0) & ((without == 0) | (spheres < without - 1e-3))
    assert closer.mean() > 0.05  # the arm covers part of the image
    assert np.all(spheres[~closer & (spheres > 0)] == pytest.approx(without[~closer & (spheres > 0)], abs=1e-6))
    capsules_scene = world.make_scene("toy_duck", world.SceneConfig(robot_geoms="capsules"))
    capsules = world.render(capsules_scene, T, SMALL, q=q).depth
    none_scene = world.make_scene("toy_duck", world.SceneConfig(robot_geoms="none"))
    assert np.array_equal(world.render(none_scene, T, SMALL, q=q).depth, without)
    assert ((capsules > 0) & ((without == 0) | (capsules < without - 1e-3))).mean() > 0.03


def test_the_hand_never_sees_itself(duck_scene):
    # Nothing is excluded from the rays: the hand's and fingers' spheres lie outside the field of view.
    config = world.CameraConfig(near=1e-5)
    robot = duck_scene.robot
    Q = np.random.default_rng(4).uniform(robot.lower, robot.upper, (6, 7))
    for q in Q:
        depth = world.render(duck_scene, q, SMALL, config=config, q=None).depth
        assert depth[depth > 0].min(initial=np.inf) > 0.05


def test_frustum_culling_changes_nothing(duck_scene, monkeypatch):
    from osvp_jax.world import camera

    q = np.asarray(duck_scene.robot.home)
    views = [world.look_at([1.2, 0.3, 0.6], [0.1, 0.0, 0.4]), world.look_at([0.9, -0.6, 0.4], [0.3, 0.0, 0.3])]
    views.append(world.default_view(duck_scene))
    culled = [world.render(duck_scene, T, SMALL, q=q) for T in views]
    n_culled = [
        len(camera._outside_frustum(duck_scene, T, np.array([1, 0, 1, 1, 0, 0], np.uint8), 0.8, 5.0)) for T in views
    ]
    monkeypatch.setattr(camera, "_outside_frustum", lambda *a: np.zeros(0, int))
    for T, frame in zip(views, culled):
        full = world.render(duck_scene, T, SMALL, q=q)
        assert np.array_equal(full.depth, frame.depth) and np.array_equal(full.rgb, frame.rgb)
    assert max(n_culled) > 20  # most of the 61 spheres lie outside the view


def test_noise_is_seeded_and_depth_proportional(box_scene):
    T = world.look_at([0.1, 0.3, 0.5], [0.1, 0.3, 0.0])  # straight down onto the table, 0.5 m
    clean = world.render(box_scene, T, SMALL).depth
    config = world.CameraConfig(noise_rel=0.01)
    a = world.render(box_scene, T, SMALL, config=config, key=7).depth
    b = world.render(box_scene, T, SMALL, config=config, key=7).depth
    c = world.render(box_scene, T, SMALL, config=config, key=8).depth
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    import jax

    k = world.render(box_scene, T, SMALL, config=config, key=jax.random.key(7)).depth
    assert np.array_equal(k, world.render(box_scene, T, SMALL, config=config, key=jax.random.key(7)).depth)
    rel = (a / clean - 1.0)[clean > 0]
    n = rel.size
    assert abs(rel.std() - 0.01) < 0.01 * 5 / np.sqrt(2 * n)  # std of a sample std: sigma / sqrt(2n)
    assert abs(rel.mean()) < 0.01 * 5 / np.sqrt(n)
    with pytest.raises(ValueError, match="key="):
        world.render(box_scene, T, SMALL, config=config)


def test_grazing_dropout_matches_its_probability(box_scene):
    T = world.look_at([0.1, 0.3, 0.08], [0.6, 0.3, 0.0])  # the table seen at grazing angles
    config = world.CameraConfig(dropout_start_deg=60.0)
    clean = world.render(box_scene, T, SMALL)
    o, u, dz = _rays(clean)
    z_hit = o[2] + u[:, 2] * clean.depth.ravel() / dz
    on_table = (clean.depth.ravel() > 0) & (np.abs(z_hit) < 1e-5)
    theta = np.arccos(np.abs(u[:, 2]))  # the table's normal is +z
    p = np.clip((theta - np.deg2rad(60.0)) / np.deg2rad(30.0), 0, 1)[on_table]
    dropped = np.zeros(on_table.sum())
    for seed in range(4):
        dropped += world.render(box_scene, T, SMALL, config=config, key=seed).depth.ravel()[on_table] == 0
    expected, var = 4 * p.sum(), 4 * (p * (1 - p)).sum()
    assert p.mean() > 0.1
    assert abs(dropped.sum() - expected) < 5 * np.sqrt(var)


def test_frame_shapes_and_bad_poses(box_scene):
    intr = Intrinsics.realsense_d435(64, 40)
    frame = world.render(box_scene, world.default_view(box_scene), intr)
    assert frame.depth.shape == (40, 64) and frame.depth.dtype == np.float32
    assert frame.rgb.shape == (40, 64, 3) and frame.rgb.dtype == np.uint8
    obj_px = frame.depth > 0
    assert frame.rgb[obj_px].mean() > 0 and np.all(frame.rgb[~obj_px] == (90, 90, 100))
    with pytest.raises(ValueError, match="pose must be q"):
        world.render(box_scene, np.zeros(6), intr)
    with pytest.raises(ValueError, match="not a rotation"):
        world.render(box_scene, np.diag([1.0, 1.0, 2.0, 1.0]), intr)
    with pytest.raises(ValueError, match="fx, fy > 0"):
        world.render(
            box_scene, world.default_view(box_scene), Intrinsics(fx=-1.0, fy=50.0, cx=1.0, cy=1.0, width=4, height=4)
        )


# ----------------------------------------------------------------------------------------- ground truth


def test_ground_truth_box_is_exact():
    gt = world.GroundTruth(world.load_object("box").mesh)  # centre (0, 0, 0.03), half extents below
    half, c = np.array([0.06, 0.04, 0.03]), np.array([0.0, 0.0, 0.03])
    rng = np.random.default_rng(0)
    p = c + rng.uniform(-2.5, 2.5, (3000, 3)) * half
    x = np.abs(p - c) - half
    sd = np.linalg.norm(np.maximum(x, 0), axis=1) + np.minimum(x.max(axis=1), 0)
    q = gt.query(p)
    np.testing.assert_allclose(q.sdf, sd, atol=1e-12)
    assert (q.sdf < 0).sum() > 50 and (q.sdf > 0).sum() > 50
    # Outside: the gradient is the direction from the box; inside: the axis of the nearest face.
    out = sd > 1e-6
    g_out = np.sign(p - c) * np.maximum(x, 0)
    g_out[out] /= np.linalg.norm(g_out[out], axis=1, keepdims=True)
    np.testing.assert_allclose(q.normal[out], g_out[out], atol=1e-9)
    srt = np.sort(x, axis=1)
    inside = (sd < -1e-6) & (srt[:, 2] - srt[:, 1] > 1e-6)
    axis = np.argmax(x, axis=1)
    g_in = np.zeros_like(p)
    g_in[np.arange(len(p)), axis] = np.sign((p - c)[np.arange(len(p)), axis])
    np.testing.assert_allclose(q.normal[inside], g_in[inside], atol=1e-9)
    # On the surface: zero distance, the face normal.
    on = np.array([[0.06, 0.01, 0.02], [-0.02, -0.04, 0.05], [0.01, 0.02, 0.06]])
    q_on = gt.query(on)
    np.testing.assert_allclose(q_on.sdf, 0.0, atol=1e-15)
    np.testing.assert_allclose(q_on.normal, [[1, 0, 0], [0, -1, 0], [0, 0, 1]], atol=1e-12)


def test_ground_truth_sphere_matches_analytic():
    mesh = world.load_object("sphere").mesh  # icosphere r = 0.06, centre (0, 0, 0.06)
    c, r = np.array([0.0, 0.0, 0.06]), 0.06
    # Facet error: the faces lie between the sphere and their planes' distance from the centre.
    facet = r - np.abs(np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center - c)).min()
    assert facet < 2e-5
    gt = world.GroundTruth(mesh)
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(2000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radius = rng.uniform(0.0, 2.0 * r, 2000)
    radius[:300] = r  # on the sphere
    p = c + dirs * radius[:, None]
    q = gt.query(p)
    np.testing.assert_allclose(q.sdf, radius - r, atol=facet + 1e-12)
    assert np.all(q.sdf[radius < r - facet] < 0) and np.all(q.sdf[radius > r + 1e-9] > 0)
    far = (np.abs(radius - r) > 0.01) & (radius > r / 2)  # off the surface, away from the centre
    assert np.all(np.einsum("ij,ij->i", q.normal[far], dirs[far]) > 0.999)
    assert gt.area == pytest.approx(4 * np.pi * r**2, rel=1e-3)


def test_closest_points_match_brute_force_and_sign_matches_winding_number(duck_scene):
    gt = world.GroundTruth.from_scene(duck_scene)
    mesh = duck_scene.object_mesh_world
    rng = np.random.default_rng(2)
    near = mesh.sample(150, seed=4) + rng.normal(0, 0.004, (150, 3))
    box = mesh.bounds[0] + rng.uniform(-0.3, 1.3, (150, 3)) * mesh.extents
    p = np.concatenate([near, box])
    q = gt.query(p)
    tri = mesh.triangles
    for i in range(len(p)):
        cp = trimesh.triangles.closest_point(tri, np.repeat(p[i : i + 1], len(tri), axis=0))
        assert abs(q.sdf[i]) == pytest.approx(np.linalg.norm(cp - p[i], axis=1).min(), abs=1e-12)
    # Generalised winding number (van Oosterom & Strackee solid angles): 1 inside, 0 outside.
    a, b, c = (tri[None, :, k] - p[:, None] for k in range(3))
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la
    den += np.einsum("pfi,pfi->pf", c, a) * lb
    winding = (2 * np.arctan2(det, den)).sum(axis=1) / (4 * np.pi)
    np.testing.assert_array_equal(q.sdf < 0, winding > 0.5)
    assert (q.sdf < 0).sum() > 20


def test_surface_samples_are_area_weighted_and_seeded():
    gt = world.GroundTruth(world.load_object("box").mesh)
    p, n = gt.surface_samples(20000, seed=5)
    p2, _ = gt.surface_samples(20000, seed=5)
    assert np.array_equal(p, p2)
    np.testing.assert_allclose(gt.sdf(p), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(n).sum(axis=1), 1.0, atol=1e-12)  # axis-aligned face normals
    # Faces normal to x have area 0.08 * 0.06 each, y: 0.12 * 0.06, z: 0.12 * 0.08 (of 0.0432 m^2).
    frac = np.array([(np.abs(n[:, k]) > 0.5).mean() for k in range(3)])
    expected = 2 * np.array([0.08 * 0.06, 0.12 * 0.06, 0.12 * 0.08]) / 0.0432
    assert np.all(np.abs(frac - expected) < 5 * np.sqrt(expected * (1 - expected) / 20000))


def test_ground_truth_batches_and_checks_input():
    gt = world.GroundTruth(world.load_object("box").mesh)
    p = np.random.default_rng(3).uniform(-0.1, 0.1, (2, 5, 3))
    q = gt.query(p)
    assert q.sdf.shape == (2, 5) and q.normal.shape == (2, 5, 3)
    np.testing.assert_array_equal(q.sdf, gt.sdf(p.reshape(-1, 3)).reshape(2, 5))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        gt.sdf(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        gt.sdf(np.array([np.nan, 0.0, 0.0]))


# ------------------------------------------------------------------------------------ benchmark objects


def test_every_benchmark_object_loads_and_renders():
    objects_dir = shared_path("objects")
    registry = world.shared_objects(objects_dir)
    assert len(registry) >= 10
    config = world.CameraConfig(see_table=False)
    for name, entry in registry.items():
        obj = world.load_object(name, objects_dir=objects_dir)
        if entry.get("size_m") is not None:
            assert obj.size == pytest.approx(entry["size_m"], abs=1e-9), name
        scene = world.make_scene(obj)
        frame = world.render(scene, world.default_view(scene), SMALL, config=config)
        assert frame.valid().mean() > 0.02, name  # the object fills part of the image
        points, _ = backproject(frame, stride=3)
        assert np.abs(world.GroundTruth.from_scene(scene).sdf(points)).max() < 1e-3, name


@pytest.mark.parametrize("closed", [True, False])
def test_least_sdf_equals_the_minimum_of_the_exact_sdf(closed):
    """least_sdf prunes points outside the bounding box whose bound cannot win; its value must be the
    exact minimum of sdf - offset, bit for bit, with the minimum set inside, near or far."""
    mesh = world.load_object("toy_duck").mesh
    if not closed:
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[: len(mesh.faces) // 2], process=False)
    gt = world.GroundTruth(mesh)
    assert gt.closed == closed
    rng = np.random.default_rng(0)
    lo, hi = mesh.bounds
    centre, size = (lo + hi) / 2, float(np.max(hi - lo))
    points = np.concatenate(
        [
            centre + rng.normal(0.0, 3.0 * size, (300, 3)),  # mostly far outside the box
            rng.uniform(lo, hi, (100, 3)),  # inside the box: inside and outside the mesh
            gt.surface_samples(50, seed=1)[0] + rng.normal(0.0, 0.002, (50, 3)),  # near the surface
        ]
    )
    offsets = rng.uniform(0.0, 0.1, len(points))
    phi = gt.sdf(points)
    for off in (offsets, 0.0, np.where(np.arange(len(points)) == 7, -10.0, offsets)):  # a far point wins
        assert gt.least_sdf(points, off) == (phi - off).min()
    centers, radii = points[:450].reshape(150, 3, 3), np.array([0.01, 0.02, 0.03])  # metrics' path through it
    assert metrics.clearance(centers, radii, gt) == metrics.clearance(centers, radii, gt.sdf)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        gt.least_sdf(points[:, :2])
