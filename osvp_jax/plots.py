"""Figures of one inspection: camera paths over the object (Fig. 1 of the paper) and errors along the path.

Pure functions of plain arrays that write a PNG and return its path. They draw on their own
matplotlib `Figure` with the Agg canvas, so they never touch pyplot's global state or the caller's
backend, and they run headless (CI, GPU machines).

    from osvp_jax import plots
    plots.plot_camera_paths(mesh.vertices, mesh.faces, p_init, e_init, p_exec, e_exec, "paths.png", d_star=0.25)
    plots.plot_error_curves(
        plots.arc_length(p_init), e_init, o_init, plots.arc_length(p_exec), e_exec, o_exec, "errors.png"
    )

Units: positions and distance errors in metres (drawn in mm), orientation errors dimensionless
(e_orient = 1 - cos, Eq. 5), path length (arc length) in metres.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from osvp_jax.files import atomic_path

# Fig. 1's colours: the initial path turquoise, the optimized (executed) one brown.
INITIAL_COLOR = "#1fb5b0"
EXECUTED_COLOR = "#8b4513"
DPI = 100
PATHS_FIGSIZE = (12.0, 5.5)  # inches: 1200 x 550 pixels
CURVES_FIGSIZE = (8.0, 6.0)  # inches: 800 x 600 pixels


def _array(x, name: str, shape: tuple, *, finite: bool = True, dtype=np.float64) -> np.ndarray:
    """x as an array of `shape` (None: any length); ValueError naming `name` otherwise."""
    try:
        a = np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a numeric array: {err}") from err
    want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    if a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if finite and a.size and not np.isfinite(a).all():
        raise ValueError(f"{name} contains non-finite values")
    return a


def _path_and_errors(p, err, p_name: str, err_name: str) -> tuple[np.ndarray, np.ndarray]:
    p = _array(p, p_name, (None, 3))
    if len(p) == 0:
        raise ValueError(f"{p_name} is empty: a path needs at least one point")
    e = _array(err, err_name, (None,), finite=False)
    if len(e) != len(p):
        raise ValueError(f"{err_name} must have one value per point of {p_name} ({len(p)}), got {len(e)}")
    return p, e


def arc_length(p_world) -> np.ndarray:
    """Cumulative path length s_i = sum_{j<=i} ||p_j - p_{j-1}|| (s_0 = 0) of positions (N, 3) [m]."""
    p = _array(p_world, "p_world", (None, 3))
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([np.zeros(min(len(p), 1)), np.cumsum(steps)])


def simplify_mesh(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A coarser copy of a triangle mesh with at most `max_faces` faces, for drawing: vertex
    clustering on a cubic grid (the vertices of a cell merge into their mean; faces that collapse or
    repeat are dropped), on the finest grid that meets the budget. Unlike a random subset of faces,
    it leaves no holes in the drawn surface. Meshes within the budget come back as they are."""
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if len(faces) <= max_faces:
        return vertices, faces
    lo = vertices.min(axis=0)
    size = max(float((vertices.max(axis=0) - lo).max()), 1e-12)

    def cluster(cells: int) -> tuple[np.ndarray, np.ndarray]:
        cell = np.minimum(np.floor((vertices - lo) * (cells / size)).astype(np.int64), cells - 1)
        _, label = np.unique((cell[:, 0] * cells + cell[:, 1]) * cells + cell[:, 2], return_inverse=True)
        f = label.reshape(-1)[faces]
        return label.reshape(-1), f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]

    best, lo_cells, hi_cells = None, 1, 2048  # cells along the longest side; faces grow with them
    while lo_cells <= hi_cells:
        cells = (lo_cells + hi_cells) // 2
        label, f = cluster(cells)
        if len(f) <= max_faces:
            best, lo_cells = (label, f), cells + 1
        else:
            hi_cells = cells - 1
    if best is None or len(best[1]) == 0:  # nothing coarse keeps a face (a sliver): draw some faces
        return vertices, faces[:max_faces]
    label, f = best
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)  # faces repeated either way round
    counts = np.bincount(label)
    v = np.stack([np.bincount(label, weights=vertices[:, k]) / counts for k in range(3)], axis=1)
    return v, f[np.sort(first)]


