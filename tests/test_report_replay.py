"""The run's folder read back, the HTML report (checked in headless Chromium) and the replay video
(rendered by MuJoCo through OSMesa or EGL), on the small run that `sphere_run` makes once."""

from __future__ import annotations

import html.parser
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from osvp_jax import campaign, replay, report
from osvp_jax.run_folder import read_run

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
# Chromium's own background services; every other request would come from the page
BROWSER_HOSTS = ("google.com", "gvt1.com", "googleapis.com", "gstatic.com")
QUIET_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--hide-scrollbars",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-default-apps",
    "--disable-domain-reliability",
    "--no-pings",
]


# ---- the run's folder --------------------------------------------------------------------------


def test_read_run_gives_the_trajectory_and_clear_errors(sphere_run, tmp_path):
    run_dir, _ = sphere_run
    run = read_run(run_dir)
    assert run.q.shape == (len(run.T_world_cam), 7) and run.object_mesh is not None and run.reconstruction is not None
    t = run.pose_times()
    assert np.all(np.diff(t) >= 0) and t[0] >= 0
    # at each frame's pose, the frame's own stamp (the last frame's where several were taken at one pose)
    fi = run.frame_index
    last = np.r_[fi[1:] != fi[:-1], True]
    np.testing.assert_allclose(t[fi[last]], run.frame_time[last], rtol=0, atol=1e-9)
    assert np.all(t[fi] >= run.frame_time - 1e-9)
    with pytest.raises(ValueError, match="no such folder"):
        read_run(tmp_path / "nothing")
    (tmp_path / "failed").mkdir()
    (tmp_path / "failed" / "metrics.json").write_text(json.dumps({"status": "failed", "reason": "no IK"}))
    (tmp_path / "failed" / "trajectory.npz").write_bytes(b"")
    with pytest.raises(ValueError, match=r"the trial failed \(no IK\)"):
        read_run(tmp_path / "failed")


def test_video_frame_poses_follow_the_time_stamps():
    index, frac = replay.video_frame_poses(np.array([0.0, 1.0, 2.0, 2.0, 4.0]), fps=2.0, speedup=1.0)
    assert index.tolist() == [0, 0, 1, 1, 3, 3, 3, 3, 4]  # a repeated stamp is skipped
    np.testing.assert_allclose(frac, [0, 0.5, 0, 0.5, 0, 0.25, 0.5, 0.75, 0])
    index, _ = replay.video_frame_poses(np.array([0.0, 1.0, 2.0, 2.0, 4.0]), fps=2.0, speedup=4.0)
    assert index.tolist() == [0, 3, 4]  # 4x faster: one video frame per 2 s of the run


# ---- the report --------------------------------------------------------------------------------


class _Cells(html.parser.HTMLParser):
    """The data-key cells of a page's metrics table, {key: text}, and every src/href attribute."""

    def __init__(self):
        super().__init__()
        self.cells, self._key, self.links = {}, None, []

    def handle_starttag(self, tag, attrs):
        self.links += [v for k, v in attrs if k in ("src", "href") and v]
        self._key = dict(attrs).get("data-key") if tag == "td" else None
        if self._key is not None:
            self.cells[self._key] = ""

    def handle_data(self, data):
        if self._key is not None:
            self.cells[self._key] += data

    def handle_endtag(self, tag):
        self._key = None


def test_the_report_shows_the_metrics_of_metrics_json_and_needs_no_network(sphere_run):
    run_dir, _ = sphere_run
    page = (run_dir / "report.html").read_text()  # `osvp-jax run` wrote it
    parser = _Cells()
    parser.feed(page)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    shown = {k: v for k, v in metrics.items() if not isinstance(v, (dict, list))}
    assert set(parser.cells) == set(shown)
    for k, v in shown.items():
        if isinstance(v, float):
            assert float(parser.cells[k]) == v, k  # repr: the exact value
        else:
            assert parser.cells[k] == ("" if v is None else str(v)), k
    assert not [u for u in parser.links if "://" in u]  # no script, style or image from elsewhere
    assert "plotly" in page and 'id="scene"' in page and 'id="errors"' in page


def _chromium(url: str, out: Path, net_log: Path) -> None:
    cmd = [
        CHROMIUM,
        *QUIET_FLAGS,
        "--window-size=1200,900",
        "--virtual-time-budget=20000",
        f"--log-net-log={net_log}",
        f"--screenshot={out}",
        url,
    ]
    subprocess.run(cmd, capture_output=True, timeout=180, check=False)
    assert out.is_file(), f"Chromium wrote no screenshot of {url}"


def _requests(net_log: Path) -> set[str]:
    """The http(s)/ws URLs that a net log shows requested, Chromium's own services left out."""
    urls: set[str] = set()

    def walk(x):
        if isinstance(x, dict):
            for k, v in x.items():
                if (
                    k in ("url", "original_url")
                    and isinstance(v, str)
                    and v.split(":")[0] in ("http", "https", "ws", "wss")
                ):
                    urls.add(v)
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)

    walk(json.loads(net_log.read_text()).get("events", []))
    return {u for u in urls if not any(u.split("/")[2].endswith(h) for h in BROWSER_HOSTS)}


