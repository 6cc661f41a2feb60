"""Global planner (issue 5): losses, set cover, order, interpolation, IK, plans on analytic and bunny priors."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from conftest import shared_path

from osvp_jax import losses
from osvp_jax.frames import Intrinsics
from osvp_jax.path import InterpolationConfig, densify, solve_joint_path
from osvp_jax.planner import (
    PlannerConfig,
    Prior,
    ViewSpaceConfig,
    VisibilityConfig,
    greedy_cover,
    held_karp,
    heuristic_path,
    plan_views,
    set_cover,
    sphere_avoiding_distances,
)
from osvp_jax.planner.ordering import path_cost
from osvp_jax.planner.viewspace import SOURCE_SURFACE, generate_candidates, lifted_normals, look_at_rotation

SMALL = PlannerConfig(
    view_space=ViewSpaceConfig(n_surface_views=24, n_sphere_views=16, n_seeds=6),
    visibility=VisibilityConfig(intrinsics=Intrinsics.realsense_d435(160, 120)),
)


# --- losses (Eq. 13 and RelaxedIK's swamp) -------------------------------------------------------
def test_groove_and_swamp_values():
    x = jnp.array([0.0, 0.1, -0.3])
    expect = -np.exp(-(np.asarray(x) ** 2) / (2 * 0.01)) + 10 * np.asarray(x) ** 2
    np.testing.assert_allclose(losses.groove(x), expect, rtol=1e-6)
    lo, hi = -2.0, 1.0
    # flat -1 at the centre, 95% of the wall (f1 + f2 = 20) at the bounds: 20 * 0.95 - 1 = 18
    np.testing.assert_allclose(losses.swamp(jnp.array([-0.5, lo, hi]), lo, hi), [-1.0, 18.0, 18.0], rtol=1e-5)


def test_loss_gradients_match_finite_differences(x64):
    x = jnp.linspace(-0.7, 0.9, 17, dtype=jnp.float64)
    h = 1e-6
    for f in (lambda v: losses.groove(v), lambda v: losses.swamp(v, -1.0, 1.2)):
        fd = (f(x + h) - f(x - h)) / (2 * h)
        np.testing.assert_allclose(jax.vmap(jax.grad(f))(x), fd, rtol=1e-6, atol=1e-6)


# --- set cover -----------------------------------------------------------------------------------
def _brute_cover(A, k=1, forced=()):
    M, _ = A.shape
    count = A.sum(0)
    demand = np.minimum(count, k)
    for size in range(M + 1):
        for S in itertools.combinations(range(M), size):
            if not set(forced) <= set(S):
                continue
            if (A[list(S)].sum(0) >= demand).all():
                return size
    raise AssertionError("no cover")


@pytest.mark.parametrize("seed", range(6))
def test_set_cover_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    A = rng.random((9, 20)) < 0.25
    A[:, 0] = False  # one uncoverable point
    for k, forced in ((1, ()), (1, (seed % 9,)), (2, ())):
        res = set_cover(sp.csr_matrix(A), k=k, forced=forced)
        assert res.status == "optimal"
        assert len(res.selected) == _brute_cover(A, k, forced)
        assert set(forced) <= set(res.selected.tolist())
        hits = A[res.selected].sum(0)
        assert (hits >= res.demand).all() and not res.coverable[0]
        assert (res.covered == res.coverable).all()
    g = greedy_cover(sp.csr_matrix(A), np.minimum(A.sum(0), 1))
    assert (A[g].sum(0) >= np.minimum(A.sum(0), 1)).all()


def test_set_cover_time_out_falls_back_to_greedy():
    rng = np.random.default_rng(0)
    A = sp.csr_matrix(rng.random((150, 400)) < 0.04)  # HiGHS needs seconds for this one
    res = set_cover(A, time_limit=1e-3)
    assert res.status in ("greedy", "time_limit")
    assert ("not minimal" in res.message) or ("incumbent" in res.message)
    assert (res.covered == res.coverable).all() and res.coverable.sum() == 398


def test_set_cover_bad_input():
    with pytest.raises(ValueError, match="k"):
        set_cover(np.ones((2, 2), bool), k=0)
    with pytest.raises(ValueError, match="forced"):
        set_cover(np.ones((2, 2), bool), forced=(5,))


# --- order ---------------------------------------------------------------------------------------
def test_sphere_avoiding_distance_analytic():
    P = np.array([[2.0, 0, 0], [-2.0, 0, 0], [2.0, 0.5, 0]])
    D = sphere_avoiding_distances(P, np.zeros(3), 1.0)
    assert D[0, 1] == pytest.approx(2 * math.sqrt(3) + math.pi / 3, rel=1e-9)  # tangent + arc + tangent
    assert D[0, 2] == pytest.approx(0.5, rel=1e-12)  # the segment misses the sphere: straight
    np.testing.assert_allclose(D, D.T)


@pytest.mark.parametrize("n", [3, 5, 7, 8])
def test_held_karp_equals_brute_force(n):
    rng = np.random.default_rng(n)
    P = rng.normal(size=(n, 3))
    D = sphere_avoiding_distances(P, np.zeros(3), 0.6)
    order, cost = held_karp(D, start=0)
    brute = min(path_cost(D, (0,) + p) for p in itertools.permutations(range(1, n)))
    assert cost == pytest.approx(brute, rel=1e-12)
    assert order[0] == 0 and sorted(order.tolist()) == list(range(n))
    assert path_cost(D, order) == pytest.approx(cost, rel=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_heuristic_within_5_percent_of_exact_n12(seed):
    rng = np.random.default_rng(100 + seed)
    D = sphere_avoiding_distances(rng.normal(size=(12, 3)), np.zeros(3), 0.6)
    _, exact = held_karp(D)
    order, cost = heuristic_path(D)
    assert order[0] == 0 and sorted(order.tolist()) == list(range(12))
    assert exact - 1e-9 <= cost <= 1.05 * exact


# --- interpolation -------------------------------------------------------------------------------
def _views(center, dirs, radii):
    dirs = np.asarray(dirs, float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    P = center + np.asarray(radii)[:, None] * dirs
    T = np.tile(np.eye(4), (len(P), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = look_at_rotation(P, np.broadcast_to(center, P.shape)), P
    return T


def _check_rotations(R):
    np.testing.assert_allclose(np.einsum("kji,kjl->kil", R, R), np.broadcast_to(np.eye(3), R.shape), atol=2e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=2e-6)


def test_interpolation_exact_section_iv_c():
    c = np.array([0.55, 0.0, 0.1])
    T = _views(c, [[0, 0, 1], [1, 0, 0.2], [0.2, 1, 0.6], [-0.5, 0.4, 0.3]], [0.3] * 4)
    cfg = InterpolationConfig(spacing=0.01, exact_endpoints=False)
    path = densify(T, c, cfg)
    # endpoints exact; constant radius (unit directions); z_c toward c everywhere
    np.testing.assert_allclose(path.T_world_cam[path.view_index], T, atol=1e-12)
    rel = path.p_world - c
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), 0.3, atol=1e-6)
    np.testing.assert_allclose(path.R_world_cam[:, :, 2], -rel / 0.3, atol=1e-5)
    _check_rotations(path.R_world_cam)
    # evenly spaced: chords all about the spacing; no flip: small rotation steps and quaternions continuous
    steps = np.linalg.norm(np.diff(path.p_world, axis=0), axis=1)
    assert steps.max() <= 0.0101 and steps.min() >= 0.005
    rel_R = np.einsum("kji,kjl->kil", path.R_world_cam[:-1], path.R_world_cam[1:])
    angles = np.arccos(np.clip((np.trace(rel_R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert angles.max() < 0.1
    assert (np.sum(path.quat_wxyz[1:] * path.quat_wxyz[:-1], axis=1) > 0.99).all()
    np.testing.assert_allclose(np.linalg.norm(path.quat_wxyz, axis=1), 1.0, atol=1e-9)
    # SLERP closed form at the middle of the first segment (a = +z, b along +x tilted)
    a = np.array([0, 0, 1.0])
    b = np.array([1, 0, 0.2]) / np.linalg.norm([1, 0, 0.2])
    th = np.arccos(a @ b)
    seg0 = path.segment == 0
    t = path.t[seg0]
    expect = (np.sin((1 - t) * th)[:, None] * a + np.sin(t * th)[:, None] * b) / np.sin(th)
    np.testing.assert_allclose(rel[seg0] / 0.3, expect, atol=2e-6)


def test_interpolation_radius_linear_and_endpoint_axes():
    c = np.zeros(3)
    T = _views(c, [[0, 0, 1], [0, 1, 1]], [0.3, 0.4])
    T[1, :3, :3] = T[1, :3, :3] @ trimesh.transformations.rotation_matrix(0.3, [1, 0, 0])[:3, :3]  # off-centre axis
    path = densify(T, c, InterpolationConfig(spacing=0.005))
    np.testing.assert_allclose(np.linalg.norm(path.p_world, axis=1), 0.3 + 0.1 * path.t, atol=1e-6)
    np.testing.assert_allclose(path.R_world_cam[-1], T[1, :3, :3], atol=1e-12)
    _check_rotations(path.R_world_cam)
    from osvp_jax.path import interpolate_batch

    p, R = interpolate_batch(T[:1], T[1:], c, jnp.array([0.0, 1.0])[:1])
    np.testing.assert_allclose(np.asarray(R)[0], T[0, :3, :3], atol=1e-6)
    with pytest.raises(ValueError, match="centre"):
        densify(np.tile(np.eye(4), (2, 1, 1)), np.zeros(3))


def test_interpolation_nan_safe_at_equal_views(robot):
    from osvp_jax.path import interpolate_pose

    T = np.asarray(robot.camera_pose(robot.home), np.float64)
    c = np.array([0.37, 0.02, 0.1])
    p, R = interpolate_pose(jnp.asarray(T), jnp.asarray(T), jnp.asarray(c), 0.5)
    np.testing.assert_allclose(p, T[:3, 3], atol=1e-6)
    g = jax.grad(lambda t: jnp.sum(interpolate_pose(jnp.asarray(T), jnp.asarray(T), jnp.asarray(c), t)[1]))(0.5)
    assert np.isfinite(g)


def test_joint_path_along_interpolated_poses(robot):
    q_a = np.asarray(robot.home, np.float64)
    q_b = q_a + np.array([0.4, -0.2, 0.1, 0.3, 0.0, -0.2, 0.3])
    T = np.asarray(robot.camera_pose(np.stack([q_a, q_b])), np.float64)
    center = np.array([0.55, 0.0, 0.1])
    path = densify(T, center, InterpolationConfig(spacing=0.01))
    jp = solve_joint_path(robot, path, q_a)
    assert jp.ok, jp.message
    T_sol = np.asarray(robot.camera_pose(jp.q), np.float64)
    assert np.linalg.norm(T_sol[:, :3, 3] - path.p_world, axis=1).max() <= 1e-3
    assert jp.largest_step <= 0.3 and bool(robot.within_limits(jp.q).all())


# --- plans ---------------------------------------------------------------------------------------
def _bunny_prior(n_points=300):
    m = trimesh.load(shared_path("objects", "bunny.obj"), force="mesh")
    m.merge_vertices()
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # file's +y up -> +z
    m.apply_scale(0.15 / m.extents.max())
    m.apply_translation(np.r_[0.55, 0.0, 0.1] - np.r_[m.bounds.mean(0)[:2], m.bounds[0, 2]])
    return Prior.from_mesh(m, n_points, seed=0)


def _independent_visibility(T, prior, cfg):
    """Frustum by the camera matrix, occlusion by trimesh's pure-Python triangle intersector."""
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(prior.mesh)
    K = cfg.intrinsics.K
    seen = np.zeros(prior.n_points, bool)
    for Tv in T:
        p_cam = (prior.surface_points - Tv[:3, 3]) @ Tv[:3, :3]
        uvw = p_cam @ K.T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        to_cam = Tv[:3, 3] - prior.surface_points
        dist = np.linalg.norm(to_cam, axis=1)
        ok = (p_cam[:, 2] >= cfg.near) & (p_cam[:, 2] <= cfg.far)
        ok &= (u >= -0.5) & (u <= cfg.intrinsics.width - 0.5) & (v >= -0.5) & (v <= cfg.intrinsics.height - 0.5)
        ok &= np.einsum("ij,ij->i", to_cam, prior.surface_normals) / dist >= np.cos(np.deg2rad(cfg.max_incidence_deg))
        idx = np.flatnonzero(ok)
        origins = np.repeat(Tv[None, :3, 3], len(idx), axis=0)
        dirs = -to_cam[idx] / dist[idx, None]
        loc, ray, _ = caster.intersects_location(origins, dirs, multiple_hits=False)
        first = np.full(len(idx), np.inf)
        first[ray] = np.linalg.norm(loc - origins[ray], axis=1)
        seen[idx[first >= dist[idx] - cfg.occlusion_tol]] = True
    return seen


