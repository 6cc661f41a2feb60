"""The Panda model and its JAX kinematics against MuJoCo C, the DH table, the Menagerie model and
finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import kinematics
from kinematics import fk, jacobians
from tests.conftest import shared_path

# Franka's modified DH parameters (a, d, alpha) of joints 1..7 and the flange, from Franka's docs.
DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
]
FLANGE_D = 0.107
LINKS = [f"link{i}" for i in range(1, 8)]


def dh_chain(q: np.ndarray) -> list[np.ndarray]:
    """T_world_link_i, i = 1..7, and the flange, by Craig's convention RotX(alpha) TransX(a) RotZ(q) TransZ(d)."""

    def rot_x(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rot_z(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def trans(x=0.0, z=0.0):
        T = np.eye(4)
        T[0, 3], T[2, 3] = x, z
        return T

    T, out = np.eye(4), []
    for (a, d, alpha), qi in zip(DH, q):
        T = T @ rot_x(alpha) @ trans(x=a) @ rot_z(qi) @ trans(z=d)
        out.append(T)
    out.append(T @ trans(z=FLANGE_D))
    return out


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle of Ra^T Rb [rad], from ||Ra - Rb||_F = 2 sqrt(2) sin(angle / 2) (well conditioned near 0)."""
    diff = np.linalg.norm(np.asarray(Ra, np.float64) - np.asarray(Rb, np.float64), axis=(-2, -1))
    return 2.0 * np.arcsin(np.clip(diff / (2.0 * np.sqrt(2.0)), 0.0, 1.0))


def random_q(robot, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(np.asarray(robot.lower, np.float64), np.asarray(robot.upper, np.float64), size=(n, robot.n_dof))


def mj_model_data():
    model = mujoco.MjModel.from_xml_path(str(kinematics.PANDA_MJCF))
    return model, mujoco.MjData(model)


def test_api_shapes(robot):
    assert {f"link{i}" for i in range(1, 8)} <= set(robot.link_names)
    q = robot.home
    assert robot.link_poses(q).shape == (robot.n_links, 4, 4)
    assert robot.camera_pose(q).shape == (4, 4)
    assert robot.sphere_centers(q).shape == (robot.n_spheres, 3)
    assert robot.sphere_radii.shape == (robot.n_spheres,)
    assert robot.lower.shape == robot.upper.shape == robot.home.shape == (7,)
    assert robot.link_poses(np.zeros((2, 3, 7))).shape == (2, 3, robot.n_links, 4, 4)
    assert robot.camera_jacobian(q).shape == (6, 7)


def test_limits_match_franka(robot):
    lower = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
    upper = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
    np.testing.assert_allclose(robot.lower, lower, atol=1e-6)
    np.testing.assert_allclose(robot.upper, upper, atol=1e-6)
    np.testing.assert_allclose(robot.velocity_limit, [2.175] * 4 + [2.61] * 3, atol=1e-6)
    assert bool(robot.within_limits(robot.home))


def test_link_frames_follow_dh_table(robot):
    Q = random_q(robot, 50, seed=1)
    T = np.asarray(robot.link_poses(Q), np.float64)
    idx = [robot.link_index(n) for n in LINKS]
    for k in range(len(Q)):
        ref = dh_chain(Q[k])
        for j, i in enumerate(idx):
            np.testing.assert_allclose(T[k, i, :3, 3], ref[j][:3, 3], atol=2e-6)
            assert rotation_angle(T[k, i, :3, :3], ref[j][:3, :3]) < 2e-6
        # The hand sits on the flange, turned -pi/4 about its z axis (Franka's convention).
        hand = T[k, robot.link_index("hand")]
        np.testing.assert_allclose(hand[:3, 3], ref[7][:3, 3], atol=2e-6)
        c, s = np.cos(-np.pi / 4), np.sin(-np.pi / 4)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        assert rotation_angle(hand[:3, :3], ref[7][:3, :3] @ Rz) < 2e-6


def test_fk_matches_mujoco(robot):
    """1000 random configurations within limits: every link within 1e-5 m and 1e-5 rad (float32)."""
    model, data = mj_model_data()
    Q = random_q(robot, 1000, seed=0)
    T = np.asarray(robot.link_poses(Q.astype(np.float32)))
    assert T.dtype == np.float32
    cam = np.asarray(robot.camera_pose(Q.astype(np.float32)))
    site = model.site("camera").id
    max_p = max_r = 0.0
    for k in range(len(Q)):
        data.qpos[:] = Q[k]
        mujoco.mj_kinematics(model, data)
        max_p = max(max_p, np.abs(T[k, :, :3, 3] - data.xpos[1:]).max())
        max_r = max(max_r, rotation_angle(T[k, :, :3, :3], data.xmat[1:].reshape(-1, 3, 3)).max())
        max_p = max(max_p, np.abs(cam[k, :3, 3] - data.site_xpos[site]).max())
        max_r = max(max_r, rotation_angle(cam[k, :3, :3], data.site_xmat[site].reshape(3, 3)))
    assert max_p <= 1e-5, max_p
    assert max_r <= 1e-5, max_r


def test_link_frames_match_menagerie(robot):
    """The Menagerie model (an independent reference) puts link1..link7 and the hand where we do."""
    xml = shared_path("reference", "franka_emika_panda", "panda.xml")
    model = mujoco.MjModel.from_xml_path(str(xml))
    data = mujoco.MjData(model)
    Q = random_q(robot, 200, seed=2)
    T = np.asarray(robot.link_poses(Q.astype(np.float32)))
    names = LINKS + ["hand"]
    for k in range(len(Q)):
        data.qpos[:] = 0.0
        data.qpos[:7] = Q[k]
        mujoco.mj_kinematics(model, data)
        for name in names:
            ours = T[k, robot.link_index(name)]
            body = model.body(name).id
            np.testing.assert_allclose(ours[:3, 3], data.xpos[body], atol=1e-5)
            assert rotation_angle(ours[:3, :3], data.xmat[body].reshape(3, 3)) <= 1e-5


def test_jacobians_match_finite_differences(robot, x64):
    """Autodiff J_p, J_z and the geometric Jacobian vs central differences, float64, rel. err <= 1e-6."""
    r64 = kinematics.load_panda(dtype=jnp.float64)
    h = 1e-6
    for q in random_q(robot, 10, seed=3):
        q = jnp.asarray(q)
        eye = np.eye(7) * h
        fd_p = np.stack([(fk.camera_position(r64, q + e) - fk.camera_position(r64, q - e)) / (2 * h) for e in eye], 1)
        fd_z = np.stack([(fk.camera_axis(r64, q + e) - fk.camera_axis(r64, q - e)) / (2 * h) for e in eye], 1)
        Jp = np.asarray(jacobians.position_jacobian(r64, q))
        Jz = np.asarray(jacobians.axis_jacobian(r64, q))
        assert Jp.dtype == np.float64
        assert np.linalg.norm(Jp - fd_p) / np.linalg.norm(fd_p) <= 1e-6
        assert np.linalg.norm(Jz - fd_z) / np.linalg.norm(fd_z) <= 1e-6
        # Angular rows: omega_k from the finite-difference rotation, vee((dR/dq_k) R^T).
        R = np.asarray(fk.camera_transform(r64, q)[0])
        fd_w = []
        for e in eye:
            dR = (np.asarray(fk.camera_transform(r64, q + e)[0]) - np.asarray(fk.camera_transform(r64, q - e)[0])) / (
                2 * h
            )
            W = dR @ R.T
            fd_w.append([W[2, 1], W[0, 2], W[1, 0]])
        fd_J = np.concatenate([fd_p, np.array(fd_w).T], 0)
        J = np.asarray(jacobians.geometric_jacobian(r64, q))
        assert np.linalg.norm(J - fd_J) / np.linalg.norm(fd_J) <= 1e-6


def test_jacobians_match_mujoco(robot, x64):
    """The camera Jacobian vs mj_jacSite, every link's vs mj_jacBody (float64, 1e-9)."""
    model, data = mj_model_data()
    r64 = kinematics.load_panda(dtype=jnp.float64)
    site = model.site("camera").id
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for q in random_q(robot, 20, seed=4):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        J = np.asarray(r64.camera_jacobian(q))
        np.testing.assert_allclose(J[:3], jacp, atol=1e-9)
        np.testing.assert_allclose(J[3:], jacr, atol=1e-9)
        np.testing.assert_allclose(np.asarray(r64.position_jacobian(q)), jacp, atol=1e-9)
        for name in LINKS + ["hand"]:
            link = robot.link_index(name)
            mujoco.mj_jacBody(model, data, jacp, jacr, link + 1)
            J = np.asarray(kinematics.api.link_jacobian(r64, q, link))
            np.testing.assert_allclose(J[:3], jacp, atol=1e-9)
            np.testing.assert_allclose(J[3:], jacr, atol=1e-9)


def damped_projector_reference(J: np.ndarray, damping: float) -> np.ndarray:
    """N = sum_i damping^2 / (s_i^2 + damping^2) v_i v_i^T + (I - V V^T), from numpy's SVD."""
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    n = J.shape[1]
    N = np.eye(n) - Vt.T @ Vt
    for si, vi in zip(s, Vt):
        N += damping**2 / (si**2 + damping**2) * np.outer(vi, vi)
    return N


NEAR_SINGULAR = [
    np.zeros(7),  # arm stretched straight up: J_p loses rank
    np.array([0.0, 0.0, 0.0, -1e-4, 0.0, 0.0, 0.0]),
    np.array([0.3, 1e-5, -0.3, -0.0698, 0.2, 1e-5, 0.1]),  # elbow at its limit, wrist aligned
    np.array([0.0, 0.5, 0.0, -0.0698, 0.0, 3.7525, 0.0]),
]


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_nullspace_projector(robot, dtype):
    """J_p N = 0 and N^2 = N up to the damping's analytic leak; finite at singularities."""
    damping = 1e-3
    with jax.enable_x64(dtype == "float64"):
        r = kinematics.load_panda(dtype=jnp.dtype(dtype))
        Q = np.concatenate([random_q(robot, 50, seed=5), np.stack(NEAR_SINGULAR)])
        N = np.asarray(r.nullspace(Q, damping), np.float64)
        J = np.asarray(r.position_jacobian(Q), np.float64)
    assert np.isfinite(N).all()
    tol = 1e-5 if dtype == "float32" else 1e-10
    for k in range(len(Q)):
        ref = damped_projector_reference(J[k], damping)
        np.testing.assert_allclose(N[k], ref, atol=20 * tol / damping if dtype == "float32" else tol)
        s = np.linalg.svd(J[k], compute_uv=False)
        # ||J N||_2 = max_i s_i d^2 / (s_i^2 + d^2) <= d / 2; ||N^2 - N||_2 = max_i w_i (1 - w_i).
        w = s**2 / (s**2 + damping**2)
        leak = np.max(s * damping**2 / (s**2 + damping**2))
        assert np.linalg.norm(J[k] @ N[k], 2) <= leak + 5 * tol
        assert np.linalg.norm(N[k] @ N[k] - N[k], 2) <= np.max(w * (1 - w)) + 50 * tol
        if s.min() > 0.02:  # away from singularities the projector is exact to (d / s_min)^2
            assert np.linalg.norm(J[k] @ N[k], 2) <= damping**2 / s.min() + 5 * tol


def test_manipulability(robot, x64):
    r64 = kinematics.load_panda(dtype=jnp.float64)
    for q in random_q(robot, 5, seed=6):
        J = np.asarray(r64.camera_jacobian(q))
        assert float(r64.manipulability(q)) == pytest.approx(np.prod(np.linalg.svd(J, compute_uv=False)), rel=1e-9)
    assert float(r64.manipulability(np.zeros(7))) < 1e-8  # stretched out: singular


def test_sphere_centers_follow_links(robot):
    if robot.n_spheres == 0:
        pytest.skip("no collision spheres loaded")
    Q = random_q(robot, 5, seed=7).astype(np.float32)
    T = np.asarray(robot.link_poses(Q))
    centers = np.asarray(robot.sphere_centers(Q))
    local = np.asarray(robot.sphere_center_link)
    for k in range(len(Q)):
        for s, link in enumerate(robot.sphere_link):
            expect = T[k, link, :3, :3] @ local[s] + T[k, link, :3, 3]
            np.testing.assert_allclose(centers[k, s], expect, atol=1e-6)


def test_batched_equals_loop(robot):
    Q = random_q(robot, 16, seed=8).astype(np.float32)
    batched = np.asarray(robot.camera_jacobian(Q))
    for k in range(len(Q)):
        np.testing.assert_allclose(batched[k], np.asarray(robot.camera_jacobian(Q[k])), atol=1e-6)
    vmapped = jax.vmap(lambda q: fk.link_poses(robot, q))(jnp.asarray(Q))
    np.testing.assert_allclose(np.asarray(vmapped), np.asarray(robot.link_poses(Q)), atol=1e-6)


def test_changing_arrays_does_not_recompile(robot):
    """The camera offset is an array leaf of the robot: a new value reuses the compiled FK."""
    kinematics.api.camera_pose(robot, robot.home)
    before = kinematics.api.camera_pose.jitted._cache_size()
    moved = type(robot)(**{**robot.__dict__, "p_link_cam": robot.p_link_cam + 0.01})
    T0, T1 = np.asarray(robot.camera_pose(robot.home)), np.asarray(moved.camera_pose(moved.home))
    assert kinematics.api.camera_pose.jitted._cache_size() == before
    assert not np.allclose(T0, T1)


@pytest.mark.parametrize(
    "q, message",
    [
        (np.zeros(6), "shape"),
        (np.zeros((3, 8)), "shape"),
        (np.float32(0.0), "shape"),
        (np.array([0, 0, np.nan, 0, 0, 0, 0.0]), "finite"),
        (np.array([0, 0, 0, np.inf, 0, 0, 0.0]), "finite"),
        ("home", "joint angles"),
    ],
)
def test_bad_q_gives_clear_error(robot, q, message):
    with pytest.raises(ValueError, match=message):
        robot.link_poses(q)


def test_within_limits_and_fk_outside_limits(robot):
    q = np.asarray(robot.home).copy()
    assert bool(robot.within_limits(q))
    q[3] = 0.5  # joint 4 above its upper limit of -0.0698
    assert not bool(robot.within_limits(q))
    assert bool(robot.within_limits(q, tol=0.6))
    assert np.isfinite(np.asarray(robot.link_poses(q))).all()  # FK still evaluates outside limits
    assert robot.within_limits(np.stack([robot.home, q])).tolist() == [True, False]


def test_camera_mount(robot):
    """The camera looks along the hand's approach axis from the documented bracket offset."""
    T = np.asarray(robot.link_poses(robot.home), np.float64)
    hand = T[robot.link_index("hand")]
    cam = np.asarray(robot.camera_pose(robot.home), np.float64)
    T_hand_cam = np.linalg.inv(hand) @ cam
    np.testing.assert_allclose(T_hand_cam[:3, 3], [0.066, -0.0175, 0.035], atol=1e-6)
    np.testing.assert_allclose(T_hand_cam[:3, 2], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(cam[:3, :3]), 1.0, atol=1e-5)
    # At home (Franka's ready pose) the camera looks straight down at the table.
    np.testing.assert_allclose(cam[:3, 2], [0, 0, -1], atol=1e-5)


def test_bad_model_files(tmp_path):
    with pytest.raises(ValueError, match="cannot load"):
        kinematics.load_robot(tmp_path / "missing.xml")
    bad = tmp_path / "spheres.json"
    bad.write_text('{"spheres": [{"body": "link99", "center": [0, 0, 0], "radius": 0.1}]}')
    with pytest.raises(ValueError, match="link99"):
        kinematics.load_robot(kinematics.PANDA_MJCF, spheres_path=bad)
    with pytest.raises(ValueError, match="no site"):
        kinematics.load_robot(kinematics.PANDA_MJCF, camera_site="nope")
