"""The coverage estimate and the pieces of online view planning (osvp_jax.pipeline.online_views),
against analytic area fractions on a sphere."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest
import trimesh

from osvp_jax.frames import Frame, Intrinsics
from osvp_jax.pipeline import Execution, OnlineViewsConfig, surface_estimate
from osvp_jax.pipeline.online_views import concatenate, footprint_rim, not_seen_through, views_reached

R = 0.1  # [m] sphere radius


@pytest.fixture(scope="module")
def sphere():
    """A dense sphere of radius R at the origin: (mesh, points (N, 3), outward normals (N, 3))."""
    mesh = trimesh.creation.icosphere(subdivisions=6, radius=R)
    pts, face = trimesh.sample.sample_surface_even(mesh, 40_000, seed=0)
    return mesh, pts, mesh.face_normals[face]


def _band_share(z_lo: float, z_hi: float) -> float:
    """Share of the sphere's area with z in [z_lo, z_hi] (Archimedes: area is linear in z)."""
    return (z_hi - z_lo) / (2 * R)


def test_prior_seen_on_one_half_estimates_its_area_share(sphere):
    _, pts, nrm = sphere
    up = pts[:, 2] > 0
    cfg = OnlineViewsConfig()
    est = surface_estimate((pts[up], nrm[up]), (pts, nrm), None, [], cfg, table_height=-1.0)
    # prior points within observed_radius of an observed point count as observed: the unobserved part
    # is z < -r (chord ~ arc this close to the equator)
    r = cfg.observed_radius
    expected = 0.5 / (0.5 + _band_share(-R, -r))
    assert est.coverage == pytest.approx(expected, abs=0.03)
    assert est.n_frontier == 0
    assert est.n_unobserved_voxels > 0
    # all of it observed: coverage 1 and nothing left to plan for
    full = surface_estimate((pts, nrm), (pts, nrm), None, [], cfg, table_height=-1.0)
    assert full.coverage == pytest.approx(1.0) and full.n_unobserved_voxels == 0


def test_frontier_is_the_maps_surface_next_to_the_observed_edge(sphere):
    mesh, pts, nrm = sphere
    up = pts[:, 2] > 0
    cfg = OnlineViewsConfig()
    est = surface_estimate((pts[up], nrm[up]), (np.zeros((0, 3)), np.zeros((0, 3))), mesh, [], cfg, table_height=-1.0)
    # frontier: the map's surface between observed_radius and frontier_reach below the equator
    expected = 0.5 / (0.5 + _band_share(-cfg.frontier_reach, -cfg.observed_radius))
    assert est.coverage == pytest.approx(expected, abs=0.03)
    front = est.points[~est.observed]
    assert len(front) == est.n_frontier > 0
    assert front[:, 2].max() < -cfg.observed_radius + 0.005 and front[:, 2].min() > -cfg.frontier_reach - 0.005
    # a frontier below the table is the map's guess into the table: none (the equator outlines the
    # hemisphere's footprint, which no view can see)
    low = surface_estimate((pts[up], nrm[up]), (np.zeros((0, 3)), np.zeros((0, 3))), mesh, [], cfg, table_height=0.0)
    assert low.n_frontier == 0 and low.observable_coverage == pytest.approx(1.0)
    # hemisphere 2 pi R^2, its disk pi R^2 of which the rim within observed_radius counts as seen
    rim = np.pi * (R**2 - (R - cfg.observed_radius) ** 2)
    assert low.coverage == pytest.approx((2 + rim / (np.pi * R**2)) / 3, abs=0.03)


