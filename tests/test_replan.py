"""Tests of the replanner stage (osvp_jax.replan): Eqs. (3)-(13) of the paper against analytic values,
finite differences and the visibility constraints on an analytic sphere."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from replan_paths import SPHERE_CENTER, SPHERE_RADIUS, arc_poses, ik_path

import kinematics
from osvp_jax import replan
from osvp_jax.replan import analytic_sdf
from osvp_jax.replan import energies as E
from osvp_jax.replan import window as W

N_WP = 40
CONFIG = replan.ReplanConfig(window=20, stride=10, iters_per_window=100)


@pytest.fixture(scope="module")
def paths(robot):
    """q on the arc at the right standoff, and perturbed: standoff +3 cm, camera tilted 20 deg."""
    return {
        "good": ik_path(robot, arc_poses(N_WP)),
        "bad": ik_path(robot, arc_poses(N_WP, standoff=0.28, tilt_deg=20.0)),
        "tilted": ik_path(robot, arc_poses(N_WP, tilt_deg=10.0)),
    }


@pytest.fixture(scope="module")
def sdf():
    return analytic_sdf.sphere(SPHERE_CENTER, SPHERE_RADIUS)


@pytest.fixture(scope="module")
def rp():
    return replan.make_replanner(CONFIG)


def camera_path_length(robot, q):
    p = np.asarray(robot.camera_pose(q))[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


# ---- groove and swamp -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "A,s,c,r,p", [(-1.0, 0.0, 0.1, 10.0, 2.0), (1.0, 0.05, 0.03, 2.0, 4.0), (-1.0, 0.2, 0.5, 0.5, 1.0)]
)
def test_groove_and_derivative_match_eq13(x64, A, s, c, r, p):
    g = replan.GrooveParams(A=A, s=s, c=c, r=r, p=p)
    chi = np.linspace(-0.6, 0.9, 151)
    expected = A * np.exp(-((chi - s) ** 2) / (2 * c**2)) + r * (chi - s) ** p
    dexpected = -A * (chi - s) / c**2 * np.exp(-((chi - s) ** 2) / (2 * c**2)) + r * p * (chi - s) ** (p - 1)
    np.testing.assert_allclose(replan.groove_fn(jnp.asarray(chi), g), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(replan.groove_derivative(jnp.asarray(chi), g), dexpected, rtol=1e-12, atol=1e-12)
    autodiff = jax.vmap(jax.grad(lambda x: replan.groove_fn(x, g)))(jnp.asarray(chi))
    np.testing.assert_allclose(autodiff, dexpected, rtol=1e-10, atol=1e-10)
    assert float(replan.groove_fn(jnp.asarray(s), g)) == pytest.approx(A, abs=1e-15)  # G(s) = A


def test_swamp_is_flat_inside_and_a_wall_at_the_limits(x64):
    lo, hi = jnp.asarray(-1.0), jnp.asarray(2.0)
    x = np.linspace(-1.3, 2.3, 73)
    x_n = (2 * x - 1.0) / 3.0
    closed_form = (10 + 10 * x_n**2) * (1 - np.exp(np.log(0.05) * x_n**20)) - 1  # (x_n/b)^20 = -ln(0.05) x_n^20
    np.testing.assert_allclose(replan.swamp(jnp.asarray(x), lo, hi), closed_form, rtol=1e-12, atol=1e-12)
    inside = replan.swamp(jnp.linspace(-0.4, 1.4, 50), lo, hi)  # |x_n| <= 0.6: flat
    np.testing.assert_allclose(inside, -1.0, atol=2e-3)
    at_bounds = replan.swamp(jnp.asarray([-1.0, 2.0]), lo, hi)
    np.testing.assert_allclose(at_bounds, 0.95 * 20.0 - 1.0, rtol=1e-12)  # 95% of the wall, f1 = f2 = 10
    beyond = replan.swamp(jnp.asarray([2.0, 2.1, 2.3]), lo, hi)
    assert np.all(np.diff(np.asarray(beyond)) > 0)


# ---- the energy terms against finite differences (float64) ---------------------------------------------


FD_TERMS = ("ten", "curv", "dist", "orient", "collision", "table", "limits")


@pytest.mark.parametrize("start,k_near", [(3, None), (0, 6)])
def test_energy_gradients_match_central_differences(x64, paths, start, k_near):
    """Every term's autodiff gradient on a w = 6 window (inside the path, and at its start where the
    neighbours are masked) against central differences, relative error <= 1e-5."""
    robot = kinematics.load_panda(dtype=jnp.float64)
    rng = np.random.default_rng(0)
    q_path = np.asarray(paths["good"][10:22], np.float64) + 0.03 * rng.standard_normal((12, 7))
    q_path[:, 3] = -2.85 + 0.02 * rng.standard_normal(12)  # joint 4 near its lower limit: swamp wall
    q_path = jnp.asarray(q_path)
    sdf = analytic_sdf.sphere(jnp.asarray(SPHERE_CENTER), 0.1)
    params = replan.ReplanParams(tau=0.05, table_height=0.45, bound_center=jnp.asarray(SPHERE_CENTER), bound_radius=0.1)
    cfg = E.EnergyConfig(terms=FD_TERMS, sphere_queries=k_near)
    ctx = E.Context(sdf, robot, params, cfg)
    win = W.extract(q_path, start, 6)

    def parts(x):
        _, p = E.total_energy(W.with_inner(win, x), ctx)
        return jnp.stack([p[t] for t in FD_TERMS])

    x0 = win.inner
    J_ad = jax.jit(jax.jacrev(parts))(x0)  # (T, 6, 7)
    h = 1e-6
    eye = jnp.eye(x0.size, dtype=x0.dtype).reshape((-1,) + x0.shape)
    f = jax.jit(jax.vmap(parts))
    J_fd = ((f(x0 + h * eye) - f(x0 - h * eye)) / (2 * h)).T.reshape((len(FD_TERMS),) + x0.shape)
    for i, term in enumerate(FD_TERMS):
        scale = float(jnp.linalg.norm(J_ad[i]))
        assert scale > 1e-6, f"{term}: gradient vanishes at the test point, the check would be empty"
        rel = float(jnp.linalg.norm(J_ad[i] - J_fd[i])) / scale
        assert rel <= 1e-5, f"{term} (sphere_queries={k_near}): relative error {rel:.2e}"


def test_bounded_collision_equals_exact_when_the_bound_ball_is_the_object(x64, paths):
    """With the object's own ball as the bound, the spheres not queried are priced exactly."""
    robot = kinematics.load_panda(dtype=jnp.float64)
    sdf = analytic_sdf.sphere(jnp.asarray(SPHERE_CENTER), SPHERE_RADIUS)
    params = replan.ReplanParams(tau=0.05, bound_center=jnp.asarray(SPHERE_CENTER), bound_radius=SPHERE_RADIUS)
    win = W.extract(jnp.asarray(paths["good"], jnp.float64), 5, 20)
    values = jax.jit(
        lambda win, sdf, robot, params: jnp.stack(
            [E.collision(win, E.Context(sdf, robot, params, E.EnergyConfig(sphere_queries=k))) for k in (None, 4, 16)]
        )
    )(win, sdf, robot, params)
    np.testing.assert_allclose(values[1:], values[0], rtol=1e-10)
    assert float(values[0]) > 1e-6
    # the one-pass window kinematics agree with kinematics' own camera pose and sphere centres
    kin = jax.jit(E.kinematics_of)(win.inner, sdf, robot)
    T = robot.camera_pose(win.inner)
    np.testing.assert_allclose(kin.p_cam, T[:, :3, 3], atol=1e-12)
    np.testing.assert_allclose(kin.z_cam, T[:, :3, 2], atol=1e-12)
    np.testing.assert_allclose(kin.centers, robot.sphere_centers(win.inner), atol=1e-12)


