"""JAX's persistent compilation cache (on by default for the CLI and the campaign), a counter of
XLA compilations, and deterministic GPU kernels (on for the CLI).

    path = compile_cache.enable()          # ~/.cache/osvp-jax/jax, $OSVP_JAX_CACHE, or None if "off"
    with compile_cache.CompileLog() as log:
        ...                                # log.compiles, log.cache_hits, log.compile_s

    compile_cache.deterministic_gpu()      # before the first computation: bit-identical GPU runs

The cache keeps XLA's compiled executables on disk, keyed by the lowered program, the backend and the
compiler flags, so a second process skips the compilations of the first; an executable read back is
the one that was written, so cached and uncached runs give bit-identical results. It grows with
every new program shape and is safe to delete.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import re
from pathlib import Path

ENV = "OSVP_JAX_CACHE"  # a folder for the cache, or "off" to disable it
OFF = ("off", "none", "0", "false", "no")
MIN_COMPILE_S = 0.0  # [s] compilations shorter than this are not written (JAX's default: 1 s; 0: every one)

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # every XLA compile request (hits included)
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
LOWER_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"
HIT_EVENT = "/jax/compilation_cache/cache_hits"
DETERMINISTIC_GPU = "xla_gpu_deterministic_ops"  # XLA flag: GPU reductions and scatters in a fixed order


def default_dir() -> Path:
    """$XDG_CACHE_HOME/osvp-jax/jax, else ~/.cache/osvp-jax/jax."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "osvp-jax" / "jax"


def resolve(path: str | os.PathLike | None = None) -> Path | None:
    """The cache folder: `path` if given, else $OSVP_JAX_CACHE, else `default_dir()`; None when the one
    that applies is "off" (or "none", "0", "false", "no")."""
    spec = os.environ.get(ENV) if path is None else path
    if spec is None or (isinstance(spec, str) and not spec.strip()):
        return default_dir()
    if str(spec).strip().lower() in OFF:
        return None
    return Path(spec).expanduser()


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent cache on in this process at `resolve(path)` (created if missing) and return
    the folder, or turn it off and return None. Call it before the first compilation; worker processes
    inherit it through $OSVP_JAX_CACHE. ValueError naming the folder if it cannot be created."""
    import jax

    folder = resolve(path)
    if folder is None:
        os.environ[ENV] = "off"
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"compile cache {folder}: cannot create the folder ({err.strerror})") from err
    folder = folder.resolve()
    os.environ[ENV] = str(folder)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return folder


def deterministic_gpu() -> bool:
    """Ask XLA for deterministic GPU kernels, so that two GPU runs of one job give bit-identical
    results (without it, reductions and scatter-adds sum in a varying order). No effect on the CPU.
    Appends --xla_gpu_deterministic_ops=true to $XLA_FLAGS unless $XLA_FLAGS names that flag already
    (the user's setting stands). Call it before JAX's first computation; worker processes inherit
    it. Returns whether the flag is on."""
    flags = os.environ.get("XLA_FLAGS", "")
    given = re.search(rf"--{DETERMINISTIC_GPU}(?:=(\S*))?", flags)
    if given is None:
        os.environ["XLA_FLAGS"] = f"{flags} --{DETERMINISTIC_GPU}=true".strip()
        return True
    return (given.group(1) or "true").lower() in ("true", "1")


@dataclasses.dataclass
class CompileLog:
    """Counts XLA compilations while open (a context manager), in total and per `stage` label:
    compiles (requests, persistent-cache hits included), cache_hits, compile_s (XLA compile or cache
    read [s]) and trace_s (tracing and lowering [s]); functions: compiles per (stage, function name);
    trace_functions: tracing and lowering [s] per (stage, function name), nested jitted functions
    counted in their own name and again in their caller's. Set `stage` to attribute what follows to it."""

    stage: str = "-"
    compiles: int = 0
    cache_hits: int = 0
    compile_s: float = 0.0
    trace_s: float = 0.0
    per_stage: dict = dataclasses.field(default_factory=dict)
    functions: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    trace_functions: collections.Counter = dataclasses.field(default_factory=collections.Counter)

    def _row(self) -> dict:
        return self.per_stage.setdefault(self.stage, {"compiles": 0, "cache_hits": 0, "compile_s": 0.0, "trace_s": 0.0})

    def _on_duration(self, event: str, duration: float, **kwargs) -> None:
        if event == COMPILE_EVENT:
            self.functions[self.stage, str(kwargs.get("fun_name", "?"))] += 1
            self.compiles += 1
            self.compile_s += duration
            row = self._row()
            row["compiles"] += 1
            row["compile_s"] += duration
        elif event in (TRACE_EVENT, LOWER_EVENT):
            name = str(kwargs.get("fun_name", "?"))
            self.trace_functions[self.stage, name.removeprefix("jit(").removesuffix(")")] += duration
            self.trace_s += duration
            self._row()["trace_s"] += duration

    def _on_event(self, event: str, **_) -> None:
        if event == HIT_EVENT:
            self.cache_hits += 1
            self._row()["cache_hits"] += 1

    def __enter__(self) -> CompileLog:
        import jax

        jax.monitoring.register_event_duration_secs_listener(self._on_duration)
        jax.monitoring.register_event_listener(self._on_event)
        return self

    def __exit__(self, *exc) -> None:
        import jax

        jax.monitoring.unregister_event_duration_listener(self._on_duration)
        jax.monitoring.unregister_event_listener(self._on_event)


__all__ = ["ENV", "CompileLog", "default_dir", "enable", "resolve"]
