"""Global view planner (Sec. IV-C), stage by stage, on a bunny prior and a plant-like prior.

Stages: view space (candidates + IK reachability + collision), visibility (frustum + ray casts), set
cover (HiGHS MILP), order (Held-Karp), interpolation (SLERP densify) and the path IK. Each prior is
planned twice in one process: the first ("cold") run includes JAX compilation, the second ("warm")
is the run time; compile = cold - warm. Objects come from ../shared/objects when present, else from
analytic stand-ins (an ellipsoid for the bunny, stems with flat leaves for the plant). Also times
Held-Karp alone against the number of views, which sets planner.ordering.EXACT_MAX.

    python benchmarks/global_planner.py [--quick] [--json out.json]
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
import trimesh

import kinematics
from osvp_jax.path import InterpolationConfig, densify, solve_joint_path
from osvp_jax.planner import PlannerConfig, Prior, ViewSpaceConfig, plan_views
from osvp_jax.planner.ordering import held_karp, sphere_avoiding_distances

OBJECTS = Path(__file__).resolve().parents[1].parent / "shared" / "objects"


def place(mesh: trimesh.Trimesh, size: float, up: str) -> trimesh.Trimesh:
    """Up axis onto +z, longest extent `size` [m], centred at (0.55, 0) on the table z = 0."""
    if up == "y":
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    mesh.apply_scale(size / mesh.extents.max())
    mesh.apply_translation(np.r_[0.55, 0.0, 0.0] - np.r_[mesh.bounds.mean(0)[:2], mesh.bounds[0, 2]])
    return mesh


def analytic_plant() -> trimesh.Trimesh:
    parts = [trimesh.creation.cylinder(radius=0.05, height=0.08).apply_translation([0, 0, 0.04])]  # pot
    rng = np.random.default_rng(0)
    for i in range(6):
        a = 2 * np.pi * i / 6
        leaf = trimesh.creation.box([0.14, 0.04, 0.004])
        leaf.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0.3, 0.7), [0, 1, 0]))
        leaf.apply_translation([0.07, 0, 0.0])
        leaf.apply_transform(trimesh.transformations.rotation_matrix(a, [0, 0, 1]))
        leaf.apply_translation([0, 0, 0.12 + 0.02 * (i % 3)])
        parts.append(leaf)
    return trimesh.util.concatenate(parts)


def load_prior(name: str, n_points: int) -> tuple[Prior, str]:
    meta = OBJECTS / "objects.json"
    if meta.exists():
        info = json.loads(meta.read_text())["objects"][name]
        mesh = trimesh.load(OBJECTS / info["file"], force="mesh")
        mesh.merge_vertices()
        source = f"{info['file']} ({len(mesh.faces)} faces)"
        mesh = place(mesh, info["size_m"] or 0.15, info["up"])
    elif name == "bunny":
        mesh = place(trimesh.creation.icosphere(3).apply_scale([1.0, 0.8, 0.9]), 0.15, "z")
        source = "analytic ellipsoid stand-in"
    else:
        mesh = place(analytic_plant(), 0.30, "z")
        source = "analytic plant stand-in"
    return Prior.from_mesh(mesh, n_points, seed=0), source


def run_once(robot, prior, config, spacing):
    plan = plan_views(prior, robot, np.asarray(robot.home), config)
    t = dict(plan.timings)
    t0 = time.perf_counter()
    poses = densify(plan.T_world_cam, plan.center, InterpolationConfig(spacing=spacing))
    t["interpolation"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jp = solve_joint_path(robot, poses, np.asarray(robot.home), q_hints=plan.q)
    t["ik_path"] = time.perf_counter() - t0
    return plan, poses, jp, t


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer points and candidates")
    parser.add_argument("--json", type=str, default=None, help="write the records here")
    args = parser.parse_args()
    n_points = 500 if args.quick else 2000
    config = PlannerConfig(
        view_space=ViewSpaceConfig(
            n_surface_views=48 if args.quick else 128, n_sphere_views=24 if args.quick else 64, n_seeds=8
        )
    )
    robot = kinematics.load_panda()
    stages = ["view_space", "visibility", "set_cover", "order", "interpolation", "ik_path"]
    records = []
    device = f"cpu:{platform.machine()}"
    for name in ("bunny", "plant"):
        prior, source = load_prior(name, n_points)
        _, _, _, cold = run_once(robot, prior, config, 0.01)
        plan, poses, jp, warm = run_once(robot, prior, config, 0.01)
        rec = dict(
            object=name,
            source=source,
            device=device,
            n_points=prior.n_points,
            n_candidates=plan.candidates.n_generated,
            n_reachable=len(plan.candidates) - 1,
            n_views=plan.n_views,
            cover_status=plan.cover.status if plan.cover else None,
            coverage=plan.coverage,
            n_uncoverable=plan.n_uncoverable,
            n_poses=len(poses),
            path_length_m=poses.length,
            ik_failed=int((~jp.success).sum()),
            run_s={s: warm[s] for s in stages},
            compile_s={s: max(0.0, cold[s] - warm[s]) for s in stages},
        )
        records.append(rec)
    print(f"device {device}; {n_points} surface points; times in s (warm run; compile = cold - warm)")
    print("| object | " + " | ".join(stages) + " | total | compile (view space, interp., IK) |")
    print("| --- |" + " ---: |" * (len(stages) + 2))
    for r in records:
        total = sum(r["run_s"].values())
        comp = ", ".join(f"{r['compile_s'][s]:.1f}" for s in ("view_space", "interpolation", "ik_path"))
        print(f"| {r['object']} | " + " | ".join(f"{r['run_s'][s]:.3f}" for s in stages) + f" | {total:.2f} | {comp} |")
    print(
        "| object | candidates | reachable | views | cover | coverage | uncoverable pts | poses | path m | IK failed |"
    )
    print("| --- |" + " ---: |" * 9)
    for r in records:
        print(
            f"| {r['object']} | {r['n_candidates']} | {r['n_reachable']} | {r['n_views']} | {r['cover_status']} | "
            f"{r['coverage']:.3f} | {r['n_uncoverable']} | {r['n_poses']} | "
            f"{r['path_length_m']:.2f} | {r['ik_failed']} |"
        )
    rng = np.random.default_rng(0)
    hk = []
    for n in (10, 14) if args.quick else (10, 12, 14, 16, 17, 18):
        D = sphere_avoiding_distances(rng.normal(size=(n, 3)), np.zeros(3), 0.5)
        t0 = time.perf_counter()
        held_karp(D)
        hk.append(dict(n_views=n, held_karp_s=time.perf_counter() - t0))
    print("| views | Held-Karp s |\n| ---: | ---: |")
    for h in hk:
        print(f"| {h['n_views']} | {h['held_karp_s']:.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(planner=records, held_karp=hk), f, indent=2)


if __name__ == "__main__":
    main()
