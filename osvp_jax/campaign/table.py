"""Table I and the summary: statistics of the rows per method and object (`summarize`), their
Markdown (`format_table`, `write_table`) and JSON (`write_summary`); pure functions of the rows."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from osvp_jax import files
from osvp_jax.campaign.results import METRIC_KEYS

# Table I's columns (the paper prints CD's unit as m^-2; CD as defined is a mean squared distance, m^2).
_TABLE_I = (
    ("path_length_m", "L̄ ± SD [m]"),
    ("mde_m", "MDE ± SD [m]"),
    ("moe", "MOE ± SD"),
    ("pdsa_per_m2", "PDSA ± SD [1/m²]"),
    ("chamfer_sq_m2", "CD ± SD [m²]"),
)
_FURTHER = (
    ("chamfer_m", "CD (distance) [m]"),
    ("coverage", "coverage"),
    ("coverage_estimate", "est. coverage"),
    ("clearance_m", "clearance [m]"),
    ("n_contact", "in contact"),
    ("share_far", "max abs(e_dist) > 5 cm"),
    ("max_abs_e_dist_m", "max abs(e_dist) [m]"),
    ("n_reconfigurations", "reconfigurations"),
    ("n_chunks_rejected", "chunks rejected"),
    ("joint_limit_violations", "limit violations"),
    ("n_views", "views"),
    ("planning_s", "planning [s]"),
    ("total_s", "total [s]"),
    ("d_star_m", "d* [m]"),
)


def _float(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


# --------------------------------------------------------------------------------------------------
# Table I and the summary (pure functions of the rows)


def _orders(rows: Sequence[Mapping], methods, objects, display) -> tuple[list[str], list[str]]:
    present_m = {r["method"] for r in rows}
    present_o = {r["object"] for r in rows}
    if methods is None:
        known = list(display or {})
        methods = [m for m in known if m in present_m] + sorted(present_m - set(known))
    if objects is None:
        objects = sorted(present_o)
    return list(methods), list(objects)


def _stats(values: Iterable[float]) -> dict:
    x = [v for v in values if math.isfinite(v)]
    n = len(x)
    if n == 0:
        return {"mean": None, "sd": None, "n": 0}
    mean = math.fsum(x) / n
    sd = math.sqrt(math.fsum((v - mean) ** 2 for v in x) / (n - 1)) if n > 1 else None
    return {"mean": mean, "sd": sd, "n": n}


def _group(rows: Sequence[Mapping], method: str) -> dict:
    mine = [r for r in rows if r["method"] == method]
    ok = [r for r in mine if r["status"] == "ok"]
    reasons: dict[str, int] = {}
    for r in mine:
        if r["status"] != "ok":
            reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    return {
        "n_ok": len(ok),
        "n_failed": len(mine) - len(ok),
        "metrics": {k: _stats(_float(r[k]) for r in ok) for k in METRIC_KEYS},
        "n_contact": sum(_float(r["clearance_m"]) < 0 for r in ok),  # trials whose robot touched the object
        # share of the ok trials (with the metric) whose camera was more than 5 cm off d* somewhere
        "share_far": _share(_float(r["max_abs_e_dist_m"]) for r in ok),
        "failure_reasons": dict(sorted(reasons.items(), key=lambda kv: (-kv[1], kv[0]))),
        "n_violating": sum(
            _float(r["joint_limit_violations"]) > 0 for r in ok
        ),  # trials with a pose outside the limits
        "n_rejecting": sum(_float(r["n_chunks_rejected"]) > 0 for r in ok),  # trials with a chunk rejected
        "n_stopped": sum(_float(r["stopped_early"]) > 0 for r in ok),  # trials whose robot stopped before the end
        "chunks_rejected": int(math.fsum(v for r in ok if math.isfinite(v := _float(r["n_chunks_rejected"])))),
    }


FAR_E_DIST = 0.05  # [m] a trial whose max |e_dist| exceeds this counts in Table I's "share_far"


def _share(values) -> str:
    """ "k / n (p%)" of the finite values above FAR_E_DIST; "–" without any."""
    v = [x for x in values if math.isfinite(x)]
    if not v:
        return "–"
    k = sum(x > FAR_E_DIST for x in v)
    return f"{k} / {len(v)} ({100.0 * k / len(v):.0f}%)"


def summarize(
    rows: Sequence[Mapping],
    *,
    methods: Sequence[str] | None = None,
    objects: Sequence[str] | None = None,
    display: Mapping[str, str] | None = None,
) -> dict:
    """Per method, over the ok trials of all objects pooled ("overall") and of each object: n_ok,
    n_failed, and mean, SD (sample, ddof=1; None for fewer than 2) and n of every metric (non-finite
    values left out), n_contact (ok trials with clearance_m < 0), and the failure reasons and their
    counts. Orders: `methods` (default: the methods of `display` in its order, then the others
    sorted) and `objects` (default sorted); groups without rows are left out."""
    methods, objects = _orders(rows, methods, objects, display)
    out = {"methods": methods, "objects": objects, "n_rows": len(rows), "overall": {}, "per_object": {}}
    for m in methods:
        if any(r["method"] == m for r in rows):
            out["overall"][m] = _group(rows, m)
    for o in objects:
        sub = [r for r in rows if r["object"] == o]
        out["per_object"][o] = {m: _group(sub, m) for m in methods if any(r["method"] == m for r in sub)}
    return out


def _fmt(x: float | None) -> str:
    if x is None:
        return "–"
    return f"{x:#.4g}"


def _cell(stat: dict) -> str:
    if stat["n"] == 0:
        return "–"
    return f"{_fmt(stat['mean'])} ± {_fmt(stat['sd'])}"


def _markdown(groups: Mapping[str, dict], columns, display: Mapping[str, str]) -> list[str]:
    head = ["Method", "n ok / failed", *(title for _, title in columns)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * len(columns)) + "|"]
    for m, g in groups.items():
        cells = [display.get(m, m), f"{g['n_ok']} / {g['n_failed']}"]
        cells += [str(g[k]) if k in g else _cell(g["metrics"][k]) for k, _ in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def format_table(
    rows: Sequence[Mapping],
    *,
    methods: Sequence[str] | None = None,
    objects: Sequence[str] | None = None,
    display: Mapping[str, str] | None = None,
) -> str:
    """Table I of the paper as Markdown: rows = methods, columns = L [m], MDE [m], MOE, PDSA [1/m²],
    CD [m²], each "mean ± SD" over the ok trials (SD sample, "–" for fewer than 2), with the counts
    of ok and failed trials; then the further metrics (CD as a distance, coverage, the robot's clearance
    from the object and how many trials touched it, views, timings, d*);
    for all objects pooled, then per object. A pure function of the rows (see `summarize`). `display`:
    the title of a method's rows (default: its name); its order is the default order of the methods."""
    display = dict(display or {})
    s = summarize(rows, methods=methods, objects=objects, display=display)
    out = ["# Table I: comparison of the methods", ""]
    out.append(f"{s['n_rows']} trials; mean ± SD over the ok trials (SD with ddof=1; – where undefined).")
    out.append("L: path length; MDE/MOE: mean distance/orientation error (Eqs. 3, 5); PDSA: surface rays per m²;")
    out.append("CD: Chamfer distance (mean squared nearest-neighbour distance, both ways).")
    sections = [("All objects", s["overall"])] + [(f"Object: {o}", s["per_object"][o]) for o in s["objects"]]
    for i, (title, groups) in enumerate(sections):
        if not groups:
            continue
        out += ["", f"## {title}", ""]
        out += _markdown(groups, _TABLE_I, display)
        out += [""]
        out += _markdown(groups, _FURTHER, display)
        if i == 0:
            out += ["", "## Reliability (all objects)", ""] + _reliability(groups, display)
    return "\n".join(out) + "\n"


