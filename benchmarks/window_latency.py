"""Latency of one replanner window step (Sec. IV-D 3, w = 20) for batch sizes 1, 64 and 1024, with an
analytic SDF and with a neural SDF, compile time separately; beside the paper's 0.62 s per window step
(31 ms per point, GTX 1660 + i7-10750H).

    python benchmarks/window_latency.py [--quick] [--json PATH] [--batches 1,64,1024] [--sdf analytic,neural]

The neural SDF is a stand-in of iSDF's size written here with flax (the project's neural SDF module is
written in parallel): iSDF's positional embedding (21 fixed directions, sin at 2^k, k = 0..8, input
scale 0.4, plus the raw coordinates), 6 hidden layers of width 256 with softplus(beta = 100) and the
skip connection that concatenates the embedding after the third, scalar output x 0.14. It is
untrained (the latency does not depend on the weights' values).

Variants of the step: `exact` queries the SDF at the 20 camera positions and at all 61 collision
spheres of every waypoint (61 x 20 = 1220 more points); `bounded` queries it exactly only at the 32
(waypoint, sphere) pairs of the window with the smallest lower bound on phi - r (the 1-Lipschitz
bound from the camera's own SDF value, and a ball around the object) and prices the others at that
bound, so the network runs at 20 + 32 points; `bounded-fixed-normal` also holds the normal fixed in
the orientation gradient as the paper's chain rule does (J_z^T n, no second derivatives of the SDF).
Waypoint-updates per second = batch x window / step time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

# benchmarks/kinematics.py shares its name with the `kinematics` package: keep this folder off the path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import flax.linen as nn  # noqa: E402
import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

import kinematics
from osvp_jax import replan
from osvp_jax.replan import analytic_sdf

PAPER_S_PER_WINDOW_STEP = 0.62
WINDOW = 20
N_WAYPOINTS = 40
OBJECT_CENTER = np.array([0.55, 0.0, 0.2])
OBJECT_RADIUS = 0.1
SPHERE_QUERIES = 32  # exact SDF queries at collision spheres per window in the bounded variants


class ISDFSizedMLP(nn.Module):
    """iSDF-sized SDF network: embedding -> 3 x 256 -> concat(embedding) -> 3 x 256 -> 1 (x 0.14)."""

    width: int = 256
    n_freq: int = 9  # k = 0..8 (iSDF's Franka configuration)
    scale: float = 0.4
    beta: float = 100.0

    @nn.compact
    def __call__(self, x):
        dirs = np.random.default_rng(0).standard_normal((21, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        xs = self.scale * x
        proj = xs @ jnp.asarray(dirs.T, x.dtype)  # (N, 21)
        freqs = 2.0 ** jnp.arange(self.n_freq, dtype=x.dtype)
        emb = jnp.concatenate([xs, jnp.sin(proj[..., None] * freqs).reshape(x.shape[0], -1)], axis=-1)
        act = lambda h: jax.nn.softplus(self.beta * h) / self.beta  # noqa: E731
        init = nn.initializers.xavier_normal()
        h = emb
        for i in range(6):
            if i == 3:
                h = jnp.concatenate([h, emb], axis=-1)
            h = act(nn.Dense(self.width, kernel_init=init)(h))
        return 0.14 * nn.Dense(1, kernel_init=init)(h)[:, 0]


_MLP = ISDFSizedMLP()


def _mlp_sdf(params, x):
    return _MLP.apply(params, x)


def neural_sdf(key=jax.random.PRNGKey(0)) -> Partial:
    params = _MLP.init(key, jnp.zeros((1, 3)))
    return Partial(_mlp_sdf, params)


def _paths(robot, batch: int) -> np.ndarray:
    """`batch` smooth joint paths (N, 7) near the home pose (the latency does not depend on them)."""
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 1.0, N_WAYPOINTS)[:, None]
    home = np.asarray(robot.home)
    sweep = np.array([0.6, 0.2, 0.3, 0.2, 0.3, 0.2, 0.4])
    offsets = rng.uniform(-0.3, 0.3, (batch, 1, 7))
    q = home + offsets * 0.3 + (t - 0.5) * sweep
    return np.clip(q, np.asarray(robot.lower) + 0.05, np.asarray(robot.upper) - 0.05).astype(np.float32)


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform != "cpu":
        return getattr(d, "device_kind", str(d))
    model = platform.processor() or "cpu"
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        model = next(line.split(":", 1)[1].strip() for line in lines if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"cpu: {model}, {os.cpu_count()} cores"


def bench_one(robot, sdf_name, sdf, variant, batch, n_rep):
    k = None if variant == "exact" else SPHERE_QUERIES
    energy = replan.EnergyConfig(sphere_queries=k, normal_gradient=variant != "bounded-fixed-normal")
    config = replan.ReplanConfig(window=WINDOW, energy=energy)
    params = replan.ReplanParams(bound_center=jnp.asarray(OBJECT_CENTER, jnp.float32), bound_radius=OBJECT_RADIUS)
    rp = replan.make_replanner(config)
    q = _paths(robot, batch)
    state = rp.init(q[0] if batch == 1 else q, sdf, robot, params)
    fn = rp.step.jitted if batch == 1 else rp.step_batched.jitted
    t0 = time.perf_counter()
    compiled = fn.lower(state, sdf, robot, params).compile()
    compile_s = time.perf_counter() - t0
    state, _ = compiled(state, sdf, robot, params)
    jax.block_until_ready(state.q)
    times = []
    for _ in range(n_rep):
        t0 = time.perf_counter()
        state, _ = compiled(state, sdf, robot, params)
        jax.block_until_ready(state.q)
        times.append(time.perf_counter() - t0)
    times = np.asarray(times)
    median = float(np.median(times))
    return dict(
        device=device_name(), backend=jax.default_backend(), sdf=sdf_name, variant=variant, batch=batch,
        window=WINDOW, median_ms=1e3 * median, p90_ms=1e3 * float(np.percentile(times, 90)), compile_s=compile_s,
        waypoint_updates_per_s=batch * WINDOW / median, n_rep=n_rep,
        speedup_vs_paper=PAPER_S_PER_WINDOW_STEP / (median / batch),  # per window step
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="batch 1, exact and bounded: about a minute on a 2-core CPU")
    ap.add_argument("--json", type=Path, help="write the records (a JSON list) here")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (default 1,64,1024)")
    ap.add_argument("--sdf", default="analytic,neural", help="comma-separated: analytic, neural")
    ap.add_argument(
        "--variants", default=None,
        help="comma-separated: exact, bounded, bounded-fixed-normal (default all; --quick: exact, bounded)",
    )
    args = ap.parse_args(argv)
    robot = kinematics.load_panda()
    batches = [int(b) for b in (args.batches or ("1" if args.quick else "1,64,1024")).split(",")]
    variants = (args.variants or ("exact,bounded" if args.quick else "exact,bounded,bounded-fixed-normal")).split(",")
    sdfs = {
        "analytic": analytic_sdf.sphere(OBJECT_CENTER.astype(np.float32), OBJECT_RADIUS),
        "neural": neural_sdf(),
    }
    records = []
    print(f"backend {jax.default_backend()}, device {device_name()}; paper: {PAPER_S_PER_WINDOW_STEP * 1e3:.0f} ms per window step")
    print(f"{'sdf':9s} {'variant':20s} {'batch':>6s} {'median ms':>10s} {'p90 ms':>9s} {'compile s':>10s} {'wp-upd/s':>11s} {'x paper':>8s}")
    for sdf_name in args.sdf.split(","):
        for variant in variants:
            for batch in batches:
                cost = batch * (20 if sdf_name == "analytic" else 400)
                n_rep = max(3, min(200, (2000 if args.quick else 20000) // cost))
                rec = bench_one(robot, sdf_name, sdfs[sdf_name], variant, batch, n_rep)
                records.append(rec)
                print(
                    f"{sdf_name:9s} {variant:20s} {batch:6d} {rec['median_ms']:10.3f} {rec['p90_ms']:9.3f} "
                    f"{rec['compile_s']:10.2f} {rec['waypoint_updates_per_s']:11.3g} {rec['speedup_vs_paper']:8.0f}",
                    flush=True,
                )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1))
    return records


if __name__ == "__main__":
    main()
