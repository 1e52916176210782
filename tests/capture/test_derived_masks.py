"""Masks without user masks: run_capture with the layered mask field (CPU preset) on the shared synthetic orbit,
against the true masks; the object NeRF trained on the derived masks, held-out PSNR (issue 8's number, CPU-sized with
a looser bar than benchmarks/bench_capture.py); and a failed mask step leaves no output.

SfM is the session's shared reconstruction (conftest.py): ``reconstruct`` is replaced by a copy of its result, so
these tests cost the mask field (trained once per module at 160 x 120, masks rendered at the frames' 320 x 240) and
one tiny object NeRF.
"""

from __future__ import annotations

import copy
import json

import cv2
import numpy as np
import pytest

import opformer_mf.capture.pipeline as pipeline
from opformer_mf.capture import run_capture
from opformer_mf.files import read_mask

pytest.importorskip("pycolmap")
torch = pytest.importorskip("torch")

from opformer_mf.nerf.object_masks import LayeredScene, MaskFieldConfig, capture_mask_trainer  # noqa: E402

MEAN_IOU = 0.8  # measured ~0.9 (see the report in nerf/object_masks.py); the GPU run's bar is 0.9 at 640 x 480
MIN_IOU = 0.6


def _without_masks(res):
    r = copy.copy(res)
    r.masks, r.mask_source, r.nerf_box, r.out_dir, r.warnings = None, "none", None, None, list(res.warnings)
    return r


def _true_masks(orbit_capture, res) -> np.ndarray:
    frames = res.frames.source_index[res.sfm.image_index[res.view_index]]
    return orbit_capture.orbit.masks[frames]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def derived_capture(orbit_capture, tmp_path_factory):
    """run_capture without masks (tiny mask field, CPU), once for this module: (CaptureResult, output folder)."""
    out = tmp_path_factory.mktemp("derived") / "capture"
    cfg = MaskFieldConfig.preset("tiny", device="cpu")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "reconstruct", lambda *a, **k: _without_masks(orbit_capture.result))
        res = run_capture(orbit_capture.root / "images", out,
                          object_size_mm=float(orbit_capture.orbit.object_size.max()),
                          train_nerf=capture_mask_trainer(cfg, progress=False))  # fmt: skip
    return res, out