def _lambert(triangles: np.ndarray) -> np.ndarray:
    """Grey RGBA per triangle (T, 3, 3), lit two-sided from above and the front (degenerate: mid grey)."""
    n = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(length > 0, length, 1.0)
    light = np.array([0.4, -0.5, 0.77]) / np.linalg.norm([0.4, -0.5, 0.77])
    grey = np.where(length[:, 0] > 0, 0.45 + 0.45 * np.abs(n @ light), 0.6)
    return np.column_stack([grey, grey, grey, np.full_like(grey, 0.6)])


def _save(fig: Figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def plot_camera_paths(
    mesh_vertices,
    mesh_faces,
    initial_p,
    initial_err,
    executed_p,
    executed_err,
    path: str | os.PathLike,
    d_star: float | None = None,
    title: str | None = None,
    *,
    max_faces: int = 3000,
) -> Path:
    """Two 3D panels side by side, as Fig. 1 of the paper: the initial path (left) and the
    optimized, executed one (right) over the object mesh, the camera positions coloured by the
    magnitude of their distance error |e_dist| = |phi(p) - d*| (Eq. 3) in mm on one shared colour
    bar; both panels have the same, equal axis scaling. Meshes with more than `max_faces` faces are
    drawn simplified to at most that many (`simplify_mesh`, for speed).

    Args:
      mesh_vertices (V, 3), mesh_faces (F, 3): the object's triangle mesh [m] in the world frame.
      initial_p (N, 3), initial_err (N,): the initial path's camera positions [m] and distance
        errors [m] (NaN: unknown, drawn grey).
      executed_p (M, 3), executed_err (M,): the same for the executed path.
      path: the PNG to write (folders are created). d_star: the stand-off d* [m], shown in the title.
    Returns the path written. ValueError naming the argument for a wrong shape or value.
    """
    v = _array(mesh_vertices, "mesh_vertices", (None, 3))
    f = _array(mesh_faces, "mesh_faces", (None, 3), dtype=np.int64)
    if len(v) == 0 or len(f) == 0:
        raise ValueError(f"the mesh is empty: mesh_vertices {v.shape}, mesh_faces {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"mesh_faces must index mesh_vertices, i.e. lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    p0, e0 = _path_and_errors(initial_p, initial_err, "initial_p", "initial_err")
    p1, e1 = _path_and_errors(executed_p, executed_err, "executed_p", "executed_err")
    if d_star is not None and not (np.isfinite(d_star) and d_star > 0):
        raise ValueError(f"d_star must be a positive number of metres, got {d_star!r}")
    if max_faces < 1:
        raise ValueError(f"max_faces must be >= 1, got {max_faces}")

    mm0, mm1 = 1e3 * np.abs(e0), 1e3 * np.abs(e1)
    finite = np.concatenate([mm0[np.isfinite(mm0)], mm1[np.isfinite(mm1)]])
    vmax = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
    norm, cmap = Normalize(0.0, vmax), colormaps["viridis"]

    # One cube around everything, the same in both panels: equal scaling on all three axes.
    everything = np.concatenate([v, p0, p1])
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    center, half = (lo + hi) / 2.0, max(float((hi - lo).max()) / 2.0, 1e-3) * 1.05
    v_draw, f_draw = simplify_mesh(v, f, max_faces)
    triangles = v_draw[f_draw]
    shade = _lambert(triangles)

    fig = Figure(figsize=PATHS_FIGSIZE, dpi=DPI, layout="constrained")
    axes = [fig.add_subplot(1, 2, i + 1, projection="3d") for i in range(2)]
    panels = (("Initial path", p0, mm0, INITIAL_COLOR), ("Executed (optimized) path", p1, mm1, EXECUTED_COLOR))
    for ax, (name, p, mm, color) in zip(axes, panels):
        ax.add_collection3d(Poly3DCollection(triangles, facecolors=shade, edgecolor="none"))
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color, linewidth=1.5)
        known = np.isfinite(mm)
        ax.scatter(*p[known].T, c=mm[known], cmap=cmap, norm=norm, s=14, depthshade=False)
        if (~known).any():
            ax.scatter(*p[~known].T, color="0.5", s=10, depthshade=False)
        length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
        ax.set_title(f"{name}: L = {length:.2f} m, {len(p)} poses")
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), center):
            setter(c - half, c + half)
        ax.set_box_aspect((1.0, 1.0, 1.0))
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=axes, shrink=0.7, label="|distance error| [mm]")
    heading = title or "Camera paths"
    if d_star is not None:
        heading += f" (d* = {d_star:.3f} m)"
    fig.suptitle(heading)
    return _save(fig, path)


