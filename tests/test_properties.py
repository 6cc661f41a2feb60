"""Property-based tests (hypothesis) of the inputs a user or a sensor can get wrong: meshes and mesh
files, depth frames, the set cover, the view ordering, the campaign's results.csv, the replanner (NaN in
the SDF, windows at the path's ends, paths of 1-3 waypoints) and the SDF maps on empty and one-pixel
frames. Each input gives a valid result or a ValueError (for frames BadFrameError, or a warning where
OnlineMap.update skips one) that names it; none hangs, crashes or writes NaN into an output.

Examples are derandomized (the same on every run) and few. The replanner and map tests reuse one
compiled step per (solver, path length) and one compiled map update across their examples.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import itertools
import math
import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from jax.tree_util import Partial

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is in the test extra: pip install -e '.[test]'")
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from replan_paths import SPHERE_CENTER, SPHERE_RADIUS

from kinematics import fk
from osvp_jax import campaign, replan
from osvp_jax.frames import Frame, Intrinsics, backproject
from osvp_jax.planner.ordering import path_cost, shortest_open_path
from osvp_jax.planner.setcover import set_cover
from osvp_jax.replan import analytic_sdf
from osvp_jax.replan import window as win_ops
from osvp_jax.sdf import BadFrameError, OnlineMap, Region, cpu_preset, fit_prior
from osvp_jax.sdf.rays import check_frame
from osvp_jax.world.objects import load_mesh_file, normalize_mesh
from tests import sdf_scenes as sc

FUZZ = settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def _check_object_mesh(mesh: trimesh.Trimesh) -> None:
    """What every loaded object satisfies: finite vertices, faces, resting on z = 0, centred in x, y."""
    v = np.asarray(mesh.vertices)
    assert len(mesh.faces) > 0 and np.isfinite(v).all()
    lo, hi = mesh.bounds
    assert abs(lo[2]) < 1e-9 and np.allclose((lo[:2] + hi[:2]) / 2, 0.0, atol=1e-9)


# --------------------------------------------------------------------------------------------------
# Meshes


@st.composite
def raw_meshes(draw):
    """Random triangles over up to 12 vertices; some with a NaN or inf coordinate, an index out of
    range, repeated vertices in a face (zero area), or nothing at all."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))  # (hypothesis' arrays favour one fill value)
    n_vertices, n_faces = draw(st.integers(0, 12)), draw(st.integers(0, 16))
    vertices = rng.uniform(-1.0, 1.0, (n_vertices, 3)) * draw(st.sampled_from([1.0, 1e-12, 1e3]))
    faces = rng.integers(0, max(n_vertices, 1), (n_faces, 3))
    if n_vertices and draw(st.integers(0, 3)) == 0:
        vertices[draw(st.integers(0, n_vertices - 1)), draw(st.integers(0, 2))] = draw(
            st.sampled_from([np.nan, np.inf])
        )
    if n_faces and draw(st.integers(0, 3)) == 0:
        faces[draw(st.integers(0, n_faces - 1)), 0] = draw(st.sampled_from([-1, n_vertices]))
    return vertices, faces


@FUZZ
@given(raw_meshes(), st.sampled_from(["z", "y", "-x"]), st.sampled_from([None, None, 0.1, 0.0, -1.0, np.nan]))
def test_normalize_mesh_gives_an_object_or_a_value_error_naming_its_source(raw, up, size_m):
    vertices, faces = raw
    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            out = normalize_mesh(mesh, up=up, size_m=size_m, source="fuzzed.obj")
        except ValueError as err:
            assert str(err).startswith("fuzzed.obj: ")
            event("refused")
            return
    event("loaded")
    _check_object_mesh(out)
    if size_m is not None:
        assert out.extents.max() == pytest.approx(size_m, rel=1e-9)


def test_normalize_mesh_drops_zero_area_faces():
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    vertices = np.vstack([box.vertices, [[0, 0, 0], [1e-3, 0, 0], [2e-3, 0, 0]]])  # a collinear triangle
    faces = np.vstack([box.faces, [[8, 9, 10], [0, 0, 1]]])  # and one with a repeated vertex
    out = normalize_mesh(trimesh.Trimesh(vertices, faces, process=False), source="box")
    _check_object_mesh(out)
    assert len(out.faces) == len(box.faces) and out.is_watertight
    assert np.allclose(out.extents, [0.1, 0.2, 0.3])


_FORMATS = ("obj", "ply", "stl", "off", "glb")


@pytest.fixture(scope="module")
def exported_boxes():
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    return {fmt: box.export(file_type=fmt) for fmt in _FORMATS}


