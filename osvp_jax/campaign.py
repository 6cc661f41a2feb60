"""Benchmark campaigns: many trials of several methods on several objects, resumable, tabulated as Table I.

A campaign is the plan objects x seeds x methods (Section V-B of the paper: every method is run from
the same random initial views of every object, here one initial view per seed, so the comparison is
paired). One trial is one call of an injected function

    trial_fn(object: str, method: str, seed: int, trial_dir: Path) -> dict

that runs a whole inspection and returns {"status": "ok" | "failed", "reason": str ("" when ok),
**{k: float for k in METRIC_KEYS}} (NaN metrics for a failed trial). This module knows nothing about
the pipeline: it plans, runs, records and tabulates.

Files in `out_dir`:
  results.csv   one row per trial, columns COLUMNS = object, method, seed, status, *METRIC_KEYS,
                reason (the issue's prefix, with the free-text reason last). Each row is appended,
                flushed and fsynced as its trial finishes, so a kill loses only the trials running;
                a torn last line (killed mid-write) is dropped on resume.
  table.md      Table I of the paper (rows = methods, columns = metrics, "mean ± SD" over the ok
                trials), for all objects pooled and per object; a pure function of the rows
                (`format_table`, `write_table`).
  summary.json  the same numbers, machine-readable (`summarize`, `write_summary`).
  trials/<object>/<method>/seed<NNNN>/   each trial's own folder (error.txt holds the traceback of a
                trial whose trial_fn raised).

Resuming: run the same call again. Trials already in results.csv are skipped (failed ones too,
unless retry_failed=True, which drops their rows and reruns them), so an interrupted campaign,
resumed, ends with the same rows (in another order) and the same table.md as one never stopped.
A results.csv recorded before a metric was added resumes too: it is rewritten with today's columns,
NaN in the new ones for the old rows.

Parallel trials (workers > 1) run in "spawn" worker processes (each imports jax afresh), so
trial_fn must be picklable: a module-level function or a functools.partial of one (no lambdas,
closures or functions defined in `__main__` of an interactive session). Worker i is pinned to GPU
devices[i % len(devices)] through CUDA_VISIBLE_DEVICES before it can initialise jax; workers sharing
one GPU get XLA_PYTHON_CLIENT_PREALLOCATE=false and an equal share of its memory
(XLA_PYTHON_CLIENT_MEM_FRACTION), unless those are set already. All workers share one persistent
JAX compilation cache (default out_dir/.jax_cache). Only the parent writes results.csv. A worker
that dies (segfault, abort, out of memory) breaks the pool: the trials it may have been running are
rerun one at a time in a fresh pool, and a trial that kills its worker alone is recorded as failed.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import math
import multiprocessing
import operator
import os
import pickle
import re
import shutil
import subprocess
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

from osvp_jax import files

#: The metrics every trial reports (NaN when failed). Units: m, m, 1 (1 - cos), 1/m^2, m^2, m, fraction,
#: m, count, s, s, m, m, count, count, count, 0/1. clearance_m is the robot's least distance from the
#: object (negative: it touched it); max_abs_e_dist_m the largest |e_dist| over the executed poses after
#: the first 10 cm of path; n_reconfigurations the initial path's IK branch switches; n_chunks_rejected
#: the chunks that failed their check before execution; joint_limit_violations executed poses outside
#: the limits; stopped_early 1 where the robot stopped before the path's end (a chunk failed its check
#: twice); coverage_estimate the planner's own estimate of coverage at the end (no ground truth, see
#: pipeline.online_views). Campaigns recorded before a metric existed read as NaN there.
METRIC_KEYS = (
    "path_length_m",
    "mde_m",
    "moe",
    "pdsa_per_m2",
    "chamfer_sq_m2",
    "chamfer_m",
    "coverage",
    "clearance_m",
    "n_views",
    "planning_s",
    "total_s",
    "d_star_m",
    "max_abs_e_dist_m",
    "n_reconfigurations",
    "n_chunks_rejected",
    "joint_limit_violations",
    "stopped_early",
    "coverage_estimate",
)
#: The columns of results.csv, in order.
COLUMNS = ("object", "method", "seed", "status", *METRIC_KEYS, "reason")
#: The methods of Table I: ours and the two baselines (as their papers describe them: straight paths,
#: images at the views), then the ablations: the paper's sliding window of 20, our initial path
#: executed as planned, and the baselines joined by our SLERP path with video capture.
VALID_METHODS = (
    "ours",
    "dm-osvp",
    "ma-scvp",
    "ours-online",
    "ours-paper",
    "ours-no-replan",
    "dm-osvp-video",
    "ma-scvp-video",
)
STATUSES = ("ok", "failed")

_DISPLAY = {
    "ours": "Ours",
    "ours-online": "Ours + online views",
    "dm-osvp": "DM-OSVP",
    "ma-scvp": "MA-SCVP",
    "ours-paper": "Ours, paper's window (20)",
    "ours-no-replan": "Ours without replanning",
    "dm-osvp-video": "DM-OSVP, our path and video",
    "ma-scvp-video": "MA-SCVP, our path and video",
}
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

TrialFn = Callable[[str, str, int, Path], Mapping]


@dataclasses.dataclass(frozen=True)
class CampaignResult:
    """What `run_campaign` did. `rows`: the plan's recorded rows in plan order (seed, object, method),
    each a dict with the keys COLUMNS (seed int, metrics float, the rest str)."""

    out_dir: Path
    rows: tuple[dict, ...]
    n_planned: int
    n_run: int  # trials run by this call
    n_skipped: int  # trials found already recorded in results.csv
    n_ok: int
    n_failed: int
    n_outside_plan: int  # rows of results.csv that belong to no trial of this plan (kept, not tabulated)
    results_csv: Path
    table_md: Path
    summary_json: Path

    @property
    def complete(self) -> bool:
        return len(self.rows) == self.n_planned


# --------------------------------------------------------------------------------------------------
# Objects


def resolve_objects(spec: str) -> list[str]:
    """Object names from a comma-separated list ("toy_duck,mug,bunny"), or from a directory: the
    names in its objects.json (see `osvp_jax.world.objects.shared_objects`), else the paths of the
    mesh files in it (sorted). ValueError for an empty spec, an empty name, or a directory without
    objects.json or mesh files."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"objects: expected a comma-separated list of names or a directory, got {spec!r}")
    path = Path(spec.strip()).expanduser()
    if path.is_dir():
        if (path / "objects.json").is_file():
            from osvp_jax.world.objects import shared_objects

            names = list(shared_objects(path))
            if not names:
                raise ValueError(f"objects: {path / 'objects.json'} lists no objects")
            return names
        suffixes = {".obj", ".ply", ".stl", ".off", ".glb", ".gltf", ".dae"}
        meshes = sorted(str(p) for p in path.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
        if not meshes:
            raise ValueError(f"objects: {path} has no objects.json and no mesh files ({', '.join(sorted(suffixes))})")
        return meshes
    names = [s.strip() for s in spec.split(",")]
    if any(not n for n in names):
        raise ValueError(f"objects: empty name in {spec!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"objects: repeated names in {spec!r}")
    return names


# --------------------------------------------------------------------------------------------------
# Rows: formatting, parsing, results.csv


def _key(row: Mapping) -> tuple[str, str, int]:
    return (row["object"], row["method"], int(row["seed"]))


def _one_line(text: str, limit: int = 500) -> str:
    text = re.sub(r"\s+", " ", str(text)).strip()
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _float(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def make_row(obj: str, method: str, seed: int, result: Mapping) -> dict:
    """A results.csv row (keys COLUMNS) from a trial_fn result; ValueError if it is malformed."""
    if not isinstance(result, Mapping):
        raise ValueError(f"trial_fn must return a dict, got {type(result).__name__}")
    status = result.get("status")
    if status not in STATUSES:
        raise ValueError(f"trial_fn returned status {status!r}; expected one of {STATUSES}")
    row = {"object": obj, "method": method, "seed": int(seed), "status": status}
    if status == "ok":
        missing = [k for k in METRIC_KEYS if k not in result]
        if missing:
            raise ValueError(f"trial_fn returned status 'ok' without the metrics {missing}")
        for k in METRIC_KEYS:
            try:
                row[k] = float(result[k])
            except (TypeError, ValueError) as err:
                raise ValueError(f"trial_fn returned a non-numeric {k}: {result[k]!r}") from err
    else:
        row.update({k: math.nan for k in METRIC_KEYS})
    row["reason"] = _one_line(result.get("reason", "") or "")
    return row


def _format_line(row: Mapping) -> str:
    buf = io.StringIO()
    fields = [row["object"], row["method"], str(int(row["seed"])), row["status"]]
    fields += [repr(float(row[k])) for k in METRIC_KEYS]  # repr round-trips exactly; "nan" for NaN
    fields.append(row["reason"])
    csv.writer(buf, lineterminator="\n").writerow(fields)
    return buf.getvalue()


def _header_line() -> str:
    return ",".join(COLUMNS) + "\n"


def _is_campaign_header(header: Sequence[str]) -> bool:
    """COLUMNS, or those of a campaign recorded before some metrics existed (COLUMNS less some of
    METRIC_KEYS, in order): its rows read with NaN for the missing metrics."""
    metrics = list(header[4:-1])
    return (
        tuple(header[:4]) == COLUMNS[:4]
        and header[-1:] == ["reason"]
        and metrics == [k for k in METRIC_KEYS if k in metrics]
    )


def _parse_rows(text: str, path: Path) -> list[dict]:
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        return []
    if not _is_campaign_header(header):
        raise ValueError(
            f"{path} has the columns {header}, not those of a campaign ({list(COLUMNS)}); "
            "it was left as it is: use another out_dir or move the file away"
        )
    rows = []
    for fields in reader:
        line = reader.line_num
        if len(fields) != len(header):
            raise ValueError(f"{path}, line {line}: expected {len(header)} fields, got {len(fields)}")
        row = {k: "nan" for k in METRIC_KEYS} | dict(zip(header, fields))
        row = {k: row[k] for k in COLUMNS}
        try:
            row["seed"] = int(row["seed"])
            for k in METRIC_KEYS:
                row[k] = float(row[k])
        except ValueError as err:
            raise ValueError(f"{path}, line {line}: {err}") from err
        if row["status"] not in STATUSES:
            raise ValueError(f"{path}, line {line}: status {row['status']!r} is not one of {STATUSES}")
        rows.append(row)
    return rows


def read_results(path: str | os.PathLike) -> list[dict]:
    """The rows of a results.csv (file order; a torn last line is ignored): dicts with keys COLUMNS
    (NaN for the metrics a file recorded before they existed lacks). ValueError naming the file for
    other columns or a malformed line."""
    path = Path(path)
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
        if not data and not _header_line().encode().startswith(path.read_bytes()):
            raise ValueError(f"{path} is not a campaign's results.csv (its first line is not {_header_line()!r})")
    return _parse_rows(data.decode("utf-8"), path)


def _write_rows(path: Path, rows: Iterable[Mapping]) -> None:
    """Replace the results.csv at `path` with the header and `rows` (atomically)."""
    files.write_text(path, _header_line() + "".join(_format_line(r) for r in rows))


def _load_for_resume(path: Path) -> tuple[list[dict], bool]:
    """Rows of an existing results.csv, deduplicated (the last row of a trial wins); whether the
    file must be rewritten (a torn last line, duplicates, or an older campaign's columns)."""
    if not path.exists():
        return [], True
    raw = path.read_bytes()
    rows = read_results(path)
    dirty = bool(raw) and not raw.endswith(b"\n")
    by_key = {}
    for row in rows:
        by_key[_key(row)] = row
    dirty |= len(by_key) != len(rows) or not raw or not raw.startswith(_header_line().encode())  # older columns
    return list(by_key.values()), dirty


# --------------------------------------------------------------------------------------------------
# Table I and the summary (pure functions of the rows)


def _orders(rows: Sequence[Mapping], methods, objects) -> tuple[list[str], list[str]]:
    present_m = {r["method"] for r in rows}
    present_o = {r["object"] for r in rows}
    if methods is None:
        methods = [m for m in VALID_METHODS if m in present_m] + sorted(present_m - set(VALID_METHODS))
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
    rows: Sequence[Mapping], *, methods: Sequence[str] | None = None, objects: Sequence[str] | None = None
) -> dict:
    """Per method, over the ok trials of all objects pooled ("overall") and of each object: n_ok,
    n_failed, and mean, SD (sample, ddof=1; None for fewer than 2) and n of every metric (non-finite
    values left out), n_contact (ok trials with clearance_m < 0), and the failure reasons and their
    counts. Orders: `methods` (default: Table I's, then the others sorted) and `objects` (default
    sorted); groups without rows are left out."""
    methods, objects = _orders(rows, methods, objects)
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


def _markdown(groups: Mapping[str, dict], columns) -> list[str]:
    head = ["Method", "n ok / failed", *(title for _, title in columns)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * len(columns)) + "|"]
    for m, g in groups.items():
        cells = [_DISPLAY.get(m, m), f"{g['n_ok']} / {g['n_failed']}"]
        cells += [str(g[k]) if k in g else _cell(g["metrics"][k]) for k, _ in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def format_table(
    rows: Sequence[Mapping], *, methods: Sequence[str] | None = None, objects: Sequence[str] | None = None
) -> str:
    """Table I of the paper as Markdown: rows = methods, columns = L [m], MDE [m], MOE, PDSA [1/m²],
    CD [m²], each "mean ± SD" over the ok trials (SD sample, "–" for fewer than 2), with the counts
    of ok and failed trials; then the further metrics (CD as a distance, coverage, the robot's clearance
    from the object and how many trials touched it, views, timings, d*);
    for all objects pooled, then per object. A pure function of the rows (see `summarize`)."""
    s = summarize(rows, methods=methods, objects=objects)
    out = ["# Table I: comparison of the methods", ""]
    out.append(f"{s['n_rows']} trials; mean ± SD over the ok trials (SD with ddof=1; – where undefined).")
    out.append("L: path length; MDE/MOE: mean distance/orientation error (Eqs. 3, 5); PDSA: surface rays per m²;")
    out.append("CD: Chamfer distance (mean squared nearest-neighbour distance, both ways).")
    sections = [("All objects", s["overall"])] + [(f"Object: {o}", s["per_object"][o]) for o in s["objects"]]
    for i, (title, groups) in enumerate(sections):
        if not groups:
            continue
        out += ["", f"## {title}", ""]
        out += _markdown(groups, _TABLE_I)
        out += [""]
        out += _markdown(groups, _FURTHER)
        if i == 0:
            out += ["", "## Reliability (all objects)", ""] + _reliability(groups)
    return "\n".join(out) + "\n"


def _reliability(groups: Mapping[str, dict]) -> list[str]:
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
            _DISPLAY.get(m, m),
            str(g["n_ok"] + g["n_failed"]),
            f"{g['n_failed']}" + (f": {reasons}" if reasons else ""),
            str(g["n_contact"]),
            str(g["n_violating"]),
            f"{g['n_rejecting']} ({g['chunks_rejected']})",
            str(g["n_stopped"]),
        ]
        lines.append("| " + " | ".join(cell.replace("|", "/") for cell in cells) + " |")
    return lines


def write_table(rows: Sequence[Mapping], path: str | os.PathLike, *, methods=None, objects=None) -> Path:
    """Write `format_table(rows)` to `path` (atomically); return the path."""
    path = Path(path)
    files.write_text(path, format_table(rows, methods=methods, objects=objects))
    return path


def write_summary(rows: Sequence[Mapping], path: str | os.PathLike, *, methods=None, objects=None, extra=None) -> Path:
    """Write `summarize(rows)` (plus `extra` entries) as JSON to `path`; return the path."""
    path = Path(path)
    data = summarize(rows, methods=methods, objects=objects)
    data.update(extra or {})
    files.write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")
    return path


# --------------------------------------------------------------------------------------------------
# Running one trial (in the parent or in a worker)


def _slug(name: str) -> str:
    base = Path(name).name if ("/" in name or os.sep in name) else name
    slug = re.sub(r"[^A-Za-z0-9._-]+", "_", base).strip("._") or "object"
    if slug != name:
        slug += "-" + hashlib.sha1(name.encode()).hexdigest()[:8]
    return slug


def trial_dir_for(out_dir: str | os.PathLike, obj: str, method: str, seed: int) -> Path:
    """The folder of one trial: out_dir/trials/<object>/<method>/seed<NNNN> (object names that are
    paths or hold odd characters become a safe name plus a short hash)."""
    return Path(out_dir) / "trials" / _slug(obj) / _slug(method) / f"seed{int(seed):04d}"


def _execute(trial_fn: TrialFn, obj: str, method: str, seed: int, trial_dir: str) -> dict:
    """Run one trial; an exception of trial_fn (or a malformed result) becomes a failed row, with
    the traceback in trial_dir/error.txt. KeyboardInterrupt and SystemExit propagate."""
    tdir = Path(trial_dir)
    tdir.mkdir(parents=True, exist_ok=True)
    error_file = tdir / "error.txt"
    with contextlib.suppress(FileNotFoundError):
        error_file.unlink()
    try:
        return make_row(obj, method, seed, trial_fn(obj, method, seed, tdir))
    except Exception as err:  # any failure of a trial is recorded, and the campaign goes on
        error_file.write_text(traceback.format_exc())
        return make_row(obj, method, seed, {"status": "failed", "reason": f"{type(err).__name__}: {err}"})


# --------------------------------------------------------------------------------------------------
# Workers


def detect_gpus() -> list[str]:
    """GPU ids for pinning workers, found without importing jax: $CUDA_VISIBLE_DEVICES if set (""
    means none), else one per line of `nvidia-smi -L`, else [] (no GPU)."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [d.strip() for d in env.split(",") if d.strip() and d.strip() != "-1"]
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return []
    try:
        out = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=20, check=False).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [str(i) for i in range(sum(line.startswith("GPU ") for line in out.splitlines()))]


def _worker_init(counter, devices: tuple[str, ...], cache_dir: str | None, mem_fraction: float | None) -> None:
    """Runs first in every worker: take an index, pin the GPU, share the compilation cache."""
    with counter.get_lock():
        index = counter.value
        counter.value += 1
    os.environ["OSVP_CAMPAIGN_WORKER"] = str(index)
    if devices:
        os.environ["CUDA_VISIBLE_DEVICES"] = devices[index % len(devices)]
    if mem_fraction is not None:
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
        os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{mem_fraction:.3f}")
    if cache_dir:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = cache_dir
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
        import sys

        if "jax" in sys.modules:  # imported already (e.g. by the parent's __main__): jax read its env then
            import jax

            jax.config.update("jax_compilation_cache_dir", cache_dir)
            jax.config.update(
                "jax_persistent_cache_min_compile_time_secs",
                float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
            )


#: A worker process is replaced after this many trials: XLA's CPU code of every program a process
#: compiled stays mapped, and a process that ran ~30 trials exhausted the kernel's map limit
#: (vm.max_map_count 65530: "LLVM ERROR: Unable to allocate section memory").
TRIALS_PER_WORKER = 8


class _Pool:
    """A spawn process pool whose workers are numbered 0, 1, ... (continuing after a restart)."""

    def __init__(self, workers: int, devices: Sequence[str], cache_dir: str | None):
        ctx = multiprocessing.get_context("spawn")
        self._ctx, self._workers, self._devices, self._cache_dir = ctx, workers, tuple(devices), cache_dir
        self._counter = ctx.Value("i", 0)
        per_gpu = math.ceil(workers / len(devices)) if devices else 0
        self._mem_fraction = 0.9 / per_gpu if per_gpu > 1 else None
        self.executor = self._new()

    def _new(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(
            max_workers=self._workers,
            max_tasks_per_child=TRIALS_PER_WORKER,
            mp_context=self._ctx,
            initializer=_worker_init,
            initargs=(self._counter, self._devices, self._cache_dir, self._mem_fraction),
        )

    def restart(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
        self.executor = self._new()

    def close(self, wait: bool) -> None:
        """Shut the pool down; without waiting (on an interruption), end its worker processes too."""
        processes = list((getattr(self.executor, "_processes", None) or {}).values())
        self.executor.shutdown(wait=wait, cancel_futures=True)
        if not wait:
            for proc in processes:
                if proc.is_alive():
                    proc.terminate()
            for proc in processes:
                proc.join(timeout=10)


# --------------------------------------------------------------------------------------------------
# The campaign


def _check_plan(objects, methods, trials, seeds, valid_methods, workers) -> tuple[list[str], list[str], list[int], int]:
    objects, methods = list(objects), list(methods)
    if not objects or not all(isinstance(o, str) and o.strip() and "\n" not in o for o in objects):
        raise ValueError(f"objects must be a non-empty list of non-empty names, got {objects!r}")
    if len(set(objects)) != len(objects):
        raise ValueError(f"objects has repeated names: {objects}")
    if not methods:
        raise ValueError("methods must name at least one method")
    unknown = [m for m in methods if m not in valid_methods]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; valid methods: {list(valid_methods)}")
    if len(set(methods)) != len(methods):
        raise ValueError(f"methods has repeated names: {methods}")
    n_trials = _integer(trials)
    if n_trials is None or n_trials < 1:
        raise ValueError(f"trials must be an integer >= 1, got {trials!r}")
    trials = n_trials
    if seeds is None:
        seeds = list(range(trials))
    else:
        given = list(seeds)
        seeds = [_integer(s) for s in given]
        if len(seeds) != trials:
            raise ValueError(f"seeds must give one seed per trial ({trials}), got {len(seeds)}")
        if any(s is None or s < 0 for s in seeds):
            raise ValueError(f"seeds must be non-negative integers, got {given!r}")
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds has repeated values: {seeds}")
    n_workers = _integer(workers)
    if n_workers is None or n_workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    return objects, methods, seeds, n_workers


def _integer(x) -> int | None:
    """x as a Python int if it is an integer (Python or NumPy, not bool), else None."""
    if isinstance(x, bool):
        return None
    try:
        return operator.index(x)
    except TypeError:
        return None


@contextlib.contextmanager
def _lock(out_dir: Path):
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with open(out_dir / ".campaign.lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"{out_dir}: another campaign is running in this folder") from None
        yield


def rewrite_results(out_dir: str | os.PathLike, rows: Sequence[Mapping], *, methods=None, objects=None) -> Path:
    """Replace out_dir/results.csv with `rows` (today's columns) and write table.md and summary.json
    from them, under the folder's campaign lock (used to re-measure recorded trials); returns the CSV."""
    out_dir = Path(out_dir)
    with _lock(out_dir):
        csv_path = out_dir / "results.csv"
        _write_rows(csv_path, rows)
        write_table(rows, out_dir / "table.md", methods=methods, objects=objects)
        old = out_dir / "summary.json"
        keep = {
            k: v
            for k, v in (json.loads(old.read_text()) if old.exists() else {}).items()
            if k in ("n_planned", "complete")
        }
        write_summary(rows, old, methods=methods, objects=objects, extra=keep)
    return csv_path


def run_campaign(
    objects: Sequence[str],
    methods: Sequence[str],
    trials: int,
    out_dir: str | os.PathLike,
    trial_fn: TrialFn,
    *,
    seeds: Sequence[int] | None = None,
    workers: int = 1,
    progress: bool = True,
    retry_failed: bool = False,
    valid_methods: Sequence[str] = VALID_METHODS,
    devices: Sequence[str | int] | None = None,
    compile_cache_dir: str | os.PathLike | None | bool = None,
) -> CampaignResult:
    """Run (or resume) the campaign objects x seeds x methods and write results.csv, table.md, summary.json.

    Args:
      objects: object names (or mesh paths) handed to trial_fn; see `resolve_objects`.
      methods: names among `valid_methods` (Table I's "ours", "dm-osvp", "ma-scvp" by default).
      trials: trials per object and method; trial i uses seeds[i] (default seed i), the same seed
        for every method, so the methods start from the same initial view (paired).
      out_dir: the campaign's folder (created); an existing results.csv there is resumed.
      trial_fn: trial_fn(object, method, seed, trial_dir) -> dict (see the module docstring);
        picklable when workers > 1.
      workers: trials run at once, in spawn worker processes when > 1, each replaced after
        TRIALS_PER_WORKER trials (1: in this process, which a campaign of ~30 trials can take past
        the kernel's memory-map limit; resume it, or use 2 or more).
      progress: show a tqdm bar (done/total, failures, ETA) on stderr.
      retry_failed: rerun the trials recorded as failed (their rows are replaced).
      devices: GPU ids to pin workers to (worker i gets devices[i % n]); None: `detect_gpus()`;
        [] for no pinning.
      compile_cache_dir: the workers' shared persistent JAX compilation cache; None:
        out_dir/.jax_cache; False: none. Not applied when workers == 1.

    The work runs in the order seed, object, method, so an interrupted campaign leaves whole
    (object, seed) groups, every object with (nearly) the same initial views. Returns a
    `CampaignResult`. Raises ValueError for an unknown method, trials < 1, or an
    out_dir/results.csv with other columns (left untouched);
    KeyboardInterrupt (and other BaseExceptions) stop the campaign after writing the table of what
    is done; the rows of finished trials are kept.
    """
    objects, methods, seeds, workers = _check_plan(objects, methods, trials, seeds, tuple(valid_methods), workers)
    if workers > 1:
        try:
            pickle.dumps(trial_fn)
        except Exception as err:  # pickle raises several types
            raise ValueError(
                "trial_fn must be picklable when workers > 1 (a module-level function or a "
                f"functools.partial of one): {type(err).__name__}: {err}"
            ) from err
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, table_path, summary_path = out_dir / "results.csv", out_dir / "table.md", out_dir / "summary.json"
    plan = [(o, m, s) for s in seeds for o in objects for m in methods]
    order = {k: i for i, k in enumerate(plan)}

    with _lock(out_dir):
        rows, dirty = _load_for_resume(csv_path)  # ValueError (file untouched) for other columns
        if retry_failed:
            n_before = len(rows)
            rows = [r for r in rows if not (r["status"] == "failed" and _key(r) in order)]
            dirty |= len(rows) != n_before
        if dirty:
            _write_rows(csv_path, rows)
        done = {_key(r): r for r in rows}
        todo = [k for k in plan if k not in done]
        n_skipped = len(plan) - len(todo)
        n_outside = sum(1 for k in done if k not in order)

        def finish(extra_complete: bool) -> list[dict]:
            plan_rows = sorted((r for k, r in done.items() if k in order), key=lambda r: order[_key(r)])
            write_table(plan_rows, table_path, methods=methods, objects=objects)
            write_summary(
                plan_rows,
                summary_path,
                methods=methods,
                objects=objects,
                extra={"n_planned": len(plan), "complete": extra_complete and len(plan_rows) == len(plan)},
            )
            return plan_rows

        bar = _progress_bar(
            len(plan), n_skipped, sum(r["status"] == "failed" for k, r in done.items() if k in order), progress
        )
        n_run = 0
        completed = False
        try:
            with open(csv_path, "a", newline="", encoding="utf-8") as f:

                def record(row: dict) -> None:
                    nonlocal n_run
                    f.write(_format_line(row))
                    f.flush()
                    os.fsync(f.fileno())
                    done[_key(row)] = row
                    n_run += 1
                    bar.update(row["status"] == "failed")

                if workers == 1:
                    for o, m, s in todo:
                        record(_execute(trial_fn, o, m, s, str(trial_dir_for(out_dir, o, m, s))))
                elif todo:
                    _run_parallel(todo, trial_fn, out_dir, workers, devices, compile_cache_dir, record)
            completed = True
        finally:
            bar.close()
            plan_rows = finish(completed)

    n_failed = sum(r["status"] == "failed" for r in plan_rows)
    return CampaignResult(
        out_dir=out_dir,
        rows=tuple(plan_rows),
        n_planned=len(plan),
        n_run=n_run,
        n_skipped=n_skipped,
        n_ok=len(plan_rows) - n_failed,
        n_failed=n_failed,
        n_outside_plan=n_outside,
        results_csv=csv_path,
        table_md=table_path,
        summary_json=summary_path,
    )


def _run_parallel(todo, trial_fn, out_dir: Path, workers: int, devices, compile_cache_dir, record) -> None:
    """Keep `workers` trials in flight, submitted in plan order; record each as it finishes. After a
    worker death, the trials that were in flight rerun one at a time; one that dies alone fails."""
    devices = detect_gpus() if devices is None else [str(d) for d in devices]
    if compile_cache_dir is None or compile_cache_dir is True:
        compile_cache_dir = out_dir / ".jax_cache"
    cache = str(Path(compile_cache_dir).resolve()) if compile_cache_dir else None
    if cache:
        Path(cache).mkdir(parents=True, exist_ok=True)
    pool = _Pool(workers, devices, cache)
    queue = list(todo)  # trials not yet submitted, in plan order
    suspects: list = []  # trials in flight when a worker died: rerun alone
    running: dict[cf.Future, tuple] = {}
    progress_since_restart, futile_restarts = False, 0

    def take(fut: cf.Future, key, alone: bool, broken: list) -> None:
        nonlocal progress_since_restart
        err = fut.exception()
        if err is None:
            record(fut.result())
            progress_since_restart = True
        elif isinstance(err, cf.process.BrokenProcessPool):
            broken.append((key, alone))
        else:  # KeyboardInterrupt, SystemExit, ... raised in the worker: stop the campaign
            raise err

    ok_exit = False
    try:
        while queue or suspects or running:
            broken: list = []
            source = suspects
            try:
                if not running and suspects:
                    key = suspects.pop(0)
                    running[_submit(pool, trial_fn, out_dir, key)] = (key, True)
                source = queue
                while not suspects and queue and len(running) < workers:
                    key = queue.pop(0)
                    running[_submit(pool, trial_fn, out_dir, key)] = (key, False)
            except (cf.process.BrokenProcessPool, OSError):  # the pool died before this submission
                # (OSError: its wake-up pipe was closed already); submit the trial again to a new pool
                source.insert(0, key)
                broken.append(None)
            if not broken:
                finished, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for fut in [f for f in running if f in finished]:
                    take(fut, *running.pop(fut), broken)
            if broken:  # the whole pool is gone: its other futures end (soon) too
                rest, _ = cf.wait(running)
                for fut in list(running):
                    take(fut, *running.pop(fut), broken)
                for item in broken:
                    if item is None:
                        continue
                    key, alone = item
                    if alone:
                        o, m, s = key
                        record(make_row(o, m, s, {"status": "failed", "reason": _DIED}))
                        progress_since_restart = True
                    else:
                        suspects.append(key)
                suspects.sort(key=todo.index)
                futile_restarts = 0 if progress_since_restart else futile_restarts + 1
                if futile_restarts >= 3:
                    raise RuntimeError("the campaign's worker processes keep dying before they finish any trial")
                progress_since_restart = False
                pool.restart()
        ok_exit = True
    finally:
        pool.close(wait=ok_exit)


_DIED = "the worker process died (crash, abort or out of memory) while running this trial"


def _submit(pool: _Pool, trial_fn, out_dir: Path, key) -> cf.Future:
    o, m, s = key
    return pool.executor.submit(_execute, trial_fn, o, m, s, str(trial_dir_for(out_dir, o, m, s)))


class _NoBar:
    def update(self, failed: bool) -> None:
        pass

    def close(self) -> None:
        pass


class _Bar:
    def __init__(self, total: int, initial: int, failed: int):
        from tqdm import tqdm

        self._failed = failed
        self._bar = tqdm(total=total, initial=initial, desc="campaign", unit="trial", dynamic_ncols=True)
        self._bar.set_postfix(failed=failed)

    def update(self, failed: bool) -> None:
        self._failed += int(failed)
        self._bar.set_postfix(failed=self._failed, refresh=False)
        self._bar.update(1)

    def close(self) -> None:
        self._bar.close()


def _progress_bar(total: int, initial: int, failed: int, enabled: bool):
    return _Bar(total, initial, failed) if enabled else _NoBar()
