"""Atomic output files (osvp_jax.files): a writer that dies mid-file leaves the old file whole."""

from __future__ import annotations

import numpy as np
import pytest

from osvp_jax import files


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "trajectory.npz"
    np.savez_compressed(target, q=np.arange(3.0))
    with pytest.raises(RuntimeError):
        with files.atomic_path(target) as tmp:
            assert tmp.suffix == ".npz" and tmp.parent == tmp_path
            tmp.write_bytes(b"PK\x03\x04 half a zip")  # a half-written file ...
            raise RuntimeError("killed")  # ... then the writer dies
    np.testing.assert_array_equal(np.load(target)["q"], np.arange(3.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trajectory.npz"]


def test_a_finished_write_replaces_the_file(tmp_path):
    target = tmp_path / "metrics.json"
    files.write_text(target, "old")
    files.write_text(target, '{"mde_m": 0.001}\n')
    assert target.read_text() == '{"mde_m": 0.001}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    with files.atomic_path(tmp_path / "mesh.ply") as tmp:  # writers that infer the format see the suffix
        assert tmp.suffix == ".ply"
        tmp.write_text("ply")
    assert (tmp_path / "mesh.ply").read_text() == "ply"
