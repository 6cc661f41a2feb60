"""Latency of one replanner window step (Sec. IV-D 3, w = 20) for batch sizes 1, 64 and 1024, with an
analytic SDF and with a neural SDF, compile time separately; beside the paper's 0.62 s per window step
(31 ms per point, GTX 1660 + i7-10750H).

    python benchmarks/window_latency.py [--quick] [--json PATH] [--batches 1,64,1024] [--sdf analytic,neural]
                                        [--variants ...] [--compile-threads N]

The neural SDF is the project's own map network, `osvp_jax.sdf` at iSDF's size (`sdf.isdf_network()`:
positional embedding with 21 directions and 9 frequencies, 6 x 256 softplus(100) layers with the skip
concatenation, output x 0.14, phi = max(network, region box)), with initial weights (`sdf.init_params`,
region a 0.3 m cube around the object) passed as `sdf.as_function(...)`; the latency does not depend on
the weights' values.

Variants of the step (`VARIANTS`): `exact` queries the SDF at the 20 camera positions and at all 60
collision spheres of every waypoint (1200 more points) and differentiates the normal too; `bounded`
queries it exactly only at the k = 32 (waypoint, sphere) pairs of the window with the smallest lower
bound on phi - r (the 1-Lipschitz bound from the camera's own SDF value, and a ball around the object)
and prices the others at that bound; `bounded-fixed-normal` also holds the normal fixed in the
orientation gradient as the paper's chain rule does (J_z^T n, no second derivatives of the SDF);
`k16-fixed-normal` / `k8-fixed-normal` spend 16 / 8 exact sphere queries; a `-bf16` suffix runs the
network's hidden matmuls in bfloat16 with float32 accumulation (`NetworkConfig.matmul_dtype`);
`exact-fixed-normal` is the reference the approximations are compared with;
`k8-fixed-normal-no-nullspace` (a diagnostic, not the paper's method) leaves out Eq. 12's nullspace
projection; `bounded-fixed-normal-step-bound` adds the executor's joint step bound (0.2 rad,
`window.bound_steps`). Each record of a variant with a reference (`REFERENCE`) carries `update_rel_diff`:
max |dq - dq_ref| / max |dq_ref| of one step from the same state (dq the change of the path), i.e. how
much the approximation changes the step. Waypoint-updates per second = batch x window / step time.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

# benchmarks/kinematics.py shares its name with the `kinematics` package: keep this folder off the path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import jax
import jax.numpy as jnp
import numpy as np

import kinematics
from osvp_jax import replan
from osvp_jax import sdf as osdf
from osvp_jax.replan import analytic_sdf

PAPER_S_PER_WINDOW_STEP = 0.62
WINDOW = 20
N_WAYPOINTS = 40
OBJECT_CENTER = np.array([0.55, 0.0, 0.2])
OBJECT_RADIUS = 0.1
SPHERE_QUERIES = 32  # exact SDF queries at collision spheres per window in the bounded variants


# name: (exact sphere queries per window or None for all, differentiate the normal, matmul dtype)
VARIANTS = {
    "exact": (None, True, None),
    "exact-fixed-normal": (None, False, None),
    "bounded": (32, True, None),
    "bounded-fixed-normal": (32, False, None),
    "k16-fixed-normal": (16, False, None),
    "k8-fixed-normal": (8, False, None),
    "bounded-fixed-normal-bf16": (32, False, "bfloat16"),
    "k16-fixed-normal-bf16": (16, False, "bfloat16"),
    "k8-fixed-normal-bf16": (8, False, "bfloat16"),
    "k8-fixed-normal-no-nullspace": (8, False, None),  # diagnostic: without Eq. 12's projection
    "bounded-fixed-normal-step-bound": (32, False, None),
}
NO_NULLSPACE = {"k8-fixed-normal-no-nullspace"}
JOINT_STEP_BOUND = {"bounded-fixed-normal-step-bound": 0.2}  # [rad] ReplanConfig.joint_step_bound (the executor's)
DEFAULT_VARIANTS = "exact,bounded,bounded-fixed-normal,k16-fixed-normal,k8-fixed-normal"
REFERENCE = {
    name: ("exact" if v[1] else "exact-fixed-normal")
    for name, v in VARIANTS.items()
    if (v[0] is not None or v[2]) and name not in NO_NULLSPACE
}
NETWORK_REGION_HALF_EXTENT = 0.15  # [m], the map's region box around the object


def neural_sdf(matmul_dtype=None, key=jax.random.PRNGKey(0)):
    """The project's iSDF-size map network as a pytree-callable phi (osvp_jax.sdf.as_function)."""
    cfg = osdf.isdf_network()
    if matmul_dtype is not None:
        cfg = dataclasses.replace(cfg, matmul_dtype=matmul_dtype)
    params = osdf.init_params(cfg, key, OBJECT_CENTER, (NETWORK_REGION_HALF_EXTENT,) * 3)
    return osdf.as_function(cfg, params)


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


