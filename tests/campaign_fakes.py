"""Deterministic fake trial functions for tests/test_campaign.py (module level, so workers can unpickle them).

Nothing heavy is imported here: spawn workers import this module, and must start fast.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import time
from pathlib import Path

from osvp_jax.campaign import METRIC_KEYS


def metrics_for(obj: str, method: str, seed: int) -> dict:
    """Fixed pseudo-random metrics of one trial (the same on every call and in every process)."""
    rng = random.Random(int(hashlib.sha256(f"{obj}|{method}|{seed}".encode()).hexdigest()[:16], 16))
    return {k: rng.uniform(0.0, 2.0) * (1e7 if k == "pdsa_per_m2" else 1.0) for k in METRIC_KEYS}


def fake_trial(
    obj: str,
    method: str,
    seed: int,
    trial_dir: Path,
    *,
    fixed: bool = False,
    stop_at=None,
    crash_at=None,
    sleep_s: float = 0.0,
) -> dict:
    """ok for most trials; (seed 1, ma-scvp) reports a failure; (object "b", seed 2, dm-osvp) raises
    unless `fixed`; KeyboardInterrupt at the trial `stop_at`; the process exits at `crash_at`."""
    key = (obj, method, seed)
    time.sleep(sleep_s)
    if stop_at is not None and key == tuple(stop_at):
        raise KeyboardInterrupt
    if crash_at is not None and key == tuple(crash_at):
        os._exit(3)
    env = {
        k: os.environ.get(k)
        for k in (
            "OSVP_CAMPAIGN_WORKER",
            "CUDA_VISIBLE_DEVICES",
            "JAX_COMPILATION_CACHE_DIR",
            "XLA_PYTHON_CLIENT_PREALLOCATE",
            "XLA_PYTHON_CLIENT_MEM_FRACTION",
        )
    }
    env["pid"] = os.getpid()
    (trial_dir / "env.json").write_text(json.dumps(env))
    if seed == 1 and method == "ma-scvp":
        return {"status": "failed", "reason": "no IK solution\nfor view 3", **{k: 1.0 for k in METRIC_KEYS}}
    if obj == "b" and seed == 2 and method == "dm-osvp" and not fixed:
        raise RuntimeError("boom")
    return {"status": "ok", "reason": "", **metrics_for(obj, method, seed)}


def main(argv: list[str]) -> None:
    """`python -m tests.campaign_fakes OUT SLEEP_S [WORKERS]`: the test campaign of tests/test_campaign.py
    (objects a, b; 3 methods; 3 trials) on fake trials that take SLEEP_S each, into OUT, in the
    process itself or with WORKERS worker processes."""
    import functools
    import sys

    from osvp_jax.campaign import run_campaign

    out, sleep_s, *rest = argv
    workers = int(rest[0]) if rest else 1
    trial = functools.partial(fake_trial, sleep_s=float(sleep_s))
    run_campaign(["a", "b"], ["ours", "dm-osvp", "ma-scvp"], 3, out, trial, progress=False, workers=workers, devices=[])
    sys.stdout.write("complete\n")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
