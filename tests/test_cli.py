"""The command line and the project's front door (README, CI script)."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

import kinematics
from osvp_jax import cli
from tests.conftest import REPO


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "robot" in out and "examples:" in out


def test_robot_json_matches_api(capsys, robot):
    assert cli.main(["robot", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(report["T_world_cam"], np.asarray(robot.camera_pose(robot.home)), atol=1e-6)
    np.testing.assert_allclose(report["lower_rad"], np.asarray(robot.lower), atol=1e-6)
    J = np.asarray(robot.camera_jacobian(robot.home), np.float64)
    assert report["manipulability"] == pytest.approx(np.sqrt(np.linalg.det(J @ J.T)), rel=1e-4)
    assert report["within_limits"] is True


def test_robot_table_and_bad_q(capsys):
    assert cli.main(["robot"]) == 0
    out = capsys.readouterr().out
    assert "joint4" in out and "-3.0718" in out and "manipulability" in out
    assert cli.main(["robot", "--q", "0", "0", "0", "nan", "0", "0", "0"]) == 2
    assert "--q must be finite" in capsys.readouterr().err


def test_ci_runs_the_readme_test_command():
    """.ci/run extracts the README's test command; both must name the same pytest run."""
    script = (REPO / ".ci" / "run").read_text()
    awk = script.split("cmd=$(", 1)[1].split(" README.md)", 1)[0]
    cmd = subprocess.run(["bash", "-c", f"{awk} {REPO / 'README.md'}"], capture_output=True, text=True, check=True)
    assert "pytest" in cmd.stdout and "pip install" in cmd.stdout
    assert cmd.stdout.strip() in (REPO / "README.md").read_text()


def test_package_data_is_declared():
    """The MJCF and the sphere file ship with the package (a non-editable install needs them)."""
    assert kinematics.PANDA_MJCF.exists() and kinematics.PANDA_SPHERES.exists()
    pyproject = (REPO / "pyproject.toml").read_text()
    assert '"panda/*.xml"' in pyproject and '"panda/*.json"' in pyproject


def test_run_and_bench_help_and_bad_arguments(capsys, tmp_path):
    from osvp_jax import cli

    for cmd in ("run", "bench"):
        with pytest.raises(SystemExit) as e:
            cli.main([cmd, "--help"])
        assert e.value.code == 0
        assert "--out" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        cli.main(["run", "--image", "5x5"])
    assert e.value.code == 2 and "too small" in capsys.readouterr().err
    assert cli.main(["run", "--mesh", str(tmp_path / "missing.stl"), "--quiet"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert (
        cli.main(["bench", "--objects", "sphere", "--methods", "ours,nbv", "--out", str(tmp_path / "b"), "--quiet"])
        == 2
    )
    assert "nbv" in capsys.readouterr().err


def test_d_star_defaults_to_the_pipelines(capsys):
    from osvp_jax.pipeline import PipelineConfig

    d_star = PipelineConfig().d_star
    for cmd in ("run", "bench"):
        with pytest.raises(SystemExit):
            cli.main([cmd, "--help"])
        assert f"(default: {d_star:g})" in capsys.readouterr().out
        parser = cli.build_parser()
        assert cli._trial_config(parser.parse_args([cmd])).pipeline.d_star == d_star
        assert cli._trial_config(parser.parse_args([cmd, "--d-star", "0.3"])).pipeline.d_star == 0.3


def test_bad_input_through_the_command_line_is_one_line_never_a_traceback(tmp_path):
    """Each case in its own `osvp-jax` process (run at once): a non-zero exit, the argument or file
    named on the last line of stderr, no traceback."""
    import sys

    empty = tmp_path / "empty.stl"
    empty.write_text("")
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    (tmp_path / "no_meshes").mkdir()
    cases = {  # arguments -> what the message must name
        ("run", "--mesh", str(tmp_path / "missing.stl")): "missing.stl",
        ("run", "--mesh", str(empty)): "empty.stl",
        ("run", "--size", "0"): "--size",
        ("run", "--seed", "-1"): "--seed",
        ("run", "--method", "nbv"): "--method",
        ("run", "--out", str(blocker / "sub")): "--out",
        ("bench", "--objects", str(tmp_path / "no_meshes"), "--out", str(tmp_path / "b")): "no_meshes",
        ("bench", "--objects", "sphere", "--out", str(blocker / "sub")): "--out",
    }
    code = "import sys; from osvp_jax.cli import main; sys.exit(main(sys.argv[1:]))"
    procs = {
        args: subprocess.Popen(
            [sys.executable, "-c", code, *args, "--quiet"] if args[0] == "run" else [sys.executable, "-c", code, *args],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for args in cases
    }
    for args, proc in procs.items():
        _, err = proc.communicate(timeout=300)
        assert proc.returncode != 0, args
        assert "Traceback" not in err, err
        assert cases[args] in err.strip().splitlines()[-1], (args, err)


def test_an_unexpected_error_is_one_line_and_debug_shows_it(capsys, monkeypatch):
    def broken(args):
        raise RuntimeError("something\nunexpected")

    parser = cli.build_parser

    def patched():
        p = parser()
        p._subparsers._group_actions[0].choices["robot"].set_defaults(func=broken)
        return p

    monkeypatch.setattr(cli, "build_parser", patched)
    assert cli.main(["robot"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["osvp-jax robot: RuntimeError: something unexpected (--debug shows the traceback)"]
    with pytest.raises(RuntimeError, match="unexpected"):
        cli.main(["robot", "--debug"])


def test_method_choices_come_from_the_experiments_registry_without_importing_it_early():
    """`--method`/`--methods` list experiment.METHODS, read only when needed: building the parser
    imports no mujoco (replay must choose the GL backend first)."""
    code = (
        "import sys; from osvp_jax import cli; p = cli.build_parser(); p.parse_args(['replay', 'x']); "
        "print('mujoco' in sys.modules, 'osvp_jax.experiment' in sys.modules)"
    )
    import sys

    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == (
        "False False\n"
    )
    from osvp_jax import experiment

    action = next(
        a for a in cli.build_parser()._subparsers._group_actions[0].choices["run"]._actions if a.dest == "method"
    )
    assert list(action.choices) == list(experiment.METHODS) and "dm-osvp" in action.choices
    assert experiment.METHOD_DISPLAY["ours-paper"] == "Ours, paper's window (20)"