def _setup(robot, sdf, variant, batch):
    k, normal_gradient, _ = VARIANTS[variant]
    energy = replan.EnergyConfig(sphere_queries=k, normal_gradient=normal_gradient)
    config = replan.ReplanConfig(
        window=WINDOW,
        energy=energy,
        nullspace=variant not in NO_NULLSPACE,
        joint_step_bound=JOINT_STEP_BOUND.get(variant),
    )
    params = replan.ReplanParams(bound_center=jnp.asarray(OBJECT_CENTER, jnp.float32), bound_radius=OBJECT_RADIUS)
    rp = replan.make_replanner(config)
    q = _paths(robot, batch)
    state = rp.init(q[0] if batch == 1 else q, sdf, robot, params)
    fn = rp.step.jitted if batch == 1 else rp.step_batched.jitted
    return fn, state, params


def compile_one(setup, sdf, robot):
    fn, state, params = setup
    t0 = time.perf_counter()
    compiled = fn.lower(state, sdf, robot, params).compile()
    return compiled, state, params, time.perf_counter() - t0


def time_one(robot, sdf_name, sdf, variant, batch, compiled, state, params, compile_s, min_time_s, max_rep):
    state, _ = compiled(state, sdf, robot, params)
    jax.block_until_ready(state.q)
    times = []
    t_start = time.perf_counter()
    while len(times) < max_rep and (len(times) < 5 or time.perf_counter() - t_start < min_time_s):
        t0 = time.perf_counter()
        state, _ = compiled(state, sdf, robot, params)
        jax.block_until_ready(state.q)
        times.append(time.perf_counter() - t0)
    times = np.asarray(times)
    median = float(np.median(times))
    k, normal_gradient, matmul_dtype = VARIANTS[variant]
    return dict(
        device=device_name(),
        backend=jax.default_backend(),
        sdf=sdf_name,
        variant=variant,
        batch=batch,
        window=WINDOW,
        sphere_queries=k,
        normal_gradient=normal_gradient,
        matmul_dtype=matmul_dtype,
        median_ms=1e3 * median,
        p90_ms=1e3 * float(np.percentile(times, 90)),
        compile_s=compile_s,
        waypoint_updates_per_s=batch * WINDOW / median,
        n_rep=len(times),
        speedup_vs_paper=PAPER_S_PER_WINDOW_STEP / (median / batch),  # per window step
    )


