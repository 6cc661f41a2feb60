"""Multi-device scaling of batched replanning (osvp_jax.replan.sharding): waypoint-updates per second
for a per-device batch (default 1024) on 1, 2, 4, 8 devices (those of jax.devices() that exist),
with an analytic SDF and with the project's neural SDF at the iSDF preset; scaling efficiency vs 1
device. Goal (issue 8): >= 0.8x linear scaling of throughput to 8 GPUs.

    python benchmarks/scaling.py [--quick] [--json PATH] [--per-device-batch 1024] [--devices 1,2,4,8]
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python benchmarks/scaling.py --quick   # CPU mechanics

The replanner is the bounded variant with the fixed normal (window 20, EnergyConfig(sphere_queries=32,
normal_gradient=False), bound ball around the object), as benchmarks/window_latency.py's
`bounded-fixed-normal`. B = per-device batch x devices distinct paths of 40 waypoints; a timed call is
`--steps` window steps in one compiled loop (`run_sharded`'s function), so per-step time = call time /
steps and waypoint-updates/s = B x window / per-step time; efficiency = (throughput / devices) /
throughput on 1 device. The neural SDF is osvp_jax.sdf's network at `isdf_network()` with untrained
weights (`init_params`; the time does not depend on the weights' values). `collectives` counts
cross-device ops in the compiled loop (0 expected). `--modes jit` also times the alternative of
feeding sharded inputs to the plain jitted `run_batched` and letting XLA propagate the sharding.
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

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

import kinematics
from osvp_jax import replan
from osvp_jax import sdf as sdf_stage
from osvp_jax.replan import analytic_sdf, sharding

WINDOW = 20
N_WAYPOINTS = 40
OBJECT_CENTER = np.array([0.55, 0.0, 0.2], np.float32)
OBJECT_RADIUS = 0.1
SPHERE_QUERIES = 32
N_CHECKED = 64  # paths passed through replanner.init's input and SDF checks; the rest share their state


def device_name(devices) -> str:
    d = devices[0]
    if d.platform != "cpu":
        return f"{len(devices)} x {getattr(d, 'device_kind', str(d))}"
    model = platform.processor() or "cpu"
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        model = next(line.split(":", 1)[1].strip() for line in lines if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{len(devices)} cpu host device(s) on {model}, {os.cpu_count()} cores"


def paths(robot, batch: int) -> np.ndarray:
    """`batch` distinct smooth joint paths (batch, N_WAYPOINTS, 7) near the home pose [rad]."""
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 1.0, N_WAYPOINTS)[:, None]
    sweep = np.array([0.6, 0.2, 0.3, 0.2, 0.3, 0.2, 0.4])
    q = np.asarray(robot.home) + rng.uniform(-0.09, 0.09, (batch, 1, 7)) + (t - 0.5) * sweep
    return np.clip(q, np.asarray(robot.lower) + 0.05, np.asarray(robot.upper) - 0.05).astype(np.float32)


def batched_state(rp, q, sdf, robot, params) -> replan.ReplanState:
    """replanner.init on the first N_CHECKED paths (its checks evaluate the SDF at every collision
    sphere of every waypoint), its per-path state repeated for all B paths, q set to all of them."""
    small = rp.init(q[:N_CHECKED], sdf, robot, params)
    reps = -(-q.shape[0] // small.q.shape[0])
    tiled = jax.tree.map(lambda a: np.concatenate([np.asarray(a)] * reps)[: q.shape[0]], small)
    return tiled._replace(q=q)


def make_sdfs():
    net = sdf_stage.isdf_network()
    params = sdf_stage.init_params(net, jax.random.PRNGKey(0), OBJECT_CENTER, np.full(3, 0.15, np.float32))
    return {
        "analytic": analytic_sdf.sphere(OBJECT_CENTER, OBJECT_RADIUS),
        "neural": sdf_stage.as_function(net, params),
    }


def bench_one(rp, robot, sdf, params, devices, per_device, steps, n_rep, mode):
    mesh = sharding.batch_mesh(devices)
    B = per_device * len(devices)
    state = sharding.shard_state(batched_state(rp, paths(robot, B), sdf, robot, params), mesh)
    args = jax.device_put((sdf, robot, params, jnp.asarray(steps, jnp.int32)), NamedSharding(mesh, PartitionSpec()))
    fn = sharding.sharded_functions(rp, mesh)[1] if mode == "shard_map" else rp.run_batched.jitted
    t0 = time.perf_counter()
    compiled = fn.lower(state.state, *args).compile()
    compile_s = time.perf_counter() - t0
    n_coll = sum(sharding.collectives(compiled.as_text()).values())
    out = compiled(state.state, *args)  # warm-up
    jax.block_until_ready(out.q)
    times = []
    for _ in range(n_rep):
        t0 = time.perf_counter()
        out = compiled(state.state, *args)
        jax.block_until_ready(out.q)
        times.append(time.perf_counter() - t0)
    if np.asarray(out.n_rejected).any():
        raise RuntimeError("some replanning steps were rejected (non-finite); the timing is not meaningful")
    step_s = float(np.median(times)) / steps
    return dict(
        backend=jax.default_backend(),
        device=device_name(devices),
        n_devices=len(devices),
        mode=mode,
        per_device_batch=per_device,
        batch=B,
        window=WINDOW,
        n_waypoints=N_WAYPOINTS,
        steps_per_call=steps,
        n_rep=n_rep,
        step_ms=1e3 * step_s,
        p90_step_ms=1e3 * float(np.percentile(times, 90)) / steps,
        compile_s=compile_s,
        waypoint_updates_per_s=B * WINDOW / step_s,
        collectives=n_coll,
        out_sharding=str(out.q.sharding.spec) if hasattr(out.q.sharding, "spec") else str(out.q.sharding),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="per-device batch 16, 2 steps per call, 3 reps")
    ap.add_argument("--json", type=Path, help="write the records (a JSON list) here")
    ap.add_argument("--per-device-batch", type=int, default=None, help="paths per device (default 1024; --quick 16)")
    ap.add_argument("--devices", default=None, help="comma-separated device counts (default: 1,2,4,8 that exist)")
    ap.add_argument("--sdf", default="analytic,neural", help="comma-separated: analytic, neural")
    ap.add_argument("--steps", type=int, default=None, help="window steps per timed call (default 10; --quick 2)")
    ap.add_argument("--reps", type=int, default=None, help="timed calls (default 5; --quick 3)")
    ap.add_argument("--modes", default="shard_map", help="comma-separated: shard_map (run_sharded), jit")
    args = ap.parse_args(argv)
    per_device = args.per_device_batch or (16 if args.quick else 1024)
    steps = args.steps or (2 if args.quick else 10)
    n_rep = args.reps or (3 if args.quick else 5)
    all_devices = jax.devices()
    counts = [int(c) for c in args.devices.split(",")] if args.devices else [1, 2, 4, 8]
    missing = [c for c in counts if c > len(all_devices)]
    if args.devices and missing:
        raise SystemExit(f"--devices asks for {missing} devices but only {len(all_devices)} exist: {all_devices}")
    counts = [c for c in counts if c <= len(all_devices)]

    robot = kinematics.load_panda()
    energy = replan.EnergyConfig(sphere_queries=SPHERE_QUERIES, normal_gradient=False)
    rp = replan.make_replanner(replan.ReplanConfig(window=WINDOW, energy=energy))
    params = replan.ReplanParams(bound_center=jnp.asarray(OBJECT_CENTER), bound_radius=OBJECT_RADIUS)
    sdfs = make_sdfs()
    print(
        f"backend {jax.default_backend()}, {device_name(all_devices)}; per-device batch {per_device}, "
        f"window {WINDOW}, {steps} steps per call"
    )
    print(
        f"{'sdf':9s} {'mode':9s} {'devices':>7s} {'batch':>6s} {'step ms':>9s} {'compile s':>10s} "
        f"{'wp-upd/s':>10s} {'efficiency':>10s} {'collectives':>11s}"
    )
    records = []
    for sdf_name in args.sdf.split(","):
        for mode in args.modes.split(","):
            base = None
            for k in counts:
                rec = bench_one(rp, robot, sdfs[sdf_name], params, all_devices[:k], per_device, steps, n_rep, mode)
                rec["sdf"] = sdf_name
                if k == 1:
                    base = rec["waypoint_updates_per_s"]
                rec["efficiency_vs_1_device"] = None if base is None else rec["waypoint_updates_per_s"] / (k * base)
                records.append(rec)
                eff = "-" if base is None else f"{rec['efficiency_vs_1_device']:.2f}"
                print(
                    f"{sdf_name:9s} {mode:9s} {k:7d} {rec['batch']:6d} {rec['step_ms']:9.2f} {rec['compile_s']:10.1f} "
                    f"{rec['waypoint_updates_per_s']:10.3g} {eff:>10s} {rec['collectives']:11d}",
                    flush=True,
                )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1))
    return records


if __name__ == "__main__":
    main()
