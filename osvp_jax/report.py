"""A self-contained HTML report of a run or a campaign (`osvp-jax report DIR`), drawn with plotly.

A run's page: an interactive 3D view (the true object, the reconstruction, the initial and the
executed camera paths coloured by |e_dist| against the truth, the planned views as frusta, and the
robot at a waypoint chosen with a slider), the errors along both paths, the metrics and the run's
messages. plotly.js is inlined, so the page opens without a network.

A campaign's page (`osvp-jax bench --out DIR`): Table I (table.md) and a link to every ok trial's
page; the trial pages share one plotly.min.js in the campaign folder.
"""

from __future__ import annotations

import html
import os
from pathlib import Path

import numpy as np

from osvp_jax import files, metrics
from osvp_jax.plots import arc_length
from osvp_jax.run_folder import RunFolder, frustum_corners, read_run

E_DIST_MAX = 0.05  # [m] the top of the colour scale of |e_dist|
N_ROBOT_POSES = 24  # waypoints the robot slider offers

_STYLE = """body{font-family:system-ui,sans-serif;margin:1.5em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}
th{background:#f3f3f3}td.num{text-align:right;font-variant-numeric:tabular-nums}h1{font-size:1.5em}
ul.messages{font-size:13px}"""


def _frusta(T_views: np.ndarray, depth: float = 0.05):
    """x, y, z lines (None-separated) of a viewing pyramid per view."""
    pts = []
    for T in T_views:
        c, o = frustum_corners(T, depth), T[:3, 3]
        for k in range(4):
            pts += [o, c[k], c[(k + 1) % 4], None]
    xs = [None if p is None else p[0] for p in pts]
    ys = [None if p is None else p[1] for p in pts]
    zs = [None if p is None else p[2] for p in pts]
    return xs, ys, zs


def path_errors(run: RunFolder) -> dict | None:
    """|e_dist| and e_orient (Eqs. 3, 5) of the initial and the executed camera paths against the
    true object, or None without it."""
    if run.object_mesh is None:
        return None
    from osvp_jax.pipeline import PipelineConfig
    from osvp_jax.world import GroundTruth

    gt = GroundTruth(run.object_mesh)
    d_star = float(run.metrics.get("d_star_m") or PipelineConfig().d_star)  # runs that predate the field
    out = {}
    for name, T in (("initial", run.T_initial), ("executed", run.T_world_cam)):
        out[name] = {
            "arc": arc_length(T[:, :3, 3]),
            "e_dist": metrics.distance_errors(T[:, :3, 3], gt.sdf, d_star),
            "e_orient": metrics.orientation_errors(T, gt.normals),
        }
    return out


def _mesh_trace(go, mesh, name, color, opacity):
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    return go.Mesh3d(
        x=v[:, 0],
        y=v[:, 1],
        z=v[:, 2],
        i=f[:, 0],
        j=f[:, 1],
        k=f[:, 2],
        color=color,
        opacity=opacity,
        name=name,
        showlegend=True,
        flatshading=False,
        hoverinfo="name",
    )


def _path_trace(go, p, err, name, width, dash=None):
    line = {"width": width}
    if err is not None:
        line.update(color=err, colorscale="Turbo", cmin=0.0, cmax=E_DIST_MAX)
        if name == "executed path":
            line["colorbar"] = {"title": "|e_dist| [m]", "len": 0.6}
    else:
        line["color"] = "royalblue"
    if dash:
        line["dash"] = dash
    return go.Scatter3d(
        x=p[:, 0],
        y=p[:, 1],
        z=p[:, 2],
        mode="lines",
        name=name,
        line=line,
        hovertext=None if err is None else [f"|e_dist| {e * 1e3:.1f} mm" for e in err],
    )