@pytest.mark.skipif(
    CHROMIUM is None, reason="Chromium is absent (Debian: apt-get install chromium; .ci/run installs it)"
)
def test_the_report_draws_its_3d_view_in_a_browser_offline(sphere_run, tmp_path):
    from PIL import Image

    run_dir, _ = sphere_run
    # the net log catches a page's requests: a page that loads from the network shows them
    probe = tmp_path / "probe.html"
    probe.write_text('<html><body><img src="https://example.invalid/x.png"></body></html>')
    _chromium(probe.as_uri(), tmp_path / "probe.png", tmp_path / "probe.json")
    assert _requests(tmp_path / "probe.json") == {"https://example.invalid/x.png"}
    _chromium((run_dir / "report.html").as_uri(), tmp_path / "shot.png", tmp_path / "net.json")
    assert _requests(tmp_path / "net.json") == set()
    img = np.asarray(Image.open(tmp_path / "shot.png").convert("RGB")).astype(int)
    canvas = img[120:700, : int(0.8 * img.shape[1])]  # the 3D view, left of its colour bar
    spread = canvas.max(axis=2) - canvas.min(axis=2)  # saturated pixels: coloured paths, frusta
    assert (spread > 80).sum() > 300, "the 3D view shows no coloured paths"
    assert len(np.unique(canvas.reshape(-1, 3), axis=0)) > 200  # shaded meshes, not a blank canvas


def test_a_campaign_report_links_every_trial_page(sphere_run, tmp_path):
    run_dir, _ = sphere_run
    root = tmp_path / "campaign"
    row = {
        "object": "sphere",
        "method": "ours",
        "seed": 0,
        "status": "ok",
        "reason": "",
        **{k: 0.0 for k in campaign.METRIC_KEYS},
    }
    failed = {**row, "seed": 1, "status": "failed", "reason": "no IK solution"}
    trial = campaign.trial_dir_for(root, "sphere", "ours", 0)
    trial.mkdir(parents=True)
    for name in ("metrics.json", "trajectory.npz"):  # what a campaign keeps of a trial
        shutil.copy(run_dir / name, trial / name)
    campaign.rewrite_results(root, [row, failed])
    page = report.report(root, progress=False).read_text()
    assert '<a href="trials/sphere/ours/seed0000/report.html">page</a>' in page and "no IK solution" in page
    assert "<table>" in page and "Table I" in page
    trial_page = (trial / "report.html").read_text()
    assert 'src="../../../../plotly.min.js"' in trial_page and (root / "plotly.min.js").stat().st_size > 1e6
    assert "true object" in trial_page  # the object was loaded by name


# ---- the replay --------------------------------------------------------------------------------


def _gl_or_skip() -> str:
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    code = "from osvp_jax import replay; print(replay.select_gl_backend())"
    probe = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    if probe.returncode != 0:
        pytest.skip(
            "no OpenGL backend for MuJoCo here (Debian: apt-get install libosmesa6; .ci/run installs it): "
            + probe.stderr.strip().splitlines()[-1]
        )
    return probe.stdout.strip()


def test_replay_writes_the_frames_the_time_stamps_ask_for_and_they_show_the_scene(sphere_run, tmp_path):
    from PIL import Image, ImageSequence

    backend = _gl_or_skip()
    run_dir, _ = sphere_run
    out = tmp_path / "replay.gif"
    env = {**os.environ, "MUJOCO_GL": backend}
    cmd = [
        sys.executable,
        "-m",
        "osvp_jax.cli",
        "replay",
        str(run_dir),
        "--out",
        str(out),
        "--size",
        "96x72",
        "--fps",
        "4",
        "--speedup",
        "4",
        "--camera",
        "orbit",
        "--quiet",
    ]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    expected = len(replay.video_frame_poses(read_run(run_dir).pose_times(), 4.0, 4.0)[0])
    with Image.open(out) as gif:
        frames = [np.asarray(f.convert("RGB")).astype(int) for f in ImageSequence.Iterator(gif)]
    assert len(frames) == expected > 3 and frames[0].shape == (72, 96, 3)
    for f in frames:
        assert f.std() > 10  # not blank: table, robot and object in the picture
    assert np.abs(frames[0] - frames[-1]).mean() > 2  # the camera orbits and the robot moves


def test_replay_without_gl_says_what_to_install(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco")
    failed = subprocess.CompletedProcess([], 1, "", "Traceback ...\nImportError: Cannot find OSMesa\n")
    monkeypatch.setattr(replay.subprocess, "run", lambda *a, **k: failed)
    with pytest.raises(replay.NoGLError, match=r"apt-get install libosmesa6.*osmesa: ImportError: Cannot find OSMesa"):
        replay.select_gl_backend()


def test_write_video_mp4_and_gif_hold_the_frames(tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs imageio-ffmpeg (the replay and test extras)")
    import imageio_ffmpeg
    from PIL import Image

    frames = [np.full((48, 64, 3), 20 * k, np.uint8) for k in range(7)]
    assert replay.write_video(iter(frames), tmp_path / "v.mp4", fps=10) == 7
    reader = imageio_ffmpeg.read_frames(str(tmp_path / "v.mp4"))
    meta = next(reader)
    got = [np.frombuffer(f, np.uint8).reshape(48, 64, 3) for f in reader]
    assert meta["size"] == (64, 48) and len(got) == 7
    np.testing.assert_allclose([g.mean() for g in got], [20 * k for k in range(7)], atol=2.0)  # (yuv420p: +-1 level)
    assert replay.write_video(iter(frames), tmp_path / "v.gif", fps=10) == 7
    with Image.open(tmp_path / "v.gif") as gif:
        assert gif.n_frames == 7
    with pytest.raises(ValueError, match=r"v\.avi: the video must be \.mp4 or \.gif"):
        replay.write_video(iter(frames), tmp_path / "v.avi", fps=10)
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left behind