@FUZZ
@given(st.sampled_from(_FORMATS), st.binary(max_size=400) | st.floats(0.0, 1.0))
def test_mesh_files_truncated_or_garbage_give_a_mesh_or_a_value_error_naming_the_file(
    exported_boxes, tmp_path_factory, fmt, content
):
    """Garbage bytes, or a valid export cut at a random fraction of its length, under each suffix."""
    path = tmp_path_factory.mktemp("fuzz") / f"object.{fmt}"
    data = exported_boxes[fmt]
    data = data if isinstance(data, bytes) else data.encode()
    path.write_bytes(content if isinstance(content, bytes) else data[: int(content * len(data))])
    try:
        out = load_mesh_file(path)
    except ValueError as err:
        assert str(path) in str(err)
        event("refused")
        return
    event("loaded")
    _check_object_mesh(out)


def test_a_large_mesh_loads(tmp_path):
    """A 2-million-face mesh (a wavy height field, binary PLY of about 35 MB) loads and keeps its faces."""
    n = 1001  # n x n vertices: 2 (n - 1)^2 = 2,000,000 triangles
    x, y = np.meshgrid(np.linspace(0, 0.2, n), np.linspace(0, 0.2, n))
    vertices = np.stack([x, y, 0.01 * np.sin(40 * x) * np.cos(30 * y)], -1).reshape(-1, 3)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]).ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + n], 1), np.stack([i + 1, i + n + 1, i + n], 1)])
    path = tmp_path / "large.ply"
    path.write_bytes(trimesh.Trimesh(vertices, faces, process=False).export(file_type="ply"))
    out = load_mesh_file(path, size_m=0.3)
    _check_object_mesh(out)
    assert len(out.faces) == 2_000_000 and out.extents.max() == pytest.approx(0.3)


# --------------------------------------------------------------------------------------------------
# Depth frames


@st.composite
def frames(draw):
    width, height = draw(st.integers(1, 6)), draw(st.integers(1, 5))
    depth = draw(
        hnp.arrays(
            np.float32,
            (height, width),
            elements=st.floats(-1.0, 3.0, width=32) | st.sampled_from([np.nan, np.inf, -np.inf, 0.0]),
        )
    )
    angle = draw(st.floats(-np.pi, np.pi))
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.rotation_matrix(angle, [0.3, -0.5, 0.8])[:3, :3]
    T[:3, 3] = draw(hnp.arrays(np.float64, 3, elements=st.floats(-1, 1)))
    intr = Intrinsics(
        fx=draw(st.floats(1.0, 500.0)),
        fy=draw(st.floats(1.0, 500.0)),
        cx=(width - 1) / 2,
        cy=(height - 1) / 2,
        width=width,
        height=height,
    )
    return Frame(depth=depth, intrinsics=intr, T_world_cam=T)


@FUZZ
@given(frames(), st.integers(1, 3))
def test_backprojection_keeps_exactly_the_valid_pixels_and_they_project_back(frame, stride):
    valid = np.isfinite(frame.depth) & (frame.depth > 0)
    try:
        check_frame(frame)
    except BadFrameError as err:
        assert not valid.any() and "frame.depth has no valid pixel" in str(err)
        return
    points, rays = backproject(frame, stride=stride)
    n_valid = int(valid[::stride, ::stride].sum())
    assert points.shape == rays.shape == (n_valid, 3)
    assert np.isfinite(points).all() and np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    T = frame.T_world_cam
    p_cam = (points - T[:3, 3]) @ T[:3, :3]  # back into the camera frame, then through the pinhole
    u, v = frame.intrinsics.project(p_cam)
    rows, cols = np.nonzero(valid[::stride, ::stride])
    assert np.allclose(u, cols * stride, atol=1e-6) and np.allclose(v, rows * stride, atol=1e-6)
    assert np.allclose(p_cam[:, 2], frame.depth[::stride, ::stride][valid[::stride, ::stride]], rtol=1e-6)


def test_bad_frames_are_refused_with_what_is_wrong():
    intr = Intrinsics.realsense_d435(8, 6)
    with pytest.raises(ValueError, match=r"Frame.depth has shape \(6, 7\), intrinsics say \(6, 8\)"):
        Frame(depth=np.ones((6, 7), np.float32), intrinsics=intr, T_world_cam=np.eye(4))
    with pytest.raises(ValueError, match=r"T_world_cam must be \(4, 4\)"):
        Frame(depth=np.ones((6, 8), np.float32), intrinsics=intr, T_world_cam=np.eye(3))
    T = np.eye(4)
    T[0, 0] = np.nan
    with pytest.raises(BadFrameError, match="non-finite"):
        check_frame(Frame(depth=np.ones((6, 8), np.float32), intrinsics=intr, T_world_cam=T), "initial frame")
    T[0, 0] = 2.0
    with pytest.raises(BadFrameError, match="initial frame.T_world_cam's rotation is not orthonormal"):
        check_frame(Frame(depth=np.ones((6, 8), np.float32), intrinsics=intr, T_world_cam=T), "initial frame")
    with pytest.raises(ValueError, match="image size must be positive"):
        Intrinsics.realsense_d435(0, 6)


