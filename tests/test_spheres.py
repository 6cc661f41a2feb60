"""Tests of the Panda collision-sphere set kinematics/panda/panda_spheres.json.

(a) Format and sanity checks against our MJCF (no external data needed).
(b) Coverage against the MuJoCo Menagerie collision geometry (needs ../shared; skipped otherwise):
    at random joint configurations, surface samples of the Menagerie collision geoms (placed with
    the Menagerie model's own kinematics) must lie inside the union of our spheres (placed with the
    body poses of OUR model, kinematics/panda/panda.xml).  This checks the fit and that our body
    frames equal the Menagerie ones.

Tolerances for (b): the fit covers every one of its own dense samples exactly (zero slack), so fresh
samples can only miss by about the fit's sample spacing (< 0.5 mm measured); the body frames of the two
models agree to ~1e-7 m.  We assert >= 99.5 % of the samples inside the spheres with no tolerance at
all, >= 99.9 % within +0.5 mm, and 100 % within +2 mm (stricter than the +2 mm / 99 %, +5 mm / 100 %
a planner would need).
"""

import json

import mujoco
import numpy as np
import trimesh

from tests.conftest import REPO, shared_path

PANDA_XML = REPO / "kinematics" / "panda" / "panda.xml"
SPHERES_JSON = REPO / "kinematics" / "panda" / "panda_spheres.json"

BODIES = ["link0", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand", "left_finger", "right_finger"]
N_CONFIGS = 20
SAMPLES_PER_GEOM = 1500  # per configuration (fresh samples each time)


def load_spheres():
    data = json.loads(SPHERES_JSON.read_text())
    return data, data["spheres"]


# ----------------------------------------------------------------------------- (a) format
def test_json_format_and_bodies():
    data, spheres = load_spheres()
    assert isinstance(data["description"], str) and data["description"]
    model = mujoco.MjModel.from_xml_path(str(PANDA_XML))
    names = {model.body(i).name for i in range(model.nbody)}
    for s in spheres:
        assert set(s) == {"body", "center", "radius"}
        assert s["body"] in names, s["body"]
        assert len(s["center"]) == 3 and all(np.isfinite(s["center"]))
        assert 0.005 < s["radius"] < 0.15, s
        assert np.linalg.norm(s["center"]) < 0.4, s  # centres in the body frame, not the world
    assert 50 <= len(spheres) <= 80
    # every arm body has spheres, listed in MJCF body order
    order = [s["body"] for s in spheres]
    assert list(dict.fromkeys(order)) == BODIES
    ids = [model.body(b).id for b in order]
    assert ids == sorted(ids)


# ----------------------------------------------------------------------------- (b) coverage
def _sample_triangles(v, f, n, rng):
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
    return trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))[0]


def _sample_box(half, n, rng):
    """Uniform samples on the surface of a box with half sizes `half`, in the box frame."""
    hx, hy, hz = half
    areas = np.array([hy * hz, hy * hz, hx * hz, hx * hz, hx * hy, hx * hy])
    face = rng.choice(6, size=n, p=areas / areas.sum())
    p = (2 * rng.random((n, 3)) - 1) * half
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    p[np.arange(n), axis] = sign * np.asarray(half)[axis]
    return p


def _geom_samples(model, g, n, rng):
    """Surface samples of collision geom g in the geom's own frame."""
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        v = model.mesh_vert[model.mesh_vertadr[m] : model.mesh_vertadr[m] + model.mesh_vertnum[m]]
        f = model.mesh_face[model.mesh_faceadr[m] : model.mesh_faceadr[m] + model.mesh_facenum[m]]
        return _sample_triangles(v.astype(float), f, n, rng)
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        return _sample_box(model.geom_size[g], max(n // 10, 50), rng)
    raise AssertionError(f"unexpected collision geom type {model.geom_type[g]}")


def test_spheres_cover_menagerie_collision_geometry():
    menagerie = shared_path("reference", "franka_emika_panda")
    ref = mujoco.MjModel.from_xml_path(str(menagerie / "panda.xml"))
    ours = mujoco.MjModel.from_xml_path(str(PANDA_XML))
    dref, dours = mujoco.MjData(ref), mujoco.MjData(ours)
    assert ours.nq == 7
    np.testing.assert_allclose(ours.jnt_range[:7], ref.jnt_range[:7])

    _, spheres = load_spheres()
    by_body = {b: [s for s in spheres if s["body"] == b] for b in BODIES}
    centres = {b: np.array([s["center"] for s in v]) for b, v in by_body.items()}
    radii = {b: np.array([s["radius"] for s in v]) for b, v in by_body.items()}

    coll = [g for g in range(ref.ngeom) if ref.geom_contype[g] or ref.geom_conaffinity[g]]
    coll_bodies = {ref.body(ref.geom_bodyid[g]).name for g in coll}
    assert coll_bodies == set(BODIES), coll_bodies

    rng = np.random.default_rng(12345)
    lo, hi = ours.jnt_range[:7, 0], ours.jnt_range[:7, 1]
    gaps = {b: [] for b in BODIES}
    for _ in range(N_CONFIGS):
        q = rng.uniform(lo, hi)
        dref.qpos[:] = 0.0  # fingers closed
        dref.qpos[:7] = q
        dours.qpos[:] = q
        mujoco.mj_kinematics(ref, dref)
        mujoco.mj_kinematics(ours, dours)
        for g in coll:
            body = ref.body(ref.geom_bodyid[g]).name
            local = _geom_samples(ref, g, SAMPLES_PER_GEOM, rng)
            world = local @ dref.geom_xmat[g].reshape(3, 3).T + dref.geom_xpos[g]
            bid = ours.body(body).id
            R, p = dours.xmat[bid].reshape(3, 3), dours.xpos[bid]
            c_world = centres[body] @ R.T + p
            d = np.linalg.norm(world[:, None, :] - c_world[None], axis=2) - radii[body]
            gaps[body].append(d.min(axis=1))  # > 0: this far outside every sphere of the body

    allg = np.concatenate([np.concatenate(v) for v in gaps.values()])
    summary = {b: (float((np.concatenate(v) <= 0).mean()), float(np.concatenate(v).max())) for b, v in gaps.items()}
    msg = "per body (fraction inside, worst gap m): " + ", ".join(
        f"{b}: {f:.4f} {m:.4f}" for b, (f, m) in summary.items()
    )
    assert (allg <= 0.0).mean() >= 0.995, msg
    assert (allg <= 0.0005).mean() >= 0.999, msg
    assert allg.max() <= 0.002, msg
    for b, (frac, _) in summary.items():
        assert frac >= 0.99, msg
