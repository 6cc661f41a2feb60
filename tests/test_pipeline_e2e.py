"""End-to-end runs of the pipeline in the simulator (Fig. 2, Sec. V): `osvp-jax run` on a small
built-in object with small frames, its outputs and metrics, and ours against the DM-OSVP baseline
on the analytic sphere. These are the slowest tests (a few minutes on 2 cores)."""

import json

import numpy as np
import pytest

from osvp_jax import cli, experiment, metrics, world
from osvp_jax.pipeline import ExecutionConfig


@pytest.fixture(scope="module")
def sphere_runs(sphere_run):
    """ours through the CLI (64x48 frames: the shared `sphere_run`, which succeeded) and dm-osvp
    through run_trial, both on the sphere, seed 0."""
    out, _ = sphere_run
    config = cli._trial_config(cli.build_parser().parse_args(["run", "--image", "64x48"]))
    dm = experiment.run_trial("sphere", "dm-osvp", 0, None, config, plots=False)
    return out, dm


def test_run_writes_every_output(sphere_runs):
    out, _ = sphere_runs
    for name in (
        "metrics.json",
        "trajectory.npz",
        "object_world.ply",
        "reconstruction.ply",
        "camera_paths.png",
        "errors.png",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    assert set(experiment.METRIC_KEYS) <= set(m) and m["status"] == "ok"
    tr = np.load(out / "trajectory.npz")
    n = len(tr["q"])
    assert tr["q"].shape == (n, 7) and tr["T_world_cam"].shape == (n, 4, 4)
    assert tr["initial_T_world_cam"].shape[1:] == (4, 4)
    # the executed camera poses are the FK of the executed joint path
    import kinematics

    np.testing.assert_allclose(np.asarray(kinematics.load_panda().camera_pose(tr["q"])), tr["T_world_cam"], atol=1e-4)
    # it starts where the camera was, and the robot moves through every step: no camera jumps
    np.testing.assert_allclose(tr["q"][0], tr["initial_q"][0])
    steps = np.linalg.norm(np.diff(tr["T_world_cam"][:, :3, 3], axis=0), axis=1)
    assert steps.max() <= 0.05, (int(steps.argmax()), float(steps.max()))
    # the robot's clearance from the mesh (icosphere faces within 12 um of r) = the analytic sphere's
    robot, c = kinematics.load_panda(), world.make_scene("sphere").object_center
    phi = np.linalg.norm(np.asarray(robot.sphere_centers(tr["q"]), np.float64) - c, axis=-1) - 0.06
    clearance = (phi - np.asarray(robot.sphere_radii)).min()
    assert m["clearance_m"] == pytest.approx(clearance, abs=1e-4) and clearance > 0.0
    # the largest |e_dist| after the first 10 cm of path, against the analytic sphere's distance
    p = tr["T_world_cam"][:, :3, 3]
    e = np.linalg.norm(p - c, axis=1) - 0.06 - m["d_star_m"]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    assert m["max_abs_e_dist_m"] == pytest.approx(np.abs(e[arc > 0.1]).max(), abs=1e-4)
    assert m["joint_limit_violations"] == 0 and bool(robot.within_limits(tr["q"], 1e-6).all())
    assert m["n_chunks_rejected"] >= 0 and m["n_reconfigurations"] >= 0 and m["stopped"] == ""


def test_bench_remeasure_recomputes_the_path_metrics(sphere_runs, tmp_path):
    from osvp_jax import campaign

    out, _ = sphere_runs
    m = json.loads((out / "metrics.json").read_text())
    wrong = {**{k: m[k] for k in experiment.METRIC_KEYS}, "mde_m": 1.0, "moe": 1.0, "clearance_m": float("nan")}
    campaign.rewrite_results(tmp_path, [campaign.make_row("sphere", "ours", 0, {"status": "ok", **wrong})])
    tdir = campaign.trial_dir_for(tmp_path, "sphere", "ours", 0)
    tdir.mkdir(parents=True)
    (tdir / "trajectory.npz").write_bytes((out / "trajectory.npz").read_bytes())
    assert cli.main(["bench", "--remeasure", "--out", str(tmp_path), "--quiet"]) == 0
    (row,) = campaign.read_results(tmp_path / "results.csv")
    for k in ("path_length_m", "mde_m", "moe", "clearance_m"):  # the recorded path is re-measured as it is
        assert row[k] == pytest.approx(m[k], rel=1e-5, abs=1e-7), k
    assert row["pdsa_per_m2"] == m["pdsa_per_m2"] and "in contact" in (tmp_path / "table.md").read_text()
    (tdir / "trajectory.npz").unlink()
    assert cli.main(["bench", "--remeasure", "--out", str(tmp_path), "--quiet"]) == 2  # names the missing file


def test_metrics_are_finite_and_in_range(sphere_runs):
    out, _ = sphere_runs
    m = json.loads((out / "metrics.json").read_text())
    assert 0.0 <= m["coverage"] <= 1.0
    assert m["mde_m"] >= 0 and m["moe"] >= 0 and m["moe"] <= 2.0
    assert m["path_length_m"] > 0 and m["n_views"] >= 2
    assert m["pdsa_per_m2"] > 0 and m["chamfer_m"] > 0 and m["chamfer_sq_m2"] > 0
    assert m["chamfer_sq_m2"] <= m["chamfer_m"] ** 2 * 10 + 1e-6  # squared distances vs their mean
    assert 0 < m["planning_s"] <= m["total_s"]
    # the start (the first chunk planned and checked) is part of the execution, which the moving factor leaves out
    execution_s, speed = m["timings_s"]["execution"], ExecutionConfig().speed
    assert 0 < m["startup_s"] < execution_s
    assert m["realtime_factor"] == pytest.approx(m["path_length_m"] / speed / execution_s, rel=1e-9)
    assert m["realtime_factor_moving"] == pytest.approx(
        m["path_length_m"] / speed / (execution_s - m["startup_s"]), rel=1e-9
    )
    assert m["d_star_m"] == 0.25
    # the camera saw most of the sphere, and the reconstruction is within centimetres of it
    assert m["coverage"] > 0.5 and m["chamfer_m"] < 0.05  # the sphere's radius is 0.06 m


def test_ours_beats_dm_osvp_on_the_sphere(sphere_runs):
    """MDE against the baseline. MOE is not compared on a sphere: DM-OSVP's cameras look at the
    (estimated) centre, and on a sphere the surface normal at any camera position points there, so
    the baseline's orientation is exact by construction. Ours must look along the normal on most of
    its path instead (the mean also holds the reconfiguration moves between IK branches)."""
    out, dm = sphere_runs
    ours = json.loads((out / "metrics.json").read_text())
    assert dm.status == "ok", dm.reason
    assert ours["mde_m"] < dm.metrics["mde_m"]
    gt = world.GroundTruth.from_scene(world.make_scene("sphere"))
    e_orient = metrics.orientation_errors(np.load(out / "trajectory.npz")["T_world_cam"], gt.normals)
    assert np.median(e_orient) < 0.01  # 1 - cos: within 8 degrees of the normal at the median


def test_a_bad_mesh_fails_cleanly(tmp_path):
    bad = tmp_path / "broken.obj"
    bad.write_text("this is not a mesh\n")
    assert cli.main(["run", "--mesh", str(bad), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    outcome = experiment.run_trial(str(bad), "ours", 0, tmp_path / "t")
    assert outcome.status == "failed" and "broken.obj" in outcome.reason
    assert (tmp_path / "t" / "metrics.json").is_file()


def _wall_with_hidden_post():
    """A wall (0.12 x 0.05 x 0.10 m) and, 6 cm behind it, a post (radius 15 mm, 35 mm high) that the
    wall hides from a camera in front of it below 40 degrees of elevation: (the object, the post
    alone) in the object's frame."""
    import trimesh

    wall = trimesh.creation.box(extents=(0.12, 0.05, 0.10))
    wall.apply_translation((0.0, 0.0, 0.05))
    post = trimesh.creation.cylinder(radius=0.015, height=0.035, sections=24)
    post.apply_translation((0.0, 0.10, 0.0175))
    return trimesh.util.concatenate([wall, post]), post


def _front_views_only(ctx):
    """ours' plan cut to the initial view and the planned view nearest it: a planned path that stays
    in front of the wall, as a prior that missed the far side would give."""
    import dataclasses

    from osvp_jax.pipeline import plan_ours

    plan = plan_ours(ctx)
    d = np.linalg.norm(plan.T_world_cam[1:, :3, 3] - plan.T_world_cam[0, :3, 3], axis=1)
    keep = np.array([0, 1 + int(np.argmin(d))])
    return dataclasses.replace(
        plan, T_world_cam=plan.T_world_cam[keep], q=plan.q[keep], candidate_index=plan.candidate_index[keep]
    )


def test_online_views_find_a_part_the_planned_path_never_sees():
    """Issue 19's analytic scene: the camera starts in front of the wall and the planned path stays
    there, so no frame of it sees the post behind (coverage of the post 0). The online views plan for
    the surface left unobserved (the wall's far side) and the one view added sees the post: coverage
    >= 0.9 (0.93 measured), both counted within the radius at which the online views call a point
    observed (`OnlineViewsConfig.observed_radius`, 1 cm: 2.5 pixels at d* in these 64x48 frames)."""
    import dataclasses

    import jax
    import trimesh

    from osvp_jax import pipeline
    from osvp_jax.frames import Intrinsics, backproject

    mesh, post = _wall_with_hidden_post()
    scene = world.make_scene(world.load_object(mesh))
    base = experiment.TrialConfig()
    pc = dataclasses.replace(
        base.pipeline,
        image=(64, 48),
        online_views=pipeline.OnlineViewsConfig(max_rounds=1, max_views=1, max_extra_path=5.0),
    )  # one view added, with a path budget for going round the wall (the planned path is 0.3 m)
    config = dataclasses.replace(
        base, initial_azimuth_deg=(-100.0, -80.0), initial_elevation_deg=(30.0, 40.0), pipeline=pc
    )
    q0 = experiment.initial_configuration(scene, scene.robot, 0, config)
    intrinsics = Intrinsics.realsense_d435(*pc.image)
    camera = experiment.SimulatedCamera(scene, intrinsics, config.camera, 0)
    frames, first_online = [], []

    def capture(q, time):
        frames.append(camera(q, time))
        return frames[-1]

    def progress(stage, done=None, total=None):
        if stage == "online views" and not first_online:
            first_online.append(len(frames))

    result = pipeline.run_pipeline(
        capture, scene.robot, q0, pc, jax.random.key(0), plan_fn=_front_views_only, progress=progress
    )
    post_world = post.copy()
    post_world.apply_translation(scene.object_mesh_world.bounds[0] - mesh.bounds[0])
    samples, face = trimesh.sample.sample_surface_even(post_world, 800, seed=0)
    samples = samples[post_world.face_normals[face][:, 2] > -0.5]  # the side and top: the bottom is on the table
    radius = pc.online_views.observed_radius

    def post_coverage(fs):
        return metrics.coverage(samples, np.concatenate([backproject(f)[0] for f in fs]), radius)

    (n_planned,) = first_online
    assert result.plan.n_views == 2 and result.diagnostics["n_online_views"] >= 1, result.messages
    assert post_coverage(frames[:n_planned]) <= 0.02
    assert post_coverage(frames) >= 0.9, result.messages