def test_prior_points_a_frame_saw_through_are_not_surface(sphere):
    """A frame from below that measured 2 m everywhere carved the whole lower half of the prior."""
    _, pts, nrm = sphere
    up = pts[:, 2] > 0
    K = Intrinsics(width=64, height=48, fx=20.0, fy=20.0, cx=31.5, cy=23.5)
    T = np.eye(4)  # camera +z along world +z: it looks up
    T[2, 3] = -0.5
    frame = Frame(depth=np.full((48, 64), 2.0, np.float32), intrinsics=K, T_world_cam=T)
    est = surface_estimate((pts[up], nrm[up]), (pts, nrm), None, [frame], OnlineViewsConfig(), table_height=-1.0)
    assert est.coverage == pytest.approx(1.0)


def _execution(n_waypoints: int, n_poses: int, n_frames: int, t0: float) -> Execution:
    q = np.random.default_rng(n_poses).normal(size=(n_poses, 7))
    T = np.repeat(np.eye(4)[None], n_poses, axis=0)
    return Execution(
        q=q,
        T_world_cam=T,
        waypoint_index=np.minimum(np.arange(n_poses), n_waypoints - 1),
        q_initial=q[:n_waypoints],
        frame_index=np.arange(n_frames),
        frame_T_world_cam=T[:n_frames],
        frame_time=t0 + np.arange(n_frames),
        e_dist_model=np.zeros(n_waypoints),
        e_orient_model=np.zeros(n_waypoints),
        timings={"replan": 1.0},
        messages=("a",),
        n_chunks_rejected=1,
    )


def test_concatenate_joins_two_executions_at_the_shared_pose():
    a, b = _execution(5, 8, 3, 0.0), _execution(4, 6, 2, 10.0)
    ab = concatenate(a, b)
    assert len(ab.q) == 8 + 6 - 1 and len(ab.q_initial) == 5 + 4 - 1 and len(ab.e_dist_model) == 8
    np.testing.assert_array_equal(ab.q[8:], b.q[1:])
    # b's waypoint 0 is a's last waypoint (index 4): its indices follow a's
    np.testing.assert_array_equal(ab.waypoint_index[8:], b.waypoint_index[1:] + 4)
    np.testing.assert_array_equal(ab.frame_index, [0, 1, 2, 4, 5])
    assert ab.timings["replan"] == 2.0 and ab.n_chunks_rejected == 2 and ab.messages == ("a", "a")
    assert ab.waypoint_index.max() == len(ab.q_initial) - 1
    # a stopped before its path's end: b's first waypoint is its own entry; the stop is kept
    a_stop = dataclasses.replace(a, stopped="stopped before waypoint 3 of 5: ...")
    ab = concatenate(a_stop, b)
    assert len(ab.q_initial) == 5 + 4 and len(ab.e_dist_model) == 9 and ab.stopped == a_stop.stopped
    np.testing.assert_array_equal(ab.waypoint_index[8:], b.waypoint_index[1:] + 5)
    np.testing.assert_array_equal(ab.q_initial[5:], b.q_initial)


def test_views_reached_counts_the_views_before_the_stop():
    # 6 IK waypoints with bridges inserted after the 2nd and the 4th: q has 9 waypoints; the views
    # are poses 0 (the start), 2, 4 and 5, i.e. waypoints 0, 3, 7 and 8 of q
    original = np.array([True, True, False, True, True, False, False, True, True])
    poses = types.SimpleNamespace(view_index=np.array([0, 2, 4, 5]))
    path = types.SimpleNamespace(poses=poses, original=original)
    done = _execution(9, 12, 2, 0.0)  # its last pose is on waypoint 8
    assert views_reached(path, done) == 3
    for last, reached in ((2, 0), (3, 1), (7, 2), (8, 3)):
        stop = dataclasses.replace(
            done, waypoint_index=np.minimum(np.arange(12), last), stopped=f"stopped before waypoint {last + 1}"
        )
        assert views_reached(path, stop) == reached


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="target_coverage"):
        OnlineViewsConfig(target_coverage=0.0)
    with pytest.raises(ValueError, match="max_views"):
        OnlineViewsConfig(max_views=-1)
    with pytest.raises(ValueError, match="frontier_reach"):
        OnlineViewsConfig(frontier_reach=0.0)


