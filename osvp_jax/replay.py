"""A replay video of a finished inspection, rendered with MuJoCo (`osvp-jax replay DIR`).

The robot (the MJCF's capsules), the table and the object of the run's work cell; the executed camera
path drawn as the camera goes (blue), the initial path faint (grey), the planned views (orange dots)
and the camera's frustum. The video's clock follows the frames' time stamps
(`RunFolder.pose_times`): at `speedup` 1 it plays at the camera's real pace.

MuJoCo picks its OpenGL backend (MUJOCO_GL) when it is first imported: call `select_gl_backend()`
before anything imports mujoco (the CLI does). It keeps a MUJOCO_GL that is set, else tries EGL (a GPU
driver, or Mesa) and then OSMesa (Debian's libosmesa6, CPU only) in a subprocess each.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np

from osvp_jax.run_folder import RunFolder, frustum_corners

BACKENDS = ("egl", "osmesa")
_PROBE = "import mujoco; r = mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 8, 8); r.render(); r.close()"


class NoGLError(RuntimeError):
    """No OpenGL backend works for MuJoCo's renderer here; the message says what to install."""


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """How the video looks."""

    fps: float = 30.0  # video frames per second
    size: tuple[int, int] = (640, 480)  # width, height [px]
    camera: str = "fixed"  # "fixed" (azimuth_deg) or "orbit" (one turn around the object over the video)
    speedup: float = 1.0  # video seconds = run seconds / speedup
    azimuth_deg: float = 130.0  # viewing direction of the fixed camera [deg] (MuJoCo's free camera)
    elevation_deg: float = -22.0  # [deg]; below 0: looking down
    distance_m: float = 1.25  # from the point looked at, between the object and the camera path [m]
    path_segments: int = 300  # at most this many segments per drawn path
    frustum_m: float = 0.08  # depth of the drawn frustum [m]

    def __post_init__(self):
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if not (np.isfinite(self.speedup) and self.speedup > 0):
            raise ValueError(f"speedup must be > 0, got {self.speedup}")
        if self.camera not in ("fixed", "orbit"):
            raise ValueError(f"camera must be 'fixed' or 'orbit', got {self.camera!r}")
        w, h = self.size
        if not (16 <= w <= 4096 and 16 <= h <= 4096):
            raise ValueError(f"size must be between 16x16 and 4096x4096 px, got {w}x{h}")


def select_gl_backend() -> str:
    """The MUJOCO_GL to render with (set in os.environ); NoGLError when none works."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        raise NoGLError("mujoco was imported before a GL backend was chosen: set MUJOCO_GL (egl or osmesa) first")
    tried = []
    for backend in BACKENDS:
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        try:
            probe = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
        except subprocess.TimeoutExpired:
            tried.append(f"{backend}: timed out")
            continue
        if probe.returncode == 0:
            os.environ["MUJOCO_GL"] = backend
            return backend
        last = (probe.stderr.strip().splitlines() or ["failed"])[-1]
        tried.append(f"{backend}: {last[:200]}")
    raise NoGLError(
        "no OpenGL backend for MuJoCo's renderer: on a CPU machine install OSMesa (Debian/Ubuntu: "
        "apt-get install libosmesa6) or Mesa's EGL (libegl1 libgl1-mesa-dri); on a GPU machine the "
        "driver's EGL; or set MUJOCO_GL. Tried " + "; ".join(tried)
    )


def video_frame_poses(times: np.ndarray, fps: float, speedup: float) -> tuple[np.ndarray, np.ndarray]:
    """For each video frame, the executed pose it shows and the fraction of the way to the next one:
    (index (K,), fraction (K,)), K = 1 + floor(duration x fps / speedup)."""
    t_video = np.arange(int(np.floor((times[-1] - times[0]) * fps / speedup)) + 1) * speedup / fps + times[0]
    i = np.clip(np.searchsorted(times, t_video, side="right") - 1, 0, len(times) - 1)
    j = np.minimum(i + 1, len(times) - 1)
    span = times[j] - times[i]
    frac = np.where(span > 0, (t_video - times[i]) / np.where(span > 0, span, 1.0), 0.0)
    return i, np.clip(frac, 0.0, 1.0)


def _scene_for(run: RunFolder):
    """The run's work cell: the robot and the table, the object where it stood."""
    from osvp_jax import world

    mesh = run.object_mesh
    if mesh is None:
        raise ValueError(f"{run.path}: no object_world.ply: replay a folder written by `osvp-jax run`")
    lo, hi = mesh.bounds
    config = world.SceneConfig(object_xy=tuple(float(v) for v in (lo[:2] + hi[:2]) / 2.0), table_height=float(lo[2]))
    return world.make_scene(mesh.copy(), config)


def _subsample(n: int, k: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, k + 1)).round().astype(int))


def _capsule(scn, a, b, radius: float, rgba) -> None:
    import mujoco

    if scn.ngeom >= scn.maxgeom or np.linalg.norm(np.subtract(b, a)) < 1e-9:
        return
    g = scn.geoms[scn.ngeom]
    mujoco.mjv_initGeom(
        g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).ravel(), np.asarray(rgba, np.float32)
    )
    mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, radius, np.asarray(a, float), np.asarray(b, float))
    scn.ngeom += 1