# ---- the optimizer -------------------------------------------------------------------------------------


def test_replanner_restores_standoff_and_orientation(robot, paths, sdf, rp):
    q0 = paths["bad"]
    e_dist0, e_orient0 = map(np.asarray, rp.errors(q0, sdf, robot))
    np.testing.assert_allclose(e_dist0, 0.03, atol=1e-4)  # the set-up: standoff off by 3 cm,
    np.testing.assert_allclose(e_orient0, 1 - np.cos(np.deg2rad(20.0)), atol=2e-3)  # camera tilted ~20 deg
    state = rp.init(q0, sdf, robot)
    params = replan.ReplanParams()
    for _ in range(2700):  # 9 sweeps of 3 window positions, 100 steps each
        state, _ = rp.step(state, sdf, robot, params)
    q = np.asarray(state.q)
    e_dist, e_orient = map(np.asarray, rp.errors(q, sdf, robot))
    assert np.abs(e_dist).max() < 2e-3, f"MDE {np.abs(e_dist).mean():.2e} m, max {np.abs(e_dist).max():.2e} m"
    assert e_orient.max() < 0.01, f"MOE {e_orient.mean():.3e}, max {e_orient.max():.3e}"
    assert bool(np.all(robot.within_limits(q)))
    centers = np.asarray(robot.sphere_centers(q))
    clearance = np.linalg.norm(centers - SPHERE_CENTER, axis=-1) - SPHERE_RADIUS - np.asarray(robot.sphere_radii)
    assert clearance.min() > 0.0
    assert camera_path_length(robot, q) <= 1.10 * camera_path_length(robot, q0)
    assert int(state.n_rejected) == 0 and int(state.iteration) == 2700


