"""The campaign: the objects (`resolve_objects`), the plan's checks, the folder's lock, the run loop
(`run_campaign`, sequential or over the worker pool, with its progress bar) and `rewrite_results`."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import json
import operator
import os
import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path

from osvp_jax.campaign.pool import WorkerPool, detect_gpus, execute_trial, trial_dir_for
from osvp_jax.campaign.results import (
    TrialFn,
    format_line,
    load_for_resume,
    make_row,
    row_key,
    write_rows,
)
from osvp_jax.campaign.table import write_summary, write_table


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
# The campaign


def _check_plan(objects, methods, trials, seeds, valid_methods, workers) -> tuple[list[str], list[str], list[int], int]:
    objects, methods = list(objects), list(methods)
    if not objects or not all(isinstance(o, str) and o.strip() and "\n" not in o for o in objects):
        raise ValueError(f"objects must be a non-empty list of non-empty names, got {objects!r}")
    if len(set(objects)) != len(objects):
        raise ValueError(f"objects has repeated names: {objects}")
    if not methods:
        raise ValueError("methods must name at least one method")
    if not all(isinstance(m, str) and m.strip() and "\n" not in m for m in methods):
        raise ValueError(f"methods must be non-empty names, got {methods!r}")
    unknown = [] if valid_methods is None else [m for m in methods if m not in valid_methods]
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


def rewrite_results(
    out_dir: str | os.PathLike, rows: Sequence[Mapping], *, methods=None, objects=None, display=None
) -> Path:
    """Replace out_dir/results.csv with `rows` (today's columns) and write table.md and summary.json
    from them (`display`: see `format_table`), under the folder's campaign lock (used to re-measure
    recorded trials); returns the CSV."""
    out_dir = Path(out_dir)
    with _lock(out_dir):
        csv_path = out_dir / "results.csv"
        write_rows(csv_path, rows)
        write_table(rows, out_dir / "table.md", methods=methods, objects=objects, display=display)
        old = out_dir / "summary.json"
        keep = {
            k: v
            for k, v in (json.loads(old.read_text()) if old.exists() else {}).items()
            if k in ("n_planned", "complete")
        }
        write_summary(rows, old, methods=methods, objects=objects, display=display, extra=keep)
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
    valid_methods: Sequence[str] | None = None,
    display: Mapping[str, str] | None = None,
    devices: Sequence[str | int] | None = None,
    compile_cache_dir: str | os.PathLike | None | bool = None,
) -> CampaignResult:
    """Run (or resume) the campaign objects x seeds x methods and write results.csv, table.md, summary.json.

    Args:
      objects: object names (or mesh paths) handed to trial_fn; see `resolve_objects`.
      methods: method names handed to trial_fn; with `valid_methods`, names among those.
      trials: trials per object and method; trial i uses seeds[i] (default seed i), the same seed
        for every method, so the methods start from the same initial view (paired).
      out_dir: the campaign's folder (created); an existing results.csv there is resumed.
      trial_fn: trial_fn(object, method, seed, trial_dir) -> dict (see the package docstring);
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
      valid_methods: the method names a campaign may run (None: any name); others are a ValueError.
      display: table.md's title of a method's rows (default: its name); see `format_table`.

    The work runs in the order seed, object, method, so an interrupted campaign leaves whole
    (object, seed) groups, every object with (nearly) the same initial views. Returns a
    `CampaignResult`. Raises ValueError for an unknown method, trials < 1, or an
    out_dir/results.csv with other columns (left untouched);
    KeyboardInterrupt (and other BaseExceptions) stop the campaign after writing the table of what
    is done; the rows of finished trials are kept.
    """
    valid = None if valid_methods is None else tuple(valid_methods)
    objects, methods, seeds, workers = _check_plan(objects, methods, trials, seeds, valid, workers)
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
        rows, dirty = load_for_resume(csv_path)  # ValueError (file untouched) for other columns
        if retry_failed:
            n_before = len(rows)
            rows = [r for r in rows if not (r["status"] == "failed" and row_key(r) in order)]
            dirty |= len(rows) != n_before
        if dirty:
            write_rows(csv_path, rows)
        done = {row_key(r): r for r in rows}
        todo = [k for k in plan if k not in done]
        n_skipped = len(plan) - len(todo)
        n_outside = sum(1 for k in done if k not in order)

        def finish(extra_complete: bool) -> list[dict]:
            plan_rows = sorted((r for k, r in done.items() if k in order), key=lambda r: order[row_key(r)])
            write_table(plan_rows, table_path, methods=methods, objects=objects, display=display)
            write_summary(
                plan_rows,
                summary_path,
                methods=methods,
                objects=objects,
                display=display,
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
                    f.write(format_line(row))
                    f.flush()
                    os.fsync(f.fileno())
                    done[row_key(row)] = row
                    n_run += 1
                    bar.update(row["status"] == "failed")

                if workers == 1:
                    for o, m, s in todo:
                        record(execute_trial(trial_fn, o, m, s, str(trial_dir_for(out_dir, o, m, s))))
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
    pool = WorkerPool(workers, devices, cache)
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


def _submit(pool: WorkerPool, trial_fn, out_dir: Path, key) -> cf.Future:
    o, m, s = key
    return pool.executor.submit(execute_trial, trial_fn, o, m, s, str(trial_dir_for(out_dir, o, m, s)))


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