# --------------------------------------------------------------------------------------------------
# Set cover and view ordering, against brute force


@st.composite
def visibility(draw):
    n_views, n_points = draw(st.integers(0, 7)), draw(st.integers(0, 10))
    A = draw(hnp.arrays(bool, (n_views, n_points)))
    if n_views and draw(st.booleans()):
        A = np.vstack([A, A[draw(st.integers(0, n_views - 1))]])  # a duplicate candidate
    forced = draw(st.sets(st.integers(0, max(len(A) - 1, 0)), max_size=2)) if len(A) else set()
    return A, sorted(forced), draw(st.integers(1, 2))


@FUZZ
@given(visibility())
def test_set_cover_is_minimal_and_meets_the_demand(case):
    A, forced, k = case
    res = set_cover(A, k=k, forced=forced)
    counts = A.sum(axis=0)
    demand = np.minimum(counts, k)
    assert np.array_equal(res.coverable, counts > 0) and np.array_equal(res.demand, demand)
    assert set(forced) <= set(res.selected.tolist())
    assert (A[res.selected].sum(axis=0) >= demand).all()
    best = min(
        len(s)
        for r in range(len(A) + 1)
        for s in itertools.combinations(range(len(A)), r)
        if set(forced) <= set(s) and (A[list(s)].sum(axis=0) >= demand).all()
    )
    assert res.status in ("optimal", "empty") and len(res.selected) == best


def test_set_cover_refuses_bad_arguments():
    A = np.eye(3, dtype=bool)
    with pytest.raises(ValueError, match="k .* must be >= 1"):
        set_cover(A, k=0)
    with pytest.raises(ValueError, match=r"forced view indices \[3\] out of range for 3 candidates"):
        set_cover(A, forced=[3])


@st.composite
def view_positions(draw):
    n = draw(st.integers(1, 7))
    kind = draw(st.sampled_from(["random", "collinear", "equal"]))
    if kind == "equal":
        p = np.zeros((n, 3))  # every cost 0: all orders are optimal
    elif kind == "collinear":
        p = draw(hnp.arrays(np.float64, n, elements=st.floats(-1, 1)))[:, None] * [1.0, 2.0, -0.5]
    else:
        p = draw(hnp.arrays(np.float64, (n, 3), elements=st.floats(-1, 1)))
    return p, draw(st.integers(0, n - 1)), kind


@FUZZ
@given(view_positions())
def test_view_order_is_the_shortest_open_path(case):
    p, start, kind = case
    D = np.linalg.norm(p[:, None] - p[None], axis=-1)
    order, cost, exact = shortest_open_path(D, start)
    assert exact and sorted(order.tolist()) == list(range(len(p))) and order[0] == start
    assert cost == pytest.approx(path_cost(D, order), abs=1e-12)
    brute = min(path_cost(D, (start, *rest)) for rest in itertools.permutations(set(range(len(p))) - {start}))
    assert cost == pytest.approx(brute, abs=1e-9)
    if kind == "collinear":  # to the nearer end of the segment, then to the other end
        t = p[:, 0]
        lo, hi = t.min(), t.max()
        expected = np.linalg.norm([1.0, 2.0, -0.5]) * (min(t[start] - lo, hi - t[start]) + hi - lo)
        assert cost == pytest.approx(expected, abs=1e-9)


def test_view_order_refuses_bad_matrices():
    with pytest.raises(ValueError, match="square and non-empty"):
        shortest_open_path(np.zeros((0, 0)))
    with pytest.raises(ValueError, match="finite"):
        shortest_open_path(np.array([[0.0, np.nan], [np.nan, 0.0]]))
    with pytest.raises(ValueError, match="start 2 out of range for 2 nodes"):
        shortest_open_path(np.zeros((2, 2)), start=2)


# --------------------------------------------------------------------------------------------------
# The campaign's results.csv


def _rows(n):
    rng = np.random.default_rng(n)
    return [
        {
            "object": f"obj,{i}",
            "method": "ours",
            "seed": i,
            "status": ("ok", "failed")[i % 2],
            "reason": "" if i % 2 == 0 else 'IK "failed", twice',
            **{k: float(rng.normal()) for k in campaign.METRIC_KEYS},
        }
        for i in range(n)
    ]