def _sphere(scn, p, radius: float, rgba) -> None:
    import mujoco

    if scn.ngeom >= scn.maxgeom:
        return
    mujoco.mjv_initGeom(
        scn.geoms[scn.ngeom],
        mujoco.mjtGeom.mjGEOM_SPHERE,
        np.full(3, radius),
        np.asarray(p, float),
        np.eye(3).ravel(),
        np.asarray(rgba, np.float32),
    )
    scn.ngeom += 1


def _frustum(scn, T: np.ndarray, depth: float, rgba) -> None:
    """The camera's viewing pyramid (optical axis +z, x right, y down) to `depth` metres."""
    corners = frustum_corners(T, depth)
    for k in range(4):
        _capsule(scn, T[:3, 3], corners[k], 0.0015, rgba)
        _capsule(scn, corners[k], corners[(k + 1) % 4], 0.0015, rgba)


def render_frames(run: RunFolder, config: ReplayConfig = ReplayConfig(), progress: bool = True):
    """Yield the video's frames, (height, width, 3) uint8 each, in order."""
    import mujoco
    from tqdm.auto import tqdm

    from osvp_jax.world import scene as world_scene

    scene = _scene_for(run)
    model, data = scene.model, scene.data
    width, height = config.size
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    renderer = mujoco.Renderer(model, height, width, max_geom=4000)
    model.vis.headlight.ambient[:] = 0.45
    model.vis.headlight.diffuse[:] = 0.6
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    option.sitegroup[:] = 0
    for group in (world_scene.GROUP_OBJECT, world_scene.GROUP_ROBOT_CAPSULES, world_scene.GROUP_TABLE):
        option.geomgroup[group] = 1
    cam = mujoco.MjvCamera()
    cam.lookat[:] = (scene.object_center + run.T_world_cam[:, :3, 3].mean(axis=0)) / 2.0
    cam.distance, cam.elevation = config.distance_m, config.elevation_deg

    times = run.pose_times()
    index, frac = video_frame_poses(times, config.fps, config.speedup)
    p_exec, p_init = run.T_world_cam[:, :3, 3], run.T_initial[:, :3, 3]
    init_keep = _subsample(len(p_init), config.path_segments)
    try:
        for k in tqdm(range(len(index)), desc="replay", unit="frame", disable=not progress, leave=False):
            i, f = int(index[k]), float(frac[k])
            j = min(i + 1, len(run.q) - 1)
            scene.set_q((1.0 - f) * run.q[i] + f * run.q[j])
            cam.azimuth = config.azimuth_deg + (360.0 * k / max(len(index), 1) if config.camera == "orbit" else 0.0)
            renderer.update_scene(data, cam, option)
            scn = renderer.scene
            for a, b in zip(init_keep[:-1], init_keep[1:]):
                _capsule(scn, p_init[a], p_init[b], 0.0012, (0.6, 0.6, 0.6, 0.35))
            for T in run.views_T_world_cam:
                _sphere(scn, T[:3, 3], 0.008, (1.0, 0.55, 0.1, 0.9))
            done = _subsample(i + 1, config.path_segments)
            for a, b in zip(done[:-1], done[1:]):
                _capsule(scn, p_exec[a], p_exec[b], 0.002, (0.15, 0.35, 0.95, 1.0))
            T_now = run.T_world_cam[i].copy()
            T_now[:3, 3] = (1.0 - f) * p_exec[i] + f * p_exec[j]
            _frustum(scn, T_now, config.frustum_m, (0.1, 0.8, 0.2, 1.0))
            yield renderer.render().copy()
    finally:
        renderer.close()


def write_video(frames, path: str | os.PathLike, fps: float) -> int:
    """Write frames to an MP4 (imageio-ffmpeg: `pip install 'osvp-jax[replay]'`) or a GIF (Pillow),
    by the file's suffix; returns the number of frames written."""
    from osvp_jax import files

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ValueError(f"{path}: the video must be .mp4 or .gif")
    n = 0
    with files.atomic_path(path) as tmp:
        if suffix == ".mp4":
            try:
                import imageio_ffmpeg
            except ImportError as err:
                raise ValueError(
                    f"{path}: MP4 needs imageio-ffmpeg (pip install 'osvp-jax[replay]'); or write a .gif"
                ) from err
            writer = None
            for frame in frames:
                if writer is None:
                    h, w = frame.shape[:2]
                    writer = imageio_ffmpeg.write_frames(
                        str(tmp), (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=2
                    )
                    with warnings.catch_warnings():  # JAX warns of any fork; ffmpeg's child process execs at once
                        warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
                        writer.send(None)
                writer.send(np.ascontiguousarray(frame))
                n += 1
            if writer is not None:
                writer.close()
        else:
            from PIL import Image

            images = [Image.fromarray(frame).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for frame in frames]
            n = len(images)
            if n:
                images[0].save(
                    tmp, format="GIF", save_all=True, append_images=images[1:], duration=1000.0 / fps, loop=0
                )
        if n == 0:
            raise ValueError(f"{path}: no frames to write")
    return n


def default_video_name() -> str:
    """replay.mp4 where imageio-ffmpeg is installed, else replay.gif."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return "replay.gif"
    return "replay.mp4"


def replay(run: RunFolder, out: str | os.PathLike, config: ReplayConfig = ReplayConfig(), progress: bool = True) -> int:
    """Render the run to the video file `out` (.mp4 or .gif); returns the number of frames."""
    return write_video(render_frames(run, config, progress), out, config.fps)