def test_bunny_plan_coverage_adds_up(robot):
    prior = _bunny_prior()
    plan = plan_views(prior, robot, np.asarray(robot.home), SMALL)
    assert not plan.fallback and plan.cover.status == "optimal", plan.messages
    assert plan.n_views >= 2 and plan.order_exact
    np.testing.assert_allclose(plan.T_world_cam[0], np.asarray(robot.camera_pose(robot.home)), atol=1e-6)
    seen = _independent_visibility(plan.T_world_cam, prior, SMALL.visibility)
    coverable = np.asarray(plan.visibility.sum(0)).ravel() > 0
    # the union of the selected views' ray-cast coverage is the reported coverage (= all coverable)
    assert (seen & coverable).sum() / coverable.sum() == pytest.approx(plan.coverage, abs=0.01)
    assert plan.coverage == 1.0
    # every selected view is reachable: its q reproduces its pose and respects the limits
    T_q = np.asarray(robot.camera_pose(plan.q), np.float64)
    np.testing.assert_allclose(T_q, plan.T_world_cam, atol=1e-5)
    assert bool(robot.within_limits(plan.q).all())


def test_plan_for_targets_covers_them_with_views_from_them(robot):
    """Online views: only the target points (the bunny's far side from home) are covered; the normal-offset
    candidates come from them, and the other points still occlude."""
    prior = _bunny_prior()
    home = np.asarray(robot.camera_pose(robot.home), np.float64)[:3, 3]
    targets = (prior.surface_points - prior.center) @ (prior.center - home) > 0.0
    plan = plan_views(prior, robot, np.asarray(robot.home), SMALL, targets=targets)
    assert plan.visibility.shape[1] == targets.sum() and plan.n_views >= 2, plan.messages
    seen = _independent_visibility(plan.T_world_cam, prior, SMALL.visibility)[targets]
    coverable = np.asarray(plan.visibility.sum(0)).ravel() > 0
    assert (seen & coverable).sum() / coverable.sum() == pytest.approx(plan.coverage, abs=0.01)
    surface = plan.candidates.source == SOURCE_SURFACE  # normal offsets, each at d* from a target point
    T = plan.candidates.T_world_cam[surface]
    aim = T[:, :3, 3] + SMALL.view_space.standoff * T[:, :3, 2]  # the point d* ahead on the optical axis
    d = np.linalg.norm(aim[:, None] - prior.surface_points[None], axis=2)
    assert len(aim) and targets[d.argmin(axis=1)].all() and d.min(axis=1).max() < 0.005
    with pytest.raises(ValueError, match="targets"):
        plan_views(prior, robot, np.asarray(robot.home), SMALL, targets=targets[:-1])


