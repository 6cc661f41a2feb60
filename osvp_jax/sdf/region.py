"""The object region of an SDF map: `Region`, an axis-aligned box in the world frame (centre and half
extents [m]) that bounds the learned shape. The prior estimates it from a frame's points
(`Region.from_points`); the ray builder keeps the rays through it (`contains`, `lo`, `hi`); `SDFMap`
closes phi with its box SDF so that the zero level set is bounded.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Region:
    """Axis-aligned object region in the world frame: centre and half extents [m]."""

    center: tuple[float, float, float]
    half_extent: tuple[float, float, float]

    def __post_init__(self):
        c, h = np.asarray(self.center, float), np.asarray(self.half_extent, float)
        if c.shape != (3,) or h.shape != (3,) or not (np.all(np.isfinite(c)) and np.all(np.isfinite(h))):
            raise ValueError(f"Region needs finite 3-vectors, got center={self.center}, half_extent={self.half_extent}")
        if np.any(h <= 0):
            raise ValueError(f"Region.half_extent must be positive, got {self.half_extent}")

    @classmethod
    def from_points(cls, p_world: np.ndarray, margin: float) -> Region:
        lo, hi = p_world.min(0) - margin, p_world.max(0) + margin
        return cls(tuple((lo + hi) / 2), tuple(np.maximum((hi - lo) / 2, 1e-3)))

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.center) - np.asarray(self.half_extent)

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.center) + np.asarray(self.half_extent)

    def contains(self, p: np.ndarray, tol: float = 0.0) -> np.ndarray:
        inside = (p >= self.lo - tol) & (p <= self.hi + tol)
        return inside[..., 0] & inside[..., 1] & inside[..., 2]  # faster than all(axis=-1) on (N, 3)