def _reliability(groups: Mapping[str, dict], display: Mapping[str, str]) -> list[str]:
    """Per method: trials, failures by reason, and the ok trials in contact, with a joint-limit
    violation, with a chunk rejected by the pre-execution check (and how many chunks), or whose
    robot stopped before the path's end."""
    lines = [
        "| Method | trials | failed (by reason) | in contact | with limit violations | "
        "with chunks rejected (chunks) | stopped early |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for m, g in groups.items():
        reasons = "; ".join(f"{n} × {reason or 'no reason given'}" for reason, n in g["failure_reasons"].items())
        cells = [
            display.get(m, m),
            str(g["n_ok"] + g["n_failed"]),
            f"{g['n_failed']}" + (f": {reasons}" if reasons else ""),
            str(g["n_contact"]),
            str(g["n_violating"]),
            f"{g['n_rejecting']} ({g['chunks_rejected']})",
            str(g["n_stopped"]),
        ]
        lines.append("| " + " | ".join(cell.replace("|", "/") for cell in cells) + " |")
    return lines


def write_table(rows: Sequence[Mapping], path: str | os.PathLike, *, methods=None, objects=None, display=None) -> Path:
    """Write `format_table(rows)` to `path` (atomically); return the path."""
    path = Path(path)
    files.write_text(path, format_table(rows, methods=methods, objects=objects, display=display))
    return path


def write_summary(
    rows: Sequence[Mapping], path: str | os.PathLike, *, methods=None, objects=None, display=None, extra=None
) -> Path:
    """Write `summarize(rows)` (plus `extra` entries) as JSON to `path`; return the path."""
    path = Path(path)
    data = summarize(rows, methods=methods, objects=objects, display=display)
    data.update(extra or {})
    files.write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")
    return path
