"""Model-free onboarding: PosedViews -> NeRF -> TemplateSet, with a quality report on held-out views.

Output folder::

    OUT/nerf/              checkpoints (resumable) and nerf.pt
    OUT/templates/         the TemplateSet (same format as CAD templates, source "nerf")
    OUT/contact_sheet.png  every template: RGB | depth | NOCS
    OUT/heldout.png        held-out ground truth vs NeRF renders (when ground truth is given)
    OUT/quality.json       masked PSNR / SSIM, depth MAE, NOCS error, timings

The NeRF trains under ``OUT/nerf`` with checkpoints, so an interrupted run resumes when started again with the same
``OUT``; the TemplateSet and the report are each written atomically at the end.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opformer_mf.files import atomic_write_json, write_png
from opformer_mf.image_metrics import depth_errors, mask_iou, masked_psnr, masked_ssim, nocs_error_mm
from opformer_mf.nocs import ObjectFrame
from opformer_mf.posed_views import PosedViews
from opformer_mf.templates.contact_sheet import colorize_depth, save_contact_sheet
from opformer_mf.templates.from_nerf import render_views, templates_from_nerf
from opformer_mf.templates.template_set import TemplateSet

__all__ = ["HeldOut", "OnboardResult", "onboard_views", "quality_report"]

log = logging.getLogger(__name__)


@dataclass
class HeldOut:
    """Ground truth of views the NeRF never saw (from a synthetic capture)."""

    views: PosedViews
    depth: np.ndarray  # [N, H, W] mm
    nocs: np.ndarray  # [N, H, W, 3]
    frame: ObjectFrame
    diameter: float  # mm

    @classmethod
    def from_synthetic_capture(cls, root: str | Path) -> "HeldOut":
        from opformer_mf.files import read_json
        from opformer_mf.templates.synthetic_capture import heldout_views

        views, depth, nocs, frame = heldout_views(root)
        held = Path(root) / "heldout" if (Path(root) / "heldout").is_dir() else Path(root)
        diameter = float(read_json(held / "gt.json")["diameter_mm"])
        return cls(views=views, depth=depth, nocs=nocs, frame=frame, diameter=diameter)


@dataclass
class OnboardResult:
    templates: TemplateSet
    out_dir: Path
    quality: dict = field(default_factory=dict)
    seconds_train: float = 0.0
    seconds_templates: float = 0.0
    stage_seconds: dict = field(default_factory=dict)  # wall time per stage (see onboard_views)


def quality_report(model, held: HeldOut, png_path: Path | None = None) -> dict:
    """Render the held-out poses and compare with the ground truth (definitions in opformer_mf.image_metrics).
    With camera refinement the held-out K gets the shared intrinsics correction it found (same camera)."""
    v = held.views
    H, W = v.images.shape[1:3]
    ref = getattr(model, "camera_refinement", None)
    K = v.K if ref is None else ref.correct_K(v.K)
    r = render_views(model, K, v.T_cam_from_obj, W, H)
    gt_xyz = held.frame.from_nocs(held.nocs)
    per = []
    for i in range(len(v)):
        gm = held.depth[i] > 0
        pm = r["depth"][i] > 0
        per.append({
            "psnr": masked_psnr(r["rgb"][i], v.images[i], pm, gm),
            "ssim": masked_ssim(r["rgb"][i], v.images[i], pm, gm),
            "mask_iou": mask_iou(pm, gm),
            "nocs_error_mm": nocs_error_mm(r["xyz"][i], gt_xyz[i], pm, gm),
            **depth_errors(r["depth"][i], held.depth[i], held.diameter),
        })  # fmt: skip
    report = {k: float(np.nanmean([p[k] for p in per])) for k in per[0]}
    report["views"] = len(per)
    report["diameter_mm"] = held.diameter
    if png_path is not None:
        rows = []
        for i in range(min(len(v), 6)):
            gm = held.depth[i] > 0
            err = np.abs(r["depth"][i] - held.depth[i]) * (gm & (r["depth"][i] > 0))
            err_img = (np.clip(err / (0.02 * held.diameter), 0, 1) * 255).astype(np.uint8)
            rows.append(np.concatenate([
                (v.images[i] * gm[..., None]).astype(np.uint8), r["rgb"][i] * r["mask"][i][..., None],
                colorize_depth(held.depth[i]), colorize_depth(r["depth"][i]), np.repeat(err_img[..., None], 3, 2),
            ], axis=1))  # fmt: skip
        write_png(png_path, np.concatenate(rows, axis=0))
    return report


def onboard_views(views: PosedViews, out_dir: str | Path, config=None, level: int = 1, size: int = 420,
                  heldout: HeldOut | None = None, overwrite: bool = False, progress: bool = True,
                  stage_seconds: dict | None = None) -> OnboardResult:
    """Train a NeRF on ``views`` and write its templates, contact sheet and (with ``heldout``) a quality report.

    ``stage_seconds``: stages the caller timed before (e.g. ``{"read": s}``); the result's and quality.json's
    ``stage_seconds`` add the NeRF's (setup, compile, train, checkpoints), templates, heldout and write. The camera
    refinement's and the object frame check's warnings are logged and listed under ``warnings``."""
    from opformer_mf.nerf.config import resolve_preset
    from opformer_mf.nerf.trainer import train_nerf

    out = Path(out_dir)
    if (out / "templates").exists() and not overwrite:
        raise FileExistsError(f"{out / 'templates'}: already onboarded (pass --overwrite to redo the templates)")
    views.validate()
    if config is None:
        config, msg = resolve_preset(None)
        log.info("%s", msg)
    out.mkdir(parents=True, exist_ok=True)
    stages = dict(stage_seconds or {})
    t0 = time.perf_counter()
    model = train_nerf(views, config, out_dir=out / "nerf", resume=True, progress=progress)
    t1 = time.perf_counter()
    stages.update({k: v for k, v in model.train_stats.get("stage_seconds", {}).items() if k != "total"})
    ts = templates_from_nerf(model, obj_id=views.obj_id, level=level, size=size, source=views.source,
                             progress=progress)  # fmt: skip
    t2 = time.perf_counter()
    stages["templates"] = t2 - t1
    frame_warnings = model.check_object_frame(ts.frame)
    for w in frame_warnings:
        log.warning("onboarding: %s", w)
    warnings = list(model.train_stats.get("cameras", {}).get("warnings", [])) + frame_warnings  # cameras: logged
    ts.save(out / "templates", overwrite=overwrite)
    save_contact_sheet(ts, out / "contact_sheet.png")
    quality: dict = {"seconds_train": t1 - t0, "seconds_templates": t2 - t1, "templates": len(ts), "size": size,
                     "object_frame": ts.frame.to_dict(), "nerf_config": config.to_dict(),
                     "train": dict(getattr(model, "train_stats", {})), "warnings": warnings,
                     "stage_seconds": stages}  # fmt: skip
    if heldout is not None:
        t_h = time.perf_counter()
        q = quality_report(model, heldout, out / "heldout.png")
        stages["heldout"] = time.perf_counter() - t_h
        quality.update(q)
        # The NeRF's own frame against the CAD one: how well NOCS normalisation is recovered without a model.
        quality["frame_center_error_mm"] = float(np.linalg.norm(ts.frame.center - heldout.frame.center))
        quality["frame_radius_error_pct"] = float(100 * abs(ts.frame.radius - heldout.frame.radius) / heldout.frame.radius)
    stages["write"] = time.perf_counter() - t2 - stages.get("heldout", 0.0)
    atomic_write_json(out / "quality.json", quality)
    return OnboardResult(templates=ts, out_dir=out, quality=quality, seconds_train=t1 - t0, seconds_templates=t2 - t1,
                         stage_seconds=stages)  # fmt: skip
