"""snap_masks_to_edges on the shared synthetic orbit: a mask short of the object (its base cut, shifted) grows back
onto the object's edges and no farther; the true masks stay as they are; only the band around the outline changes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opformer_mf.capture.edge_masks import EdgeSnapConfig, snap_masks_to_edges
from opformer_mf.image_metrics import mask_iou


def _areas(masks: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """(extra, missing) as fractions of the true masks' area, mean over views."""
    area = true.sum((1, 2))
    return float(((masks & ~true).sum((1, 2)) / area).mean()), float(((~masks & true).sum((1, 2)) / area).mean())


def test_short_masks_grow_onto_the_object_and_no_farther(orbit_capture, degraded_masks):
    o = orbit_capture.orbit
    bad = degraded_masks
    out = snap_masks_to_edges(o.images, bad)
    assert out.shape == bad.shape and out.dtype == bool
    assert not (bad & ~out).any()  # without trim it only adds
    (extra0, missing0), (extra1, missing1) = _areas(bad, o.masks), _areas(out, o.masks)
    # measured: missing 0.029 -> 0.010, extra 0.0229 -> 0.0229
    assert missing1 < 0.5 * missing0, (missing0, missing1)
    assert extra1 < extra0 + 0.002, (extra0, extra1)
    # the true masks: the object's edges are where they are already
    assert np.mean([mask_iou(a, b) for a, b in zip(snap_masks_to_edges(o.images, o.masks), o.masks)]) > 0.998
    # with trim the cut also takes the rim of table away (measured 0.949 -> 0.985)
    trimmed = snap_masks_to_edges(o.images, bad, EdgeSnapConfig(trim=True))
    before = np.mean([mask_iou(a, b) for a, b in zip(bad, o.masks)])
    assert np.mean([mask_iou(a, b) for a, b in zip(trimmed, o.masks)]) > before + 0.03
    # outside the band (2 px at 320x240) nothing changes
    r = EdgeSnapConfig().band(*bad.shape[1:3])
    assert r == 2
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    for b, t in zip(bad, trimmed):
        far = ~(cv2.dilate(b.astype(np.uint8), k) > 0) | (cv2.erode(b.astype(np.uint8), k) > 0)
        assert np.array_equal(b[far], t[far])


def test_empty_full_and_bad_input(orbit_capture):
    o = orbit_capture.orbit
    images = o.images[:3]
    masks = np.zeros(images.shape[:3], bool)
    masks[1] = True
    np.testing.assert_array_equal(snap_masks_to_edges(images, masks, EdgeSnapConfig(trim=True)), masks)
    with pytest.raises(ValueError, match="same views"):
        snap_masks_to_edges(images, o.masks[:2])
    with pytest.raises(ValueError, match="uint8"):
        snap_masks_to_edges(images.astype(np.float32), masks)
    with pytest.raises(ValueError, match="band_px"):
        EdgeSnapConfig(band_px=0)