@FUZZ
@given(st.integers(0, 4), st.floats(0.0, 1.0), st.sampled_from(["as written", "reordered", "unknown column"]))
def test_results_csv_torn_reordered_or_foreign_reads_as_a_prefix_or_a_value_error(tmp_path_factory, n, cut, change):
    rows = _rows(n)
    text = campaign.header_line() + "".join(campaign.format_line(r) for r in rows)
    if change != "as written":
        table = list(csv.reader(io.StringIO(text)))
        if change == "reordered":  # the first two columns swapped
            table = [[f[1], f[0], *f[2:]] for f in table]
        else:
            table = [table[0] + ["extra"]] + [f + ["1"] for f in table[1:]]
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(table)
        text = buf.getvalue()
    data = text.encode()[: int(cut * len(text.encode()))] if cut < 1 else text.encode()
    path = tmp_path_factory.mktemp("csv") / "results.csv"
    path.write_bytes(data)
    try:
        got = campaign.read_results(path)
    except ValueError as err:
        assert str(path) in str(err)
        assert change != "as written"  # a torn file of ours always reads
        return
    assert change == "as written" or not got
    assert len(got) <= n
    for row, want in zip(got, rows):
        assert row["object"] == want["object"] and row["reason"] == want["reason"]
        assert all(row[k] == want[k] or (math.isnan(row[k]) and math.isnan(want[k])) for k in campaign.METRIC_KEYS)


def test_results_csv_quotes_round_trip(tmp_path):
    rows = _rows(3)
    path = tmp_path / "results.csv"
    campaign.write_rows(path, rows)
    assert [r["reason"] for r in campaign.read_results(path)] == [r["reason"] for r in rows]
    assert io.StringIO(path.read_text()).readline() == campaign.header_line()


# --------------------------------------------------------------------------------------------------
# The replanner: NaN in the SDF, windows at the path's ends, paths of 1-3 waypoints

REPLAN_FUZZ = settings(max_examples=4, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])

# Two small solvers with every energy term, one compiled step per path length. "ends" has the pipeline's
# energy (ExecutionConfig.paper(): exact SDF queries at the 32 nearest collision spheres, the normal held
# fixed, Eq. 12 on), holds the path's first and last waypoint (fix_endpoints) and sweeps a window of 2
# with stride 2, so on 3 waypoints its second position (2, one waypoint left) is clamped to the last
# possible start (1). "one" has the default energy (every sphere queried, the normal differentiated) but
# not Eq. (12), so that its step compiles in two thirds of the time; it optimizes one waypoint at a time
# and, as by default, moves the endpoints too.
_REPLAN_CONFIGS = {
    "ends": replan.ReplanConfig(
        window=2,
        stride=2,
        iters_per_window=1,
        fix_endpoints=True,
        energy=replan.EnergyConfig(sphere_queries=32, normal_gradient=False),
    ),
    "one": replan.ReplanConfig(window=1, stride=1, iters_per_window=1, nullspace=False),
}
_SCHEDULE = {("ends", 3): [0, 1, 0, 1], ("one", 1): [0, 0, 0, 0], ("one", 2): [0, 1, 0, 1]}  # window starts
_STEP_COMPILES: dict = {}


@functools.cache
def _replanner(name: str) -> replan.Replanner:
    return replan.make_replanner(_REPLAN_CONFIGS[name])


def _replan_params(frozen: np.ndarray) -> replan.ReplanParams:
    """Default weights, `frozen` waypoints, and the test sphere as the bound ball of sphere_queries
    (leaves of fixed dtypes: no recompilation between examples)."""
    return replan.ReplanParams(
        frozen=np.asarray(frozen, bool),
        bound_center=np.asarray(SPHERE_CENTER, np.float32),
        bound_radius=np.float32(SPHERE_RADIUS),
    )


@jax.custom_jvp
def _scale_tangent(phi, factor):
    """phi, with its derivative multiplied by `factor` (NaN: a network whose backward pass overflows)."""
    return phi


@_scale_tangent.defjvp
def _scale_tangent_jvp(primals, tangents):
    phi, factor = primals
    return phi, tangents[0] * factor


def _patchy_sphere(center, radius, direction, cut, bad_value, bad_slope, x):
    phi = analytic_sdf.safe_norm(x - center) - radius
    bad = x @ direction > cut
    return _scale_tangent(jnp.where(bad, phi + bad_value, phi), jnp.where(bad, bad_slope, 1.0))


def patchy_sphere(direction, cut, bad_value=0.0, bad_slope=1.0) -> Partial:
    """The test sphere's SDF, but phi + bad_value and grad phi * bad_slope where x . direction > cut (NaN
    or inf there: an SDF that is not finite in part of space). Every number is a float32 leaf, so each
    variant reuses the solver's one compilation."""
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    return Partial(
        _patchy_sphere, f32(SPHERE_CENTER), f32(SPHERE_RADIUS), f32(direction), f32(cut), f32(bad_value), f32(bad_slope)
    )


@jax.jit
def _fk_points(robot, q):
    return jax.vmap(fk.camera_position, (None, 0))(robot, q), jax.vmap(fk.sphere_centers, (None, 0))(robot, q)


def _queried_points(robot, q):
    """Where a step (or init's check) queries phi for waypoints q (k <= 3, 7): camera positions (k, 3)
    and collision sphere centres (k * S, 3) [m] (q padded to 3 rows: one compilation)."""
    k = len(q)
    q = jnp.asarray(np.concatenate([q, np.repeat(q[-1:], 3 - k, axis=0)]), robot.lower.dtype)
    cams, centers = _fk_points(robot, q)
    return np.asarray(cams)[:k], np.asarray(centers)[:k].reshape(-1, 3)