def scene_figure(run: RunFolder, errors: dict | None):
    """The 3D view (plotly Figure)."""
    import plotly.graph_objects as go

    import kinematics

    traces = []
    if run.object_mesh is not None:
        traces.append(_mesh_trace(go, run.object_mesh, "true object", "lightgray", 0.55))
    if run.reconstruction is not None:
        traces.append(_mesh_trace(go, run.reconstruction, "reconstruction", "darkorange", 0.45))
    e = errors or {}
    traces.append(
        _path_trace(go, run.T_initial[:, :3, 3], e.get("initial", {}).get("e_dist"), "initial path", 3, "dot")
    )
    traces.append(_path_trace(go, run.T_world_cam[:, :3, 3], e.get("executed", {}).get("e_dist"), "executed path", 6))
    xs, ys, zs = _frusta(run.views_T_world_cam)
    traces.append(
        go.Scatter3d(x=xs, y=ys, z=zs, mode="lines", name="planned views", line={"color": "orangered", "width": 3})
    )
    robot = kinematics.load_panda()
    picks = np.unique(np.linspace(0, len(run.q) - 1, N_ROBOT_POSES).round().astype(int))
    first_robot = len(traces)
    for n, i in enumerate(picks):
        p = np.asarray(robot.link_poses(run.q[i]))[:, :3, 3]
        p = np.vstack([p, run.T_world_cam[i][:3, 3]])  # the skeleton ends at the camera
        traces.append(
            go.Scatter3d(
                x=p[:, 0],
                y=p[:, 1],
                z=p[:, 2],
                mode="lines+markers",
                name="robot",
                line={"color": "dimgray", "width": 10},
                marker={"size": 4, "color": "black"},
                visible=n == 0,
                showlegend=n == 0,
            )
        )
    fig = go.Figure(traces)
    steps = []
    for n, i in enumerate(picks):
        visible = [True] * first_robot + [k == n for k in range(len(picks))]
        steps.append({"method": "restyle", "args": [{"visible": visible}], "label": str(int(i))})
    fig.update_layout(
        height=700,
        margin={"l": 0, "r": 0, "t": 30, "b": 0},
        legend={"x": 0.01, "y": 0.98},
        scene={"aspectmode": "data", "xaxis_title": "x [m]", "yaxis_title": "y [m]", "zaxis_title": "z [m]"},
        sliders=[
            {"active": 0, "currentvalue": {"prefix": "robot at executed pose "}, "steps": steps, "pad": {"t": 10}}
        ],
    )
    return fig


