"""The campaign runner: plan order, recording, resuming after interruptions, Table I, workers, objects."""

from __future__ import annotations

import functools
import json
import math
import os
import re
import statistics

import numpy as np
import pytest

from osvp_jax import campaign
from osvp_jax.campaign import COLUMNS, METRIC_KEYS, format_table, read_results, resolve_objects, run_campaign
from tests.campaign_fakes import fake_trial, metrics_for
from tests.conftest import shared_path

OBJECTS, METHODS, TRIALS = ["a", "b"], ["ours", "dm-osvp", "ma-scvp"], 3
DISPLAY = {"ours": "Ours", "dm-osvp": "DM-OSVP", "ma-scvp": "MA-SCVP"}  # titles of the methods' rows
PLAN = [(o, m, s) for s in range(TRIALS) for o in OBJECTS for m in METHODS]


def run(out, fn=fake_trial, **kw):
    return run_campaign(OBJECTS, METHODS, TRIALS, out, fn, progress=False, **kw)


def data_lines(out):
    lines = (out / "results.csv").read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS)
    return sorted(lines[1:])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted sequential campaign."""
    out = tmp_path_factory.mktemp("reference")
    return out, run(out)


def test_uninterrupted_campaign_records_every_trial(reference):
    out, result = reference
    assert result.complete and result.n_run == len(PLAN) == 18 and result.n_skipped == 0
    assert [campaign.row_key(r) for r in result.rows] == PLAN  # seed, object, method order
    rows = {campaign.row_key(r): r for r in read_results(out / "results.csv")}
    assert len(rows) == 18
    # (seed 1, ma-scvp) failed as reported: NaN metrics, reason on one line
    for o in OBJECTS:
        r = rows[(o, "ma-scvp", 1)]
        assert r["status"] == "failed" and r["reason"] == "no IK solution for view 3"
        assert all(math.isnan(r[k]) for k in METRIC_KEYS)
    # the trial that raised: failed, with the exception as reason and the traceback on disk
    r = rows[("b", "dm-osvp", 2)]
    assert r["status"] == "failed" and r["reason"] == "RuntimeError: boom"
    error = (campaign.trial_dir_for(out, "b", "dm-osvp", 2) / "error.txt").read_text()
    assert "Traceback" in error and "RuntimeError: boom" in error
    # ok rows hold exactly what trial_fn returned (repr round-trips floats)
    r = rows[("a", "ours", 2)]
    assert r["status"] == "ok" and r["reason"] == ""
    assert all(r[k] == v for k, v in metrics_for("a", "ours", 2).items())
    assert (result.n_ok, result.n_failed) == (15, 3)


def test_interrupted_and_torn_campaign_resumes_to_the_same_results(reference, tmp_path):
    ref_out, _ = reference
    stop = ("b", "ours", 1)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, functools.partial(fake_trial, stop_at=stop))
    rows = read_results(tmp_path / "results.csv")
    # everything before the interrupted trial, in plan order: whole (object, seed) groups
    assert [campaign.row_key(r) for r in rows] == PLAN[: PLAN.index(stop)]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] is False and summary["n_rows"] == len(rows)
    # a kill in the middle of writing a row leaves a torn last line
    with open(tmp_path / "results.csv", "a") as f:
        f.write("b,ours,1,ok,0.12")
    result = run(tmp_path)
    assert result.complete and result.n_skipped == PLAN.index(stop) and result.n_run == len(PLAN) - PLAN.index(stop)
    assert data_lines(tmp_path) == data_lines(ref_out)
    assert (tmp_path / "table.md").read_text() == (ref_out / "table.md").read_text()
    assert (tmp_path / "summary.json").read_text() == (ref_out / "summary.json").read_text()
    # resuming a complete campaign runs nothing, failed trials included
    again = run(tmp_path)
    assert again.n_run == 0 and again.n_skipped == 18 and data_lines(tmp_path) == data_lines(ref_out)


def test_retry_failed_replaces_the_failed_rows(reference, tmp_path):
    ref_out, _ = reference
    for name in ("results.csv",):
        (tmp_path / name).write_bytes((ref_out / name).read_bytes())
    result = run(tmp_path, functools.partial(fake_trial, fixed=True), retry_failed=True)
    assert result.n_run == 3 and result.n_skipped == 15  # the three failed trials, rerun
    rows = read_results(tmp_path / "results.csv")
    assert len(rows) == 18 and len({campaign.row_key(r) for r in rows}) == 18
    fixed = {campaign.row_key(r): r for r in rows}[("b", "dm-osvp", 2)]
    assert fixed["status"] == "ok" and fixed["mde_m"] == metrics_for("b", "dm-osvp", 2)["mde_m"]
    assert not (campaign.trial_dir_for(tmp_path, "b", "dm-osvp", 2) / "error.txt").exists()
    assert result.n_failed == 2  # the reported failures fail again


def test_a_campaign_recorded_before_a_metric_resumes_with_nan_there(reference, tmp_path):
    ref_out, _ = reference
    lines = (ref_out / "results.csv").read_text().splitlines()
    drop = COLUMNS.index("clearance_m")
    old = [",".join(f for i, f in enumerate(line.split(",")) if i != drop) for line in lines]  # no commas in reasons
    (tmp_path / "results.csv").write_text("\n".join(old) + "\n")
    rows, ref_rows = read_results(tmp_path / "results.csv"), read_results(ref_out / "results.csv")
    assert [campaign.row_key(r) for r in rows] == [campaign.row_key(r) for r in ref_rows]
    for r, ref in zip(rows, ref_rows):
        assert math.isnan(r["clearance_m"])
        assert all(r[k] == ref[k] or (math.isnan(r[k]) and math.isnan(ref[k])) for k in COLUMNS if k != "clearance_m")
    result = run(tmp_path)  # nothing to run; the file gets today's columns
    assert result.n_run == 0 and (tmp_path / "results.csv").read_text().splitlines()[0] == ",".join(COLUMNS)
    assert all(math.isnan(r["clearance_m"]) for r in read_results(tmp_path / "results.csv"))
    # metrics out of order, or unknown, are not a campaign's
    swapped = list(COLUMNS)
    swapped[4], swapped[5] = swapped[5], swapped[4]
    (tmp_path / "results.csv").write_text(",".join(swapped) + "\n")
    with pytest.raises(ValueError, match="not those of a campaign"):
        read_results(tmp_path / "results.csv")


def test_the_table_counts_trials_in_contact():
    rows = [
        {
            "object": "a",
            "method": "ours",
            "seed": s,
            "status": "ok",
            "reason": "",
            **metrics_for("a", "ours", s),
            "clearance_m": c,
        }
        for s, c in enumerate([-0.004, 0.02, math.nan, -0.0])
    ]
    rows.append({**rows[0], "seed": 9, "status": "failed", "clearance_m": -1.0})
    table = format_table(rows, display=DISPLAY)
    assert _cell(table, "All objects", "Ours", 1) == "4 / 1"
    body = table.split("## All objects\n")[1].splitlines()
    h = next(i for i, line in enumerate(body) if "in contact" in line)  # the further metrics' table

    def cells(line):
        return [c.strip() for c in line.strip("|").split("|")]

    ours = cells(next(line for line in body[h:] if line.startswith("| Ours |")))
    assert ours[cells(body[h]).index("in contact")] == "1"  # -0.004; 0 is touching, not in it; NaN unknown
    assert json.loads(json.dumps(campaign.summarize(rows)))["overall"]["ours"]["n_contact"] == 1


def test_the_reliability_section_counts_failures_contacts_violations_and_rejected_chunks():
    def row(seed, status="ok", reason="", **kw):
        return {
            "object": "a",
            "method": "ours",
            "seed": seed,
            "status": status,
            "reason": reason,
            **metrics_for("a", "ours", seed),
            "clearance_m": 0.1,
            "joint_limit_violations": 0.0,
            "n_chunks_rejected": 0.0,
            "stopped_early": 0.0,
            **kw,
        }

    rows = [
        row(0, clearance_m=-0.01, n_chunks_rejected=2.0),
        row(1, joint_limit_violations=3.0),
        row(2, n_chunks_rejected=1.0, stopped_early=1.0),
        row(3, n_chunks_rejected=math.nan),
        row(4, "failed", "no IK | solution"),
        row(5, "failed", "no IK | solution"),
        row(6, "failed", "boom"),
    ]
    rows.append({**row(7), "method": "dm-osvp"})
    section = format_table(rows, display=DISPLAY).split("## Reliability (all objects)\n")[1].split("\n## ")[0]
    assert "| Ours | 7 | 3: 2 × no IK / solution; 1 × boom | 1 | 1 | 2 (3) | 1 |" in section
    assert "| DM-OSVP | 1 | 0 | 0 | 0 | 0 (0) | 0 |" in section


def _cell(table: str, section: str, method: str, column: int) -> str:
    body = table.split(f"## {section}\n")[1]
    line = next(ln for ln in body.splitlines() if ln.startswith(f"| {method} |"))
    return [c.strip() for c in line.strip("|").split("|")][column]


def test_table_matches_an_independent_computation(reference):
    out, result = reference
    table = (out / "table.md").read_text()
    assert table == format_table(list(result.rows), methods=METHODS, objects=OBJECTS)
    assert "L̄ ± SD [m]" in table and "PDSA ± SD [1/m²]" in table and "CD ± SD [m²]" in table
    # dm-osvp, all objects: trial (b, 2) failed, 5 ok (rows titled by the method's name: no display given)
    ok = [metrics_for(o, "dm-osvp", s) for o in OBJECTS for s in range(TRIALS) if (o, s) != ("b", 2)]
    assert _cell(table, "All objects", "dm-osvp", 1) == "5 / 1"
    mean, sd = statistics.fmean(m["mde_m"] for m in ok), statistics.stdev(m["mde_m"] for m in ok)
    got = re.fullmatch(r"(\S+) ± (\S+)", _cell(table, "All objects", "dm-osvp", 3))
    assert float(got[1]) == pytest.approx(mean, rel=1e-3) and float(got[2]) == pytest.approx(sd, rel=1e-3)
    # ma-scvp on object a: seeds 0 and 2 ok
    vals = [metrics_for("a", "ma-scvp", s)["pdsa_per_m2"] for s in (0, 2)]
    got = re.fullmatch(r"(\S+) ± (\S+)", _cell(table, "Object: a", "ma-scvp", 5))
    assert _cell(table, "Object: a", "ma-scvp", 1) == "2 / 1"
    assert float(got[1]) == pytest.approx(statistics.fmean(vals), rel=1e-4)
    assert float(got[2]) == pytest.approx(statistics.stdev(vals), rel=1e-4)
    summary = json.loads((out / "summary.json").read_text())
    stat = summary["per_object"]["a"]["ma-scvp"]["metrics"]["pdsa_per_m2"]
    assert stat["n"] == 2 and stat["mean"] == pytest.approx(statistics.fmean(vals), rel=1e-12)
    assert summary["overall"]["dm-osvp"]["failure_reasons"] == {"RuntimeError: boom": 1}
    # one ok trial: SD undefined
    single = [dict(r) for r in result.rows if (r["object"], r["method"], r["seed"]) == ("a", "ours", 0)]
    assert f"{metrics_for('a', 'ours', 0)['moe']:#.4g} ± –" in format_table(single)


def test_clear_errors(tmp_path):
    with pytest.raises(ValueError, match=r"unknown method.*'osvp'.*valid methods"):
        run_campaign(["a"], ["ours", "osvp"], 1, tmp_path, fake_trial, progress=False, valid_methods=METHODS)
    with pytest.raises(ValueError, match="methods must be non-empty names"):
        run_campaign(["a"], ["ours", ""], 1, tmp_path, fake_trial, progress=False)
    with pytest.raises(ValueError, match="trials must be an integer >= 1"):
        run_campaign(["a"], ["ours"], 0, tmp_path, fake_trial, progress=False)
    with pytest.raises(ValueError, match="trials must be an integer >= 1, got 2.5"):
        run_campaign(["a"], ["ours"], 2.5, tmp_path, fake_trial, progress=False)
    with pytest.raises(ValueError, match=r"seeds must give one seed per trial \(2\), got 3"):
        run_campaign(["a"], ["ours"], 2, tmp_path, fake_trial, seeds=[4, 5, 6], progress=False)
    with pytest.raises(ValueError, match="seeds has repeated values"):
        run_campaign(["a"], ["ours"], 2, tmp_path, fake_trial, seeds=[4, 4], progress=False)
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        run_campaign(["a"], ["ours"], 1, tmp_path, fake_trial, workers=0, progress=False)
    with pytest.raises(ValueError, match="objects has repeated names"):
        run_campaign(["a", "a"], ["ours"], 1, tmp_path, fake_trial, progress=False)
    with pytest.raises(ValueError, match="picklable"):
        run_campaign(["a"], ["ours"], 1, tmp_path, lambda *a: {}, workers=2, progress=False)
    other = tmp_path / "other"
    other.mkdir()
    (other / "results.csv").write_text("object,method,seed,status,L\nx,ours,0,ok,1.0\n")
    with pytest.raises(ValueError, match=r"results.csv has the columns .*left as it is"):
        run_campaign(["a"], ["ours"], 1, other, fake_trial, progress=False)
    assert (other / "results.csv").read_text() == "object,method,seed,status,L\nx,ours,0,ok,1.0\n"
    # a malformed trial result is a failed trial, not a crash
    result = run_campaign(["a"], ["ours"], 1, tmp_path / "bad", _no_metrics, progress=False)
    assert result.rows[0]["status"] == "failed" and "without the metrics" in result.rows[0]["reason"]
    # explicit seeds (NumPy integers too) name the trials; odd object names get safe folders
    result = run_campaign(
        ["a/b c.obj"], ["ours"], 2, tmp_path / "seeds", fake_trial, seeds=np.array([7, 3]), progress=False
    )
    assert [r["seed"] for r in result.rows] == [7, 3] and result.n_ok == 2
    tdir = campaign.trial_dir_for(tmp_path / "seeds", "a/b c.obj", "ours", 7)
    assert tdir.parent.parent.name.startswith("b_c.obj-") and (tdir / "env.json").is_file()
    # a torn header (killed while creating the file) is rewritten
    (tmp_path / "torn").mkdir()
    (tmp_path / "torn" / "results.csv").write_text("object,meth")
    assert run_campaign(["a"], ["ours"], 1, tmp_path / "torn", fake_trial, progress=False).n_run == 1
    assert (tmp_path / "torn" / "results.csv").read_text().splitlines()[0] == ",".join(COLUMNS)
    # custom method names are accepted when declared valid
    result = run_campaign(["a"], ["mine"], 1, tmp_path / "mine", _no_metrics, progress=False, valid_methods=["mine"])
    assert result.n_planned == 1
    # and any name without valid_methods
    assert run_campaign(["a"], ["theirs"], 1, tmp_path / "any", _no_metrics, progress=False).n_planned == 1


def test_display_titles_the_rows_and_orders_the_methods():
    rows = [
        {"object": "a", "method": m, "seed": 0, "status": "ok", "reason": "", **metrics_for("a", m, 0)}
        for m in ("zeta", "ours", "alpha", "dm-osvp")
    ]

    def titles(table):
        body = table.split("## All objects\n")[1].strip().split("\n\n")[0].splitlines()[2:]
        return [line.split(" | ")[0].removeprefix("| ") for line in body]

    assert titles(format_table(rows)) == ["alpha", "dm-osvp", "ours", "zeta"]  # no display: sorted, by name
    display = {"dm-osvp": "DM-OSVP", "ours": "Ours"}
    assert titles(format_table(rows, display=display)) == ["DM-OSVP", "Ours", "alpha", "zeta"]
    assert campaign.summarize(rows, display=display)["methods"] == ["dm-osvp", "ours", "alpha", "zeta"]
    assert titles(format_table(rows, methods=["zeta", "ours"], display=display)) == ["zeta", "Ours"]


def _no_metrics(obj, method, seed, trial_dir):
    return {"status": "ok", "reason": ""}


def test_one_campaign_per_folder(tmp_path):
    fcntl = pytest.importorskip("fcntl")
    with open(tmp_path / ".campaign.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(RuntimeError, match="another campaign is running"):
            run(tmp_path)


def test_parallel_workers_share_gpus_and_match_sequential(reference, tmp_path, monkeypatch):
    ref_out, _ = reference
    for var in ("XLA_PYTHON_CLIENT_PREALLOCATE", "XLA_PYTHON_CLIENT_MEM_FRACTION", "JAX_COMPILATION_CACHE_DIR"):
        monkeypatch.delenv(var, raising=False)
    # 3 workers on 2 "GPUs": worker i gets GPU devices[i % 2]; two share one, so memory is split
    result = run(tmp_path, functools.partial(fake_trial, sleep_s=0.02), workers=3, devices=["3", "5"])
    assert result.complete and result.n_run == 18
    assert data_lines(tmp_path) == data_lines(ref_out)
    assert (tmp_path / "table.md").read_text() == (ref_out / "table.md").read_text()
    envs = [json.loads(p.read_text()) for p in (tmp_path / "trials").rglob("env.json")]
    assert len(envs) == 18
    for env in envs:
        assert env["CUDA_VISIBLE_DEVICES"] == ["3", "5"][int(env["OSVP_CAMPAIGN_WORKER"]) % 2]
        assert env["JAX_COMPILATION_CACHE_DIR"] == str((tmp_path / ".jax_cache").resolve())
        assert env["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
        assert float(env["XLA_PYTHON_CLIENT_MEM_FRACTION"]) == pytest.approx(0.45)
    index_of_pid = {e["pid"]: e["OSVP_CAMPAIGN_WORKER"] for e in envs}
    assert len(set(index_of_pid.values())) == len(index_of_pid)  # each process has its own index


def test_a_trial_that_kills_its_worker_fails_alone(reference, tmp_path):
    ref_out, _ = reference
    crash = ("a", "dm-osvp", 1)
    result = run(tmp_path, functools.partial(fake_trial, crash_at=crash), workers=2, devices=[])
    assert result.complete
    rows = {campaign.row_key(r): r for r in result.rows}
    assert rows[crash]["status"] == "failed" and "worker process died" in rows[crash]["reason"]
    ref = {campaign.row_key(r): r for r in read_results(ref_out / "results.csv")}
    for key in PLAN:
        if key != crash:  # the innocent trials in flight beside it were rerun and are unaffected
            assert campaign.format_line(rows[key]) == campaign.format_line(ref[key])


def test_resolve_objects(tmp_path):
    assert resolve_objects(" toy_duck, mug ,sphere") == ["toy_duck", "mug", "sphere"]
    with pytest.raises(ValueError, match="empty name"):
        resolve_objects("mug,,box")
    with pytest.raises(ValueError, match="repeated"):
        resolve_objects("mug,mug")
    with pytest.raises(ValueError, match="no objects.json and no mesh files"):
        resolve_objects(str(tmp_path))
    for name in ("b.ply", "a.obj", "notes.txt"):
        (tmp_path / name).write_text("")
    assert resolve_objects(str(tmp_path)) == [str(tmp_path / "a.obj"), str(tmp_path / "b.ply")]
    objects_dir = shared_path("objects")
    expected = list(json.loads((objects_dir / "objects.json").read_text())["objects"])
    assert resolve_objects(str(objects_dir)) == expected and "bunny" in expected


def test_parallel_campaign_interrupted_then_resumed(reference, tmp_path):
    ref_out, _ = reference
    stop = ("a", "ma-scvp", 2)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, functools.partial(fake_trial, stop_at=stop), workers=2, devices=[])
    rows = read_results(tmp_path / "results.csv")
    assert 0 < len(rows) < len(PLAN) and stop not in {campaign.row_key(r) for r in rows}
    # trials run in plan order, two at a time: all before the stop are done but one that was in flight
    assert len(set(PLAN[: PLAN.index(stop)]) - {campaign.row_key(r) for r in rows}) <= 1
    result = run(tmp_path, workers=2, devices=[])
    assert result.complete and result.n_skipped == len(rows)
    assert data_lines(tmp_path) == data_lines(ref_out)
    assert (tmp_path / "table.md").read_text() == (ref_out / "table.md").read_text()


def test_progress_bar(tmp_path, capsys):
    run_campaign(["a"], ["ours", "ma-scvp"], 2, tmp_path, fake_trial, progress=True)
    err = capsys.readouterr().err
    assert "4/4" in err and "failed=1" in err


def test_detect_gpus_without_jax(tmp_path, monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,2")
    assert campaign.detect_gpus() == ["0", "2"]
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert campaign.detect_gpus() == []
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    fake = tmp_path / "nvidia-smi"
    fake.write_text("#!/bin/sh\necho 'GPU 0: NVIDIA H100 (UUID: GPU-1)'\necho 'GPU 1: NVIDIA H100 (UUID: GPU-2)'\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", str(tmp_path))
    assert campaign.detect_gpus() == ["0", "1"]
    monkeypatch.setenv("PATH", str(tmp_path / "nowhere"))
    assert campaign.detect_gpus() == []


def test_a_campaign_killed_at_random_moments_resumes_to_the_same_results(reference, tmp_path):
    """SIGKILL a campaign process 20 times at random moments (between trials, inside a trial, while a
    row or the table is written); each restart resumes, and the end equals the uninterrupted run.
    While a process holds the folder, a second campaign there is refused."""
    import os
    import random
    import signal
    import subprocess
    import sys
    import time

    ref_out, _ = reference
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "tests.campaign_fakes", str(out), "0.5"]
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rng = random.Random(0)
    kills = 0
    for _ in range(20):
        proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(rng.uniform(0.1, 1.0))  # start-up ~0.3 s, then 0.5 s a trial: 18 trials outlast 20 kills
        if proc.poll() is None:
            if kills == 0 and (out / "results.csv").exists():
                with pytest.raises(RuntimeError, match="another campaign is running"):
                    run(out)
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.communicate(timeout=60)
        if (out / "results.csv").exists():  # what a kill left: a readable file, no key twice
            keys = [campaign.row_key(r) for r in read_results(out / "results.csv")]
            assert len(keys) == len(set(keys)) and set(keys) <= set(PLAN)
    assert kills >= 15, f"only {kills} of 20 runs were killed: the campaign ran faster than assumed"
    last = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=120)
    assert last.returncode == 0 and last.stdout.strip() == "complete", last.stderr
    assert data_lines(out) == data_lines(ref_out)
    assert (out / "table.md").read_text() == (ref_out / "table.md").read_text()
    assert (out / "summary.json").read_text() == (ref_out / "summary.json").read_text()


def _stat_fields(pid) -> list[str]:
    """The fields of /proc/<pid>/stat after the command name (state, parent id, ...); [] if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except OSError:
        return []