_DIRECTIONS = [
    (1.0, 0.0, 0.0),
    (-1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, 0.0, 1.0),
    (0.0, 0.0, -1.0),
    (0.6, -0.48, 0.64),
]


@st.composite
def replan_cases(draw, n_waypoints: int):
    """A path (joints uniform in their range, some exactly at a limit), where an SDF is bad (beyond a
    plane that cuts all, part or none of the path's query points), the sign of its inf, a learning rate
    up to 1 rad per unit gradient, frozen waypoints and a forced window start (as the pipeline sets one;
    None: the solver's own schedule), some of them beyond the path."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    u = rng.uniform(0.1, 0.9, (n_waypoints, 7))
    limit = draw(st.sampled_from(["inside", "lower", "upper", "both"]))
    at = rng.random((n_waypoints, 7)) < 0.3
    if limit == "both":
        u[at] = rng.integers(0, 2, int(at.sum()))
    elif limit != "inside":
        u[at] = 0.0 if limit == "lower" else 1.0
    return {
        "u": u,
        "direction": np.asarray(draw(st.sampled_from(_DIRECTIONS))),
        "where": draw(st.sampled_from(["everywhere", "part", "beyond the path"])),
        "fraction": draw(st.floats(0.0, 1.0)),
        "offset": draw(st.sampled_from([1e-3, 0.02, 0.2])),
        "inf": draw(st.sampled_from([np.inf, -np.inf])),
        "learning_rate": draw(st.sampled_from([1e-3, 0.05, 1.0])),
        "frozen": draw(hnp.arrays(bool, n_waypoints)),
        "start": draw(st.sampled_from([None, None, -3, 0, n_waypoints - 1, n_waypoints, n_waypoints + 2])),
    }


def _cut(s: np.ndarray, case) -> float:
    """The plane's offset along the direction, 1 mm or more from every projected query point s."""
    if case["where"] == "everywhere":
        return float(s.min() - 1.0)
    if case["where"] == "part":
        v = np.sort(s)
        mids = [(a + b) / 2 for a, b in itertools.pairwise(v) if b - a > 2e-3]
        if mids:
            return float(mids[min(int(case["fraction"] * len(mids)), len(mids) - 1)])
    return float(s.max() + case["offset"])


@pytest.mark.parametrize("name,n_waypoints", [("ends", 3), ("one", 1)])
@REPLAN_FUZZ
@given(data=st.data())
def test_replanner_on_nan_sdfs_and_short_paths_moves_only_its_window_and_never_writes_nan(
    robot, name, n_waypoints, data
):
    """For each SDF that is NaN, inf (or -inf) or has a NaN gradient beyond a plane: init refuses an SDF
    that is not finite where the path queries it (a ValueError naming the value, the point and which
    points); a step where phi or grad phi is NaN in the window is not applied. No step writes NaN or
    leaves the joint limits, and a step moves only its window's waypoints: not the frozen ones, not the
    path's ends under fix_endpoints, and nothing outside the path's last window for a start beyond it."""
    case = data.draw(replan_cases(n_waypoints))
    rp = _replanner(name)
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    q0 = (lo + case["u"] * (hi - lo)).astype(lo.dtype)
    q0 = np.where(case["u"] == 0.0, lo, np.where(case["u"] == 1.0, hi, q0))  # exactly at the limit
    d = case["direction"] / np.linalg.norm(case["direction"])
    cams, spheres = _queried_points(robot, q0)
    cut = _cut(np.concatenate([cams, spheres]) @ d, case)
    event(case["where"])
    for poison, bad_value, bad_slope in (
        ("nan", np.nan, 1.0),
        ("inf", case["inf"], 1.0),
        ("nan gradient", 0.0, np.nan),
    ):
        sdf = patchy_sphere(d, cut, bad_value, bad_slope)
        _check_replanner_steps(robot, rp, name, q0, sdf, poison, d, cut, case)
    compiled = rp.step.jitted._cache_size()
    assert _STEP_COMPILES.setdefault((name, n_waypoints), compiled) == compiled, "an example recompiled the step"


