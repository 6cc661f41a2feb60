"""Property-based tests (hypothesis) of the inputs a user or a sensor can get wrong: meshes and mesh
files, depth frames, the set cover, the view ordering and the campaign's results.csv. Each input gives
a valid result or a ValueError that names it; none hangs, crashes or returns NaN.

Examples are derandomized (the same on every run) and few, so the file runs in seconds on CI.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import warnings

import numpy as np
import pytest
import trimesh

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is in the test extra: pip install -e '.[test]'")
from hypothesis import HealthCheck, event, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from osvp_jax import campaign  # noqa: E402
from osvp_jax.frames import Frame, Intrinsics, backproject  # noqa: E402
from osvp_jax.planner.ordering import path_cost, shortest_open_path  # noqa: E402
from osvp_jax.planner.setcover import set_cover  # noqa: E402
from osvp_jax.sdf import BadFrameError  # noqa: E402
from osvp_jax.sdf.maps import check_frame  # noqa: E402
from osvp_jax.world.objects import load_mesh_file, normalize_mesh  # noqa: E402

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
        vertices[draw(st.integers(0, n_vertices - 1)), draw(st.integers(0, 2))] = draw(st.sampled_from([np.nan, np.inf]))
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
    depth = draw(hnp.arrays(np.float32, (height, width), elements=st.floats(-1.0, 3.0, width=32)
                            | st.sampled_from([np.nan, np.inf, -np.inf, 0.0])))  # fmt: skip
    angle = draw(st.floats(-np.pi, np.pi))
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.rotation_matrix(angle, [0.3, -0.5, 0.8])[:3, :3]
    T[:3, 3] = draw(hnp.arrays(np.float64, 3, elements=st.floats(-1, 1)))
    intr = Intrinsics(fx=draw(st.floats(1.0, 500.0)), fy=draw(st.floats(1.0, 500.0)), cx=(width - 1) / 2,
                      cy=(height - 1) / 2, width=width, height=height)  # fmt: skip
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
        len(s) for r in range(len(A) + 1) for s in itertools.combinations(range(len(A)), r)
        if set(forced) <= set(s) and (A[list(s)].sum(axis=0) >= demand).all()
    )  # fmt: skip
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
        {"object": f"obj,{i}", "method": "ours", "seed": i, "status": ("ok", "failed")[i % 2],
         "reason": "" if i % 2 == 0 else 'IK "failed", twice', **{k: float(rng.normal()) for k in campaign.METRIC_KEYS}}
        for i in range(n)
    ]  # fmt: skip


@FUZZ
@given(st.integers(0, 4), st.floats(0.0, 1.0), st.sampled_from(["as written", "reordered", "unknown column"]))
def test_results_csv_torn_reordered_or_foreign_reads_as_a_prefix_or_a_value_error(tmp_path_factory, n, cut, change):
    rows = _rows(n)
    text = campaign._header_line() + "".join(campaign._format_line(r) for r in rows)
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
    campaign._write_rows(path, rows)
    assert [r["reason"] for r in campaign.read_results(path)] == [r["reason"] for r in rows]
    assert io.StringIO(path.read_text()).readline() == campaign._header_line()
