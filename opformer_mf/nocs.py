"""Object normalisation and NOCS (docs/CONVENTIONS.md).

centre = centre of the object's 3D bounding box, radius = bounding-sphere radius about that centre,
NOCS(p) = (p - centre) / (2 * radius) + 0.5, which lies in [0, 1]^3 for every point of the object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ObjectFrame", "object_frame_from_points"]


@dataclass(frozen=True)
class ObjectFrame:
    center: np.ndarray  # [3] mm, in the object's own frame (BOP model frame)
    radius: float  # mm

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(c)) or not np.isfinite(self.radius) or self.radius <= 0:
            raise ValueError(f"invalid object frame: centre {c.tolist()}, radius {self.radius}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "radius", float(self.radius))

    def to_nocs(self, points: np.ndarray) -> np.ndarray:
        """Object points [..., 3] mm -> NOCS [..., 3]."""
        return (np.asarray(points) - self.center) / (2.0 * self.radius) + 0.5

    def from_nocs(self, nocs: np.ndarray) -> np.ndarray:
        """NOCS [..., 3] -> object points [..., 3] mm (exact inverse of ``to_nocs``)."""
        return (np.asarray(nocs, dtype=np.float64) - 0.5) * (2.0 * self.radius) + self.center

    def to_dict(self) -> dict:
        return {"center_mm": [float(v) for v in self.center], "radius_mm": self.radius}

    @classmethod
    def from_dict(cls, d: dict) -> "ObjectFrame":
        return cls(center=np.asarray(d["center_mm"], dtype=np.float64), radius=float(d["radius_mm"]))


def object_frame_from_points(points: np.ndarray) -> ObjectFrame:
    """Frame of a point set (e.g. mesh vertices [N, 3] mm): bbox centre and max distance from it."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"object_frame_from_points: need [N, 3] points, got shape {points.shape}")
    center = (points.min(0) + points.max(0)) / 2.0
    radius = float(np.linalg.norm(points - center, axis=1).max())
    return ObjectFrame(center=center, radius=radius)
