"""The simulated world: objects, the MuJoCo work cell, the eye-in-hand RGB-D camera, ground truth.

    from osvp_jax import world
    scene = world.make_scene("toy_duck")                    # Panda + table + object (MjSpec)
    frame = world.render(scene, q)                          # Frame: depth, rgb, intrinsics, T_world_cam
    gt = world.GroundTruth.from_scene(scene)                # metrics only: gt.sdf(p), gt.normals(p)
    points, normals = gt.surface_samples(10_000, seed=0)

This stage is the simulator: planning stages never import it and read the world only through the
`osvp_jax.frames.Frame`s that `render` returns; the ground truth is for metrics.
"""

from osvp_jax.world.camera import CameraConfig, default_view, look_at, render, render_with_mask
from osvp_jax.world.ground_truth import GroundTruth, SurfaceQuery, closest_points_on_triangles
from osvp_jax.world.objects import (
    BUILTIN_OBJECTS,
    WorldObject,
    load_mesh_file,
    load_object,
    normalize_mesh,
    rotation_up_to_z,
    shared_objects,
)
from osvp_jax.world.scene import Scene, SceneConfig, make_scene

__all__ = [
    "BUILTIN_OBJECTS",
    "CameraConfig",
    "GroundTruth",
    "Scene",
    "SceneConfig",
    "SurfaceQuery",
    "WorldObject",
    "closest_points_on_triangles",
    "default_view",
    "load_mesh_file",
    "load_object",
    "look_at",
    "make_scene",
    "normalize_mesh",
    "render",
    "render_with_mask",
    "rotation_up_to_z",
    "shared_objects",
]
