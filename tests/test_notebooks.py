"""The notebooks in notebooks/ (issue 20): every one runs top to bottom in quick mode
(OSVP_NOTEBOOK_QUICK=1: small batches, windows, images and few iterations), so that none can rot
unnoticed, and every one is committed without outputs.

The notebooks run in their own kernels, two at a time (most of their time is XLA compilation); a
cell that raises fails its notebook's test with the cell and the traceback."""

from __future__ import annotations

import concurrent.futures
import os
import time
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT = 900  # [s] per cell: generous, a loaded machine compiles slowly
WORKERS = max(1, min(2, os.cpu_count() or 1))
# started first, so that the longest runs do not end up alone at the end (quick mode, 2-core CPU)
SLOWEST_FIRST = ("inspect_object.ipynb", "window_latency.ipynb", "batch_optimize.ipynb", "gradient_checks.ipynb")


def execute(name: str) -> float:
    """Run notebooks/<name> in a fresh kernel in quick mode (outputs are not written back); its wall time [s]."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    env = {**os.environ, "OSVP_NOTEBOOK_QUICK": "1", "MPLBACKEND": "Agg"}
    client = NotebookClient(
        nb, timeout=CELL_TIMEOUT, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK_DIR)}}
    )
    t0 = time.perf_counter()
    client.execute(env=env)
    return time.perf_counter() - t0


@pytest.fixture(scope="module")
def runs(request):
    """The selected notebooks started at once, WORKERS at a time: {name: future of its wall time}."""
    pytest.importorskip("nbclient", reason="the notebook tests need the test extra: pip install '.[test]'")
    selected = [
        item.callspec.params["name"]
        for item in request.session.items
        if getattr(item, "originalname", None) == "test_notebook_runs" and item.module.__name__ == __name__
    ]
    selected.sort(key=lambda name: SLOWEST_FIRST.index(name) if name in SLOWEST_FIRST else len(SLOWEST_FIRST))
    pool = concurrent.futures.ThreadPoolExecutor(WORKERS)
    futures = {name: pool.submit(execute, name) for name in selected}
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def test_there_are_notebooks():
    assert {
        "batch_optimize.ipynb",
        "gradient_checks.ipynb",
        "inspect_object.ipynb",
        "kinematics_tour.ipynb",
        "window_latency.ipynb",
    } <= set(NOTEBOOKS)


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs(name, runs, capsys):
    seconds = runs[name].result()  # re-raises the first failing cell (nbclient's CellExecutionError)
    with capsys.disabled():
        print(f"\n{name}: ran in {seconds:.0f} s (quick mode, {WORKERS} at a time)", end="")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_committed_without_outputs(name):
    import json

    nb = json.loads((NOTEBOOK_DIR / name).read_text())
    dirty = [
        i
        for i, cell in enumerate(nb["cells"])
        if cell["cell_type"] == "code" and (cell.get("outputs") or cell.get("execution_count") is not None)
    ]
    assert not dirty, (
        f"{name}: code cells {dirty} have outputs or execution counts; clear them before "
        f"committing (jupyter nbconvert --clear-output --inplace notebooks/{name})"
    )
