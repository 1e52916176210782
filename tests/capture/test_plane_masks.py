"""refine_masks_on_plane on the shared synthetic orbit (true cameras, world frame: the table is z = 0): masks with
the derived masks' kinds of error (a pixel or two of offset along the outline, the base missing) come back close to
the truth; the table and a static camera give no evidence, so nothing else changes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opformer_mf.capture.plane_masks import PlaneMaskConfig, refine_masks_on_plane
from opformer_mf.image_metrics import mask_iou


def _degrade(masks: np.ndarray, seed: int = 0) -> np.ndarray:
    """Each mask shifted by up to 2 px and its lowest 4 rows (the object's base, near the table) dropped."""
    rng = np.random.default_rng(seed)
    out = np.empty_like(masks)
    for i, m in enumerate(masks):
        dy, dx = rng.integers(-2, 3, 2)
        d = np.roll(m, (int(dy), int(dx)), (0, 1))
        rows = np.nonzero(d.any(1))[0]
        if len(rows):
            d[rows.max() - 3 :] = False
        out[i] = d
    return out


def test_degraded_masks_come_back_near_the_truth(orbit_capture):
    o = orbit_capture.orbit
    n = len(o.images)
    K = np.repeat(o.K[None], n, 0)
    bad = _degrade(o.masks)
    before = np.array([mask_iou(a, b) for a, b in zip(bad, o.masks)])
    out = refine_masks_on_plane(o.images, bad, K, o.T_cam_from_world, 0.0)
    after = np.array([mask_iou(a, b) for a, b in zip(out, o.masks)])
    assert out.shape == bad.shape and out.dtype == bool
    # measured 0.949 -> 0.977 (footprint fraction 0.7; 0.980 at 0.8, which claims less of the table in front of the
    # base on this orbit but leaves more of the base out on the GPU benchmark's)
    assert after.mean() > before.mean() + 0.025, (before.mean(), after.mean())
    assert after.mean() > 0.95 and after.min() > 0.9, (after.mean(), after.min())
    # far from the outline nothing changes: each round moves it by at most band_px + 1 (the median filter)
    cfg = PlaneMaskConfig()
    band_px, _ = cfg.distances_px(*bad.shape[1:3])
    assert band_px == 3  # the 640x480 default of 6 px at this orbit's 320x240
    r_max = cfg.rounds * (band_px + 1)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_max + 1, 2 * r_max + 1))
    for b, r in zip(bad, out):
        far = ~(cv2.dilate(b.astype(np.uint8), k) > 0) | (cv2.erode(b.astype(np.uint8), k) > 0)
        assert np.array_equal(b[far], r[far])


def test_no_evidence_no_change_and_bad_input(orbit_capture):
    o = orbit_capture.orbit
    n = len(o.images)
    K = np.repeat(o.K[None], n, 0)
    # a static camera: no view sees the table from elsewhere, and every P lands inside the other (same) masks only
    # where the mask already is
    T = np.repeat(o.T_cam_from_world[:1], n, 0)
    masks = np.repeat(o.masks[:1], n, 0)
    images = np.repeat(o.images[:1], n, 0)
    out = refine_masks_on_plane(images, masks, K, T, 0.0)
    assert mask_iou(out[0], masks[0]) > 0.99
    np.testing.assert_array_equal(refine_masks_on_plane(o.images, o.masks, K, o.T_cam_from_world, 0.0,
                                                        PlaneMaskConfig(rounds=0)), o.masks)  # fmt: skip
    with pytest.raises(ValueError, match="same"):
        refine_masks_on_plane(o.images[:-1], o.masks, K, o.T_cam_from_world, 0.0)
    with pytest.raises(ValueError, match="footprint_fraction"):
        PlaneMaskConfig(footprint_fraction=0.0)
