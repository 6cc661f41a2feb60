"""Frames per second of the simulated RGB-D camera (mujoco.mj_multiRay), and ground-truth query speed.

For each object (the bunny and the dragon of ../shared/objects; the built-in toy_duck and
potted_plant when ../shared is absent) and each resolution (160x120, 320x240, 640x480; D435-like
intrinsics scaled to the size), renders the object from a free camera 0.4 m away with the Panda at
home in the scene (its collision spheres are ray-cast too), noise-free and with the noisy D435 preset.

    python benchmarks/camera.py [--objects bunny dragon] [--repeats 20] [--json out.json] [--quick]

Prints a table and writes JSON records (fps = 1000 / median ms; min ms shows the spread on a busy
machine). "build_s" is make_scene (load, normalise, MjSpec compile: the only compile this stage
has); "first_ms" is the first frame at a resolution (ray directions cached after it). The ray cast
is MuJoCo C on one CPU thread (its Python binding holds the GIL), so a GPU does not change it; the
backend is reported for completeness. Ground truth: exact signed distance queries per second at 1 mm
from the surface and uniformly in the inflated bounding box.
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
import numpy as np

from osvp_jax import world
from osvp_jax.frames import Intrinsics

RESOLUTIONS = ((160, 120), (320, 240), (640, 480))


def device_name() -> str:
    dev = jax.devices()[0]
    if dev.platform != "cpu":
        return f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    return f"cpu:{platform.processor() or platform.machine()} x{os.cpu_count()}"


def pick_objects(requested: list[str]) -> list[str]:
    registry = world.shared_objects()
    out = [name for name in requested if name in registry or name in world.BUILTIN_OBJECTS]
    if len(out) < len(requested):
        missing = [n for n in requested if n not in out]
        print(f"note: {missing} not available (../shared/objects absent?); using built-in objects instead")
        out += [n for n in ("toy_duck", "potted_plant") if n not in out][: len(missing)]
    return out


def time_ms(fn, repeats: int) -> np.ndarray:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * np.array(times)


def bench_object(name: str, repeats: int, resolutions) -> list[dict]:
    t0 = time.perf_counter()
    scene = world.make_scene(name)
    build_s = time.perf_counter() - t0
    q = np.asarray(scene.robot.home)
    T = world.default_view(scene, distance=0.4, elevation_deg=30.0, azimuth_deg=200.0)
    noisy = world.CameraConfig.noisy()
    records = []
    for w, h in resolutions:
        intr = Intrinsics.realsense_d435(w, h)
        t0 = time.perf_counter()
        frame = world.render(scene, T, intr, q=q)
        first_ms = 1e3 * (time.perf_counter() - t0)
        clean = time_ms(lambda: world.render(scene, T, intr, q=q), repeats)
        rng = np.random.default_rng(0)
        with_noise = time_ms(lambda: world.render(scene, T, intr, q=q, config=noisy, key=rng), repeats)
        records.append(
            dict(
                object=name,
                faces=int(len(scene.object.mesh.faces)),
                width=w,
                height=h,
                rays=w * h,
                valid_fraction=float(frame.valid().mean()),
                build_s=build_s,
                first_ms=first_ms,
                min_ms=float(np.min(clean)),
                median_ms=float(np.median(clean)),
                p90_ms=float(np.percentile(clean, 90)),
                fps=float(1e3 / np.median(clean)),
                noisy_median_ms=float(np.median(with_noise)),
                noisy_fps=float(1e3 / np.median(with_noise)),
            )
        )
    return records


def bench_ground_truth(name: str, n: int) -> dict:
    scene = world.make_scene(name)
    t0 = time.perf_counter()
    gt = world.GroundTruth.from_scene(scene)
    build_s = time.perf_counter() - t0
    p, normals = gt.surface_samples(n, seed=0)
    near = p + 0.001 * normals
    lo, hi = scene.object_mesh_world.bounds
    box = np.random.default_rng(0).uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (n, 3))
    t_near = time_ms(lambda: gt.sdf(near), 3)
    t_box = time_ms(lambda: gt.sdf(box), 3)
    return dict(
        object=name,
        faces=int(len(scene.object.mesh.faces)),
        points=n,
        build_s=build_s,
        near_points_per_s=float(n / (np.median(t_near) / 1e3)),
        box_points_per_s=float(n / (np.median(t_box) / 1e3)),
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--objects", nargs="+", default=["bunny", "dragon"])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--gt-points", type=int, default=20000)
    parser.add_argument("--json", type=str, default=None, help="write the records to this JSON file")
    parser.add_argument("--quick", action="store_true", help="3 repeats, 2000 ground-truth points")
    args = parser.parse_args(argv)
    repeats = 3 if args.quick else args.repeats
    n_gt = 2000 if args.quick else args.gt_points
    objects = pick_objects(args.objects)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"backend {jax.default_backend()}, device {device_name()}, "
        f"mujoco ray cast on 1 CPU thread, load average {load:.1f}"
    )
    print(
        f"{'object':<14} {'faces':>6} {'size':>9} {'valid':>6} {'build s':>8} {'first ms':>9} "
        f"{'min ms':>7} {'median ms':>10} {'p90 ms':>8} {'fps':>7} {'noisy fps':>10}"
    )
    camera = []
    for name in objects:
        for r in bench_object(name, repeats, RESOLUTIONS):
            camera.append(r)
            print(
                f"{r['object']:<14} {r['faces']:>6} {r['width']:>4}x{r['height']:<4} {r['valid_fraction']:>6.2f} "
                f"{r['build_s']:>8.2f} {r['first_ms']:>9.1f} {r['min_ms']:>7.1f} "
                f"{r['median_ms']:>10.1f} {r['p90_ms']:>8.1f} "
                f"{r['fps']:>7.1f} {r['noisy_fps']:>10.1f}"
            )
    print(f"\nground truth (exact SDF), {n_gt} points:")
    print(f"{'object':<14} {'faces':>6} {'build s':>8} {'near pts/s':>11} {'bbox pts/s':>11}")
    gt = []
    for name in objects:
        r = bench_ground_truth(name, n_gt)
        gt.append(r)
        print(
            f"{r['object']:<14} {r['faces']:>6} {r['build_s']:>8.3f} "
            f"{r['near_points_per_s']:>11.0f} {r['box_points_per_s']:>11.0f}"
        )
    if args.json:
        meta = dict(
            backend=jax.default_backend(),
            device=device_name(),
            quick=args.quick,
            repeats=repeats,
            load_average=load,
            cpu_count=os.cpu_count(),
        )
        with open(args.json, "w") as f:
            json.dump(dict(meta=meta, camera=camera, ground_truth=gt), f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
