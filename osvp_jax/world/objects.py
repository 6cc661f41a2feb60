"""Objects to inspect: mesh loading and normalisation, built-in procedural objects, the benchmark registry.

Every object is a `WorldObject`: a clean triangle mesh in its own *object frame* (metres, +z up, the
origin at the centre of the bottom face of its bounding box, so that it stands on the plane z = 0)
plus where it came from. `osvp_jax.world.scene` then places the object frame on the table.

Normalisation (`normalize_mesh`), in order:
  1. reject empty meshes and non-finite vertices;
  2. merge duplicate vertices, ignoring texture seams and split normals (the YCB .obj files and
     duck.glb look open until merged), drop degenerate and duplicate faces and unused vertices;
  3. rotate the file's up axis onto +z;
  4. if the mesh is several closed shells, fuse them into one closed surface by a boolean union
     (manifold3d, in float32: vertices move by about 1e-7 of the object's size), so that the
     ground-truth signed distance is that of the union;
  5. scale so that the longest bounding-box extent equals `size_m` (None: the file is in metres);
     a closed mesh with inward normals is inverted;
  6. move the bottom centre of the bounding box to the origin.

Built-in objects (no file needed; made here from trimesh primitives, our own vertex code and
booleans; names distinct from the benchmark's): "toy_duck" (ellipsoid body, neck, head, beak, tail;
0.14 m long), "potted_plant" (a tapered pot with an orchid-like rosette of six thin, about 3 mm,
drooping leaves and a flower stalk; 0.30 m), "mug" (hollow cylinder with 5 mm walls and a torus
handle; 0.12 m), and the analytic test shapes "sphere" (radius 0.06 m) and "box" (0.12 x 0.08 x
0.06 m).

The benchmark objects of ../shared/objects/objects.json ("bunny", "dragon", ...) load by name when
that folder exists (or from `objects_dir`, $OSVP_JAX_OBJECTS, or $OSVP_SHARED/objects).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import warnings
from pathlib import Path

import numpy as np
import trimesh

#: Default folder of the benchmark objects: ../shared/objects beside the repository checkout.
SHARED_OBJECTS_DIR = Path(__file__).resolve().parents[3] / "shared" / "objects"

_UP_AXES = {
    "x": (1.0, 0.0, 0.0),
    "y": (0.0, 1.0, 0.0),
    "z": (0.0, 0.0, 1.0),
    "-x": (-1.0, 0.0, 0.0),
    "-y": (0.0, -1.0, 0.0),
    "-z": (0.0, 0.0, -1.0),
}


@dataclasses.dataclass(frozen=True, eq=False)
class WorldObject:
    """A normalised object mesh in its object frame (m; +z up; bottom centre of the bounding box at 0).

    `mesh` is a trimesh.Trimesh (float64); `source` names the file or built-in it came from (used in
    error messages); `closed` says whether the mesh is watertight, i.e. whether its signed distance
    has a meaningful sign.
    """

    name: str
    mesh: trimesh.Trimesh
    source: str

    @property
    def closed(self) -> bool:
        return bool(self.mesh.is_watertight)

    @property
    def extents(self) -> np.ndarray:
        """Bounding-box extents (3,) [m]."""
        return np.asarray(self.mesh.extents, np.float64)

    @property
    def size(self) -> float:
        """Longest bounding-box extent [m]."""
        return float(self.extents.max())


def rotation_up_to_z(up: str) -> np.ndarray:
    """The 4 x 4 rotation taking the axis `up` ("x", "y", "z", "-x", "-y", "-z") onto +z by the shortest turn.

    "y" (as in most scans): +90 deg about x, (x, y, z) -> (x, -z, y); "x": -90 deg about y.
    """
    key = str(up).strip().lower().lstrip("+")
    if key not in _UP_AXES:
        raise ValueError(f"up axis must be one of {sorted(_UP_AXES)}, got {up!r}")
    a, z = np.array(_UP_AXES[key]), np.array([0.0, 0.0, 1.0])
    if key == "z":
        return np.eye(4)
    axis = np.cross(a, z) if key != "-z" else np.array([1.0, 0.0, 0.0])  # the shortest turn; -z: pi about x
    return trimesh.transformations.rotation_matrix(np.arccos(np.clip(a @ z, -1.0, 1.0)), axis)


def normalize_mesh(
    mesh: trimesh.Trimesh, *, up: str = "z", size_m: float | None = None, source: str = "<mesh>"
) -> trimesh.Trimesh:
    """A clean copy of `mesh` in the object frame (see the module docstring); ValueError naming `source`."""
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{source}: expected a triangle mesh, got {type(mesh).__name__}")
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        raise ValueError(f"{source}: the mesh is empty ({len(vertices)} vertices, {len(faces)} faces)")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{source}: vertices must be (V, 3) and faces (F, 3), got {vertices.shape}, {faces.shape}")
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        raise ValueError(
            f"{source}: {int((~finite).sum())} of {len(vertices)} vertices are not finite (NaN or inf), "
            f"e.g. vertex {int(np.argmin(finite))} = {vertices[np.argmin(finite)]}"
        )
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{source}: face indices must lie in [0, {len(vertices)}), got [{faces.min()}, {faces.max()}]")
    if size_m is not None and not (np.isfinite(size_m) and size_m > 0):
        raise ValueError(f"{source}: size_m must be a positive number of metres, got {size_m!r}")

    used = vertices[np.unique(faces)]
    raw_extents = used.max(axis=0) - used.min(axis=0)
    if not raw_extents.max() > 1e-9 * max(1.0, float(np.abs(used).max())):
        raise ValueError(f"{source}: the object has zero size (bounding-box extents {raw_extents.tolist()})")
    out = trimesh.Trimesh(vertices, faces, process=False)
    out.merge_vertices(merge_tex=True, merge_norm=True)
    out.update_faces(out.nondegenerate_faces() & out.unique_faces())
    out.remove_unreferenced_vertices()
    if len(out.faces) == 0:
        raise ValueError(f"{source}: the mesh has no non-degenerate faces (it is flat or collapsed)")

    out.apply_transform(rotation_up_to_z(up))
    out = _fuse_shells(out, source)
    if size_m is not None:
        out.apply_scale(float(size_m) / float(out.extents.max()))
    if out.is_watertight and out.volume < 0:
        out.invert()
    lo, hi = out.bounds
    out.apply_translation([-(lo[0] + hi[0]) / 2.0, -(lo[1] + hi[1]) / 2.0, -lo[2]])
    return out


def _fuse_shells(mesh: trimesh.Trimesh, source: str) -> trimesh.Trimesh:
    """One closed surface from several closed shells (boolean union); the mesh itself otherwise."""
    if mesh.body_count <= 1:
        return mesh
    shells = mesh.split(only_watertight=False)
    if not all(s.is_volume for s in shells):
        return mesh  # open or inconsistent pieces: leave as they are (`WorldObject.closed` says so)
    try:
        fused = trimesh.boolean.union(shells, engine="manifold")
    except Exception as err:  # manifold3d raises its own types; keep the input mesh
        warnings.warn(f"{source}: could not fuse {len(shells)} shells ({err}); keeping them as they are", stacklevel=3)
        return mesh
    return fused if (fused.is_watertight and len(fused.faces) > 0) else mesh


def load_mesh_file(path: str | os.PathLike, *, up: str = "z", size_m: float | None = None) -> trimesh.Trimesh:
    """Read any mesh file trimesh reads and normalise it (`normalize_mesh`); ValueError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such mesh file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for unreadable files
        raise ValueError(f"{path}: trimesh cannot read this file ({type(err).__name__}: {err})") from err
    if not isinstance(loaded, trimesh.Trimesh):
        raise ValueError(f"{path}: the file holds no triangle mesh (trimesh returned {type(loaded).__name__})")
    return normalize_mesh(loaded, up=up, size_m=size_m, source=str(path))