def test_bad_input_fallbacks(robot):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.06)
    empty = Prior(np.zeros((0, 3)), np.zeros((0, 3)), trimesh.Trimesh(), np.array([0.55, 0.0, 0.1]))
    plan = plan_views(empty, robot, np.asarray(robot.home), SMALL)
    assert plan.fallback and "empty prior" in plan.messages[0] and plan.n_views >= 1
    far = Prior.from_mesh(sphere.copy().apply_translation([3.0, 0.0, 0.5]), 100)
    plan = plan_views(far, robot, np.asarray(robot.home), SMALL)
    assert plan.fallback and plan.n_views == 1 and "reachable" in " ".join(plan.messages)
    with pytest.raises(ValueError, match="surface_normals"):
        Prior(np.zeros((3, 3)), np.zeros((2, 3)), sphere, np.zeros(3))
    with pytest.raises(ValueError, match="q_start"):
        plan_views(far, robot, np.zeros(6), SMALL)


def test_bridge_jumps_interpolates_only_the_jumps():
    from osvp_jax.path import bridge_jumps

    q = np.zeros((4, 7))
    q[2:, 3] = 0.35  # one jump of 0.35 rad between waypoints 1 and 2
    q[3, 0] = 0.05
    qb, orig = bridge_jumps(q, max_step=0.1)
    assert len(qb) == 4 + 3 and orig.sum() == 4
    np.testing.assert_array_equal(qb[orig], q)
    assert np.abs(np.diff(qb, axis=0)).max() <= 0.1 + 1e-12
    np.testing.assert_allclose(qb[2:5, 3], [0.0875, 0.175, 0.2625])


