"""The main job's time per stage (`osvp-jax run`: toy duck, ours, seed 0, defaults), split into XLA
compilation and the rest, for three runs: a first run in a fresh process with an empty persistent
compilation cache, a second run in the same process, and a run in a new process that reads the cache
the first one wrote. Also the execution's parts (replanning and checks, map updates, captures), the
real-time factor, and whether the cached run's executed joint path is bit-identical to the first.

    python benchmarks/end_to_end.py [--object toy_duck] [--seed 0] [--method ours] [--json PATH]
                                    [--cache-dir DIR]

Compilations are counted with `osvp_jax.compile_cache.CompileLog` (jax.monitoring events): "compiles"
counts XLA compile requests, persistent-cache hits included ("hits"); "compile s" is the time in XLA's
compiler or the cache read, "trace s" the tracing and lowering to MLIR before it. A stage's "run s" is
its wall time minus both. It also lists the functions that take the most tracing and lowering in the
cached run (what the persistent cache cannot save). The cache folder is a new temporary one unless
--cache-dir is given (then it is used as it is, so the first run may hit too).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# benchmarks/kinematics.py shares its name with the `kinematics` package: keep this folder off the path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


def one_run(obj: str, method: str, seed: int, log) -> dict:
    """Run the main job once in this process; wall, compile and trace seconds per stage."""
    from osvp_jax import experiment

    marks: list[tuple[str, float, int, float, float]] = []

    def mark(stage):
        marks.append((stage, time.perf_counter(), log.compiles, log.compile_s, log.trace_s))
        log.stage = stage

    def progress(stage, done=None, total=None):
        if not marks or marks[-1][0] != stage:
            mark(stage)

    mark("before the initial frame")
    t0 = time.perf_counter()
    out = experiment.run_trial(obj, method, seed, None, experiment.TrialConfig(), progress=progress, plots=False)
    mark("end")
    if out.status != "ok":
        raise SystemExit(f"the trial failed: {out.reason}")
    stages = {}
    for (name, t, c, cs, ts), (_, t1, c1, cs1, ts1) in zip(marks[:-1], marks[1:]):
        row = log.per_stage.get(name, {})
        stages[name] = {
            "wall_s": t1 - t,
            "compiles": c1 - c,
            "cache_hits": row.get("cache_hits", 0),
            "compile_s": cs1 - cs,
            "trace_s": ts1 - ts,
        }
    ex = out.result.execution
    return {
        "wall_s": time.perf_counter() - t0,
        "stages": stages,
        "execution_parts_s": {k: float(v) for k, v in ex.timings.items()},
        "n_waypoints": int(len(ex.q_initial)),
        "n_frames": int(len(ex.frame_index)),
        "realtime_factor": out.metrics["realtime_factor"],
        "realtime_factor_moving": out.metrics["realtime_factor_moving"],
        "metrics": {k: out.metrics[k] for k in ("n_views", "path_length_m", "mde_m", "moe", "coverage")},
        "functions": {f"{stage} | {name}": n for (stage, name), n in log.functions.most_common()},
        "trace_functions_s": {f"{stage} | {name}": t for (stage, name), t in log.trace_functions.most_common()},
        "_q": ex.q,
    }


def child(args) -> None:
    """One process: enable the cache at args.cache_dir, run `args.runs` times, write JSON."""
    t_import = time.perf_counter()
    import numpy as np

    from osvp_jax import compile_cache

    compile_cache.deterministic_gpu()  # as the CLI does
    compile_cache.enable(args.cache_dir)
    import_s = time.perf_counter() - t_import
    runs = []
    for _ in range(args.runs):
        with compile_cache.CompileLog() as log:
            runs.append(one_run(args.object, args.method, args.seed, log))
    np.save(args.child_out + ".q.npy", runs[0].pop("_q"))
    for r in runs[1:]:
        r.pop("_q")
    Path(args.child_out).write_text(json.dumps({"import_s": import_s, "runs": runs}))


def spawn(args, runs: int, out: Path) -> tuple[dict, float]:
    cmd = [
        sys.executable,
        __file__,
        "--child-out",
        str(out),
        "--runs",
        str(runs),
        "--object",
        args.object,
        "--method",
        args.method,
        "--seed",
        str(args.seed),
        "--cache-dir",
        str(args.cache_dir),
    ]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return json.loads(out.read_text()), time.perf_counter() - t0


def table(records: list[dict]) -> str:
    head = (
        "| run | stage | wall s | compile s | trace s | run s | compiles | hits |\n"
        "|---|---|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for rec in records:
        for name, st in rec["stages"].items():
            run_s = st["wall_s"] - st["compile_s"] - st["trace_s"]
            lines.append(
                f"| {rec['label']} | {name} | {st['wall_s']:.1f} | {st['compile_s']:.1f} | {st['trace_s']:.1f} | "
                f"{run_s:.1f} | {st['compiles']} | {st['cache_hits']} |"
            )
        tot = {
            k: sum(st[k] for st in rec["stages"].values())
            for k in ("wall_s", "compile_s", "trace_s", "compiles", "cache_hits")
        }
        lines.append(
            f"| {rec['label']} | **all** (process {rec['process_s']:.0f} s) | **{tot['wall_s']:.1f}** | "
            f"{tot['compile_s']:.1f} | {tot['trace_s']:.1f} | "
            f"{tot['wall_s'] - tot['compile_s'] - tot['trace_s']:.1f} | "
            f"{tot['compiles']} | {tot['cache_hits']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--object", default="toy_duck")
    ap.add_argument("--method", default="ours")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=Path("end_to_end.json"), help="output (default: end_to_end.json)")
    ap.add_argument("--cache-dir", type=Path, help="persistent cache folder (default: a new temporary one)")
    ap.add_argument("--runs", type=int, default=2, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_out:
        child(args)
        return 0
    import jax
    import numpy as np

    with tempfile.TemporaryDirectory(prefix="osvp_e2e_") as tmp:
        if args.cache_dir is None:
            args.cache_dir = Path(tmp) / "cache"
        first, first_s = spawn(args, 2, Path(tmp) / "first.json")
        cached, cached_s = spawn(args, 1, Path(tmp) / "cached.json")
        identical = bool(
            np.array_equal(np.load(Path(tmp) / "first.json.q.npy"), np.load(Path(tmp) / "cached.json.q.npy"))
        )
    records = [
        {"label": "first run", "process_s": first_s, **first["runs"][0]},
        {"label": "second run, same process", "process_s": float("nan"), **first["runs"][1]},
        {"label": "new process, cached", "process_s": cached_s, **cached["runs"][0]},
    ]
    print(table(records))
    for rec in records:
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in rec["execution_parts_s"].items())
        print(
            f"{rec['label']}: execution {rec['stages'].get('execution', {}).get('wall_s', float('nan')):.1f} s "
            f"({parts}; {rec['n_waypoints']} waypoints, {rec['n_frames']} frames), real-time factor "
            f"{rec['realtime_factor']:.2f}, once moving {rec['realtime_factor_moving']:.2f}"
        )
    print("most compiled in the first run (stage | function: compilations):")
    for name, n in list(records[0]["functions"].items())[:12]:
        print(f"  {name}: {n}")
    print("most tracing and lowering in the cached run (stage | function: s; nested ones count in their caller too):")
    for name, t in list(records[2]["trace_functions_s"].items())[:12]:
        print(f"  {name}: {t:.2f}")
    print(f"cached run's executed joint path bit-identical to the first: {identical}")
    meta = {
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
        "commit": _commit(),
        "object": args.object,
        "method": args.method,
        "seed": args.seed,
    }
    args.json.write_text(json.dumps({"meta": meta, "identical": identical, "records": records}, indent=1))
    print(f"wrote {args.json}")
    return 0


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
