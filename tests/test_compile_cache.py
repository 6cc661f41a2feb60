"""The persistent compilation cache (osvp_jax.compile_cache): where it lives, that a run reading it
gives bit-identical results to one compiling afresh (and so that a trial is deterministic across
processes), and the compile counter."""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from osvp_jax import compile_cache
from tests.conftest import cli_run

TIMES = ("planning_s", "total_s", "realtime_factor", "startup_s", "realtime_factor_moving", "timings_s")  # may differ


def _outputs(out: Path) -> tuple[dict, np.ndarray]:
    return json.loads((out / "metrics.json").read_text()), np.load(out / "trajectory.npz")["q"]


def test_a_trial_is_deterministic_and_the_cache_changes_nothing(sphere_run, tmp_path):
    """Two processes, same object, method, seed and settings: the first (the shared `sphere_run`)
    found the cache empty (it compiled everything, as without a cache) and filled it, the second
    reads it. metrics.json agrees to the last digit (timings aside) and the executed joint path bit
    for bit."""
    first_dir, cache = sphere_run
    assert any(cache.iterdir()), "the first run wrote nothing to the cache"
    cli_run(tmp_path / "second", cache, "--no-plots", "--no-report")
    (first, q_first), (second, q_second) = _outputs(first_dir), _outputs(tmp_path / "second")
    assert q_second.tobytes() == q_first.tobytes()
    assert {k: v for k, v in second.items() if k not in TIMES} == {k: v for k, v in first.items() if k not in TIMES}
    assert first["status"] == "ok" and first["mde_m"] < 0.02


def test_resolve_the_folder(monkeypatch, tmp_path):
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.resolve() == tmp_path / "xdg" / "osvp-jax" / "jax"
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "mine"))
    assert compile_cache.resolve() == tmp_path / "mine"
    assert compile_cache.resolve(tmp_path / "arg") == tmp_path / "arg"  # the argument wins
    for off in ("off", "OFF", "none", "0"):
        monkeypatch.setenv(compile_cache.ENV, off)
        assert compile_cache.resolve() is None
    assert compile_cache.resolve("off") is None


def test_deterministic_gpu_adds_the_flag_and_keeps_the_users(monkeypatch):
    """XLA_FLAGS gets --xla_gpu_deterministic_ops=true beside the flags already there; a setting
    of the user's for that flag is kept as it is, and reported."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert compile_cache.deterministic_gpu()
    assert os.environ["XLA_FLAGS"] == "--xla_gpu_deterministic_ops=true"
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert compile_cache.deterministic_gpu()
    assert os.environ["XLA_FLAGS"].split() == [
        "--xla_force_host_platform_device_count=2",
        "--xla_gpu_deterministic_ops=true",
    ]
    for users, on in (("--xla_gpu_deterministic_ops=false", False), ("--xla_gpu_deterministic_ops", True)):
        monkeypatch.setenv("XLA_FLAGS", users)
        assert compile_cache.deterministic_gpu() is on and os.environ["XLA_FLAGS"] == users


def test_unusable_folder_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match=str(blocker / "sub")):
        compile_cache.enable(blocker / "sub")


def test_compile_log_counts_compilations_per_stage():
    x7, x9, x11 = jnp.ones(7), jnp.ones(9), jnp.ones(11)
    f = jax.jit(lambda x: jnp.cos(x) * 3.0 + 0.123456)
    with compile_cache.CompileLog() as log:
        log.stage = "a"
        f(x7).block_until_ready()
        f(x7).block_until_ready()  # same shape: no new compilation
        log.stage = "b"
        f(x9).block_until_ready()  # a new shape compiles again
    assert log.per_stage["a"]["compiles"] == 1 and log.per_stage["b"]["compiles"] == 1
    assert log.compiles == 2 and log.compile_s > 0
    assert set(log.trace_functions) == {("a", "<lambda>"), ("b", "<lambda>")}  # traced once per shape
    assert sum(log.trace_functions.values()) == pytest.approx(log.trace_s)
    f(x11).block_until_ready()  # after exit: not counted
    assert log.compiles == 2
