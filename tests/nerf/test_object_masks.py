"""nerf/object_masks.py units that the capture tests (tests/capture/test_derived_masks.py) do not isolate."""

from __future__ import annotations

import numpy as np
import torch

from opformer_mf.nerf.object_masks import LayeredScene, MaskFieldConfig


def _scene() -> LayeredScene:
    box = np.array([[-60.0, -40.0, -28.0], [60.0, 40.0, 30.0]])
    return LayeredScene(MaskFieldConfig.preset("tiny", device="cpu"), box, table_z=-30.0, extent_mm=500.0)


def _solid(scene: LayeredScene, sl: tuple) -> None:
    """Make the finest grid's cells ``sl`` (indices [z, y, x]) solid and everything else empty."""
    with torch.no_grad():  # the levels' raw densities add up: coarse ones 0, the finest one decides
        for g in scene.grids:
            g[:, 0] = 0.0
        scene.grids[0][:, 0] = -20.0
        scene.grids[0][(0, 0, *sl)] = 40.0


def test_cut_faces_names_the_faces_a_solid_object_runs_into():
    s = _scene()
    rz, ry, rx = s.grids[0].shape[2:]
    _solid(s, (slice(2, rz - 3), slice(3, ry - 3), slice(3, rx - 3)))  # well inside: no face
    assert s.cut_faces() == []
    _solid(s, (slice(2, rz - 3), slice(3, ry - 3), slice(rx // 2, rx)))  # reaches x+
    assert s.cut_faces() == [(0, 1)]
    _solid(s, (slice(0, rz), slice(0, ry // 2), slice(3, rx - 3)))  # reaches y- and the top; the bottom is never named
    assert s.cut_faces() == [(1, 0), (2, 1)]
    _solid(s, (slice(2, rz - 3), slice(ry // 2, ry // 2 + 1), slice(rx - 1, rx)))  # a sliver: under min_fraction
    assert s.cut_faces(min_fraction=0.05) == []