def test_chord_excursion_of_a_base_rotation_is_a_circle_against_its_chord(robot):
    """Turning joint 1 alone by theta moves the camera on a circle of radius r about the base's
    vertical axis: at t it is at angle t theta, its chord point at (1 - t) p_a + t p_b, so the
    distance is r |exp(i t theta) - (1 - t) - t exp(i theta)|, the largest over t in _CHORD_T."""
    from osvp_jax.path.joint_path import _CHORD_T, chord_excursion

    q0 = np.asarray(robot.home, np.float64)
    alpha, beta = np.array([-0.3, 0.0, 0.2]), np.array([0.0, 0.05, 0.8, 2.0])  # joint 1 of a, of b [rad]
    cq = np.zeros((2, 4, 7))
    cq[0, :3], cq[1] = q0, q0
    cq[0, :3, 0] += alpha
    cq[0, 3] = cq[0, 2]  # a padded fourth candidate
    cq[1, :, 0] += beta
    x = np.asarray(chord_excursion(robot, jnp.asarray(cq, jnp.float32)), np.float64)[0]
    p = np.asarray(robot.camera_pose(jnp.asarray(cq[1, :2], jnp.float32)), np.float64)[:, :3, 3]
    r = np.linalg.norm(p[1] - p[0]) / (2.0 * np.sin(0.025))  # the chord of 0.05 rad
    t = np.asarray(_CHORD_T)[:, None, None]
    theta = beta[None, :] - alpha[:, None]
    want = r * np.abs(np.exp(1j * t * theta) - (1.0 - t) - t * np.exp(1j * theta)).max(0)
    assert x.shape == (4, 4)
    np.testing.assert_allclose(x[:3], want, atol=2e-5)  # float32 forward kinematics
    assert np.all(x[:3, 0][alpha == 0.0] < 2e-5)  # no motion, no excursion


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cheapest_branches_equals_brute_force(seed):
    """The branch choice's Viterbi against every sequence of candidates, with the joint-step,
    reconfiguration, unary and camera-excursion costs of select_branches."""
    from osvp_jax.path import JointPathConfig
    from osvp_jax.path.joint_path import cheapest_branches

    rng = np.random.default_rng(seed)
    K, C = 4, 3
    cq = rng.uniform(-0.3, 0.3, (K, C, 7))
    unary = rng.uniform(0.0, 0.5, (K, C)) * (rng.uniform(size=(K, C)) > 0.5)
    excursion = rng.uniform(0.0, 0.01, (K - 1, C, C))
    q_start = rng.uniform(-0.1, 0.1, 7)
    config = JointPathConfig(max_joint_step=0.3, excursion_weight=300.0)

    def step(a, b, x=None):
        d = b - a
        c = np.sum(d * d) + 100.0 * (np.abs(d).max() > 0.3)
        return c if x is None else c + 300.0 * (np.abs(d).max() > 0.1) * x

    def total(s):
        c = step(q_start, cq[0, s[0]]) + sum(unary[i, s[i]] for i in range(K))
        return c + sum(step(cq[i - 1, s[i - 1]], cq[i, s[i]], excursion[i - 1, s[i - 1], s[i]]) for i in range(1, K))

    pick = cheapest_branches(cq, unary, q_start, config, excursion, bridge_step=0.1)
    brute = min(itertools.product(range(C), repeat=K), key=total)
    assert total(pick) == pytest.approx(total(brute), rel=1e-12)
    assert sum(np.abs(np.diff(cq[np.arange(K), pick], axis=0)).max(1) > 0.1) >= 1  # the excursion counts here
    unpriced = cheapest_branches(cq, unary, q_start, config)  # without it: the cost of select_branches before
    assert total(unpriced) >= total(pick) - 1e-12


