"""The `osvp-jax` command line: a thin layer that parses arguments, calls the library, prints results."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

DESCRIPTION = """\
osvp-jax plans how an eye-in-hand depth camera on a Franka Emika Panda inspects an unknown object:
from one RGB-D frame it predicts the object's shape, plans the fewest views that cover it, orders them
into the shortest path, and reshapes that path online as the camera learns the real surface.
"""

EPILOG = """\
examples:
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
    print(f"Franka Emika Panda ({kinematics.PANDA_MJCF.name}), {robot.n_dof} joints, {robot.n_spheres} collision spheres")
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="osvp-jax",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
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
    robot.set_defaults(func=cmd_robot)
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
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