CYLINDER = (0.05, 0.123)  # [m] radius, height (the top not on a voxel boundary)


def _cylinder():
    """A cylinder standing on the table at (0.5, 0): points, normals, and all but its bottom."""
    a, h = CYLINDER
    mesh = trimesh.creation.cylinder(radius=a, height=h, sections=128).apply_translation([0.5, 0.0, h / 2])
    pts, face = trimesh.sample.sample_surface_even(mesh, 40_000, seed=1)
    return pts, mesh.face_normals[face], pts[:, 2] > 1e-4


def test_footprint_of_a_cylinder_on_the_table_is_its_unseen_bottom():
    """A cylinder (radius a, height h) standing on the table, its wall and top all observed: the
    estimate counts its bottom disk as unobserved (coverage = (wall + top) / all) and the observable
    coverage is 1; nothing is left to plan views for."""
    a, h = CYLINDER
    pts, nrm, seen = _cylinder()
    est = surface_estimate(
        (pts[seen], nrm[seen]), (np.zeros((0, 3)), np.zeros((0, 3))), None, [], OnlineViewsConfig(), table_height=0.0
    )
    wall, disk = 2 * np.pi * a * h, np.pi * a * a
    rim = disk - np.pi * (a - OnlineViewsConfig().observed_radius) ** 2  # within observed_radius of the wall
    assert est.coverage == pytest.approx((wall + disk + rim) / (wall + 2 * disk), abs=0.02)
    assert est.observable_coverage == pytest.approx(1.0)
    assert est.on_table.any() and not est.targets.any() and est.n_unobserved_voxels == 0
    assert 0 < est.observed[est.on_table].mean() < 1
    base = est.points[est.on_table]
    assert np.linalg.norm(base[:, :2] - [0.5, 0.0], axis=1).max() < a
    # the rim all round the bottom, next to the wall's lowest points: observed
    rim = est.points[est.rim]
    assert len(rim) > 0.8 * 2 * np.pi * a / 0.008 and est.rim_coverage == 1.0  # about one per 8 mm
    np.testing.assert_allclose(np.linalg.norm(rim[:, :2] - [0.5, 0.0], axis=1), a, atol=0.008)
    # the wall seen down to 12 mm only: the rim is not, and its points are the targets
    high = pts[:, 2] > 0.012
    est = surface_estimate(
        (pts[high], nrm[high]), (np.zeros((0, 3)), np.zeros((0, 3))), None, [], OnlineViewsConfig(), table_height=0.0
    )
    assert est.rim.any() and est.rim_coverage == 0.0 and (est.targets == est.rim).all()


def test_prior_points_inside_the_map_are_not_surface(sphere):
    """Prior points half-way to the centre are unobserved surface without M_c's phi, and dropped with it."""
    _, pts, nrm = sphere
    up = pts[:, 2] > 0
    cfg = OnlineViewsConfig()
    inner = 0.5 * pts[up]  # a phantom surface inside the observed half
    without = surface_estimate((pts[up], nrm[up]), (inner, nrm[up]), None, [], cfg, table_height=-1.0)
    assert without.coverage < 0.9  # the phantom is 1/4 of the observed area

    def phi(p):
        return np.linalg.norm(p, axis=1) - R

    est = surface_estimate((pts[up], nrm[up]), (inner, nrm[up]), None, [], cfg, table_height=-1.0, map_phi=phi)
    assert est.coverage == pytest.approx(1.0)


def test_no_footprint_where_a_frame_saw_the_table():
    pts, nrm, seen = _cylinder()
    # a frame from above that measured the bare table there: the table was seen, nothing lies on it
    K = Intrinsics(width=64, height=48, fx=20.0, fy=20.0, cx=31.5, cy=23.5)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera +z along world -z: it looks down
    T[:3, 3] = [0.5, 0.0, 0.5]
    table_seen = Frame(depth=np.full((48, 64), 0.5, np.float32), intrinsics=K, T_world_cam=T)
    est = surface_estimate(
        (pts[seen], nrm[seen]),
        (np.zeros((0, 3)), np.zeros((0, 3))),
        None,
        [table_seen],
        OnlineViewsConfig(),
        table_height=0.0,
    )
    assert not est.on_table.any() and est.coverage == pytest.approx(1.0)


