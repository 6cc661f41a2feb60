"""How much of each benchmark object a camera above the table can see at all: the coverage (Sec. V-A,
true-surface samples within 5 mm of an observed point) of the object pixels of many ideal frames,
rendered from free camera poses all round the object, against the share of the surface that rests
on the table. An upper bound on what any method's coverage can reach with these frames.

    python benchmarks/coverage_bound.py [--objects bunny duck ...] [--elevations 10] [--azimuths 36]
                                        [--image 160x120] [--json PATH]

The cameras look at the object's centre from a sphere of radius (the object's bounding radius + d*)
about it, at `--elevations` elevations from 5 to 85 degrees and `--azimuths` azimuths each, through
the trial's camera (noise-free by default) at the pipeline's image size; the robot is not drawn (so
nothing occludes but the object itself). "on the table" counts surface samples less than 2 mm above
the table whose normal points down (more than 60 degrees below the horizontal). Needs
../shared/objects (or $OSVP_JAX_OBJECTS) for the benchmark objects; the built-in ones need nothing.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

# benchmarks/kinematics.py shares its name with the `kinematics` package: keep this folder off the path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np
from tqdm import tqdm

from osvp_jax import experiment, metrics, world
from osvp_jax.frames import Intrinsics, backproject

ON_TABLE_HEIGHT = 0.002  # [m] samples this close above the table ...
ON_TABLE_NZ = -0.866  # ... with a normal's z below this (60 deg below the horizontal) rest on it


def bound(name: str, n_el: int, n_az: int, image: tuple[int, int], config: experiment.TrialConfig) -> dict:
    """The coverage of all the ideal frames of object `name`, and the share of its surface on the table."""
    scene = world.make_scene(name)
    gt = world.GroundTruth.from_scene(scene)
    samples, normals = gt.surface_samples(config.n_surface_samples, seed=0)
    center = np.asarray(scene.object_center, np.float64)
    mesh = scene.object_mesh_world
    radius = float(np.linalg.norm(mesh.vertices - center, axis=1).max()) + config.pipeline.d_star
    intrinsics = Intrinsics.realsense_d435(*image)
    points = []
    for el in np.deg2rad(np.linspace(5.0, 85.0, n_el)):
        for az in np.deg2rad(np.arange(n_az) * 360.0 / n_az):
            eye = center + radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            frame, mask = world.render_with_mask(
                scene, world.look_at(eye, center), intrinsics, config=config.camera, key=len(points)
            )
            p, _ = backproject(frame)
            points.append(p[mask[frame.valid()]])
    cloud = np.concatenate(points)
    on_table = (samples[:, 2] - scene.config.table_height < ON_TABLE_HEIGHT) & (normals[:, 2] < ON_TABLE_NZ)
    return {
        "object": name,
        "n_views": n_el * n_az,
        "coverage_bound": metrics.coverage(samples, cloud, config.coverage_radius),
        "on_table_share": float(on_table.mean()),
        "coverage_bound_above_table": metrics.coverage(samples[~on_table], cloud, config.coverage_radius),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--objects", nargs="+", help="object names (default: every benchmark object)")
    parser.add_argument("--elevations", type=int, default=10, help="camera elevations from 5 to 85 deg (default 10)")
    parser.add_argument("--azimuths", type=int, default=36, help="camera azimuths per elevation (default 36)")
    parser.add_argument("--image", default="160x120", help="frame size WxH (default: the pipeline's, 160x120)")
    parser.add_argument("--json", type=Path, help="write the records here")
    args = parser.parse_args(argv)
    try:
        image = tuple(int(v) for v in args.image.lower().split("x"))
        if len(image) != 2 or min(image) < 8:
            raise ValueError
    except ValueError:
        parser.error(f"--image must be WxH with both at least 8, got {args.image!r}")
    if args.elevations < 1 or args.azimuths < 1:
        parser.error("--elevations and --azimuths must be >= 1")
    names = args.objects or sorted(world.shared_objects())
    if not names:
        print("no benchmark objects (../shared/objects is absent): name built-in ones with --objects, e.g. toy_duck")
        return 0
    config = experiment.TrialConfig()
    t0 = time.perf_counter()
    rows = [bound(n, args.elevations, args.azimuths, image, config) for n in tqdm(names, desc="objects")]
    mm = config.coverage_radius * 1e3
    print(f"\n{rows[0]['n_views']} ideal views per object, {image[0]}x{image[1]}, coverage within {mm:.0f} mm")
    print(f"{'object':12s} {'bound':>7s} {'on table':>9s} {'bound above table':>18s}")
    for r in rows:
        b, t, a = r["coverage_bound"], r["on_table_share"], r["coverage_bound_above_table"]
        print(f"{r['object']:12s} {b:7.3f} {t:9.3f} {a:18.3f}")
    mean = float(np.mean([r["coverage_bound"] for r in rows]))
    print(f"{'mean':12s} {mean:7.3f}   ({time.perf_counter() - t0:.0f} s)")
    if args.json:
        meta = {"machine": platform.platform(), "image": list(image), "coverage_radius_m": config.coverage_radius}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