def test_nullspace_step_keeps_camera_position(robot, paths, sdf, rp):
    """Orientation only, |e_dist| < eps_pos everywhere: Eq. (12) turns the camera without moving it;
    with the projection disabled (eps_pos < 0) the same steps move it by millimetres."""
    q0 = paths["tilted"]  # standoff exact, camera tilted 10 deg
    zero = replan.Weights(ten=0.0, curv=0.0, dist=0.0, orient=8.5, collision=0.0, table=0.0, limits=0.0)
    moved = {}
    for eps_pos in (0.002, -1.0):
        params = replan.ReplanParams(weights=zero, eps_pos=eps_pos)
        state = rp.init(q0, sdf, robot, learning_rate=0.01)
        for _ in range(5):
            state, info = rp.step(state, sdf, robot, params)
        assert int(info.n_nullspace) == (20 if eps_pos > 0 else 0)
        p0 = np.asarray(robot.camera_pose(q0[:20]))[:, :3, 3]
        p1 = np.asarray(robot.camera_pose(state.q[:20]))[:, :3, 3]
        moved[eps_pos] = np.linalg.norm(p1 - p0, axis=1).max()
        e_before = np.asarray(rp.errors(q0[:20], sdf, robot)[1])
        e_after = np.asarray(rp.errors(state.q[:20], sdf, robot)[1])
        assert np.all(e_after < e_before - 1e-3), (e_before, e_after)
    assert moved[0.002] < 1e-4, f"nullspace step moved the camera by {moved[0.002] * 1e3:.3f} mm"
    assert moved[-1.0] > 1e-3


def test_batched_equals_unbatched(robot, paths, sdf, rp):
    qs = np.stack([paths["bad"], paths["good"], paths["tilted"]])
    params = replan.ReplanParams()
    batched = rp.init(qs, sdf, robot)
    singles = [rp.init(q, sdf, robot) for q in qs]
    for _ in range(3):
        batched, info_b = rp.step_batched(batched, sdf, robot, params)
        stepped = [rp.step(s, sdf, robot, params) for s in singles]
        singles = [s for s, _ in stepped]
    for b, (s, info) in enumerate(stepped):
        np.testing.assert_allclose(batched.q[b], s.q, rtol=0, atol=2e-6)
        np.testing.assert_allclose(info_b.energy[b], info.energy, rtol=1e-5)
    assert not np.allclose(batched.q, qs, atol=1e-5)  # the steps did move the paths


def test_weights_params_sdf_and_learning_rate_do_not_recompile(robot, paths, sdf, rp):
    q0 = paths["bad"]
    state = rp.init(q0, sdf, robot)
    s1, _ = rp.step(state, sdf, robot, replan.ReplanParams())
    compiled = rp.step.jitted._cache_size()
    variants = [
        replan.ReplanParams().with_weights(dist=1.0, orient=0.5, ten=10.0),
        replan.ReplanParams(d_star=0.3, tau=0.02, table_height=-0.1, eps_pos=0.0),
    ]
    for params in variants:
        rp.step(state, sdf, robot, params)
    rp.step(state, analytic_sdf.sphere(SPHERE_CENTER + 0.01, 0.12), robot, replan.ReplanParams())
    s2, _ = rp.step(rp.init(q0, sdf, robot, learning_rate=0.002), sdf, robot, replan.ReplanParams())
    assert rp.step.jitted._cache_size() == compiled
    # the learning rate did take effect: Eq. (11) is linear in eta
    np.testing.assert_allclose(np.asarray(s2.q - q0), 2.0 * np.asarray(s1.q - q0), rtol=1e-3, atol=1e-7)


@pytest.fixture(scope="module")
def rpc():
    """A small solver (smoothing and limits) whose compiled `run` tests share."""
    cfg = replan.ReplanConfig(nullspace=False, energy=replan.EnergyConfig(terms=("ten", "curv", "limits")))
    return replan.make_replanner(cfg)


def test_run_batched_equals_run_path_by_path(robot, paths, sdf, rpc):
    """One compiled loop for a batch of paths gives each path's own run."""
    params = replan.ReplanParams()
    qs = np.stack([paths["good"], paths["tilted"]])
    both = rpc.run_batched(rpc.init(qs, sdf, robot, params), sdf, robot, params, n_steps=120)
    for b in range(2):
        one = rpc.run(rpc.init(qs[b], sdf, robot, params), sdf, robot, params, n_steps=120)
        np.testing.assert_allclose(both.q[b], one.q, rtol=0, atol=2e-6)
        assert np.abs(np.asarray(one.q) - qs[b]).max() > 1e-4  # the steps moved the path


# ---- bad input ----------------------------------------------------------------------------------------


