"""results.csv: the metrics and columns of a trial's row, making rows from trial results, and
writing, reading and resuming the CSV (`make_row`, `format_line`, `read_results`, `write_rows`,
`load_for_resume`)."""

from __future__ import annotations

import csv
import io
import math
import os
import re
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
STATUSES = ("ok", "failed")

#: trial_fn(object, method, seed, trial_dir) -> dict (see the package docstring).
TrialFn = Callable[[str, str, int, Path], Mapping]


# --------------------------------------------------------------------------------------------------
# Rows: formatting, parsing, results.csv


def row_key(row: Mapping) -> tuple[str, str, int]:
    """A row's trial: (object, method, seed)."""
    return (row["object"], row["method"], int(row["seed"]))


def _one_line(text: str, limit: int = 500) -> str:
    text = re.sub(r"\s+", " ", str(text)).strip()
    return text if len(text) <= limit else text[: limit - 3] + "..."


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


def format_line(row: Mapping) -> str:
    """One row as a line of results.csv (newline-terminated; metrics as repr, which round-trips)."""
    buf = io.StringIO()
    fields = [row["object"], row["method"], str(int(row["seed"])), row["status"]]
    fields += [repr(float(row[k])) for k in METRIC_KEYS]  # repr round-trips exactly; "nan" for NaN
    fields.append(row["reason"])
    csv.writer(buf, lineterminator="\n").writerow(fields)
    return buf.getvalue()


def header_line() -> str:
    """The header line of results.csv (COLUMNS, newline-terminated)."""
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
        if not data and not header_line().encode().startswith(path.read_bytes()):
            raise ValueError(f"{path} is not a campaign's results.csv (its first line is not {header_line()!r})")
    return _parse_rows(data.decode("utf-8"), path)


def write_rows(path: Path, rows: Iterable[Mapping]) -> None:
    """Replace the results.csv at `path` with the header and `rows` (atomically)."""
    files.write_text(path, header_line() + "".join(format_line(r) for r in rows))


def load_for_resume(path: Path) -> tuple[list[dict], bool]:
    """Rows of an existing results.csv, deduplicated (the last row of a trial wins); whether the
    file must be rewritten (a torn last line, duplicates, or an older campaign's columns)."""
    if not path.exists():
        return [], True
    raw = path.read_bytes()
    rows = read_results(path)
    dirty = bool(raw) and not raw.endswith(b"\n")
    by_key = {}
    for row in rows:
        by_key[row_key(row)] = row
    dirty |= len(by_key) != len(rows) or not raw or not raw.startswith(header_line().encode())  # older columns
    return list(by_key.values()), dirty