def _children(pid: int) -> set[int]:
    """The ids of the processes whose parent is `pid`."""
    ids = (entry for entry in os.listdir("/proc") if entry.isdigit())
    return {int(c) for c in ids if (fields := _stat_fields(c)) and int(fields[1]) == pid}


def _running(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (ended, not yet reaped)."""
    fields = _stat_fields(pid)
    return bool(fields) and fields[0] != "Z"


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc to find the worker processes")
def test_workers_end_when_the_campaign_process_is_killed(tmp_path):
    """SIGKILL the parent of a two-worker campaign while its workers are inside 60 s trials: the
    workers end within seconds (they do not finish their trials as orphans)."""
    import signal
    import subprocess
    import sys
    import time

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cmd = [sys.executable, "-m", "tests.campaign_fakes", str(tmp_path / "out"), "60", "2"]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while len(children := _children(proc.pid)) < 3 and time.monotonic() < deadline:  # 2 workers + the
            time.sleep(0.2)  # resource tracker
        assert len(children) >= 3, f"the campaign started {len(children)} child processes, expected 2 workers and more"
        time.sleep(2.0)  # the workers are inside their first trials
        assert proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 20
        while (alive := {c for c in children if _running(c)}) and time.monotonic() < deadline:
            time.sleep(0.2)
        for c in alive:  # clean up before failing
            os.kill(c, signal.SIGKILL)
        assert not alive, f"{len(alive)} worker processes outlived the campaign process by 20 s"
    finally:
        if proc.poll() is None:
            proc.kill()