def _check_replanner_steps(robot, rp, name, q0, sdf, poison, d, cut, case):
    """init, then 4 steps of solver `name` on path q0 with `sdf` (bad where x . d > cut), checked."""
    n, w = len(q0), rp.config.window
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    cams, spheres = _queried_points(robot, q0)
    which = "camera positions" if (cams @ d > cut).any() else "collision sphere centres"
    expect_refusal = poison != "nan gradient" and ((cams @ d > cut).any() or (spheres @ d > cut).any())
    params = _replan_params(case["frozen"])
    exact = rp.config.energy.sphere_queries is None  # every sphere centre queried, else the nearest ones
    try:
        state = rp.init(q0, sdf, robot, params, learning_rate=case["learning_rate"])
    except ValueError as err:
        assert expect_refusal, str(err)
        assert re.fullmatch(rf"sdf returned (nan|inf|-inf) at \[.*\] \({which} of q_path\)", str(err)), str(err)
        event(f"{poison}: refused")
        return
    assert not expect_refusal
    np.testing.assert_array_equal(state.q, q0)

    if case["start"] is not None:
        state = state._replace(start=jnp.asarray(case["start"], jnp.int32))
    q_prev, rejected = np.asarray(state.q), 0
    for i in range(4):
        if i or case["start"] is None:
            assert int(state.start) == _SCHEDULE[name, n][i]
        start = min(max(int(state.start), 0), n - w)  # a start beyond the path means its last window
        rows = np.arange(start, start + w)
        c, sp = _queried_points(robot, q_prev[rows])
        clear = np.abs(np.concatenate([c, sp]) @ d - cut).min() > 1e-4  # no point within rounding of the plane
        cam_bad, any_bad = bool((c @ d > cut).any()), bool((np.concatenate([c, sp]) @ d > cut).any())
        state, info = rp.step(state, sdf, robot, params)
        q = np.asarray(state.q)
        assert np.isfinite(q).all(), f"step {i} wrote a non-finite joint angle"
        assert ((q >= lo) & (q <= hi)).all(), f"step {i} left the joint limits"
        assert int(info.start) == start
        may_move = np.zeros(n, bool)
        may_move[rows] = True
        may_move &= ~case["frozen"]
        if rp.config.fix_endpoints:
            may_move[[0, -1]] = False
        moved = (q != q_prev).any(axis=1)
        assert not (moved & ~may_move).any(), f"step {i} at start {start} moved waypoints {np.flatnonzero(moved)}"
        if clear and not any_bad:
            assert bool(info.finite), f"step {i} rejected although phi is finite and smooth in its window"
        # (a NaN gradient at a sphere fixed to the base does not reach dE/dq; at the camera it does; with
        # sphere_queries a far sphere is priced at a bound, not queried)
        if clear and (cam_bad and poison != "inf" or poison == "nan" and any_bad and exact):
            assert not bool(info.finite), f"step {i} applied although phi or grad phi is NaN in its window"
        if not bool(info.finite):
            rejected += 1
            assert not moved.any()
        assert int(state.n_rejected) == rejected
        q_prev = q
    event(f"{poison}: {rejected} of 4 steps rejected")


def test_replanner_moves_free_endpoints_holds_fixed_ones_and_refuses_paths_shorter_than_its_window(robot):
    """As designed (ReplanConfig.fix_endpoints, default False): a 1- or 2-waypoint path is optimized
    everywhere, its first and last waypoint included; under fix_endpoints only the inner waypoint of a
    3-waypoint path moves, in either window position. A path shorter than the window (0 or 1 waypoints
    for a window of 2) or not (N, 7) is refused by name."""
    sdf = patchy_sphere((0.0, 0.0, 1.0), 1e3)  # nowhere bad: the same compiled steps as above
    home = np.asarray(robot.home)
    for name, n, expected in (("one", 1, [True]), ("one", 2, [True, True]), ("ends", 3, [False, True, False])):
        rp = _replanner(name)
        q0 = (home + 0.05 * np.arange(n)[:, None]).astype(home.dtype)
        params = _replan_params(np.zeros(n, bool))
        state = rp.init(q0, sdf, robot, params, learning_rate=0.05)
        for _ in range(2):
            state, info = rp.step(state, sdf, robot, params)
            assert bool(info.finite)
        assert (np.asarray(state.q) != q0).any(axis=1).tolist() == expected, name
    rp = _replanner("ends")
    for n in (0, 1):
        with pytest.raises(ValueError, match=rf"the window \(2 waypoints\) is longer than the path \(q_path has {n} "):
            rp.init(np.tile(home, (n, 1)), sdf, robot, _replan_params(np.zeros(n, bool)))
    with pytest.raises(ValueError, match=r"q_path must have shape \(N, 7\) or \(B, N, 7\), got \(7,\)"):
        rp.init(home, sdf, robot, _replan_params(np.zeros(1, bool)))