def test_capture_without_masks(orbit_capture, derived_capture):
    res, out = derived_capture
    assert res.mask_source == "nerf" and res.masks.shape == res.images.shape[:3]
    true = _true_masks(orbit_capture, res)
    ious = np.array([_iou(m, t) for m, t in zip(res.masks, true)])
    assert ious.mean() >= MEAN_IOU and ious.min() >= MIN_IOU, np.round(ious, 3)
    # what stands on the table in the box is all of the mask: no table slab, no box outline
    area = res.masks.sum((1, 2)) / true.sum((1, 2))
    assert np.all((area > 0.8) & (area < 1.25)), np.round(area, 2)

    # the folder: derived masks, their overview, the model, and the BOP onboarding scene the object NeRF trains on
    rep = json.loads((out / "capture.json").read_text())
    assert rep["mask_source"] == "nerf" and np.asarray(rep["nerf_box"])[0, 2] > -res.box_size[2] / 2
    for j in (0, len(res.masks) - 1):
        assert (read_mask(out / "masks" / f"{j:06d}.png") == res.masks[j]).all()
    assert (out / "masks_overview.png").is_file()
    onboarding = out / "onboarding" / "obj_000001_up"
    assert len(json.loads((onboarding / "scene_camera.json").read_text())) == len(res.masks)
    model = LayeredScene.load(out / "nerf" / "mask_field.pt", device="cpu")
    H, W = res.images.shape[1:3]
    r = model.render(res.K[0], res.T_cam_from_obj[0], W, H)
    # the saved field is the one the masks came from (before cleaning and the plane refinement)
    assert res.field_masks is not None and _iou(r["mask"], res.field_masks[0]) > 0.95
    # ... and the table + room behind the object come with the masks, for the object NeRF's edge band: the frame's
    # own pixels away from the object (the layered scene's fit there), not the object's
    assert res.backgrounds is not None and res.backgrounds.shape == (*res.images.shape[:3], 4)
    assert res.posed_views().backgrounds is res.backgrounds
    far = ~cv2.dilate(res.masks[0].astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    err = np.abs(res.backgrounds[0, ..., :3].astype(float) - res.images[0].astype(float)).mean(-1)
    assert err[far].mean() < 25 and err[res.masks[0]].mean() > err[far].mean()
    # alpha 0 marks the table under the object, which no view sees: behind the object only, and not all of it
    # (its top is seen against the open table behind)
    hidden = res.backgrounds[..., 3] == 0
    assert set(np.unique(res.backgrounds[..., 3])) <= {0, 255}
    assert hidden[~res.masks].mean() < 0.01 and 0.05 < hidden[res.masks].mean() < 0.95


# Object NeRF on the derived masks, held out: measured 17.7 and 18.4 dB mean in two runs (17.2 .. 19.0 per view; 14.1
# dB after 150 steps), 18.4 with the 3 px edge band over the mask field's background (17.8 without, same run),
# rendered-vs-true mask IoU 0.89 .. 0.94; ~21 s on 2 idle cores (training 18 s, 4 renders 2.5 s).
HOLDOUT = 9  # every k-th registered view is held out of the object NeRF
NERF_STEPS = 400
MIN_HELDOUT_PSNR = 15.0  # dB, mean over the held-out views (the GPU benchmark's bar is 28 dB at 640 x 480)
MIN_HELDOUT_IOU = 0.8


def test_object_nerf_on_derived_masks(orbit_capture, derived_capture, tmp_path):
    """Issue 8's held-out PSNR, small: the object NeRF (tiny preset) on the derived-mask views minus every HOLDOUT-th
    one, rendered at the held-out cameras; ``masked_psnr`` as in benchmarks/bench_capture.py (rendered vs captured
    frame over the union of the rendered and the *true* mask of the frame, each composited over black)."""
    from opformer_mf.image_metrics import mask_iou, masked_psnr
    from opformer_mf.nerf import NerfConfig, train_nerf

    res, _ = derived_capture
    views = res.posed_views()
    true = _true_masks(orbit_capture, res)
    n = len(views)
    held = np.arange(0, n, HOLDOUT)
    train = views.subset(np.setdiff1d(np.arange(n), held))
    # The edge band pinned at 3 px, as measured here when the default was 6 px (a wider band leaves the tiny 400-step
    # NeRF's outline unsettled: rendered-vs-true mask IoU min 0.79 at 6 px); the default is 1 px now, for the GPU
    # benchmark's edge-snapped 640x480 masks.
    cfg = NerfConfig.preset("tiny", device="cpu", steps=NERF_STEPS, edge_band_px=3.0)
    model = train_nerf(train, cfg, out_dir=tmp_path / "nerf", resume=False, progress=False)
    H, W = views.images.shape[1:3]
    psnr, iou = [], []
    for j in held:
        r = model.render(views.K[j], views.T_cam_from_obj[j], W, H)
        psnr.append(masked_psnr(r["rgb"], views.images[j], r["mask"], true[j]))
        iou.append(mask_iou(r["mask"], true[j]))
    psnr, iou = np.array(psnr), np.array(iou)
    assert psnr.mean() >= MIN_HELDOUT_PSNR, np.round(psnr, 2)
    assert iou.min() >= MIN_HELDOUT_IOU, np.round(iou, 3)


def test_failed_mask_step_leaves_no_output(orbit_capture, tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "reconstruct", lambda *a, **k: _without_masks(orbit_capture.result))

    def fails(views, box, table_z, out_dir):
        out_dir.mkdir(parents=True)
        (out_dir / "half.pt").write_bytes(b"x")
        raise RuntimeError("mask field diverged")

    out = tmp_path / "capture"
    with pytest.raises(RuntimeError, match="diverged"):
        run_capture(orbit_capture.root / "images", out, object_size_mm=100.0, train_nerf=fails)
    assert not out.exists() and list(tmp_path.iterdir()) == []
