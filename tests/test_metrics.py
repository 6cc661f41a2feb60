"""Section V-A metrics on hand-made inputs with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from osvp_jax import metrics

R_SPHERE, D_STAR = 0.1, 0.25
CENTER = np.array([0.55, 0.0, 0.2])


def sphere_sdf(x):
    return np.linalg.norm(x - CENTER, axis=-1) - R_SPHERE


def sphere_normals(x):
    d = x - CENTER
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def circle_poses(n: int, radius: float, tilt_rad: float = 0.0) -> np.ndarray:
    """Camera poses on a horizontal circle around the sphere, looking at its centre (tilted about x_c)."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for i, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        p = CENTER + radius * np.array([np.cos(a), np.sin(a), 0.0])
        z = (CENTER - p) / radius
        y = np.array([0.0, 0.0, -1.0])
        x = np.cross(y, z)
        R = np.stack([x, y, z], axis=1)
        c, s = np.cos(tilt_rad), np.sin(tilt_rad)
        R = R @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        T[i, :3, :3], T[i, :3, 3] = R, p
    return T


def test_circle_at_the_standoff_has_no_error():
    n, r = 360, R_SPHERE + D_STAR
    T = circle_poses(n, r)
    p = T[:, :3, 3]
    assert metrics.mde(p, sphere_sdf, D_STAR) == pytest.approx(0.0, abs=1e-12)
    assert metrics.moe(T, sphere_normals) == pytest.approx(0.0, abs=1e-12)
    # A closed regular polygon would have length 2 n r sin(pi/n); the open path lacks one edge.
    assert metrics.path_length(p) == pytest.approx((n - 1) * 2 * r * np.sin(np.pi / n), rel=1e-12)
    assert metrics.path_length(p) == pytest.approx(2 * np.pi * r * (n - 1) / n, rel=1e-4)


def test_known_errors():
    T = circle_poses(100, R_SPHERE + D_STAR + 0.03, tilt_rad=np.deg2rad(20))
    assert metrics.mde(T[:, :3, 3], sphere_sdf, D_STAR) == pytest.approx(0.03, abs=1e-12)
    assert metrics.moe(T, sphere_normals) == pytest.approx(1 - np.cos(np.deg2rad(20)), abs=1e-12)


def test_chamfer_and_coverage():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=R_SPHERE)
    P, _ = trimesh.sample.sample_surface(mesh, 4000, seed=0)
    assert metrics.chamfer(P, P) == (0.0, 0.0)
    Q, _ = trimesh.sample.sample_surface(mesh, 4000, seed=1)
    cd_sq, cd = metrics.chamfer(P, Q)
    # Two samplings of the same 0.126 m^2 surface: nearest neighbours ~ sqrt(area / n) apart.
    spacing = np.sqrt(4 * np.pi * R_SPHERE**2 / 4000)
    assert 0 < cd < 2 * spacing and 0 < cd_sq < 2 * spacing**2
    # A copy shifted by 1 cm along x: every distance is at most 1 cm.
    cd_sq, cd = metrics.chamfer(P, P + [0.01, 0, 0])
    assert cd <= 0.02 + 1e-12 and cd_sq <= 2e-4 + 1e-12
    dense, _ = trimesh.sample.sample_surface(mesh, 40000, seed=2)  # ~1.8 mm apart, well inside 5 mm
    assert metrics.coverage(P, dense, 0.005) == pytest.approx(1.0, abs=0.002)
    upper = dense[dense[:, 2] > 0]
    assert metrics.coverage(P, upper, 0.005) == pytest.approx(0.5, abs=0.03)
    assert metrics.coverage(P, np.zeros((0, 3))) == 0.0


def test_pdsa_counts_surface_hits_only():
    on_surface = CENTER + R_SPHERE * sphere_normals(np.random.default_rng(0).normal(size=(500, 3)) + CENTER)
    off_surface = CENTER + np.array([[0.5, 0, 0]] * 200)
    hits = metrics.count_surface_rays(np.concatenate([on_surface, off_surface]), sphere_sdf, tol_m=0.002)
    assert hits == 500
    area = 4 * np.pi * R_SPHERE**2
    assert metrics.pdsa(hits, area) == pytest.approx(500 / area)


def test_clearance_of_spheres_passing_the_object():
    # two spheres (radii 2 cm, 5 cm) on a line through the object's centre: the nearer one decides
    radii = np.array([0.02, 0.05])
    along = np.array([0.0, 0.0, 1.0])
    d = np.array([0.30, 0.16, 0.11, 0.25])  # the 2 cm sphere's centre distance from CENTER per pose
    centers = np.stack([CENTER + d[:, None] * along, CENTER + (d[:, None] + 0.2) * along], axis=1)
    expect = np.minimum(d - R_SPHERE - 0.02, d + 0.2 - R_SPHERE - 0.05)
    np.testing.assert_allclose(metrics.clearances(centers, radii, sphere_sdf), expect, atol=1e-12)
    assert metrics.clearance(centers, radii, sphere_sdf) == pytest.approx(0.11 - 0.1 - 0.02, abs=1e-12)  # -1 cm: inside
    with pytest.raises(ValueError, match=r"\(N, 2, 3\) for 2 radii"):
        metrics.clearance(centers[:, :1], radii, sphere_sdf)
    with pytest.raises(ValueError, match="no pose"):
        metrics.clearance(np.zeros((0, 2, 3)), radii, sphere_sdf)


def test_bad_input():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        metrics.path_length(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        metrics.mde(np.array([[np.nan, 0, 0]]), sphere_sdf, D_STAR)
    with pytest.raises(ValueError, match="positive"):
        metrics.pdsa(10, 0.0)
