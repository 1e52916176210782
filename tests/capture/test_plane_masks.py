"""refine_masks_on_plane on the shared synthetic orbit (true cameras, world frame: the table is z = 0): masks with
the derived masks' kinds of error (a pixel or two of offset along the outline, the base missing) come back close to
the truth; the table and a static camera give no evidence, so nothing else changes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opformer_mf.capture.plane_masks import PlaneMaskConfig, refine_masks_on_plane
from opformer_mf.image_metrics import mask_iou


def test_degraded_masks_come_back_near_the_truth(orbit_capture, degraded_masks):
    o = orbit_capture.orbit
    n = len(o.images)
    K = np.repeat(o.K[None], n, 0)
    bad = degraded_masks
    before = np.array([mask_iou(a, b) for a, b in zip(bad, o.masks)])
    # This degrade cuts every base by 4 rows and shifts the masks: a footprint fraction of 0.8 suits it (measured
    # 0.949 -> 0.980). The default, 0.65, is for the derived masks of the GPU benchmark's orbit, which miss the base
    # in most views at once (there 0.65 beats 0.7 and 0.8); here it also claims table in front of the base (0.971).
    cfg = PlaneMaskConfig(footprint_fraction=0.8)
    out = refine_masks_on_plane(o.images, bad, K, o.T_cam_from_world, 0.0, cfg)
    after = np.array([mask_iou(a, b) for a, b in zip(out, o.masks)])
    assert out.shape == bad.shape and out.dtype == bool
    assert after.mean() > before.mean() + 0.025, (before.mean(), after.mean())
    assert after.mean() > 0.95 and after.min() > 0.9, (after.mean(), after.min())
    default = refine_masks_on_plane(o.images, bad, K, o.T_cam_from_world, 0.0)
    assert np.mean([mask_iou(a, b) for a, b in zip(default, o.masks)]) > before.mean() + 0.015
    # far from the outline nothing changes: each round moves it by at most band_px + 1 (the median filter)
    band_px, _ = cfg.distances_px(*bad.shape[1:3])
    assert band_px == 3  # the 640x480 default of 6 px at this orbit's 320x240
    r_max = cfg.rounds * (band_px + 1)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_max + 1, 2 * r_max + 1))
    for b, r in zip(bad, out):
        far = ~(cv2.dilate(b.astype(np.uint8), k) > 0) | (cv2.erode(b.astype(np.uint8), k) > 0)
        assert np.array_equal(b[far], r[far])


def test_flat_patches_are_no_evidence_of_table(orbit_capture):
    """Plain grey frames match under any warp: without the texture test every band pixel whose P the nearby views
    see would be called table and the masks would shrink; with it they stay."""
    o = orbit_capture.orbit
    n = len(o.images)
    K = np.repeat(o.K[None], n, 0)
    grey = np.full_like(o.images, 128)
    kept = refine_masks_on_plane(grey, o.masks, K, o.T_cam_from_world, 0.0)
    shrunk = refine_masks_on_plane(grey, o.masks, K, o.T_cam_from_world, 0.0, PlaneMaskConfig(texture_min=0.0))
    iou_kept = np.mean([mask_iou(a, b) for a, b in zip(kept, o.masks)])
    iou_shrunk = np.mean([mask_iou(a, b) for a, b in zip(shrunk, o.masks)])
    # measured 0.987 against 0.801
    assert iou_kept > 0.97 and iou_kept > iou_shrunk + 0.1, (iou_kept, iou_shrunk)


def test_table_seen_through_a_hole_is_not_claimed():
    """A torus seen from above shows the table through its hole. Most views see the ring in front of that table, so
    it lies in the visual hull's footprint; the footprint test must still leave the hole alone (true cameras and
    masks; before the hole rule 40% of the hole pixels were kept, now 99%)."""
    pytest.importorskip("moderngl")
    from opformer_mf.capture.plane_masks import _holes
    from opformer_mf.synthetic.orbit import make_phone_orbit

    o = make_phone_orbit(None, n_frames=24, loops=2, width=320, height=240, seed=0, radius_mm=300.0,
                         object_kind="torus", write_video=False)  # fmt: skip
    holes = np.stack([_holes(m) for m in o.masks])
    assert (holes.sum((1, 2)) > 50).sum() >= 10  # the orbit does look through the hole
    out = refine_masks_on_plane(o.images, o.masks, np.repeat(o.K[None], len(o.images), 0), o.T_cam_from_world, 0.0)
    assert (~out & holes).sum() > 0.95 * holes.sum(), (~out & holes).sum() / holes.sum()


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