def test_look_at_bridges_keep_the_camera_on_the_centre(robot):
    from osvp_jax.path import bridge_jumps, look_at_bridges

    q_a = np.asarray(robot.home, np.float64)
    T_a = np.asarray(robot.camera_pose(q_a), np.float64)
    c = T_a[:3, 3] + 0.3 * T_a[:3, 2]  # q_a looks at c; q_b, a reconfiguration away, looks 75 deg off
    q_b = q_a + np.array([0.9, 0.0, 0.0, 0.0, 1.0, 0.0, 1.2])
    q = np.stack([q_a, q_a, q_b, q_b])
    qb, orig = bridge_jumps(q, 0.1)
    q2, orig2 = look_at_bridges(robot, qb, orig, c, table_height=0.0, max_step=0.1)

    def look_error(Q):  # 1 - cos of the angle between the optical axis and the direction to c
        T = np.asarray(robot.camera_pose(Q), np.float64)
        u = c - T[:, :3, 3]
        return 1.0 - np.einsum("ij,ij->i", T[:, :3, 2], u / np.linalg.norm(u, axis=1, keepdims=True)), T

    np.testing.assert_array_equal(q2[orig2], q)  # the path's own waypoints are untouched
    assert np.abs(np.diff(q2, axis=0)).max() <= 0.1 + 1e-9
    e_lin, _ = look_error(qb[~orig])
    e_opt, T_opt = look_error(q2[~orig2])
    assert e_opt.mean() < 0.5 * e_lin.mean()
    # the camera turns away only near q_b, where it must: the first half of the bridge looks at c
    assert e_opt[: len(e_opt) // 2].max() < 0.01
    assert T_opt[:, 2, 3].min() >= 0.05 - 0.01 and bool(robot.within_limits(q2).all())
    q3, orig3 = look_at_bridges(robot, q[:2], np.ones(2, bool), c, table_height=0.0)  # no bridge: unchanged
    np.testing.assert_array_equal(q3, q[:2])


def test_look_at_bridges_look_at_the_nearest_surface_point(robot):
    from osvp_jax.path import bridge_jumps, look_at_bridges

    q_a = np.asarray(robot.home, np.float64)
    T_a = np.asarray(robot.camera_pose(q_a), np.float64)
    c = T_a[:3, 3] + 0.3 * T_a[:3, 2]
    side = T_a[:3, 3] + 0.3 * T_a[:3, 2] + 0.12 * T_a[:3, 0]  # a surface 12 cm beside the centre, 22 deg off
    surface = side + 0.005 * np.random.default_rng(0).standard_normal((50, 3))
    q_b = q_a + np.array([0.9, 0.0, 0.0, 0.0, 1.0, 0.0, 1.2])
    qb, orig = bridge_jumps(np.stack([q_a, q_a, q_b, q_b]), 0.1)
    q2, orig2 = look_at_bridges(robot, qb, orig, c, table_height=0.0, max_step=0.1, surface_points=surface)
    T = np.asarray(robot.camera_pose(q2[~orig2]), np.float64)
    d = surface[None] - T[:, None, :3, 3]
    nearest = d[np.arange(len(T)), np.argmin(np.linalg.norm(d, axis=-1), axis=1)]
    e_surface = 1.0 - np.einsum("ij,ij->i", T[:, :3, 2], nearest / np.linalg.norm(nearest, axis=1, keepdims=True))
    u = c - T[:, :3, 3]
    e_center = 1.0 - np.einsum("ij,ij->i", T[:, :3, 2], u / np.linalg.norm(u, axis=1, keepdims=True))
    # q_a looks at c: the bridge turns to the surface within two steps, and until q_b's forced turn it
    # looks at the surface, not at c
    half = len(T) // 2
    assert e_surface[2:half].max() < 0.01 and e_center[2:half].mean() > 0.03
    with pytest.raises(ValueError, match="surface_points"):
        look_at_bridges(robot, qb, orig, c, 0.0, surface_points=np.zeros((0, 3)))


def _standoff_case(robot):
    """q_a looks at a sphere of surface points 0.25 m ahead (at d* = 0.25 m from it); q_b is a
    reconfiguration away. Returns q_a, q_b, the surface (M, 3), its centre and d*."""
    q_a = np.asarray(robot.home, np.float64)
    T_a = np.asarray(robot.camera_pose(q_a), np.float64)
    radius, d_star = 0.08, 0.25
    c = T_a[:3, 3] + (d_star + radius) * T_a[:3, 2]
    u = np.random.default_rng(1).standard_normal((400, 3))
    surface = c + radius * u / np.linalg.norm(u, axis=1, keepdims=True)
    return q_a, q_a + np.array([0.9, 0.0, 0.0, 0.0, 1.0, 0.0, 1.2]), surface, c, d_star


def test_bridge_standoff_holds_the_camera_at_d_star(robot):
    from osvp_jax.path import BridgeConfig, bridge_jumps, look_at_bridges

    q_a, q_b, surface, c, d_star = _standoff_case(robot)
    qb, orig = bridge_jumps(np.stack([q_a, q_a, q_b, q_b]), 0.1)

    def e_dist(Q):  # the camera's distance to the nearest surface point, minus d*, on the bridge [m]
        p = np.asarray(robot.camera_pose(Q), np.float64)[:, :3, 3]
        return np.linalg.norm(p[:, None] - surface[None], axis=-1).min(1) - d_star

    free, orig_free = look_at_bridges(robot, qb, orig, c, 0.0, 0.1, BridgeConfig(), surface_points=surface)
    held, orig_held = look_at_bridges(
        robot, qb, orig, c, 0.0, 0.1, BridgeConfig(standoff_weight=1e4), surface_points=surface, d_star=d_star
    )
    np.testing.assert_array_equal(held[orig_held], np.stack([q_a, q_a, q_b, q_b]))
    assert np.abs(np.diff(held, axis=0)).max() <= 0.1 + 1e-9 and bool(robot.within_limits(held, tol=0.0).all())
    e_free, e_held = np.abs(e_dist(free[~orig_free])), np.abs(e_dist(held[~orig_held]))
    # q_b's camera is 19 cm off d*: near it the bridge must leave d*; before that, only the held one keeps it
    half = len(e_held) // 2
    assert e_held[:half].max() < 0.002 < 0.01 < e_free[: len(e_free) // 2].max()
    assert e_held.mean() < 0.5 * e_free.mean()
    with pytest.raises(ValueError, match="standoff_weight"):
        look_at_bridges(robot, qb, orig, c, 0.0, 0.1, BridgeConfig(standoff_weight=1e4), surface_points=surface)


def test_bridge_standoff_holds_only_the_long_reconfigurations(robot):
    """hold_min_travel: the bridge that turns a joint by 1.2 rad is held at d* exactly as with every
    bridge held (at held_look_weight, where given); the one of 0.15 rad is shaped as without w_d
    (looking at the centre, at look_weight)."""
    from osvp_jax.path import BridgeConfig, bridge_jumps, look_at_bridges

    q_a, q_b, surface, c, d_star = _standoff_case(robot)
    q_c = q_b + np.array([0.0, 0.0, 0.0, 0.0, 0.15, 0.0, 0.0])
    qb, orig = bridge_jumps(np.stack([q_a, q_a, q_b, q_b, q_c, q_c]), 0.1)
    held = BridgeConfig(standoff_weight=1e4)
    all_held, selective, selective_look = (
        look_at_bridges(robot, qb, orig, c, 0.0, 0.1, cfg, surface_points=surface, d_star=d_star)[0]
        for cfg in (
            held,
            dataclasses.replace(held, hold_min_travel=0.5),
            dataclasses.replace(held, hold_min_travel=0.5, held_look_weight=1e3),
        )
    )
    centre, _ = look_at_bridges(robot, qb, orig, c, 0.0, 0.1, BridgeConfig())
    # the long bridge alone, held at w_look = 1e3 (optimized in a batch of one, as in selective_look)
    q1, orig1 = bridge_jumps(np.stack([q_a, q_a, q_b, q_b]), 0.1)
    alone_look, _ = look_at_bridges(
        robot, q1, orig1, c, 0.0, 0.1, dataclasses.replace(held, look_weight=1e3), surface_points=surface, d_star=d_star
    )

    def split(Q):  # the first bridge (up to q_b) and the rest
        k = int(np.flatnonzero(np.abs(Q - q_b).max(1) == 0)[0])
        return Q[:k], Q[k:]

    (long_sel, short_sel), (long_all, short_all) = split(selective), split(all_held)
    assert len(short_sel) > 2 and len(short_all) > 2
    np.testing.assert_allclose(long_sel, long_all, atol=1e-5)
    np.testing.assert_allclose(short_sel, centre[len(centre) - len(short_sel) :], atol=1e-5)
    assert np.abs(short_sel[2:] - short_all[len(short_all) - len(short_sel) + 2 :]).max() > 1e-3
    # held_look_weight reaches the held bridge only
    long_look, short_look = split(selective_look)
    np.testing.assert_allclose(long_look, split(alone_look)[0], atol=1e-5)
    assert len(long_look) != len(long_sel) or np.abs(long_look - long_sel).max() > 1e-3
    np.testing.assert_array_equal(short_look, short_sel)


def test_bridge_energy_gradient_matches_finite_differences(x64):
    import kinematics
    from osvp_jax.path.bridge import BridgeConfig, _energy

    robot = kinematics.load_panda(jnp.float64)
    q_a, q_b, surface, c, d_star = _standoff_case(robot)
    t = np.linspace(0.1, 0.9, 5)[:, None]
    inner = q_a + t * (q_b - q_a) + 0.01 * np.random.default_rng(2).standard_normal((5, 7))
    mask = np.array([1.0, 1.0, 1.0, 1.0, 0.0])  # the last one is padding
    config = BridgeConfig(standoff_weight=1e4, min_center_distance=0.4)  # the centre term acts too

    def f(x):
        return _energy(x, mask, q_a, q_b, robot, c, surface, 0.05, d_star, config)

    g = np.asarray(jax.grad(f)(jnp.asarray(inner)))
    h, fd = 1e-6, np.zeros_like(inner)
    for i, j in itertools.product(range(5), range(7)):
        e = np.zeros_like(inner)
        e[i, j] = h
        fd[i, j] = (f(inner + e) - f(inner - e)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


# --- the order chosen with the arm's IK solutions -------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_joint_aware_path_equals_brute_force(seed):
    from osvp_jax.planner.ordering import joint_aware_path

    rng = np.random.default_rng(seed)
    n, S, w = 5, 3, 0.3
    D = sphere_avoiding_distances(rng.normal(size=(n, 3)), np.zeros(3), 0.6)
    Q = rng.uniform(-2.0, 2.0, (n, S, 7))
    valid = rng.uniform(size=(n, S)) > 0.4
    valid[:, 0] = True
    order, sol, cost, exact = joint_aware_path(D, Q, valid, w)

    def total(o, s):
        return sum(D[o[k], o[k + 1]] + w * np.linalg.norm(Q[o[k], s[k]] - Q[o[k + 1], s[k + 1]]) for k in range(n - 1))

    brute = min(
        total((0,) + p, (0,) + s)
        for p in itertools.permutations(range(1, n))
        for s in itertools.product(range(S), repeat=n - 1)
        if all(valid[v, j] for v, j in zip(p, s))
    )
    assert exact and cost == pytest.approx(brute, rel=1e-12)
    assert order[0] == 0 and sol[0] == 0 and sorted(order.tolist()) == list(range(n))
    assert all(valid[order, sol]) and total(order, sol) == pytest.approx(cost, rel=1e-12)
    # the heuristic (order first, then the solutions along it) is never better than the exact optimum
    assert joint_aware_path(D, Q, valid, w, exact_max=1)[2] >= cost - 1e-12
    # with one solution per view and no joint weight it is Held-Karp
    assert joint_aware_path(D, Q[:, :1], valid[:, :1], 0.0)[2] == pytest.approx(held_karp(D)[1], rel=1e-12)


def test_free_roll_path_ik_avoids_the_reconfigurations_of_a_recorded_segment(robot):
    """Two consecutive views of the toy duck's plan (seed 0) where the IK with the views' roll imposed
    switches branches three times; with the roll about the optical axis free it follows them."""
    from osvp_jax.ik import IKConfig
    from osvp_jax.path import JointPathConfig, count_jumps

    case = np.load(Path(__file__).parent / "data" / "duck_segment_reconfigures.npz")
    path = densify(case["T_views"], case["center"], InterpolationConfig(spacing=0.01))
    q0 = case["q_start"]
    fixed = JointPathConfig(ik=IKConfig(n_iters=20), retry_ik=IKConfig(n_iters=40))

    def jumps(jp):
        return count_jumps(np.concatenate([q0[None], jp.q]), 0.1)

    before, after = solve_joint_path(robot, path, q0, fixed), solve_joint_path(robot, path, q0)
    assert jumps(before) >= 2 and jumps(after) == 0 and after.ok  # 3 here; the count by XLA's CPU code
    T = np.asarray(robot.camera_pose(after.q), np.float64)  # the poses are met: position and optical axis
    assert np.linalg.norm(T[:, :3, 3] - path.p_world, axis=1).max() <= 1e-3
    assert np.arccos(np.clip(np.sum(T[:, :3, 2] * path.R_world_cam[:, :, 2], axis=1), -1, 1)).max() <= 0.01


def test_straight_segments_go_around_the_sphere_as_the_baselines_edge_cost():
    """The baselines' path between two views: its length is the edge cost of
    sphere_avoiding_distances (straight where the segment misses the sphere, tangent + arc + tangent
    where it would cut it), it never enters the sphere, and the camera looks at the centre."""
    from osvp_jax.path import straight_segments
    from osvp_jax.planner.viewspace import look_at_rotation

    c, rho = np.array([0.55, 0.0, 0.1]), 0.12
    P = c + np.array([[0.3, 0.0, 0.0], [-0.3, 0.05, 0.1], [-0.1, 0.35, 0.2]])  # opposite sides, then a miss
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, 3], T[:, :3, :3] = P, look_at_rotation(P, np.broadcast_to(c, P.shape))
    path = straight_segments(T, c, rho, spacing=0.005)
    D = sphere_avoiding_distances(P, c, rho)
    for s in range(2):
        i, j = path.view_index[s], path.view_index[s + 1]
        seg = np.linalg.norm(np.diff(path.p_world[i : j + 1], axis=0), axis=1).sum()
        assert seg == pytest.approx(D[s, s + 1], rel=2e-3)  # chords of the arc at 5 mm spacing
    assert np.linalg.norm(path.p_world - c, axis=1).min() >= rho - 1e-9
    np.testing.assert_allclose(path.p_world[path.view_index], P, atol=1e-12)
    to_c = (c - path.p_world) / np.linalg.norm(c - path.p_world, axis=1, keepdims=True)
    np.testing.assert_allclose(np.sum(path.R_world_cam[:, :, 2] * to_c, axis=1), 1.0, atol=1e-9)


def test_order_plan_prices_the_arcs_out_of_reach():
    """Six views on a circle: the shortest order walks round it; with the arc between views 2 and 3
    out of the arm's reach (a stand-in check), the order avoids it, and only arcs of the orders found
    are checked."""
    from osvp_jax.planner import order_plan
    from osvp_jax.planner.viewspace import Candidates

    center = np.array([0.5, 0.0, 0.2])
    angles = np.deg2rad([0.0, 40.0, 80.0, 120.0, 160.0, 200.0])
    p = center + 0.3 * np.stack([np.cos(angles), np.sin(angles), np.zeros(6)], axis=1)
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = look_at_rotation(p, center), p
    cands = Candidates(T, np.zeros((6, 7)), np.zeros(6, int), 6)
    prior = Prior.from_mesh(trimesh.creation.icosphere(subdivisions=1, radius=0.05).apply_translation(center), 50)
    A = sp.csr_matrix(np.eye(6))
    config = PlannerConfig(joint_weight=None, obstacle_radius=0.05)
    checked = []

    def arcs(T_a, T_b, c, q_views, n_samples):
        assert n_samples == config.reach_samples and q_views.shape == (6, 7)
        pairs = {frozenset(e) for e in zip(_view_of(T_a, p), _view_of(T_b, p))}
        checked.extend(pairs)
        return np.array([float({a, b} == {2, 3}) for a, b in zip(_view_of(T_a, p), _view_of(T_b, p))])

    plain = order_plan(cands, A, np.arange(6), None, prior, config, {}, [], False)
    np.testing.assert_array_equal(plain.candidate_index, np.arange(6))  # round the circle
    priced = order_plan(cands, A, np.arange(6), None, prior, config, {}, [], False, arc_misses=arcs)
    order = priced.candidate_index.tolist()
    assert {frozenset(e) for e in zip(order[:-1], order[1:])}.isdisjoint({frozenset({2, 3})})
    assert order[0] == 0 and sorted(order) == list(range(6))
    assert frozenset({2, 3}) in checked and len(checked) <= 5 * 4  # the orders' arcs only, 4 rounds at most
    assert not any("reach" in m for m in priced.messages)
    all_out = order_plan(
        cands, A, np.arange(6), None, prior, config, {}, [], False, arc_misses=lambda a, b, c, q, n: np.ones(len(a))
    )
    assert np.isfinite(all_out.order_cost) and any("leave the arm's reach" in m for m in all_out.messages)
    with pytest.raises(ValueError, match="reach_samples"):
        PlannerConfig(reach_samples=-1)


def _view_of(T, p):
    """The index into p (n, 3) of each pose's position (T (P, 4, 4))."""
    return np.linalg.norm(T[:, None, :3, 3] - p[None], axis=2).argmin(axis=1).tolist()


def test_arc_misses_find_the_poses_out_of_reach(robot):
    """An arc between two of the arm's own camera poses is reached everywhere; one toward a view 2 m
    from the base is not reached over its far part."""
    from osvp_jax.path import arc_misses

    q_a = np.asarray(robot.home, np.float64)
    q_b = q_a + np.array([0.4, -0.2, 0.1, 0.3, 0.0, -0.2, 0.3])
    T = np.asarray(robot.camera_pose(np.stack([q_a, q_b])), np.float64)
    far = T[1].copy()
    far[:3, 3] = [2.0, 0.0, 0.4]
    center = np.array([0.55, 0.0, 0.1])
    frac = arc_misses(robot, T[[0, 0]], np.stack([T[1], far]), center, np.stack([q_a, q_b]), n_samples=8)
    assert frac.shape == (2,) and frac[0] == 0.0 and frac[1] >= 0.5
    with pytest.raises(ValueError, match="n_samples"):
        arc_misses(robot, T[:1], T[1:], center, q_a[None], n_samples=0)


def test_lift_low_turns_a_downward_normal_up_to_the_lowest_camera():
    """A rim point 4 mm above the table whose normal points 40 degrees below the horizontal: lifted,
    its candidate camera sits at table + min_camera_height, in the normal's azimuth; without the
    lift it is dropped. A normal straight down and one that already clears the table are kept as
    they are."""
    cfg = ViewSpaceConfig(standoff=0.25, table_height=0.0, min_camera_height=0.05, n_sphere_views=0, lift_low=True)
    down = np.deg2rad(-40.0)
    pts = np.array([[0.5, 0.0, 0.004], [0.6, 0.0, 0.004], [0.7, 0.0, 0.004]])
    nrm = np.array([[0.0, np.cos(down), np.sin(down)], [0.0, 0.0, -1.0], [0.6, 0.0, 0.8]])
    lifted = lifted_normals(pts, nrm, cfg)
    np.testing.assert_allclose(np.linalg.norm(lifted, axis=1), 1.0, atol=1e-12)
    assert pts[0, 2] + cfg.standoff * lifted[0, 2] == pytest.approx(cfg.min_camera_height, abs=1e-6)
    assert lifted[0, 0] == 0.0 and lifted[0, 1] > 0  # the same azimuth (+y)
    np.testing.assert_array_equal(lifted[1:], nrm[1:])
    prior = Prior(pts, nrm, trimesh.creation.box(extents=(0.01, 0.01, 0.01)), pts[0])
    p_lift, _, _ = generate_candidates(prior, cfg)
    p_drop, _, _ = generate_candidates(prior, dataclasses.replace(cfg, lift_low=False))
    assert len(p_lift) == 2 and len(p_drop) == 1  # the straight-down normal's camera is below the table
    assert p_lift[:, 2].min() == pytest.approx(cfg.min_camera_height, abs=1e-6)
