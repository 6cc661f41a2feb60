"""FK of all links + the camera's 6x7 Jacobian, per configuration, side by side.

Peers, in one run: this project's JAX kinematics (jit + vmap), MuJoCo C (mj_kinematics + mj_comPos +
mj_jacSite in a Python loop, the way a user would call it) and MuJoCo MJX (mjx.kinematics + the
camera-site Jacobian, jit + vmap; by default only on a GPU, since its CPU compile takes minutes).

    python benchmarks/kinematics.py [--batches 1 20 1024 16384] [--json out.json] [--mjx auto|on|off] [--quick]

Prints a table of median microseconds per configuration and compile seconds, and writes JSON records
{impl, device, batch, median_us_per_config, p90_us_per_config, compile_s}.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

# This file shares its name with the `kinematics` package: keep its own folder off the import path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import kinematics
from kinematics import fk, jacobians


def device_name() -> str:
    dev = jax.devices()[0]
    return (
        f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
        if dev.platform != "cpu"
        else f"cpu:{platform.processor() or platform.machine()}"
    )


def time_calls(fn, repeats: int) -> np.ndarray:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return np.array(times)


def compile_and_time(single, Q: np.ndarray, repeats: int):
    """jit(vmap(single)) over Q: (call times [s], compile seconds)."""
    q = jnp.asarray(Q, jnp.float32)
    t0 = time.perf_counter()
    compiled = jax.jit(jax.vmap(single)).lower(q).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(q))
    return time_calls(lambda: jax.block_until_ready(compiled(q)), repeats), compile_s


def bench_jax(robot, Q: np.ndarray, repeats: int):
    def single(q):
        R, p = fk.link_transforms(robot, q)  # all links
        J = jacobians.geometric_jacobian(robot, q)  # the camera's 6 x 7 Jacobian
        return R, p, J

    return compile_and_time(single, Q, repeats)


def bench_mujoco_c(Q: np.ndarray, repeats: int):
    model = mujoco.MjModel.from_xml_path(str(kinematics.PANDA_MJCF))
    data = mujoco.MjData(model)
    site = model.site("camera").id
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))

    def loop():
        for q in Q:
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_jacSite(model, data, jacp, jacr, site)

    loop()
    return time_calls(loop, repeats), 0.0


def bench_mjx(Q: np.ndarray, repeats: int):
    from mujoco import mjx

    model = mujoco.MjModel.from_xml_path(str(kinematics.PANDA_MJCF))
    mx = mjx.put_model(model)
    site = model.site("camera").id
    body = int(model.site_bodyid[site])

    def single(q):
        d = mjx.make_data(mx).replace(qpos=q)
        d = mjx.kinematics(mx, d)
        d = mjx.com_pos(mx, d)
        jacp, jacr = mjx._src.support.jac(mx, d, d.site_xpos[site], body)
        return d.xpos, d.xmat, jacp, jacr

    return compile_and_time(single, Q, repeats)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 20, 1024, 16384])
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per cell (median and p90 over them)")
    parser.add_argument(
        "--mujoco-max-batch",
        type=int,
        default=1024,
        help="the C loop is linear in the batch: larger batches are timed on this many configurations",
    )
    parser.add_argument("--mjx", choices=["auto", "on", "off"], default="auto", help="auto: only on a GPU")
    parser.add_argument("--quick", action="store_true", help="batches 1 and 1024, 10 repeats, no MJX")
    parser.add_argument("--json", type=str, default=None, help="write the records here")
    args = parser.parse_args(argv)
    if args.quick:
        args.batches, args.repeats, args.mjx = [1, 1024], 10, "off"
    use_mjx = args.mjx == "on" or (args.mjx == "auto" and jax.default_backend() == "gpu")

    robot = kinematics.load_panda()
    rng = np.random.default_rng(0)
    device = device_name()
    records = []
    for batch in args.batches:
        Q = rng.uniform(np.asarray(robot.lower), np.asarray(robot.upper), size=(batch, 7)).astype(np.float32)
        peers = [("osvp-jax (JAX)", lambda: bench_jax(robot, Q, args.repeats), batch)]
        n_c = min(batch, args.mujoco_max_batch)
        peers.append(
            ("MuJoCo C loop", lambda: bench_mujoco_c(Q[:n_c].astype(np.float64), max(3, args.repeats // 3)), n_c)
        )
        if use_mjx:
            peers.append(("MJX", lambda: bench_mjx(Q, args.repeats), batch))
        for name, run, n in peers:
            times, compile_s = run()
            records.append(
                dict(
                    impl=name,
                    device="cpu (host)" if name == "MuJoCo C loop" else device,
                    batch=batch,
                    median_us_per_config=float(np.median(times) / n * 1e6),
                    p90_us_per_config=float(np.percentile(times, 90) / n * 1e6),
                    compile_s=float(compile_s),
                )
            )
            r = records[-1]
            print(
                f"{name:<16} batch {batch:>6}: {r['median_us_per_config']:10.4f} us/config "
                f"(p90 {r['p90_us_per_config']:.4f}), compile {compile_s:.2f} s",
                flush=True,
            )

    print(f"\ndevice: {device}, jax {jax.__version__}, backend {jax.default_backend()}")
    print(f"{'impl':<16} {'batch':>6} {'median us/config':>17} {'p90 us/config':>14} {'compile s':>10}")
    for r in records:
        print(
            f"{r['impl']:<16} {r['batch']:>6} {r['median_us_per_config']:>17.4f} "
            f"{r['p90_us_per_config']:>14.4f} {r['compile_s']:>10.2f}"
        )
    by = {(r["impl"], r["batch"]): r["median_us_per_config"] for r in records}
    for batch in args.batches:
        if ("MuJoCo C loop", batch) in by:
            print(
                f"batch {batch}: JAX throughput = "
                f"{by[('MuJoCo C loop', batch)] / by[('osvp-jax (JAX)', batch)]:.1f}x the MuJoCo C loop"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
