"""Atomic output files: a trial's outputs are written to a temporary file beside the target and
renamed over it, so a process killed mid-write leaves the old file or none, never half of one.

    with atomic_path(out / "trajectory.npz") as tmp:
        np.savez_compressed(tmp, q=q)
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path in `path`'s folder with the same suffix (so writers that infer the format
    from it still do); on success it is fsynced and renamed to `path`, on an exception removed."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Replace `path` atomically with `text` (UTF-8)."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8", newline="")
    return Path(path)


__all__ = ["atomic_path", "write_text"]
