"""Reading back what a trial wrote (`experiment.write_outputs`): the folder of `osvp-jax run` or one
trial of a campaign, for the replay video and the HTML report.

    run = read_run("osvp_run")
    run.q, run.T_world_cam, run.pose_times(), run.metrics["mde_m"], run.object_mesh

Files: metrics.json and trajectory.npz (always), object_world.ply and reconstruction.ply (written by
`osvp-jax run`; a campaign's trials have none, so `object_mesh` is None there unless given).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import trimesh

from osvp_jax.frames import Intrinsics
from osvp_jax.plots import arc_length

DEFAULT_SPEED = 0.1  # [m/s] the camera speed assumed where a run has fewer than two frames


@dataclasses.dataclass(frozen=True, eq=False)
class RunFolder:
    """One finished trial. Arrays as trajectory.npz holds them; meshes in the world frame."""

    path: Path
    metrics: dict  # metrics.json
    q: np.ndarray  # (P, 7) executed joint configurations [rad]
    T_world_cam: np.ndarray  # (P, 4, 4) executed camera poses
    q_initial: np.ndarray  # (N, 7) the initial joint path [rad]
    T_initial: np.ndarray  # (N, 4, 4) its camera poses
    frame_index: np.ndarray  # (F,) executed pose of each captured frame
    frame_time: np.ndarray  # (F,) the frames' time stamps [s]
    views_T_world_cam: np.ndarray  # (V, 4, 4) the planned views
    object_mesh: trimesh.Trimesh | None  # the true object (object_world.ply)
    reconstruction: trimesh.Trimesh | None  # reconstruction.ply

    def arc_length(self) -> np.ndarray:
        """(P,) camera distance travelled up to each executed pose [m]."""
        return arc_length(self.T_world_cam[:, :3, 3])

    def pose_times(self) -> np.ndarray:
        """(P,) time of each executed pose [s], from the frames' time stamps: interpolated between
        frames along the camera's arc length and extended beyond them at the frames' mean speed (at a
        pose where several frames were taken, the last one's stamp)."""
        s = self.arc_length()
        fi, ft = self.frame_index, self.frame_time
        if len(fi) >= 2 and ft[-1] > ft[0] and s[fi[-1]] > s[fi[0]]:
            speed = (s[fi[-1]] - s[fi[0]]) / (ft[-1] - ft[0])
            s0, t0 = s[fi[0]], ft[0]
        else:
            speed, s0, t0 = DEFAULT_SPEED, 0.0, 0.0
        t = t0 + (s - s0) / speed
        if len(fi) >= 2:
            inside = (s >= s[fi[0]]) & (s <= s[fi[-1]])
            t[inside] = np.interp(s[inside], s[fi], ft)
        t = np.maximum.accumulate(t)
        return t - min(t[0], 0.0)


def frustum_corners(T_world_cam: np.ndarray, depth: float) -> np.ndarray:
    """(4, 3) world corners, at `depth` [m] along the optical axis (+z; x right, y down), of the
    simulated camera's field of view (`Intrinsics.realsense_d435`, the same at every image size)."""
    intr = Intrinsics.realsense_d435()
    x, y = depth * 0.5 * intr.width / intr.fx, depth * 0.5 * intr.height / intr.fy
    corners = np.array([[sx * x, sy * y, depth] for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return corners @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def read_run(path, object_mesh: trimesh.Trimesh | None = None) -> RunFolder:
    """The trial in folder `path`; ValueError naming the folder or file when something is missing or
    unreadable. `object_mesh` (world frame) stands in for a missing object_world.ply."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: no such folder (expected the --out folder of `osvp-jax run`)")
    for name in ("metrics.json", "trajectory.npz"):
        if not (path / name).is_file():
            raise ValueError(f"{path}: no {name} here: not a finished trial's folder")
    try:
        metrics = json.loads((path / "metrics.json").read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path / 'metrics.json'}: not readable JSON ({err})") from err
    if metrics.get("status") != "ok":
        raise ValueError(f"{path}: the trial failed ({metrics.get('reason', 'no reason recorded')}): nothing to show")
    try:
        with np.load(path / "trajectory.npz") as z:
            data = {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError) as err:
        raise ValueError(f"{path / 'trajectory.npz'}: not readable ({err})") from err
    need = ("q", "T_world_cam", "initial_q", "initial_T_world_cam", "frame_index", "frame_time", "views_T_world_cam")
    missing = [k for k in need if k not in data]
    if missing:
        raise ValueError(f"{path / 'trajectory.npz'}: lacks {', '.join(missing)}")
    return RunFolder(
        path=path,
        metrics=metrics,
        q=data["q"],
        T_world_cam=data["T_world_cam"],
        q_initial=data["initial_q"],
        T_initial=data["initial_T_world_cam"],
        frame_index=data["frame_index"].astype(int),
        frame_time=data["frame_time"],
        views_T_world_cam=data["views_T_world_cam"],
        object_mesh=_mesh(path / "object_world.ply") if object_mesh is None else object_mesh,
        reconstruction=_mesh(path / "reconstruction.ply"),
    )


def _mesh(path: Path) -> trimesh.Trimesh | None:
    if not path.is_file():
        return None
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for unreadable files
        raise ValueError(f"{path}: not a readable mesh ({type(err).__name__}: {err})") from err
    return mesh if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) else None
