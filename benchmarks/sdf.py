"""Benchmark of the SDF stage (issue 4): training step, prior fit, online update, queries.

    python benchmarks/sdf.py [--quick] [--json PATH] [--presets cpu,isdf] [--max-steps N] [--study]
                             [--budget N] [--matmul bfloat16] [--online-only] [--profile]

For each preset: seconds per training step (online window), the prior fit from one frame, the
update per new frame over a 10-frame stream of an analytic sphere (tests/sdf_scenes.py), and the
query time of phi and phi + grad for 1k and 100k points; compile times separately. `--max-steps N`
caps every training call at N steps (for the iSDF preset on a CPU, where one step takes seconds): the
prior fit is scaled by (steps / N), an update gets its left-out steps added at the measured step time;
such numbers are marked "scaled". `--budget N` sets `MapConfig.schedule.max_steps_per_update` (the steps a
frame asks for beyond N are carried over to the next updates; the steps still pending after the stream
are reported); `--matmul bfloat16` sets `NetworkConfig.matmul_dtype`; `--profile` times the phases of
`OnlineMap.update` (see `profile_updates`; not scaled under `--max-steps`) on a second map over the
same stream. `--study` trains candidate designs on the same stream until the median |phi| on the
observed surface and the median normal error reach a target and reports the training time to get
there (speed at equal accuracy).
Runs unchanged on a GPU (the JSON records the backend and device).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from osvp_jax import sdf as S
from osvp_jax.sdf import online as M
from osvp_jax.sdf import training as T
from tests import sdf_scenes as sc


def _block(x):
    return jax.block_until_ready(x)


def _timed(f, *a, **k):
    t = time.perf_counter()
    out = _block(f(*a, **k))
    return out, time.perf_counter() - t


def _accuracy(sdf_map, shape, frames):
    p, _ = sc.observed_surface(frames, stride=2)
    phi = np.asarray(sdf_map.phi(p))
    n = np.asarray(sdf_map.normals(p))
    ang = np.degrees(np.arccos(np.clip(np.sum(n * shape.normal(p), -1), -1, 1)))
    return float(np.median(np.abs(phi))), float(np.median(ang))


def bench_preset(
    name: str,
    cfg: S.MapConfig,
    frames,
    shape,
    quick: bool,
    cap: int | None,
    online_only: bool = False,
    profile: bool = False,
) -> dict:
    out: dict = {
        "preset": name,
        "network": dataclasses.asdict(cfg.network),
        "samples": dataclasses.asdict(cfg.samples),
        "points_per_step": cfg.samples.points_per_step,
    }

    def scale(n):
        return 1.0 if cap is None or n <= cap else n / cap

    def capped(n):
        return n if cap is None else min(n, cap)

    n_prior = cfg.prior.steps
    out["prior_steps"] = n_prior
    if online_only:
        out.update(prior_compile_s=float("nan"), prior_fit_s=float("nan"), prior_scaled=False)
    # Prior fit from one frame (first call compiles).
    pc = dataclasses.replace(cfg, prior=dataclasses.replace(cfg.prior, steps=capped(n_prior)))
    if not online_only:
        _, t_first = _timed(lambda: S.fit_prior(frames[0], pc, jax.random.key(0)).params)
        prior, t_run = _timed(lambda: S.fit_prior(frames[0], pc, jax.random.key(0)))
        out["prior_compile_s"] = t_first - t_run
        out["prior_fit_s"] = t_run * scale(n_prior)
        out["prior_scaled"] = scale(n_prior) != 1.0
        if not out["prior_scaled"]:
            vis, _ = sc.observed_surface(frames[:1])
            out["prior_visible_median_mm"] = 1e3 * float(np.median(np.abs(np.asarray(prior.phi(vis)))))
    # Online stream: update per new frame.
    s = cfg.schedule
    sched = dataclasses.replace(s, steps_keyframe=capped(s.steps_keyframe), steps_frame=capped(s.steps_frame))
    if s.max_steps_per_update is not None:
        sched = dataclasses.replace(sched, max_steps_per_update=capped(s.max_steps_per_update))
    oc = dataclasses.replace(cfg, schedule=sched)
    region = S.Region(tuple(np.asarray(shape.center, float)), (0.1, 0.1, 0.1))
    om, t_create = _timed(lambda: S.OnlineMap(region, oc, jax.random.key(1)))
    out["online_create_s"] = t_create  # includes compiling the training loop and the keyframe test
    times, kfs, missing, steps_run = [], [], [], []
    for f in frames:
        info, t = _timed(om.update, f)
        times.append(t)
        kfs.append(info.keyframe)
        steps_run.append(info.steps)
        # Steps left out by --max-steps (with a budget: the budget, as if the backlog never ran dry).
        wanted = s.max_steps_per_update or (s.steps_keyframe if info.keyframe else s.steps_frame)
        missing.append(0 if cap is None else max(wanted - info.steps, 0))
    out["steps_per_update"] = steps_run
    out["pending_after_stream"] = om.pending_steps
    # Seconds per training step, on the full window, after compilation.
    n = 3 if quick else 10
    n = min(n, cap) if cap else n
    om.train(1)
    _, t = _timed(om.train, n)
    out["step_s"] = t / n
    # Update times, with steps left out by --max-steps added at the measured step time.
    times = np.asarray(times) + np.asarray(missing) * out["step_s"]
    out["update_first_s"] = float(times[0])  # includes compilation
    rest, kf = times[1:], np.asarray(kfs[1:])
    out["update_mean_s"] = float(rest.mean())
    # The median is robust to the one update that first compiles the keyframe test (render_depth).
    out["update_median_s"] = float(np.median(rest))
    out["update_max_s"] = float(rest.max())
    out["update_frame_s"] = float(rest[~kf].mean()) if (~kf).any() else None
    out["update_keyframe_s"] = float(rest[kf].mean()) if kf.any() else None
    out["n_keyframes"] = int(sum(kfs))
    out["update_scaled"] = bool(any(missing))
    if profile:
        out["profile_ms"] = profile_updates(oc, frames, shape)
    # Queries.
    rng = np.random.default_rng(0)
    mp = om.map
    for npts in () if online_only else (1_000, 100_000):
        x = jnp.asarray(np.asarray(shape.center) + rng.uniform(-0.1, 0.1, (npts, 3)), jnp.float32)
        for label, fn in (("phi", S.sdf_values), ("phi_grad", S.sdf_values_and_grads)):
            t0 = time.perf_counter()
            fn.lower(mp.network, mp.params, x).compile()
            tc = time.perf_counter() - t0
            _block(fn(mp.network, mp.params, x))  # warm the call path
            reps = 20 if npts == 1_000 else (3 if quick else 10)
            t0 = time.perf_counter()
            for _ in range(reps):
                _block(fn(mp.network, mp.params, x))
            tr = (time.perf_counter() - t0) / reps
            out[f"query_{label}_{npts}_s"] = tr
            out[f"query_{label}_{npts}_compile_s"] = tc
    if not out["update_scaled"]:
        err, out["online_normal_deg"] = _accuracy(mp, shape, frames)
        out["online_median_mm"] = 1e3 * err
    return out


def profile_updates(cfg: S.MapConfig, frames, shape) -> dict:
    """Milliseconds per phase of OnlineMap.update (medians over the stream without its first frame).

    frame_rays: frame -> packed rays in NumPy; update_no_steps: an update of a second map whose budget
    is 0 steps (`max_steps_per_update=0`: host -> device copy of the rays, keyframe test, store
    writes, dispatch and the one sync), less frame_rays; keyframe_test: its sphere trace alone;
    train_call: `train(0)`'s dispatch and sync; update: the whole update; step: (update - frame_rays -
    update_no_steps) / steps.
    """
    region = S.Region(tuple(np.asarray(shape.center, float)), (0.1, 0.1, 0.1))
    om = S.OnlineMap(region, cfg, jax.random.key(1))
    no_steps = dataclasses.replace(cfg, schedule=dataclasses.replace(cfg.schedule, max_steps_per_update=0))
    om_fixed = S.OnlineMap(region, no_steps, jax.random.key(1))  # the same calls and shapes, no training
    c, rng = om.config, np.random.default_rng(0)
    ms: dict = {k: [] for k in ("frame_rays", "update_no_steps", "keyframe_test", "train_call", "update", "step")}
    for i, f in enumerate(frames):
        t0 = time.perf_counter()
        packed = M.frame_rays(f, region, c, rng, closing=False, image=False)[1].packed
        t_rays = time.perf_counter() - t0
        _, t_fixed = _timed(om_fixed.update, f)
        t_fixed -= t_rays
        idx = jnp.asarray(rng.integers(0, int(np.count_nonzero(packed[:, 9] > packed[:, 8])), c.schedule.keyframe_rays))
        rays = [jnp.asarray(packed[:, a:b])[idx] for a, b in ((0, 3), (3, 6), (8, 9), (9, 10))]
        rays[2:] = [r[:, 0] for r in rays[2:]]
        _, t_test = _timed(T.render_depth, om.map.params, *rays, net_cfg=c.network)
        _, t_train = _timed(om.train, 0) if om.n_frames else (None, float("nan"))
        info, t_update = _timed(om.update, f)
        if i == 0:
            continue
        for k, v in (
            ("frame_rays", t_rays),
            ("update_no_steps", t_fixed),
            ("keyframe_test", t_test),
            ("train_call", t_train),
            ("update", t_update),
        ):
            ms[k].append(1e3 * v)
        if info.steps:
            ms["step"].append(1e3 * (t_update - t_rays - t_fixed) / info.steps)
    return {k: float(np.median(v)) if v else float("nan") for k, v in ms.items()}


def study(frames, shape, budget_s: float, target_mm: float, target_deg: float) -> list[dict]:
    """Training time (stream + extra steps) until median |phi| <= target_mm and the median normal
    error <= target_deg on the observed surface, per candidate design."""
    cpu = S.cpu_preset()
    isdf_samples = T.SampleConfig()
    cands = {
        "cpu preset (4x64, 3k pts)": cpu,
        "4x128, 3k pts": dataclasses.replace(cpu, network=dataclasses.replace(cpu.network, width=128)),
        "6x256 iSDF net, 3k pts": dataclasses.replace(cpu, network=S.isdf_network()),
        "4x64, iSDF sampling (27k pts)": dataclasses.replace(cpu, samples=isdf_samples),
    }
    rows = []
    region = S.Region(tuple(np.asarray(shape.center, float)), (0.1, 0.1, 0.1))
    for name, cfg in cands.items():
        om = S.OnlineMap(region, cfg, jax.random.key(1))
        om.update(frames[0])  # compiles
        om.train(1)
        t_train, steps, err = 0.0, 0, float("inf")
        t0 = time.perf_counter()
        for f in frames[1:]:
            om.update(f)
        _block(om.map.params)
        t_train += time.perf_counter() - t0
        while True:
            err, ang = _accuracy(om.map, shape, frames)
            done = err * 1e3 <= target_mm and ang <= target_deg
            if done or t_train > budget_s:
                break
            _, t = _timed(om.train, 25)
            t_train, steps = t_train + t, steps + 25
        rows.append(
            {
                "design": name,
                "points_per_step": cfg.samples.points_per_step,
                "extra_steps": steps,
                "train_s": t_train,
                "median_mm": 1e3 * err,
                "normal_deg": ang,
                "reached": bool(done),
            }
        )
        print(
            f"  {name:32s} {rows[-1]['train_s']:8.1f} s  {rows[-1]['median_mm']:.2f} mm  {ang:.1f} deg  "
            f"(+{steps} steps{'' if rows[-1]['reached'] else ', budget spent'})",
            flush=True,
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (timings noisier)")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--presets", default="cpu,isdf", help="comma list of: cpu, isdf")
    ap.add_argument("--max-steps", type=int, default=None, help="cap steps per training call, scale times up")
    ap.add_argument("--study", action="store_true", help="also time candidate designs to equal accuracy")
    ap.add_argument("--study-budget", type=float, default=300.0, help="seconds of training per candidate")
    ap.add_argument("--study-target-mm", type=float, default=1.0, help="median |phi| target [mm]")
    ap.add_argument("--study-target-deg", type=float, default=8.0, help="median normal error target [deg]")
    ap.add_argument(
        "--budget",
        default="none",
        help="comma list of MapConfig.schedule.max_steps_per_update values (none: no budget), each run per preset",
    )
    ap.add_argument("--matmul", default="none", help="comma list of NetworkConfig.matmul_dtype values: none, bfloat16")
    ap.add_argument("--online-only", action="store_true", help="skip the prior fit and the queries")
    ap.add_argument("--profile", action="store_true", help="also time the phases of OnlineMap.update [ms]")
    args = ap.parse_args(argv)
    presets = {"cpu": S.cpu_preset, "isdf": S.isdf_preset}
    names = [p.strip() for p in args.presets.split(",") if p.strip()]
    for p in names:
        if p not in presets:
            ap.error(f"--presets: unknown preset {p!r} (choose from {sorted(presets)})")
    if args.max_steps is not None and args.max_steps < 1:
        ap.error("--max-steps must be >= 1")
    dev = jax.devices()[0]
    env = {
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "jax": jax.__version__,
        "platform": platform.platform(),
        "cpu_count": __import__("os").cpu_count(),
    }
    print(f"backend {env['backend']} ({env['device']}), jax {env['jax']}")
    shape = sc.Sphere()
    frames = sc.views(shape, 10, 80, 60)
    results = []
    for p in names:
        cap = args.max_steps
        for mm in args.matmul.split(","):
            for b in args.budget.split(","):
                budget = None if b == "none" else int(b)
                pc = presets[p]()
                if budget is not None:
                    pc = dataclasses.replace(pc, schedule=dataclasses.replace(pc.schedule, max_steps_per_update=budget))
                if mm != "none":
                    pc = dataclasses.replace(pc, network=dataclasses.replace(pc.network, matmul_dtype=mm))
                r = bench_preset(p, pc, frames, shape, args.quick, cap, args.online_only, args.profile)
                r["budget"], r["matmul_dtype"] = budget, None if mm == "none" else mm
                results.append(r)
    hdr = (
        f"{'preset':7s} {'pts/step':>8s} {'step':>9s} {'prior fit':>10s} {'(compile)':>9s} {'update':>8s} "
        f"{'(median)':>8s} {'(max)':>7s} {'phi 1k':>8s} {'phi 100k':>9s} "
        f"{'grad 1k':>8s} {'grad 100k':>9s} {'|phi| mm':>8s}"
    )
    print(hdr)
    for r in results:
        mm = r.get("online_median_mm")
        print(
            f"{r['preset']:7s} {r['points_per_step']:8d} {r['step_s'] * 1e3:7.1f}ms {r['prior_fit_s']:9.2f}s"
            f"{'*' if r['prior_scaled'] else ' '}{r['prior_compile_s']:8.1f}s {r['update_mean_s']:7.3f}s"
            f"{'*' if r['update_scaled'] else ' '}{r['update_median_s']:7.3f}s {r['update_max_s']:6.2f}s "
            f"{r.get('query_phi_1000_s', np.nan) * 1e3:6.2f}ms {r.get('query_phi_100000_s', np.nan) * 1e3:7.1f}ms "
            f"{r.get('query_phi_grad_1000_s', np.nan) * 1e3:6.2f}ms "
            f"{r.get('query_phi_grad_100000_s', np.nan) * 1e3:7.1f}ms "
            f"{'' if mm is None else f'{mm:8.2f}'}"
        )
    for r in results:
        fr, kf = r["update_frame_s"], r["update_keyframe_s"]
        print(
            f"{r['preset']}: updates ordinary {'-' if fr is None else f'{fr * 1e3:.1f} ms'}, keyframe "
            f"{'-' if kf is None else f'{kf * 1e3:.1f} ms'} ({r['n_keyframes']} of {len(r['steps_per_update'])}), max "
            f"{r['update_max_s'] * 1e3:.1f} ms; steps per update {r['steps_per_update']}, pending after the stream "
            f"{r['pending_after_stream']}; OnlineMap() {r['online_create_s']:.2f} s (compiles); budget {r['budget']}, "
            f"matmul {r['matmul_dtype']}"
        )
    for r in results:
        if "profile_ms" in r:
            print(
                f"{r['preset']} budget {r['budget']}: update phases, median ms: "
                + ", ".join(f"{k} {v:.2f}" for k, v in r["profile_ms"].items())
            )
    if any(r["prior_scaled"] or r["update_scaled"] for r in results):
        print(f"* scaled from --max-steps {args.max_steps} to the preset's step counts")
    out = {"benchmark": "sdf", "env": env, "quick": args.quick, "max_steps": args.max_steps, "results": results}
    if args.study:
        print(
            f"study: training time to median |phi| <= {args.study_target_mm} mm and normals <= "
            f"{args.study_target_deg} deg on the observed sphere surface (10 frames)"
        )
        out["study"] = study(frames, shape, args.study_budget, args.study_target_mm, args.study_target_deg)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
