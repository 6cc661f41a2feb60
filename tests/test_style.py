"""One formatter and one linter for the whole tree: `ruff format` and `ruff check` as configured in
pyproject.toml ([tool.ruff]); a change that is not formatted or not lint-clean fails here."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("command", [["format", "--check", "--diff"], ["check", "--output-format", "concise"]])
def test_the_tree_is_formatted_and_lint_clean(command):
    if importlib.util.find_spec("ruff") is None:
        pytest.skip("ruff is not installed (it comes with the test extra: pip install '.[test]')")
    run = subprocess.run([sys.executable, "-m", "ruff", *command, "."], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, (
        f"ruff {' '.join(command)} (run `ruff format . && ruff check --fix .`):\n" + (run.stdout + run.stderr)[-4000:]
    )