@settings(FUZZ, max_examples=20)
@given(
    st.integers(1, 6).flatmap(
        lambda n: st.integers(1, n).flatmap(
            lambda w: st.tuples(st.just(n), st.just(w), st.integers(1, w), st.integers(1, 3))
        )
    )
)
def test_window_positions_cover_the_path_and_the_last_one_ends_at_its_end(case):
    """The sweep (window_start): starts in [0, N - w], each held iters_per_window steps, 0 first, then
    stride apart, the last clamped to N - w (a window never runs past the path); then again from 0; with
    stride <= w every waypoint is optimized. At every start the cut-out window (extract) is the path
    there, its neighbours beyond the path's ends masked, and embed puts it back there."""
    n, w, stride, ipw = case
    n_pos = win_ops.n_positions(n, w, stride)
    starts = np.asarray(win_ops.window_start(jnp.arange(2 * n_pos * ipw), n, w, stride, ipw))
    positions = starts[::ipw][:n_pos]
    assert (starts.reshape(-1, ipw) == starts[::ipw, None]).all()  # held iters_per_window steps
    assert np.array_equal(starts[: n_pos * ipw], starts[n_pos * ipw :])  # the sweep repeats
    assert positions[0] == 0 and positions[-1] == n - w and ((0 <= positions) & (positions <= n - w)).all()
    steps = np.diff(positions)
    assert (steps[:-1] == stride).all() and ((0 < steps) & (steps <= stride)).all()
    covered = np.zeros(n, bool)
    q = np.arange(n * 7, dtype=np.float32).reshape(n, 7)
    m = 2  # energies.N_NEIGHBOURS
    for s in positions:
        covered[s : s + w] = True
        win_q, valid, full = map(np.asarray, _extract_embed(jnp.asarray(q), jnp.int32(s), w))
        index = np.arange(s - m, s + w + m)
        inside = (index >= 0) & (index < n)
        assert np.array_equal(valid, inside) and np.array_equal(win_q[inside], q[index[inside]])
        assert np.array_equal(full[s : s + w], q[s : s + w]) and not full[:s].any() and not full[s + w :].any()
    assert covered.all()


@given(
    st.integers(0, 2**32 - 1),
    st.tuples(st.integers(2, 12), st.integers(0, 8)).map(lambda wp: (wp[0], wp[0] + wp[1])),
    st.booleans(),
)
@FUZZ
def test_bound_steps_bounds_every_step_at_and_within_the_window(seed, w_n, all_active):
    """window.bound_steps on a random path: rows outside the window and inactive rows never move; with
    every row active and the two fixed neighbours reachable, no joint steps more than the bound from
    the row before the window to the row after it; a path already within the bound comes back bit for
    bit; a second projection changes nothing (a projection)."""
    w, n = w_n
    rng = np.random.default_rng(seed)
    bound = 0.1
    start = int(rng.integers(0, n - w + 1))
    q = np.cumsum(rng.normal(0.0, 0.15, (n, 7)), axis=0).astype(np.float32)
    if start > 0 and start + w < n:  # neighbours within reach: (w + 1) * bound apart at most
        gap = q[start + w] - q[start - 1]
        q[start + w :] -= gap - np.clip(gap, -(w + 1) * bound * 0.99, (w + 1) * bound * 0.99)
    active = np.ones(w, bool) if all_active else rng.random(w) < 0.7
    out = np.asarray(_bound(jnp.asarray(q), jnp.int32(start), w, jnp.asarray(active), bound))
    inside = np.zeros(n, bool)
    inside[start : start + w] = active
    assert np.array_equal(out[~inside], q[~inside])
    if all_active:
        lo, hi = max(start - 1, 0), min(start + w + 1, n)
        assert np.abs(np.diff(out[lo:hi], axis=0)).max() <= bound + 1e-5
        again = np.asarray(_bound(jnp.asarray(out), jnp.int32(start), w, jnp.asarray(active), bound))
        assert np.array_equal(again, out)
    smooth = (np.cumsum(rng.uniform(-bound, bound, (n, 7)), axis=0) * 0.99).astype(np.float32)
    assert np.array_equal(
        np.asarray(_bound(jnp.asarray(smooth), jnp.int32(start), w, jnp.asarray(active), bound)), smooth
    )


@functools.partial(jax.jit, static_argnums=(2, 4))
def _bound(q, start, w, active, bound):
    return win_ops.bound_steps(q, start, w, active, bound)


@functools.partial(jax.jit, static_argnums=2)
def _extract_embed(q, start, w):
    """The window at `start` (its rows and valid mask) and its inner rows embedded back (one compilation
    per shape, not one per primitive)."""
    win = win_ops.extract(q, start, w)
    return win.q, win.valid, win_ops.embed(win.inner, start, q.shape[0])


# --------------------------------------------------------------------------------------------------
# The online map and the prior on frames with no valid pixel or one

MAP_FUZZ = settings(max_examples=16, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])

_SPHERE = sc.Sphere()
_REGION = Region(tuple(np.asarray(_SPHERE.center, float)), (0.1, 0.1, 0.1))
_VIEWS = [sc.render(_SPHERE, T, Intrinsics.realsense_d435(16, 12)) for T in sc.ring_poses(_SPHERE.center, 3)]
_PROBES = np.asarray(_SPHERE.center) + np.array([[0, 0, 0], [0.08, 0, 0], [0, -0.05, 0.05], [0.3, 0.3, 0.3]])


