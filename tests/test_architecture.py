"""The import rules of ARCHITECTURE.md, read from the source with `ast` (function-local imports too)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# stage -> rank: a module may import modules of its own rank or lower (ARCHITECTURE.md's table)
RANK = {
    "kinematics": 0,
    "osvp_jax.frames": 0,
    "osvp_jax.losses": 0,
    "osvp_jax.files": 0,
    "osvp_jax.plots": 0,
    "osvp_jax.compile_cache": 0,
    "osvp_jax.traced": 0,
    "osvp_jax.numerics": 0,
    "osvp_jax.defaults": 0,
    "osvp_jax.world": 1,
    "osvp_jax.sdf": 2,
    "osvp_jax.ik": 2,
    "osvp_jax.planner": 3,
    "osvp_jax.path": 4,
    "osvp_jax.replan": 5,
    "osvp_jax.pipeline": 6,
    "osvp_jax.run_folder": 7,
    "osvp_jax.metrics": 7,
    "osvp_jax.baselines": 8,
    "osvp_jax.campaign": 9,
    "osvp_jax.experiment": 10,
    "osvp_jax.report": 11,
    "osvp_jax.replay": 11,
    "osvp_jax.cli": 12,
    "osvp_jax": 12,
}
PLANNING = (
    "osvp_jax.sdf",
    "osvp_jax.planner",
    "osvp_jax.path",
    "osvp_jax.replan",
    "osvp_jax.pipeline",
    "osvp_jax.losses",
    "osvp_jax.ik",
    "osvp_jax.baselines",
)


def _stage(module: str) -> str:
    """The RANK key a dotted module name belongs to (its longest prefix there)."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in RANK:
            return ".".join(parts[:n])
    raise KeyError(module)


def _imports(path: Path) -> set[str]:
    """The dotted modules a file imports, `from osvp_jax import x` read as osvp_jax.x."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module in ("osvp_jax", "kinematics"):
                out |= {f"{node.module}.{a.name}" for a in node.names}
            else:
                out.add(node.module)
    return out


def _modules():
    for package in ("osvp_jax", "kinematics"):
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            yield name, path


MODULES = list(_modules())


def test_the_rules_see_every_module():
    names = {n for n, _ in MODULES}
    assert {"osvp_jax.pipeline.execute", "osvp_jax.replan.energies", "kinematics.model"} <= names
    assert all(_stage(n) for n in names)  # a new top-level module needs its rank


@pytest.mark.parametrize("name,path", MODULES, ids=[n for n, _ in MODULES])
def test_imports_follow_the_stages(name, path):
    own = _stage(name)
    ours = [m for m in _imports(path) if m.split(".")[0] in ("osvp_jax", "kinematics")]
    later = [m for m in ours if RANK[_stage(m)] > RANK[own] and _stage(m) != own]
    assert not later, f"{name} imports later stages: {later}"
    if own == "kinematics":
        assert not [m for m in ours if m.startswith("osvp_jax")], f"{name} imports osvp_jax"
    if own in PLANNING:  # no simulator, no ground truth
        bad = [
            m
            for m in _imports(path)
            if m.split(".")[0] == "mujoco" or _stage_or_none(m) in ("osvp_jax.world", "osvp_jax.metrics")
        ]
        assert not bad, f"{name} (a planning stage) imports {bad}"
    if own == "osvp_jax.replan":  # the SDF comes in as a function
        assert not [m for m in ours if _stage(m) in ("osvp_jax.sdf", "osvp_jax.pipeline")], name


def _stage_or_none(module: str):
    try:
        return _stage(module)
    except KeyError:
        return None


def test_the_rules_catch_a_planning_stage_that_reads_the_world(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from osvp_jax import world\n    import mujoco\n", encoding="utf-8")
    assert {"osvp_jax.world", "mujoco"} <= _imports(bad)
    assert RANK[_stage("osvp_jax.world")] < RANK["osvp_jax.sdf"]  # allowed by rank alone: the planning rule stops it


@pytest.mark.parametrize("name,path", MODULES, ids=[n for n, _ in MODULES])
def test_no_module_imports_another_modules_private_names(name, path):
    private = [
        f"{node.module}.{a.name}"
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] in RANK
        for a in node.names
        if a.name.startswith("_") and a.name != "__version__"
    ]
    assert not private, f"{name} imports private names: {private}"


def test_one_source_for_d_star_and_table_height():
    """Every stage's default standoff and table height is `osvp_jax.defaults`' (issue 23)."""
    import inspect

    from osvp_jax import defaults, pipeline, planner, replan, world
    from osvp_jax.pipeline import online_views

    d_stars = {
        "PipelineConfig.d_star": pipeline.PipelineConfig().d_star,
        "ViewSpaceConfig.standoff": planner.ViewSpaceConfig().standoff,
        "ReplanParams.d_star": replan.ReplanParams().d_star,
        "path_errors(d_star)": inspect.signature(replan.path_errors).parameters["d_star"].default,
    }
    heights = {
        "PerceptionConfig.table_height": pipeline.PerceptionConfig().table_height,
        "ViewSpaceConfig.table_height": planner.ViewSpaceConfig().table_height,
        "ReplanParams.table_height": replan.ReplanParams().table_height,
        "SceneConfig.table_height": world.SceneConfig().table_height,
        "execute_path(table_height)": inspect.signature(pipeline.execute_path).parameters["table_height"].default,
        "surface_estimate(table_height)": inspect.signature(online_views.surface_estimate)
        .parameters["table_height"]
        .default,
    }
    assert all(v == defaults.D_STAR for v in d_stars.values()), d_stars
    assert all(v == defaults.TABLE_HEIGHT for v in heights.values()), heights
