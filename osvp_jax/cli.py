"""The `osvp-jax` command line: a thin layer that parses arguments, calls the library, prints results."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

DESCRIPTION = """\
osvp-jax plans how an eye-in-hand depth camera on a Franka Emika Panda inspects an unknown object:
from one RGB-D frame it predicts the object's shape, plans the fewest views that cover it, orders them
into the shortest path, and reshapes that path online as the camera learns the real surface.
"""

EPILOG = """\
examples:
  osvp-jax run                        inspect the built-in toy duck with our planner, outputs in osvp_run/
  osvp-jax run --object mug --method dm-osvp --seed 3 --out runs/mug_dm
                                      the same harness with the DM-OSVP baseline's views
  osvp-jax run --mesh part.stl --size 0.15
                                      any mesh file trimesh reads, scaled to 0.15 m
  osvp-jax bench --objects toy_duck,mug --trials 3 --out bench/
                                      objects x initial views x methods -> results.csv, table.md
  osvp-jax bench --objects ../shared/objects --trials 10 --workers 4 --out table1/
                                      Table I on the benchmark objects (resumes where it stopped)
  osvp-jax replay osvp_run            a video of that run: the robot, the camera's path and frustum
  osvp-jax report osvp_run            osvp_run/report.html: 3D view, error plots, metrics (run writes it too)
  osvp-jax robot                      the Panda's joint limits, camera pose and manipulability at home
  osvp-jax robot --q 0 0 0 -1.6 0 1.6 0.8 --json
                                      the same at another configuration, as JSON

