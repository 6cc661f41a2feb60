"""Figures: PNGs of the promised size with content, and clear errors for bad input."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh
from matplotlib.image import imread

from osvp_jax import plots

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def circle(n: int, radius: float, z: float = 0.1) -> np.ndarray:
    a = np.linspace(0.0, 1.5 * np.pi, n)
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, z)], axis=1)


@pytest.fixture(scope="module")
def mesh():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.08)
    return m.vertices + [0.0, 0.0, 0.1], m.faces


def test_camera_paths_png(mesh, tmp_path):
    v, f = mesh
    p0, p1 = circle(30, 0.35), circle(40, 0.33)
    e0, e1 = np.linspace(-0.02, 0.03, 30), np.full(40, 0.002)
    e1[5] = np.nan  # unknown errors are allowed (drawn grey)
    out = plots.plot_camera_paths(v, f, p0, e0, p1, e1, tmp_path / "sub" / "paths.png", d_star=0.25, title="sphere")
    assert out == tmp_path / "sub" / "paths.png"
    w, h = png_size(out)
    assert (w, h) == (round(plots.PATHS_FIGSIZE[0] * plots.DPI), round(plots.PATHS_FIGSIZE[1] * plots.DPI))
    img = imread(out)[..., :3]
    # the turquoise initial path and the brown executed path are drawn
    for hex_color in (plots.INITIAL_COLOR, plots.EXECUTED_COLOR):
        rgb = np.array([int(hex_color[i : i + 2], 16) for i in (1, 3, 5)]) / 255.0
        assert (np.abs(img - rgb).max(axis=-1) < 0.06).sum() > 50, hex_color


def test_error_curves_png(tmp_path):
    s0 = plots.arc_length(circle(30, 0.35))
    s1 = plots.arc_length(circle(40, 0.33))
    # independent check of the arc length: a 3/4 circle sampled by 30 points
    assert s0[-1] == pytest.approx(29 * 2 * 0.35 * np.sin(0.75 * np.pi / 29), rel=1e-12)
    out = plots.plot_error_curves(
        s0, 0.01 * np.sin(s0), 0.1 * s0, s1, 0.001 * np.cos(s1), 0.01 * s1, tmp_path / "e.png"
    )
    assert png_size(out) == (round(plots.CURVES_FIGSIZE[0] * plots.DPI), round(plots.CURVES_FIGSIZE[1] * plots.DPI))
    img = imread(out)[..., :3]
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # not blank


def test_large_mesh_is_simplified_without_holes():
    r = 0.1
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=r)  # 20480 faces
    v, f = plots.simplify_mesh(sphere.vertices, sphere.faces, 3000)
    assert 1000 < len(f) <= 3000  # the finest grid within the budget, not a much coarser one
    coarse = trimesh.Trimesh(v, f, process=False)
    assert coarse.area == pytest.approx(4 * np.pi * r**2, rel=0.03)  # the whole surface is still there
    radii = np.linalg.norm(v, axis=1)
    assert radii.max() <= r * (1 + 1e-12) and radii.min() > 0.95 * r  # cluster means lie just inside
    assert len(coarse.faces) == len(np.unique(np.sort(f, axis=1), axis=0))  # no repeated faces
    small_v, small_f = plots.simplify_mesh(sphere.vertices, sphere.faces, 30_000)
    np.testing.assert_array_equal(small_f, sphere.faces)  # within the budget: unchanged


def test_bad_shapes_name_the_argument(mesh, tmp_path):
    v, f = mesh
    p, e = circle(10, 0.3), np.zeros(10)
    out = tmp_path / "x.png"
    cases = [
        ((v[:, :2], f, p, e, p, e), r"mesh_vertices must have shape \(N, 3\)"),
        ((v, f[:, :2], p, e, p, e), r"mesh_faces must have shape"),
        ((v, f + len(v), p, e, p, e), r"mesh_faces must index mesh_vertices"),
        ((v, f, p[:, :2], e, p, e), r"initial_p must have shape \(N, 3\), got \(10, 2\)"),
        ((v, f, p, e[:5], p, e), r"initial_err must have one value per point of initial_p \(10\), got 5"),
        ((v, f, p, e, p[:0], e[:0]), r"executed_p is empty"),
        ((v, f, p, e, p, e[:, None]), r"executed_err must have shape \(N,\)"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            plots.plot_camera_paths(*args, out)
    with pytest.raises(ValueError, match="initial_p contains non-finite"):
        plots.plot_camera_paths(v, f, np.full((10, 3), np.nan), e, p, e, out)
    with pytest.raises(ValueError, match="d_star must be a positive"):
        plots.plot_camera_paths(v, f, p, e, p, e, out, d_star=-1.0)
    s = np.linspace(0, 1, 10)
    with pytest.raises(ValueError, match=r"e_orient_exec must have one value per entry of arc_exec \(10\), got 9"):
        plots.plot_error_curves(s, e, e, s, e, e[:9], out)
    with pytest.raises(ValueError, match="arc_initial must be non-decreasing.*index 5"):
        plots.plot_error_curves(np.r_[s[:5], s[:5]], e, e, s, e, e, out)
    with pytest.raises(ValueError, match=r"arc_exec must have shape \(N,\)"):
        plots.plot_error_curves(s, e, e, s[:, None], e, e, out)
    assert not out.exists()