@functools.cache
def _online_map(min_object_rays: int) -> OnlineMap:
    """An online map of the CPU preset (the same compiled update as tests/test_sdf.py's), 2 steps per
    keyframe and 1 per frame, shared by the examples (warm_up off: the first update compiles)."""
    base = cpu_preset()
    schedule = dataclasses.replace(base.schedule, min_object_rays=min_object_rays, steps_keyframe=2, steps_frame=1)
    cfg = dataclasses.replace(base, schedule=schedule)
    return OnlineMap(_REGION, cfg, jax.random.key(3), warm_up=False)


_INVALID_DEPTH = st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -0.0]) | st.floats(-1024.0, -(2.0**-100), width=32)


@st.composite
def sparse_frames(draw):
    """A 16 x 12 frame of the test sphere with no valid pixel (NaN, inf, zero or negative depth) or with
    one: on the object, or anywhere at any positive depth."""
    base = _VIEWS[draw(st.integers(0, len(_VIEWS) - 1))]
    depth = draw(hnp.arrays(np.float32, base.depth.shape, elements=_INVALID_DEPTH))
    kind = draw(st.sampled_from(["no valid pixel", "one on the object", "one anywhere"]))
    if kind == "one on the object":
        rows, cols = np.nonzero(base.valid())
        i = draw(st.integers(0, len(rows) - 1))
        depth[rows[i], cols[i]] = base.depth[rows[i], cols[i]]
    elif kind == "one anywhere":
        depth[draw(st.integers(0, depth.shape[0] - 1)), draw(st.integers(0, depth.shape[1] - 1))] = draw(
            st.floats(2.0**-10, 3.0, width=32)
        )
    return dataclasses.replace(base, depth=depth), kind


def _expected_refusal(frame: Frame, region: Region | None, min_object_rays: int) -> str | None:
    """What the frame checks say about `frame` (None: nothing, it is used)."""
    valid = frame.valid()
    if not valid.any():
        return f"frame.depth has no valid pixel (all {valid.size} are 0, negative, NaN or inf)"
    n_obj = len(backproject(frame)[0]) if region is None else int(region.contains(backproject(frame)[0], 1e-6).sum())
    if n_obj < min_object_rays:
        return (
            f"frame misses the object: {n_obj} of {int(valid.sum())} valid pixels hit the object region "
            f"(need {min_object_rays})"
        )
    return None


@MAP_FUZZ
@given(sparse_frames())
def test_online_update_skips_or_uses_an_empty_or_one_pixel_frame_and_stays_finite(frame_kind):
    """OnlineMap.update on a frame without a valid pixel, or with one, skips it with a warning saying
    why and leaves the map as it was, or (one pixel on the object, a map that needs only 1) counts it
    and trains: finite loss, parameters, phi and grad phi. Each frame goes to a map of the preset
    (min_object_rays 20) and to one that needs a single object ray."""
    frame, kind = frame_kind
    event(kind)
    for min_object_rays in (20, 1):
        _check_online_update(_online_map(min_object_rays), frame, min_object_rays)


def _check_online_update(om: OnlineMap, frame: Frame, min_object_rays: int) -> None:
    before, n_frames, pending = jax.tree_util.tree_leaves(om.map.params), om.n_frames, om.pending_steps
    expected = _expected_refusal(frame, _REGION, min_object_rays)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        info = om.update(frame)
    said = [str(m.message) for m in caught if str(m.message).startswith("OnlineMap.update")]
    if expected is not None:
        assert said == [f"OnlineMap.update: skipped a frame: {expected}"]
        assert not info.used and info.steps == 0 and math.isnan(info.loss) and info.pending == pending
        assert om.n_frames == n_frames and om.pending_steps == pending
        assert all(np.array_equal(a, b) for a, b in zip(before, jax.tree_util.tree_leaves(om.map.params)))
        event(f"min_object_rays {min_object_rays}: skipped")
        return
    event(f"min_object_rays {min_object_rays}: used")
    assert not said and info.used and info.steps == (2 if info.keyframe else 1) and info.pending == 0
    assert math.isfinite(info.loss) and om.n_frames == n_frames + 1 and om.map.params_finite()
    phi, grad = om.map.phi_and_grad(_PROBES)
    assert np.isfinite(phi).all() and np.isfinite(grad).all()


@FUZZ
@given(sparse_frames(), st.booleans())
def test_fit_prior_refuses_an_empty_or_one_pixel_frame_saying_what_is_wrong(frame_kind, with_region):
    """fit_prior on a frame without a valid pixel, or with one (fewer than min_object_rays), raises
    BadFrameError saying which, before any training step."""
    frame, _ = frame_kind
    region = _REGION if with_region else None
    with pytest.raises(BadFrameError) as err:
        fit_prior(frame, cpu_preset(), jax.random.key(0), region=region)
    assert str(err.value) == _expected_refusal(frame, region, cpu_preset().schedule.min_object_rays)