def errors_figure(errors: dict):
    """|e_dist| and e_orient along the initial and the executed paths (plotly Figure)."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(
        rows=2,
        cols=1,
        shared_xaxes=False,
        vertical_spacing=0.12,
        subplot_titles=("|e_dist| = |phi(p) - d*| [m]", "e_orient = 1 - z_c . (-n)"),
    )
    for name, color in (("initial", "gray"), ("executed", "royalblue")):
        e = errors[name]
        for row, key in ((1, "e_dist"), (2, "e_orient")):
            fig.add_trace(
                go.Scatter(
                    x=e["arc"],
                    y=e[key],
                    mode="lines",
                    name=f"{name} path",
                    line={"color": color},
                    showlegend=row == 1,
                    legendgroup=name,
                ),
                row=row,
                col=1,
            )
    fig.update_xaxes(title_text="camera path length [m]")
    fig.update_layout(height=520, margin={"l": 60, "r": 20, "t": 40, "b": 40})
    return fig


def _value(v) -> str:
    if isinstance(v, float):
        return repr(v)
    return "" if v is None else str(v)


def metrics_table(m: dict) -> str:
    """The metrics as an HTML table; each value cell carries its key (data-key) and the exact value."""
    rows = []
    for k, v in m.items():
        if isinstance(v, (dict, list)):
            continue
        cls = ' class="num"' if isinstance(v, (int, float)) and not isinstance(v, bool) else ""
        rows.append(
            f'<tr><th>{html.escape(k)}</th><td{cls} data-key="{html.escape(k)}">{html.escape(_value(v))}</td></tr>'
        )
    return '<table id="metrics">' + "".join(rows) + "</table>"


def _num(m: dict, key: str) -> float:
    v = m.get(key)
    return float(v) if isinstance(v, (int, float)) else float("nan")


def _page(title: str, body: list[str]) -> str:
    return (
        '<!DOCTYPE html><html><head><meta charset="utf-8"><title>'
        + html.escape(title)
        + "</title><style>"
        + _STYLE
        + "</style></head><body>"
        + "\n".join(body)
        + "</body></html>\n"
    )


def run_report(run: RunFolder, out: str | os.PathLike | None = None, plotly_js: str | bool = True) -> Path:
    """Write the run's page to `out` (default: its folder's report.html). plotly_js: True inlines
    plotly.js (self-contained), a path ending in .js refers to a shared copy."""
    out = Path(out) if out is not None else run.path / "report.html"
    errors = path_errors(run)
    m = run.metrics
    title = f"{run.path.resolve().name}: {m.get('method', '')}"
    body = [f"<h1>osvp-jax run {html.escape(title)}</h1>"]
    summary = (
        f"{m.get('n_views')} views, path {_num(m, 'path_length_m'):.2f} m, MDE {1e3 * _num(m, 'mde_m'):.1f} mm, "
        f"MOE {_num(m, 'moe'):.4f}, coverage {_num(m, 'coverage'):.3f}, Chamfer {1e3 * _num(m, 'chamfer_m'):.1f} mm"
    )
    body.append(f"<p>{html.escape(summary)}</p>")
    body.append(scene_figure(run, errors).to_html(full_html=False, include_plotlyjs=plotly_js, div_id="scene"))
    if errors is not None:
        body.append("<h2>Errors along the path</h2>")
        body.append(errors_figure(errors).to_html(full_html=False, include_plotlyjs=False, div_id="errors"))
    body += ["<h2>Metrics</h2>", metrics_table(m)]
    messages = m.get("messages") or []
    if messages:
        body += [
            "<h2>Messages</h2>",
            '<ul class="messages">' + "".join(f"<li>{html.escape(s)}</li>" for s in messages) + "</ul>",
        ]
    files.write_text(out, _page(title, body))
    return out


def markdown_tables(text: str) -> str:
    """The headings and pipe tables of a table.md as HTML (other lines as paragraphs)."""
    out, table = [], []

    def flush():
        if table:
            cells = [[c.strip() for c in line.strip().strip("|").split("|")] for line in table]
            head, rows = cells[0], [r for r in cells[1:] if not all(set(c) <= set("-: ") for c in r)]
            out.append(
                "<table><tr>"
                + "".join(f"<th>{html.escape(c)}</th>" for c in head)
                + "</tr>"
                + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
                + "</table>"
            )
            table.clear()

    for line in text.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        flush()
        if line.startswith("#"):
            level = min(len(line) - len(line.lstrip("#")), 4)
            out.append(f"<h{level}>{html.escape(line.lstrip('#').strip())}</h{level}>")
        elif line.strip():
            out.append(f"<p>{html.escape(line)}</p>")
    flush()
    return "\n".join(out)


def campaign_report(campaign_dir: str | os.PathLike, progress: bool = True) -> Path:
    """Write campaign_dir/report.html (Table I, links to the trials) and each ok trial's
    report.html; the trials' true objects are loaded by name (their meshes are not in the folder)."""
    import plotly.offline
    from tqdm.auto import tqdm

    from osvp_jax import campaign

    root = Path(campaign_dir)
    if not (root / "results.csv").is_file():
        raise ValueError(f"{root}: no results.csv here: not a campaign folder (`osvp-jax bench --out DIR`)")
    rows = campaign.read_results(root / "results.csv")
    files.write_text(root / "plotly.min.js", plotly.offline.get_plotlyjs())
    meshes: dict[str, object] = {}
    links = []
    for r in tqdm(rows, desc="trial pages", unit="trial", disable=not progress, leave=False):
        tdir = campaign.trial_dir_for(root, r["object"], r["method"], r["seed"])
        if r["status"] != "ok" or not (tdir / "trajectory.npz").is_file():
            links.append((r, None))
            continue
        if r["object"] not in meshes:
            meshes[r["object"]] = _object_mesh(r["object"])
        page = run_report(
            read_run(tdir, object_mesh=meshes[r["object"]]), plotly_js=os.path.relpath(root / "plotly.min.js", tdir)
        )
        links.append((r, page.relative_to(root)))
    table = (root / "table.md").read_text() if (root / "table.md").is_file() else ""
    items = "".join(
        f"<tr><td>{html.escape(r['object'])}</td><td>{html.escape(r['method'])}</td><td>{r['seed']}</td>"
        f"<td>{html.escape(r['status'])}</td><td>"
        + (f'<a href="{page.as_posix()}">page</a>' if page else html.escape(r["reason"]))
        + "</td></tr>"
        for r, page in links
    )
    body = [
        f"<h1>osvp-jax campaign {html.escape(root.resolve().name)}</h1>",
        markdown_tables(table),
        "<h2>Trials</h2>",
        "<table><tr><th>object</th><th>method</th><th>seed</th><th>status</th><th>trial</th></tr>" + items + "</table>",
    ]
    out = root / "report.html"
    files.write_text(out, _page(f"campaign {root.name}", body))
    return out


def _object_mesh(name: str):
    """The benchmark object `name` placed as in its trials, or None if it cannot be loaded here."""
    from osvp_jax import world

    try:
        return world.make_scene(name).object_mesh_world
    except ValueError:
        return None


def report(path: str | os.PathLike, progress: bool = True) -> Path:
    """The report of a run folder or a campaign folder (by its results.csv)."""
    path = Path(path)
    if (path / "results.csv").is_file():
        return campaign_report(path, progress)
    return run_report(read_run(path))


__all__ = ["campaign_report", "report", "run_report", "scene_figure", "errors_figure", "path_errors", "metrics_table"]
