"""Masks without user masks: run_capture with the layered mask field (CPU preset) on the shared synthetic orbit,
against the true masks; and a failed mask step leaves no output.

SfM is the session's shared reconstruction (conftest.py): ``reconstruct`` is replaced by a copy of its result, so
these tests cost only the mask field (trained at 160 x 120, masks rendered at the frames' 320 x 240).
"""

from __future__ import annotations

import copy
import json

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


def test_capture_without_masks(orbit_capture, tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "reconstruct", lambda *a, **k: _without_masks(orbit_capture.result))
    out = tmp_path / "capture"
    cfg = MaskFieldConfig.preset("tiny", device="cpu")
    res = run_capture(orbit_capture.root / "images", out, object_size_mm=float(orbit_capture.orbit.object_size.max()),
                      train_nerf=capture_mask_trainer(cfg, progress=False))  # fmt: skip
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
    assert _iou(r["mask"], res.masks[0]) > 0.95  # the saved field is the one the masks came from (before cleaning)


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