def test_the_rim_is_observed_only_by_what_was_seen_of_it():
    """A prior point 4 mm above the table (the rim, under an object's side) with an observed point
    7 mm above it stays a target: what a camera saw above the rim does not show the rim. The same pair
    3 cm higher counts as observed (within observed_radius). On the rim, the fused cloud decides,
    within rim_radius: a cloud point 4 mm beside it observes it, 8 mm does not."""
    cfg = OnlineViewsConfig()
    nrm = np.array([[0.0, -1.0, 0.0]])
    rim, high = np.array([[0.5, 0.0, 0.004]]), np.array([[0.5, 0.0, 0.034]])
    up, side = np.array([0.0, 0.0, 0.007]), np.array([0.001, 0.0, 0.0])
    cases = ((rim, rim + up, None, True), (high, high + up, None, False))
    cases += ((rim, rim + 8 * side, rim + 4 * side, False), (rim, rim + 4 * side, rim + 8 * side, True))
    for prior_p, obs_p, cloud, target in cases:
        est = surface_estimate((obs_p, nrm), (prior_p, nrm), None, [], cfg, table_height=0.0, cloud=cloud)
        assert est.targets.any() == target


def test_footprint_rim_is_the_grid_edge_with_outward_normals():
    """A 5 x 5 footprint grid: its 16 border points are the rim, each normal pointing away from the
    centre (axis-aligned at the sides' middles, diagonal at the corners); one point alone has none."""
    s = 0.008
    g = np.stack(np.meshgrid(np.arange(5), np.arange(5), indexing="ij"), -1).reshape(-1, 2) * s
    base = np.concatenate([g, np.zeros((25, 1))], axis=1)
    rim, nrm = footprint_rim(base, s)
    assert len(rim) == 16 and not np.isin(rim[:, :2], [s, 2 * s, 3 * s]).all(axis=1).any()
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0)
    assert (np.einsum("ij,ij->i", nrm, rim - base.mean(axis=0)) > 0).all() and (nrm[:, 2] == 0).all()
    by_point = {tuple(np.round(p[:2] / s).astype(int)): n[:2] for p, n in zip(rim, nrm)}
    np.testing.assert_allclose(by_point[(0, 2)], [-1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(by_point[(2, 4)], [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(by_point[(4, 4)], [np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    assert len(footprint_rim(base[:1], s)[0]) == 0


def test_the_online_occluder_leaves_out_the_faces_frames_saw_through():
    """A frame from below measured 2 m in every pixel: a box 0.5 m in front of it lies in seen free
    space and is left out of the occluder; a box about 2 m away, where the rays ended, stays."""
    K = Intrinsics(width=64, height=48, fx=20.0, fy=20.0, cx=31.5, cy=23.5)
    T = np.eye(4)  # camera +z along world +z: it looks up
    T[2, 3] = -0.5
    frame = Frame(depth=np.full((48, 64), 2.0, np.float32), intrinsics=K, T_world_cam=T)
    near, far = (trimesh.creation.box(extents=(0.05, 0.05, 0.05)).apply_translation([0, 0, z]) for z in (0.0, 1.52))
    occluder = not_seen_through(trimesh.util.concatenate([near, far]), [frame], 0.015, table_height=-1.0)
    assert len(occluder.faces) == len(far.faces)
    np.testing.assert_allclose(occluder.bounds, far.bounds)
    assert not_seen_through(near, [frame], 0.015, table_height=-1.0) is near  # nothing left: the mesh as it was
