"""Running trials: one trial's folder and its run (`trial_dir_for`, `execute_trial`, in the parent or in
a worker), the GPUs (`detect_gpus`) and the spawn worker pool pinning each worker to one (`WorkerPool`)."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import math
import multiprocessing
import multiprocessing.connection
import os
import re
import shutil
import subprocess
import threading
import traceback
from collections.abc import Sequence
from pathlib import Path

from osvp_jax import compile_cache
from osvp_jax.campaign.results import TrialFn, make_row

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


def execute_trial(trial_fn: TrialFn, obj: str, method: str, seed: int, trial_dir: str) -> dict:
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


def _exit_with_parent() -> None:
    """In a worker: end this process as soon as the campaign process that started it is gone (killed,
    or ended without shutting the pool down), so that no orphan goes on running an unrecorded trial."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])  # ready when the parent has exited
        os._exit(1)

    threading.Thread(target=watch, name="osvp-jax-parent-watch", daemon=True).start()


def _worker_init(counter, devices: tuple[str, ...], cache_dir: str | None, mem_fraction: float | None) -> None:
    """Runs first in every worker: watch the parent, take an index, pin the GPU, share the compilation cache."""
    _exit_with_parent()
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
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(compile_cache.MIN_COMPILE_S))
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


class WorkerPool:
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
