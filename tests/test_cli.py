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
    assert cli.main(["bench", "--objects", "sphere", "--methods", "ours,nbv", "--out", str(tmp_path / "b"),
                     "--quiet"]) == 2  # fmt: skip
    assert "nbv" in capsys.readouterr().err