def plot_error_curves(
    arc_initial,
    e_dist_initial,
    e_orient_initial,
    arc_exec,
    e_dist_exec,
    e_orient_exec,
    path: str | os.PathLike,
) -> Path:
    """The distance error e_dist = phi(p) - d* (Eq. 3) [mm] (top) and the orientation error
    e_orient = 1 - cos (Eq. 5) (bottom) along the path length [m], initial against executed path.

    Args:
      arc_initial (N,): arc length of the initial path at each pose [m] (finite, non-decreasing;
        see `arc_length`); e_dist_initial (N,) [m]; e_orient_initial (N,) (NaN: unknown, a gap).
      arc_exec (M,), e_dist_exec (M,), e_orient_exec (M,): the same for the executed path.
      path: the PNG to write.
    Returns the path written. ValueError naming the argument for a wrong shape or value.
    """
    curves = []
    for tag, arc, ed, eo in (
        ("initial", arc_initial, e_dist_initial, e_orient_initial),
        ("exec", arc_exec, e_dist_exec, e_orient_exec),
    ):
        s = _array(arc, f"arc_{tag}", (None,))
        if len(s) == 0:
            raise ValueError(f"arc_{tag} is empty")
        if (np.diff(s) < 0).any():
            raise ValueError(
                f"arc_{tag} must be non-decreasing (an arc length), "
                f"it decreases at index {int(np.argmax(np.diff(s) < 0)) + 1}"
            )
        ed = _array(ed, f"e_dist_{tag}", (None,), finite=False)
        eo = _array(eo, f"e_orient_{tag}", (None,), finite=False)
        for name, e in ((f"e_dist_{tag}", ed), (f"e_orient_{tag}", eo)):
            if len(e) != len(s):
                raise ValueError(f"{name} must have one value per entry of arc_{tag} ({len(s)}), got {len(e)}")
        curves.append((s, ed, eo))

    fig = Figure(figsize=CURVES_FIGSIZE, dpi=DPI, layout="constrained")
    ax_d, ax_o = fig.subplots(2, 1, sharex=True)
    for (s, ed, eo), label, color in zip(curves, ("initial", "executed"), (INITIAL_COLOR, EXECUTED_COLOR)):
        ax_d.plot(s, 1e3 * ed, color=color, label=label, linewidth=1.5)
        ax_o.plot(s, eo, color=color, label=label, linewidth=1.5)
    ax_d.axhline(0.0, color="0.4", linewidth=0.8)
    ax_d.set_ylabel("distance error [mm]")
    ax_o.set_ylabel("orientation error (1 − cos)")
    ax_o.set_xlabel("path length [m]")
    ax_d.legend(loc="best")
    ax_d.grid(alpha=0.3)
    ax_o.grid(alpha=0.3)
    fig.suptitle("Visibility-constraint errors along the path")
    return _save(fig, path)
