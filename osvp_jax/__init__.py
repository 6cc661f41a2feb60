"""osvp-jax: one-shot view planning with optimization-based online replanning, in JAX.

The pipeline's stages live in subpackages in the order data flows (scene and camera -> SDF ->
global view planning -> path and IK -> replanning -> pipeline -> metrics, baselines, CLI); the
robot models and their kinematics are the sibling package `kinematics`.
"""

__version__ = "0.1.0"
