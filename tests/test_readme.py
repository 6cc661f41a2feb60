"""The README's Python examples run as written (each in a fresh interpreter, from the repository root)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from tests.conftest import REPO

BLOCKS = re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.S)
# An example that runs the small sphere trial reads the compilation cache of the shared `sphere_run`
# (the same trial through the CLI; a cached run gives bit-identical results, tests/test_compile_cache.py)
# and so runs on its worker under pytest-xdist.
RUNS_THE_SPHERE = ["run_trial(" in block and '"sphere"' in block for block in BLOCKS]


def test_readme_has_examples():
    assert len(BLOCKS) >= 3 and any(RUNS_THE_SPHERE)


@pytest.mark.parametrize(
    "index",
    [
        pytest.param(i, marks=pytest.mark.xdist_group("sphere_run")) if RUNS_THE_SPHERE[i] else i
        for i in range(len(BLOCKS))
    ],
)
def test_readme_example_runs(index, tmp_path, request):
    script = tmp_path / f"readme_{index}.py"
    script.write_text(BLOCKS[index])
    env = dict(os.environ)
    if RUNS_THE_SPHERE[index]:
        env["JAX_COMPILATION_CACHE_DIR"] = str(request.getfixturevalue("sphere_run")[1])
    result = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, f"README example {index} failed:\n{BLOCKS[index]}\n{result.stderr[-3000:]}"