Run `osvp-jax COMMAND --help` for the options of a command.
"""


def _format_matrix(T: np.ndarray, indent: str = "  ") -> str:
    return "\n".join(indent + " ".join(f"{v:+.4f}" for v in row) for row in T)


def cmd_robot(args: argparse.Namespace) -> int:
    import kinematics

    robot = kinematics.load_panda()
    q = robot.home if args.q is None else args.q
    try:
        q = kinematics.check_q(robot, q, name="--q")
    except ValueError as err:
        print(f"osvp-jax robot: {err}", file=sys.stderr)
        return 2
    T_world_cam = np.asarray(robot.camera_pose(q))
    manip = float(robot.manipulability(q))
    inside = bool(robot.within_limits(q))
    lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
    vel = np.asarray(robot.velocity_limit)
    if args.json:
        print(
            json.dumps(
                {
                    "joint_names": list(robot.joint_names),
                    "lower_rad": lower.tolist(),
                    "upper_rad": upper.tolist(),
                    "velocity_limit_rad_s": vel.tolist(),
                    "q_rad": np.asarray(q).tolist(),
                    "within_limits": inside,
                    "T_world_cam": T_world_cam.tolist(),
                    "manipulability": manip,
                    "n_spheres": robot.n_spheres,
                },
                indent=2,
            )
        )
        return 0
    print(
        f"Franka Emika Panda ({kinematics.PANDA_MJCF.name}), {robot.n_dof} joints, {robot.n_spheres} collision spheres"
    )
    print(f"{'joint':<8} {'lower [rad]':>12} {'upper [rad]':>12} {'|qdot| max [rad/s]':>19} {'q [rad]':>9}")
    for name, lo, hi, v, qi in zip(robot.joint_names, lower, upper, vel, np.asarray(q)):
        print(f"{name:<8} {lo:>12.4f} {hi:>12.4f} {v:>19.3f} {qi:>9.4f}")
    where = "home (Franka's ready pose)" if args.q is None else "q"
    print(f"\ncamera pose T_world_cam at {where} (camera +z = optical axis; m):")
    print(_format_matrix(T_world_cam))
    print(f"\nmanipulability sqrt(det(J J^T)) of the 6x7 camera Jacobian: {manip:.5f}")
    if not inside:
        print("warning: q is outside the joint limits", file=sys.stderr)
    return 0


def _stage_printer(quiet: bool):
    """progress(stage, done, total) for run_trial: a line per stage, a tqdm bar while executing."""
    import time

    from tqdm import tqdm

    t0 = time.perf_counter()
    state = {"bar": None, "stage": None}

    def progress(stage, done=None, total=None):
        if quiet:
            return
        if stage != state["stage"]:
            if state["bar"] is not None:
                state["bar"].close()
                state["bar"] = None
            state["stage"] = stage
            if total is None:
                print(f"[{time.perf_counter() - t0:6.1f} s] {stage}", file=sys.stderr, flush=True)
        if total is not None:
            if state["bar"] is None:
                state["bar"] = tqdm(
                    total=total,
                    desc=f"[{time.perf_counter() - t0:6.1f} s] {stage}",
                    unit="wp",
                    file=sys.stderr,
                    leave=True,
                )
            state["bar"].update(done - state["bar"].n)

    return progress


def _trial_config(args):
    import dataclasses

    from osvp_jax.experiment import TrialConfig
    from osvp_jax.pipeline import PipelineConfig

    w, h = args.image
    pipeline = dataclasses.replace(PipelineConfig(), image=(w, h))
    if args.d_star is not None:
        pipeline = dataclasses.replace(pipeline, d_star=args.d_star)
    return TrialConfig(pipeline=pipeline)


def _image(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 160x120, got {text!r}") from None
    if w < 16 or h < 12:
        raise argparse.ArgumentTypeError(f"image {w}x{h} is too small (at least 16x12)")
    return w, h


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _natural(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def _writable(command: str, out: Path) -> bool:
    """Create the output folder and try a file in it; False (after one line on stderr) if that fails."""
    import tempfile

    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write_test_"):
            pass
    except OSError as err:
        print(f"osvp-jax {command}: --out {out}: cannot write there ({err.strerror or err})", file=sys.stderr)
        return False
    return True


def cmd_run(args: argparse.Namespace) -> int:
    from osvp_jax import experiment, world

    obj = args.object
    if args.mesh is not None:
        if not Path(args.mesh).is_file():
            print(f"osvp-jax run: --mesh {args.mesh}: no such file", file=sys.stderr)
            return 2
        try:
            obj = world.load_object(args.mesh, size_m=args.size)
        except ValueError as err:
            print(f"osvp-jax run: --mesh {args.mesh}: {err}", file=sys.stderr)
            return 2
    elif args.size is not None:
        obj = world.load_object(obj, size_m=args.size)
    out = Path(args.out)
    if not _writable("run", out):
        return 2
    _enable_cache("run", args.compile_cache)
    progress = _stage_printer(args.quiet)
    outcome = experiment.run_trial(
        obj, args.method, args.seed, out, _trial_config(args), progress=progress, plots=not args.no_plots
    )
    if outcome.status == "ok" and not args.no_report:
        progress("report")
        from osvp_jax import report
        from osvp_jax.run_folder import read_run

        report.run_report(read_run(out))
    progress("done")
    if outcome.status != "ok":
        print(f"osvp-jax run: the trial failed: {outcome.reason}", file=sys.stderr)
        print(f"(details in {out / 'error.txt'})", file=sys.stderr)
        return 1
    m = outcome.metrics
    print(
        f"{outcome.object} / {args.method} / seed {args.seed}: {m['n_views']} views, path {m['path_length_m']:.2f} m, "
        f"MDE {m['mde_m'] * 1e3:.1f} mm, MOE {m['moe']:.3f}, coverage {m['coverage']:.3f}, "
        f"Chamfer {m['chamfer_m'] * 1e3:.1f} mm, clearance {m['clearance_m'] * 1e3:.0f} mm, "
        f"max |e_dist| {m['max_abs_e_dist_m'] * 1e3:.0f} mm after 10 cm, {m['n_reconfigurations']} reconfigurations, "
        f"{m['total_s']:.0f} s, real-time factor {m['realtime_factor']:.2f} "
        f"({m['realtime_factor_moving']:.2f} once moving, after {m['startup_s']:.1f} s to start)"
    )
    if outcome.result.execution.stopped:
        print(f"the robot {outcome.result.execution.stopped}")
    print(f"outputs in {out}/: " + ", ".join(sorted(p.name for p in out.iterdir() if p.is_file())))
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from osvp_jax import replay  # imports no mujoco: the GL backend must be chosen first
    from osvp_jax.run_folder import read_run

    try:
        run = read_run(args.dir)
        config = replay.ReplayConfig(fps=args.fps, size=args.size, camera=args.camera, speedup=args.speedup)
        if run.object_mesh is None:
            raise ValueError(f"{args.dir}: no object_world.ply: replay a folder written by `osvp-jax run`")
        backend = replay.select_gl_backend()
    except (ValueError, replay.NoGLError) as err:
        print(f"osvp-jax replay: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.dir) / replay.default_video_name()
    n = replay.replay(run, out, config, progress=not args.quiet)
    print(
        f"{out}: {n} frames at {config.fps:g} fps ({n / config.fps:.1f} s, {config.speedup:g}x the run's pace; "
        f"MUJOCO_GL={backend})"
    )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from osvp_jax import report

    try:
        out = report.report(args.dir, progress=not args.quiet)
    except ValueError as err:
        print(f"osvp-jax report: {err}", file=sys.stderr)
        return 2
    print(f"{out} ({out.stat().st_size / 1e6:.1f} MB): open it in a browser; it needs no network")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    import functools
    import os

    from osvp_jax import campaign, experiment

    if args.remeasure:
        try:
            rows = experiment.remeasure_campaign(args.out, _trial_config(args), progress=not args.quiet)
        except ValueError as err:
            print(f"osvp-jax bench: {err}", file=sys.stderr)
            return 2
        print(Path(args.out, "table.md").read_text())
        print(
            f"re-measured {sum(r['status'] == 'ok' for r in rows)} ok trials; "
            f"results in {Path(args.out, 'results.csv')}"
        )
        return 0
    if not _writable("bench", Path(args.out)):
        return 2
    try:
        objects = campaign.resolve_objects(args.objects)
        methods = [m.strip() for m in str(args.methods).split(",") if m.strip()]
        if Path(args.objects).is_dir() and (Path(args.objects) / "objects.json").is_file():
            os.environ["OSVP_JAX_OBJECTS"] = str(Path(args.objects).resolve())  # workers inherit it
        trial_fn = functools.partial(experiment.campaign_trial, config=_trial_config(args))
        seeds = list(range(args.first_seed, args.first_seed + args.trials))
        result = campaign.run_campaign(
            objects,
            methods,
            args.trials,
            args.out,
            trial_fn,
            seeds=seeds,
            workers=args.workers,
            progress=not args.quiet,
            retry_failed=args.retry_failed,
            compile_cache_dir=_enable_cache("bench", args.compile_cache) or False,
            valid_methods=list(experiment.METHODS),
            display=experiment.METHOD_DISPLAY,
        )
    except ValueError as err:
        print(f"osvp-jax bench: {err}", file=sys.stderr)
        return 2
    print(Path(result.table_md).read_text())
    print(
        f"{result.n_ok} ok, {result.n_failed} failed ({result.n_run} run now, {result.n_skipped} done before); "
        f"results in {result.results_csv}"
    )
    return 0


def _methods() -> dict:
    """experiment.METHODS, imported when first needed (a --method to check, a --help to print):
    experiment imports mujoco, which `osvp-jax replay` must let choose its GL backend first."""
    from osvp_jax import experiment

    return experiment.METHODS


class _MethodNames(Sequence):
    """The names of experiment.METHODS, in order, read when first used (see `_methods`)."""

    def __getitem__(self, i):
        return list(_methods())[i]

    def __len__(self) -> int:
        return len(_methods())


class _Lazy:
    """A text argparse formats (a default, a help's %(name)s) that is fn(), computed when first formatted."""

    def __init__(self, fn: Callable[[], str]):
        self._fn = fn

    def __str__(self) -> str:
        return self._fn()


def _d_star_option(parser: argparse.ArgumentParser) -> None:
    """--d-star; its default (None) is the pipeline's d*, PipelineConfig.d_star, its one source."""
    d_star = parser.add_argument(
        "--d-star", type=_positive_float, metavar="M", help="standoff d* [m] (default: %(pipeline_d_star)s)"
    )
    d_star.pipeline_d_star = _Lazy(_pipeline_d_star)


def _pipeline_d_star() -> str:
    from osvp_jax.pipeline import PipelineConfig

    return f"{PipelineConfig().d_star:g}"


def _cache_option(parser: argparse.ArgumentParser, why: str) -> None:
    from osvp_jax.compile_cache import ENV, default_dir

    parser.add_argument(
        "--compile-cache",
        metavar="DIR|off",
        help=f"JAX's persistent compilation cache ({why}; default: ${ENV}, else "
        f"{str(default_dir()).replace(str(Path.home()), '~')}; 'off' disables it)",
    )


def _enable_cache(command: str, spec: str | None):
    """Turn on the compilation cache of --compile-cache / $OSVP_JAX_CACHE; None if off or unusable."""
    from osvp_jax import compile_cache

    try:
        return compile_cache.enable(spec)
    except ValueError as err:
        print(f"osvp-jax {command}: --compile-cache: {err}; running without it", file=sys.stderr)
        return None


def _debug_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--debug", action="store_true", help="show the traceback of an unexpected error")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="osvp-jax",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    parser.set_defaults(debug=False)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    robot = sub.add_parser(
        "robot",
        help="show the robot model: joint limits, camera pose, manipulability",
        description="Print the Panda's joint position and velocity limits, the eye-in-hand camera's pose "
        "T_world_cam and the manipulability sqrt(det(J J^T)) of its 6x7 geometric Jacobian, at the home "
        "configuration or at --q.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    robot.add_argument("--q", type=float, nargs=7, metavar="Q", help="joint angles q1..q7 [rad] (default: home)")
    robot.add_argument("--json", action="store_true", help="print JSON instead of a table")
    _debug_option(robot)
    robot.set_defaults(func=cmd_robot)

    run = sub.add_parser(
        "run",
        help="inspect one object end to end (Fig. 2) and write metrics, trajectory, meshes and plots",
        description="Simulate the Panda and its eye-in-hand camera in front of an object: take a random initial "
        "view (--seed), predict the object's SDF from that one frame, plan the fewest views that cover it, order "
        "them, follow the path while learning the real surface online and replanning every window so the camera "
        "keeps --d-star from the surface and looks along its normal. Writes DIR/metrics.json, trajectory.npz, "
        "object_world.ply, reconstruction.ply, camera_paths.png, errors.png and report.html (open it in a browser).",
    )
    what = run.add_mutually_exclusive_group()
    what.add_argument(
        "--object",
        default="toy_duck",
        metavar="NAME",
        help="a built-in object (toy_duck, potted_plant, mug, sphere, box) or a name of "
        "../shared/objects/objects.json (default: toy_duck)",
    )
    what.add_argument("--mesh", metavar="FILE", help="a mesh file (any format trimesh reads), up axis +z, in metres")
    run.add_argument("--size", type=_positive_float, metavar="M", help="scale the object's longest extent to M metres")
    method = run.add_argument("--method", default="ours", help="view planner (default: ours)")
    method.choices = _MethodNames()  # set after add_argument, which would read them (see `_methods`)
    run.add_argument("--seed", type=_natural, default=0, help="initial view and all randomness (default: 0)")
    run.add_argument("--out", default="osvp_run", metavar="DIR", help="output folder (default: osvp_run)")
    run.add_argument(
        "--image", type=_image, default=(160, 120), metavar="WxH", help="depth image size (default: 160x120)"
    )
    _d_star_option(run)
    run.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    run.add_argument("--no-report", action="store_true", help="skip report.html (see `osvp-jax report`)")
    run.add_argument("--quiet", action="store_true", help="no progress output")
    _cache_option(run, "a second run skips the first one's compilations")
    _debug_option(run)
    run.set_defaults(func=cmd_run)

    bench = sub.add_parser(
        "bench",
        help="run objects x initial views x methods, resumably, into results.csv and a Table I",
        description="Run every method on every object from --trials random initial views (seed i = trial i, the "
        "same for every method). Finished trials are appended to DIR/results.csv at once; run the same command "
        "again to resume after an interruption. Writes DIR/table.md (mean and SD per metric and method, like the "
        "paper's Table I) and DIR/summary.json; each trial's outputs are under DIR/trials/.",
    )
    bench.add_argument(
        "--objects",
        default="toy_duck,mug,potted_plant",
        metavar="NAMES|DIR",
        help="comma-separated object names, or a folder (its objects.json, else its mesh files)",
    )
    bench.add_argument("--trials", type=int, default=3, metavar="N", help="initial views per object (default: 3)")
    bench.add_argument(
        "--first-seed",
        type=_natural,
        default=0,
        metavar="S",
        help="trial i uses seed S + i (default: 0): tune on seeds 0-1, report on 100 and up",
    )
    methods = bench.add_argument(
        "--methods",
        default=_Lazy(lambda: ",".join(list(_methods())[:3])),
        help="comma-separated, of %(all_methods)s (default: %(default)s: Table I's main rows; "
        "the others are ablations)",
    )
    methods.all_methods = _Lazy(lambda: ",".join(_methods()))  # for the help's %(all_methods)s
    bench.add_argument("--out", default="osvp_bench", metavar="DIR", help="output folder (default: osvp_bench)")
    bench.add_argument("--workers", type=int, default=1, metavar="N", help="trials run in parallel processes")
    bench.add_argument("--retry-failed", action="store_true", help="rerun the trials recorded as failed")
    _cache_option(bench, "the workers share it")
    bench.add_argument(
        "--image", type=_image, default=(160, 120), metavar="WxH", help="depth image size (default: 160x120)"
    )
    _d_star_option(bench)
    bench.add_argument(
        "--remeasure",
        action="store_true",
        help="run nothing: recompute L, MDE, MOE and the robot's clearance of the trials recorded in "
        "--out from their trajectories with today's metrics (PDSA, CD, coverage as recorded), and "
        "rewrite results.csv and table.md (for a campaign recorded before a metric changed)",
    )
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    _debug_option(bench)
    bench.set_defaults(func=cmd_bench)

    replay = sub.add_parser(
        "replay",
        help="render a finished run to a video: the robot, its camera's path and frustum",
        description="Render the robot carrying out the inspection of a finished `osvp-jax run` (its --out DIR) "
        "with MuJoCo: the robot, the table and the object, the executed camera path drawn as the camera goes, "
        "the initial path faint, the planned views and the camera's frustum. The video's clock follows the "
        "frames' time stamps (--speedup 1: the real pace). Needs an OpenGL backend: EGL (a GPU driver, or Mesa) "
        "or OSMesa (Debian: apt-get install libosmesa6); MUJOCO_GL=egl|osmesa picks one. MP4 needs "
        "imageio-ffmpeg (pip install 'osvp-jax[replay]'), else the video is a GIF.",
    )
    replay.add_argument("dir", metavar="DIR", help="the folder `osvp-jax run --out DIR` wrote")
    replay.add_argument(
        "--out",
        metavar="FILE",
        help="video file, .mp4 or .gif (default: DIR/replay.mp4, or .gif without imageio-ffmpeg)",
    )
    replay.add_argument("--fps", type=_positive_float, default=30.0, help="video frames per second (default: 30)")
    replay.add_argument("--size", type=_image, default=(640, 480), metavar="WxH", help="video size (default: 640x480)")
    replay.add_argument(
        "--camera",
        choices=("fixed", "orbit"),
        default="fixed",
        help="a fixed viewpoint, or one turn around the object over the video (default: fixed)",
    )
    replay.add_argument(
        "--speedup",
        type=_positive_float,
        default=1.0,
        metavar="X",
        help="play X times faster than the run's real pace (default: 1)",
    )
    replay.add_argument("--quiet", action="store_true", help="no progress bar")
    _debug_option(replay)
    replay.set_defaults(func=cmd_replay)

    report = sub.add_parser(
        "report",
        help="write report.html: an interactive 3D view, error plots and metrics of a run or a campaign",
        description="Write DIR/report.html, one page that opens in a browser without a network: for a run "
        "(`osvp-jax run --out DIR`), a 3D view of the true object, the reconstruction, the initial and the "
        "executed camera paths coloured by |e_dist|, the planned views and the robot at a waypoint you pick, "
        "plots of the errors along the path, the metrics and the run's messages; for a campaign "
        "(`osvp-jax bench --out DIR`), Table I and a page per trial.",
    )
    report.add_argument("dir", metavar="DIR", help="a run's or a campaign's output folder")
    report.add_argument("--quiet", action="store_true", help="no progress bar")
    _debug_option(report)
    report.set_defaults(func=cmd_report)
    return parser


def _version() -> str:
    from osvp_jax import __version__

    return __version__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from osvp_jax import compile_cache

    compile_cache.deterministic_gpu()  # bit-identical results on a GPU too (before the first computation)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"osvp-jax {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # one line instead of a traceback, unless --debug
        if args.debug:
            raise
        text = " ".join(str(err).split()) or "(no message)"
        print(
            f"osvp-jax {args.command}: {type(err).__name__}: {text[:500]} (--debug shows the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