def step_change(compiled, state, sdf, robot, params) -> np.ndarray:
    """dq of one step from `state` (the path's change), float64 on the host."""
    new, _ = compiled(state, sdf, robot, params)
    return np.asarray(new.q, np.float64) - np.asarray(state.q, np.float64)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="batch 1, exact and bounded: about a minute on a 2-core CPU")
    ap.add_argument("--json", type=Path, help="write the records (a JSON list) here")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (default 1,64,1024)")
    ap.add_argument("--sdf", default="analytic,neural", help="comma-separated: analytic, neural")
    ap.add_argument(
        "--variants",
        default=None,
        help=f"comma-separated, of {sorted(VARIANTS)} (default {DEFAULT_VARIANTS}; --quick: exact, bounded)",
    )
    ap.add_argument(
        "--compile-threads",
        type=int,
        default=1,
        help="compile the cases in this many threads first, then time them one by one",
    )
    ap.add_argument(
        "--min-time", type=float, default=None, help="seconds of timed steps per case (default 1; quick 0.3)"
    )
    args = ap.parse_args(argv)
    robot = kinematics.load_panda()
    batches = [int(b) for b in (args.batches or ("1" if args.quick else "1,64,1024")).split(",")]
    variants = (args.variants or ("exact,bounded" if args.quick else DEFAULT_VARIANTS)).split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"--variants: unknown {unknown}; known: {sorted(VARIANTS)}")
    min_time = args.min_time if args.min_time is not None else (0.3 if args.quick else 1.0)
    variants.sort(key=lambda v: v not in REFERENCE.values())  # references first: the others compare with them
    cases = [(s, v, b) for s in args.sdf.split(",") for v in variants for b in batches]
    sdfs = {}
    for s, v, _ in cases:
        key = (s, VARIANTS[v][2])
        if key not in sdfs:
            sdfs[key] = (
                analytic_sdf.sphere(OBJECT_CENTER.astype(np.float32), OBJECT_RADIUS)
                if s == "analytic"
                else neural_sdf(VARIANTS[v][2])
            )

    def sdf_of(s, v):
        return sdfs[(s, VARIANTS[v][2])]

    lock = threading.Lock()

    def build(case):
        s, v, b = case
        try:
            with lock:  # the replanner's init queries the SDF at every path point: one at a time
                setup = _setup(robot, sdf_of(s, v), v, b)
            return compile_one(setup, sdf_of(s, v), robot)
        except Exception as err:  # e.g. out of device memory at a large batch: recorded, not fatal
            return err

    with concurrent.futures.ThreadPoolExecutor(max(1, args.compile_threads)) as pool:
        if args.compile_threads > 1:
            built = dict(zip(cases, pool.map(build, cases)))
        else:
            built = None
        records = []
        print(
            f"backend {jax.default_backend()}, device {device_name()}; "
            f"paper: {PAPER_S_PER_WINDOW_STEP * 1e3:.0f} ms per window step"
        )
        print(
            f"{'sdf':9s} {'variant':26s} {'batch':>6s} {'median ms':>10s} {'p90 ms':>9s} "
            f"{'compile s':>10s} {'wp-upd/s':>11s} {'x paper':>8s} {'d(step)':>8s}"
        )
        changes = {}
        for case in cases:
            s, v, b = case
            got = built[case] if built is not None else build(case)
            if isinstance(got, Exception):
                msg = str(got).splitlines()[0][:200]
                records.append(
                    dict(
                        device=device_name(),
                        backend=jax.default_backend(),
                        sdf=s,
                        variant=v,
                        batch=b,
                        window=WINDOW,
                        error=msg,
                    )
                )
                print(f"{s:9s} {v:26s} {b:6d} failed: {msg}", flush=True)
                continue
            compiled, state, params, compile_s = got
            try:
                rec = time_one(robot, s, sdf_of(s, v), v, b, compiled, state, params, compile_s, min_time, 200)
                changes[case] = step_change(compiled, state, sdf_of(s, v), robot, params)
            except Exception as err:
                msg = str(err).splitlines()[0][:200]
                records.append(dict(device=device_name(), sdf=s, variant=v, batch=b, window=WINDOW, error=msg))
                print(f"{s:9s} {v:26s} {b:6d} failed: {msg}", flush=True)
                continue
            ref = (s, REFERENCE.get(v), b)
            if ref in changes:
                dq_ref = changes[ref]
                rec["update_rel_diff"] = float(np.abs(changes[case] - dq_ref).max() / max(np.abs(dq_ref).max(), 1e-30))
            records.append(rec)
            diff = rec.get("update_rel_diff")
            print(
                f"{s:9s} {v:26s} {b:6d} {rec['median_ms']:10.3f} {rec['p90_ms']:9.3f} "
                f"{rec['compile_s']:10.2f} {rec['waypoint_updates_per_s']:11.3g} {rec['speedup_vs_paper']:8.0f} "
                f"{'' if diff is None else f'{diff:8.1e}'}",
                flush=True,
            )
            if built is not None:
                built[case] = None  # free the executable
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1))
    return records


if __name__ == "__main__":
    main()