# --------------------------------------------------------------------------------------------------
# The benchmark registry (../shared/objects/objects.json)


def resolve_objects_dir(objects_dir: str | os.PathLike | None = None) -> Path:
    """The folder of objects.json: the argument, else $OSVP_JAX_OBJECTS, else $OSVP_SHARED/objects,
    else ../shared/objects."""
    if objects_dir is not None:
        return Path(objects_dir)
    if os.environ.get("OSVP_JAX_OBJECTS"):
        return Path(os.environ["OSVP_JAX_OBJECTS"])
    if os.environ.get("OSVP_SHARED"):
        return Path(os.environ["OSVP_SHARED"]) / "objects"
    return SHARED_OBJECTS_DIR


def shared_objects(objects_dir: str | os.PathLike | None = None) -> dict[str, dict]:
    """The entries of objects.json by name ({"file", "up", "size_m", "kind"}); {} if the folder is absent."""
    root = resolve_objects_dir(objects_dir)
    index = root / "objects.json"
    if not index.is_file():
        return {}
    try:
        entries = json.loads(index.read_text())["objects"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{index}: not an objects index with an 'objects' table ({err})") from err
    return dict(entries)


# --------------------------------------------------------------------------------------------------
# Built-in procedural objects (object frame, metres)


def _ellipsoid(semi_axes, center, subdivisions: int = 3) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    m.apply_scale(semi_axes)
    m.apply_translation(center)
    return m


def _union(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.boolean.union(parts, engine="manifold")


def make_duck() -> trimesh.Trimesh:
    """A duck-like composite, 0.14 m long (+x forward): ellipsoid body, head, neck, flat beak, raised tail."""
    body = _ellipsoid((0.062, 0.045, 0.036), (0.0, 0.0, 0.036), 4)
    neck = trimesh.creation.cylinder(radius=0.018, segment=[(0.032, 0.0, 0.045), (0.036, 0.0, 0.082)], sections=32)
    head = _ellipsoid((0.029, 0.026, 0.027), (0.036, 0.0, 0.092), 4)
    beak = _ellipsoid((0.024, 0.014, 0.006), (0.064, 0.0, 0.086), 3)
    tail = _ellipsoid((0.022, 0.016, 0.009), (-0.058, 0.0, 0.052), 3)
    tail.apply_transform(trimesh.transformations.rotation_matrix(0.6, (0, 1, 0), point=(-0.058, 0.0, 0.052)))
    return _union([body, neck, head, beak, tail])


def _leaf(
    length: float, width: float, thickness: float, droop: float, yaw: float, pitch: float, base
) -> trimesh.Trimesh:
    """A thin, drooping leaf: a flattened ellipsoid bent down along its length, then turned and placed."""
    leaf = _ellipsoid((length / 2.0, width / 2.0, thickness / 2.0), (length / 2.0, 0.0, 0.0), 3)
    v = leaf.vertices.copy()
    s = v[:, 0] / length  # 0 at the base, 1 at the tip
    v[:, 2] -= droop * s**2  # bend downwards towards the tip
    leaf.vertices = v
    leaf.apply_transform(trimesh.transformations.rotation_matrix(-pitch, (0, 1, 0)))
    leaf.apply_transform(trimesh.transformations.rotation_matrix(yaw, (0, 0, 1)))
    leaf.apply_translation(base)
    return leaf


def make_plant() -> trimesh.Trimesh:
    """A potted orchid-like plant, 0.30 m tall: a tapered pot, six thin (3 mm) drooping leaves, a stalk with flowers."""
    pot = trimesh.creation.cylinder(radius=0.05, height=0.09, sections=48)
    v = pot.vertices.copy()
    v[:, :2] *= np.where(v[:, 2:3] > 0, 1.2, 0.85)  # wider at the top
    v[:, 2] += 0.045
    pot.vertices = v
    parts = [pot]
    for i in range(6):
        yaw = i * (2 * np.pi / 6) + 0.3 * (i % 2)
        length = 0.13 + 0.01 * ((i * 7) % 3)
        parts.append(_leaf(length, 0.045, 0.003, 0.05 + 0.01 * (i % 3), yaw, 0.5, (0.0, 0.0, 0.085 + 0.004 * i)))
    stalk = trimesh.creation.cylinder(radius=0.003, segment=[(0.0, 0.0, 0.08), (0.02, 0.01, 0.27)], sections=16)
    parts.append(stalk)
    for k, t in enumerate((0.75, 0.88, 1.0)):
        c = np.array([0.0, 0.0, 0.08]) + t * np.array([0.02, 0.01, 0.19]) + np.array([0.012, 0.0, 0.0]) * (k - 1)
        parts.append(_ellipsoid((0.018, 0.018, 0.006), c, 3))
    return _union(parts)


def make_mug() -> trimesh.Trimesh:
    """A mug with a handle: a cylinder of radius 0.04 m and height 0.1 m, 5 mm walls, a torus handle."""
    outer = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=64)
    outer.apply_translation((0.0, 0.0, 0.05))
    inner = trimesh.creation.cylinder(radius=0.035, height=0.1, sections=64)
    inner.apply_translation((0.0, 0.0, 0.056 + 0.05))
    handle = trimesh.creation.torus(0.026, 0.007, major_sections=48, minor_sections=16)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    handle.apply_translation((0.046, 0.0, 0.052))
    cup = trimesh.boolean.difference([_union([outer, handle]), inner], engine="manifold")
    return cup


def make_sphere(radius: float = 0.06, subdivisions: int = 5) -> trimesh.Trimesh:
    """An icosphere (vertices on the sphere; at 5 subdivisions the faces lie within 0.02% of r of it)."""
    return _ellipsoid((radius, radius, radius), (0.0, 0.0, 0.0), subdivisions)


def make_box(extents=(0.12, 0.08, 0.06)) -> trimesh.Trimesh:
    """An axis-aligned box with the given extents [m]."""
    return trimesh.creation.box(extents=extents)


#: Built-in objects: name -> (factory, default size [m] or None for the factory's own size).
BUILTIN_OBJECTS = {
    "toy_duck": (make_duck, 0.14),
    "potted_plant": (make_plant, 0.30),
    "mug": (make_mug, 0.12),
    "sphere": (make_sphere, None),
    "box": (make_box, None),
}


@functools.lru_cache(maxsize=None)
def _built(name: str) -> trimesh.Trimesh:
    return BUILTIN_OBJECTS[name][0]()


def _builtin_mesh(name: str) -> trimesh.Trimesh:
    """A fresh copy of a built-in object's mesh (each is made once per process)."""
    return _built(name).copy()


def load_object(
    obj: str | os.PathLike | trimesh.Trimesh | WorldObject,
    *,
    size_m: float | None = None,
    up: str | None = None,
    objects_dir: str | os.PathLike | None = None,
) -> WorldObject:
    """A normalised `WorldObject` from a built-in name, a benchmark name, a mesh file or a trimesh.

    Args:
      obj: a built-in name (`BUILTIN_OBJECTS`), a name of objects.json (e.g. "bunny"), a path to
        any mesh file trimesh reads, a trimesh.Trimesh, or a WorldObject (returned as it is unless
        `size_m` is given).
      size_m: longest bounding-box extent to scale to [m]; default: objects.json's size_m for
        benchmark objects, the native size for built-ins, files and meshes (taken to be in m).
      up: the file's up axis ("x", "y", "z", "-x", ...), rotated onto +z; default: objects.json's
        for benchmark objects, "z" otherwise.
      objects_dir: folder of objects.json (default: see `resolve_objects_dir`).
    Raises:
      ValueError naming the object or file and what is wrong.
    """
    if isinstance(obj, WorldObject):
        if size_m is None and up is None:
            return obj
        return WorldObject(
            obj.name, normalize_mesh(obj.mesh, up=up or "z", size_m=size_m, source=obj.source), obj.source
        )
    if isinstance(obj, trimesh.Trimesh):
        return WorldObject(
            "mesh", normalize_mesh(obj, up=up or "z", size_m=size_m, source="<trimesh.Trimesh>"), "<trimesh.Trimesh>"
        )
    if isinstance(obj, str) and obj in BUILTIN_OBJECTS:
        size = BUILTIN_OBJECTS[obj][1] if size_m is None else size_m
        source = f"built-in {obj!r}"
        return WorldObject(obj, normalize_mesh(_builtin_mesh(obj), up=up or "z", size_m=size, source=source), source)
    if isinstance(obj, str) and not Path(obj).suffix and not Path(obj).is_file():
        registry = shared_objects(objects_dir)
        if obj in registry:
            entry = registry[obj]
            path = resolve_objects_dir(objects_dir) / entry["file"]
            size = entry.get("size_m") if size_m is None else size_m
            mesh = load_mesh_file(path, up=up or entry.get("up", "z"), size_m=size)
            return WorldObject(obj, mesh, str(path))
        known = sorted(BUILTIN_OBJECTS) + sorted(registry)
        where = resolve_objects_dir(objects_dir)
        raise ValueError(
            f"unknown object {obj!r}: not a built-in, not in {where / 'objects.json'}"
            f"{'' if registry else ' (absent)'} and not a file; known names: {known}"
        )
    if isinstance(obj, str | os.PathLike):
        path = Path(obj)
        return WorldObject(path.stem, load_mesh_file(path, up=up or "z", size_m=size_m), str(path))
    raise ValueError(f"object must be a name, a path, a trimesh.Trimesh or a WorldObject, got {type(obj).__name__}")