def test_bad_input_gives_clear_errors(robot, paths, sdf, rp, rpc):
    q = paths["good"]
    bad = q.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match="q_path must be finite"):
        rp.init(bad, sdf, robot)
    with pytest.raises(ValueError, match="longer than the path"):
        rp.init(q[:10], sdf, robot)
    with pytest.raises(ValueError, match=r"shape \(N, 7\)"):
        rp.init(q[:, :6], sdf, robot)
    out = q.copy()
    out[3, 0] = 3.5
    with pytest.raises(ValueError, match="outside joint 0's limits"):
        rp.init(out, sdf, robot)
    nan_sdf = jax.tree.map(lambda a: a + np.nan, sdf)  # same function and shapes: no recompilation
    with pytest.raises(ValueError, match="sdf returned nan"):
        rp.init(q, nan_sdf, robot)
    with pytest.raises(ValueError, match="sphere_queries"):
        replan.make_replanner(replan.ReplanConfig(energy=replan.EnergyConfig(sphere_queries=8))).init(q, sdf, robot)
    with pytest.raises(ValueError, match="window must be a positive int"):
        replan.ReplanConfig(window=0)
    with pytest.raises(ValueError, match="joint_step_bound must be None or > 0 rad"):
        replan.ReplanConfig(joint_step_bound=0.0)
    # An SDF that turns NaN mid-run: the step is rejected, nothing NaN is written, run() says why.
    state = rp.init(q, sdf, robot)
    stepped, info = rp.step(state, nan_sdf, robot, replan.ReplanParams())
    assert not bool(info.finite) and int(stepped.n_rejected) == 1
    np.testing.assert_array_equal(stepped.q, state.q)
    # run() reports rejected steps (checked with the small solver rpc, whose run is compiled anyway; its
    # terms do not read the SDF, so the NaN enters through a weight)
    params = replan.ReplanParams().with_weights(ten=np.nan)
    with pytest.raises(ValueError, match="non-finite energy or gradient"):
        rpc.run(rpc.init(q, sdf, robot, params), sdf, robot, params, n_steps=3)


# ---- analytic SDFs ---------------------------------------------------------------------------------------


def test_analytic_sdfs(x64):
    box = analytic_sdf.box(jnp.zeros(3), jnp.array([0.1, 0.2, 0.3]))
    x = jnp.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.2, 0.3, 0.0], [0.05, 0.0, 0.0], [0.2, 0.3, 0.4]])
    np.testing.assert_allclose(box(x), [-0.1, 0.1, np.hypot(0.1, 0.1), -0.05, np.sqrt(3) * 0.1], atol=1e-12)
    ball = analytic_sdf.sphere(jnp.array([1.0, 0.0, 0.0]), 0.5)
    both = analytic_sdf.union(box, ball)
    np.testing.assert_allclose(both(x), np.minimum(box(x), ball(x)), atol=0)
    table = analytic_sdf.half_space(jnp.array([0.0, 0.0, 0.1]), jnp.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(table(x), x[:, 2] - 0.1, atol=1e-15)
    at = jnp.concatenate([x, jnp.array([[1.0, 0.0, 0.0]])])
    for phi in (box, ball, both):  # NaN-free gradients, also at the centres and medial axes
        g = jax.jit(jax.vmap(jax.grad(lambda p, f: f(p[None])[0]), (0, None)))(at, phi)
        assert bool(jnp.all(jnp.isfinite(g)))
    with pytest.raises(ValueError, match="radius must be positive"):
        analytic_sdf.sphere(jnp.zeros(3), -1.0)


def test_fixed_normal_gradient_is_the_papers_chain_rule(x64, paths):
    """normal_gradient=False: grad of G(chi_orient) is G'(chi) J_z^T n (Sec. IV-D 2 a)."""
    robot = kinematics.load_panda(dtype=jnp.float64)
    sdf = analytic_sdf.sphere(jnp.asarray(SPHERE_CENTER), SPHERE_RADIUS)
    params = replan.ReplanParams()
    ctx = E.Context(sdf, robot, params, E.EnergyConfig(terms=("orient",), normal_gradient=False))
    q = jnp.asarray(paths["tilted"][:8], jnp.float64)
    win = W.extract(q, 0, 8)
    g = jax.jit(jax.grad(lambda x: E.orientation(W.with_inner(win, x), ctx)))(win.inner)
    _, e_orient, _, p = E.camera_errors(ctx, q)
    n = (np.asarray(p) - SPHERE_CENTER) / np.linalg.norm(np.asarray(p) - SPHERE_CENTER, axis=1, keepdims=True)
    J_z = np.asarray(robot.axis_jacobian(q))
    expected = np.asarray(replan.groove_derivative(e_orient, params.groove_orient))[:, None] * np.einsum(
        "wij,wi->wj", J_z, n
    )
    np.testing.assert_allclose(g, expected, rtol=1e-9, atol=1e-12)
