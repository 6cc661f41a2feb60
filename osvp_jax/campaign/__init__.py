"""Benchmark campaigns: many trials of several methods on several objects, resumable, tabulated as Table I.

A campaign is the plan objects x seeds x methods (Section V-B of the paper: every method is run from
the same random initial views of every object, here one initial view per seed, so the comparison is
paired). One trial is one call of an injected function

    trial_fn(object: str, method: str, seed: int, trial_dir: Path) -> dict

that runs a whole inspection and returns {"status": "ok" | "failed", "reason": str ("" when ok),
**{k: float for k in METRIC_KEYS}} (NaN metrics for a failed trial). This package knows nothing about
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

Modules: `results` (the columns, rows and results.csv: writing, reading, resuming), `table` (Table I
and the summary), `pool` (one trial's run, the GPUs, the worker pool), `runner` (the objects, the plan,
the lock and the run loop: `run_campaign`, `rewrite_results`). Everything public is importable from
`osvp_jax.campaign` itself.
"""

from osvp_jax.campaign.pool import TRIALS_PER_WORKER, WorkerPool, detect_gpus, execute_trial, trial_dir_for
from osvp_jax.campaign.results import (
    COLUMNS,
    METRIC_KEYS,
    STATUSES,
    TrialFn,
    format_line,
    header_line,
    load_for_resume,
    make_row,
    read_results,
    row_key,
    write_rows,
)
from osvp_jax.campaign.runner import CampaignResult, resolve_objects, rewrite_results, run_campaign
from osvp_jax.campaign.table import FAR_E_DIST, format_table, summarize, write_summary, write_table

__all__ = [
    "COLUMNS",
    "FAR_E_DIST",
    "METRIC_KEYS",
    "STATUSES",
    "TRIALS_PER_WORKER",
    "CampaignResult",
    "TrialFn",
    "WorkerPool",
    "detect_gpus",
    "execute_trial",
    "format_line",
    "format_table",
    "header_line",
    "load_for_resume",
    "make_row",
    "read_results",
    "resolve_objects",
    "rewrite_results",
    "row_key",
    "run_campaign",
    "summarize",
    "trial_dir_for",
    "write_rows",
    "write_summary",
    "write_table",
]
