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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from opformer_mf.files import atomic_write_json, write_png
from opformer_mf.image_metrics import (aligned_masked_psnr, depth_errors, mask_iou, masked_psnr, masked_ssim,
                                      nocs_error_mm)
from opformer_mf.nocs import ObjectFrame
from opformer_mf.posed_views import PosedViews
from opformer_mf.templates.contact_sheet import (colorize_depth, colorize_error, colour_scale, save_contact_sheet,
                                                 titled_grid)
from opformer_mf.templates.from_nerf import render_views, templates_from_nerf
from opformer_mf.templates.template_set import TemplateSet

if TYPE_CHECKING:
    from opformer_mf.nerf.warmup import Warmup

__all__ = ["HeldOut", "OnboardResult", "ViewSource", "find_heldout", "nerf_config", "onboard", "onboard_views",
           "onboard_summary", "quality_report", "heldout_picture", "synthetic_views"]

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
        from opformer_mf.synthetic.capture import heldout_views

        views, depth, nocs, frame = heldout_views(root)
        held = Path(root) / "heldout" if (Path(root) / "heldout").is_dir() else Path(root)
        diameter = float(read_json(held / "gt.json")["diameter_mm"])
        return cls(views=views, depth=depth, nocs=nocs, frame=frame, diameter=diameter)


def synthetic_views(mesh, capture_dir: str | Path, *, obj_id: int = 1, n_views: int = 24, size_px: int = 128,
                    n_heldout: int = 4, seed: int = 0, overwrite: bool = False
                    ) -> tuple[PosedViews, HeldOut, "SyntheticCapture"]:  # noqa: F821
    """Render ``mesh`` (mm) as a synthetic capture (``n_views`` up + ``n_views`` down, square ``size_px``) into
    ``capture_dir`` and read it back the way a user's capture is read: (views, held-out truth, the capture)."""
    from opformer_mf.readers import read_bop_onboarding
    from opformer_mf.synthetic.capture import make_synthetic_capture

    cap = make_synthetic_capture(mesh, capture_dir, obj_id=int(obj_id), n_up=n_views, n_down=n_views, width=size_px,
                                 height=size_px, n_heldout=n_heldout, seed=seed, overwrite=overwrite)  # fmt: skip
    views = read_bop_onboarding(cap.root, int(obj_id))
    return views, HeldOut.from_synthetic_capture(cap.root), cap


@dataclass
class OnboardResult:
    templates: TemplateSet
    out_dir: Path
    quality: dict = field(default_factory=dict)
    seconds_train: float = 0.0
    seconds_templates: float = 0.0
    n_views: int = 0  # posed views the NeRF trained on
    stage_seconds: dict = field(default_factory=dict)  # wall time per stage (see onboard_views)


@dataclass
class ViewSource:
    """Where onboarding's posed views come from: exactly one of ``bop_onboarding`` (a BOP dataset root or its
    onboarding folder), ``transforms`` (transforms.json) or ``colmap`` (a sparse model, with ``images``)."""

    bop_onboarding: Path | None = None
    transforms: Path | None = None
    colmap: Path | None = None
    images: Path | None = None  # COLMAP image folder
    masks: Path | None = None  # transforms.json / COLMAP mask folder (default: alpha channel)
    scale_mm: float | None = None  # mm per unit of transforms.json / COLMAP poses
    obj_id: int = 1
    max_views: int | None = None
    image_scale: float = 1.0
    pixel_center: str | None = None  # "opencv" | "corner" (centres at u + 0.5); None: the reader's default

    def check(self) -> None:
        """The argument combinations, checked before anything is read."""
        given = [n for n in ("bop_onboarding", "transforms", "colmap") if getattr(self, n) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of --bop-onboarding, --transforms, --colmap")
        if self.bop_onboarding is None and self.scale_mm is None:
            raise ValueError("--scale-mm is required with --transforms / --colmap (e.g. 1000 for metres)")
        if self.colmap is not None and self.images is None:
            raise ValueError("--colmap needs --images")
        if self.scale_mm is not None and not self.scale_mm > 0:
            raise ValueError(f"--scale-mm {self.scale_mm}: must be positive")
        if not self.image_scale > 0:
            raise ValueError(f"--image-scale {self.image_scale}: must be positive")

    def read(self) -> PosedViews:
        """The posed views, through the reader of the source given."""
        from opformer_mf import readers

        self.check()
        kw = {"max_views": self.max_views, "image_scale": self.image_scale}
        if self.pixel_center is not None:
            kw["pixel_center"] = self.pixel_center
        if self.bop_onboarding is not None:
            return readers.read_bop_onboarding(self.bop_onboarding, self.obj_id, **kw)
        if self.transforms is not None:
            return readers.read_transforms_json(self.transforms, self.scale_mm, masks_dir=self.masks,
                                                obj_id=self.obj_id, **kw)  # fmt: skip
        return readers.read_colmap(self.colmap, self.images, self.masks, self.scale_mm, obj_id=self.obj_id, **kw)

    @property
    def poses_estimated(self) -> bool:
        """Whether the source's poses come from SfM or a tracker (transforms.json, COLMAP), not from a renderer."""
        return self.bop_onboarding is None

    def heldout_root(self) -> Path | None:
        """Ground truth that came with the source (a synthetic capture's ``heldout/``), if any."""
        return find_heldout(self.bop_onboarding) if self.bop_onboarding is not None else None


def find_heldout(bop_onboarding: str | Path) -> Path | None:
    """The synthetic capture root whose ``heldout/gt.json`` sits in or next to a BOP onboarding folder, or None."""
    p = Path(bop_onboarding)
    for cand in (p, p.parent):
        if (cand / "heldout" / "gt.json").is_file():
            return cand
    return None


def nerf_config(preset: str | None = None, steps: int | None = None, max_seconds: float | None = None,
                device: str = "auto", camera_opt: str | None = None):
    """The NerfConfig of a preset with the command-line overrides, for this machine: without ``preset`` the GPU
    preset on CUDA and the CPU preset elsewhere (nerf.config.resolve_preset). The choice and, on a CPU, the time it
    expects are logged; a GPU preset named on a CPU is a warning with that time. ``device`` is resolved first, so a
    bad one fails here."""
    from opformer_mf.devices import resolve_device
    from opformer_mf.nerf.config import CPU_PRESET, resolve_preset

    overrides: dict = {}
    if camera_opt is not None:
        overrides["camera_opt"] = camera_opt
    if max_seconds is not None:
        overrides["max_seconds"] = max_seconds
    if steps is not None:
        if steps <= 0:
            raise ValueError(f"--steps {steps}: must be positive")
        overrides["steps"] = steps
    config, msg = resolve_preset(preset, resolve_device(device), **overrides)
    if msg.startswith("GPU preset"):
        log.warning("%s; --preset %s trains for the CPU", msg, CPU_PRESET)
    else:
        log.info("%s", msg)
    return config


def onboard(source: ViewSource, out_dir: str | Path, preset: str | None = None, steps: int | None = None,
            max_seconds: float | None = None, device: str = "auto", level: int = 1, size: int = 420,
            heldout: str | Path | None = None, overwrite: bool = False, camera_opt: str | None = None
            ) -> OnboardResult:
    """``opformer-mf onboard``: read the views, train the NeRF into ``out_dir``, write its templates and report.

    Every argument is checked before the views are read. ``heldout``: a synthetic capture root for the quality
    report (default: the one found next to a BOP onboarding source). A run that fails or is interrupted removes
    ``out_dir`` if it made it and no checkpoint is in it yet (with one, the same command resumes). The NeRF's
    start-up (``nerf.warmup.Warmup``: imports, and on CUDA the context and the kernels' compilation) runs on a
    thread from before the views are read.
    """
    from opformer_mf.nerf.warmup import Warmup
    from opformer_mf.workflows.checks import check_obj_id, check_template_size
    from opformer_mf.workflows.outputs import check_output_dir, output_dir

    source.check()
    check_obj_id(source.obj_id)
    check_template_size(size)
    config = nerf_config(preset, steps, max_seconds, device, camera_opt)
    out = check_output_dir(out_dir, overwrite, resumable=True)
    if (out / "templates").exists() and not overwrite:
        raise FileExistsError(f"{out / 'templates'}: already onboarded (pass --overwrite to redo the templates)")
    # imports, CUDA start-up and kernel compilation on a thread while the views are read and set up
    warmup = Warmup(config, position_grads=config.camera_opt == "on" or (config.camera_opt == "auto"
                                                                          and source.poses_estimated))  # fmt: skip
    try:
        with output_dir(out, keep_partial=True):
            t0 = time.perf_counter()
            views = source.read()
            held_root = Path(heldout) if heldout is not None else source.heldout_root()
            held = HeldOut.from_synthetic_capture(held_root) if held_root is not None else None
            return onboard_views(views, out, config=config, level=level, size=size, heldout=held,
                                 overwrite=overwrite, stage_seconds={"read": time.perf_counter() - t0},
                                 warmup=warmup)  # fmt: skip
    finally:
        warmup.wait()


def onboard_summary(res: OnboardResult) -> str:
    """One line: views, NeRF and template times, held-out quality when known."""
    q = res.quality
    extra = ""
    if "psnr" in q:
        aligned = f" ({q['psnr_aligned']:.2f} aligned)" if q.get("train", {}).get("cameras") else ""
        extra = (f"; held-out PSNR {q['psnr']:.2f} dB{aligned}, SSIM {q['ssim']:.3f}, depth MAE "
                 f"{q['depth_mae_mm']:.2f} mm ({q['depth_mae_pct_diameter']:.2f}% of diameter)")
    st = q.get("train", {})
    if st:
        extra = f"; {st['steps']} steps, {st['seconds']:.1f} s training (stopped by {st['stopped_by']})" + extra
    stages = res.stage_seconds
    if stages:
        extra += "; wall s: " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
    for w in q.get("warnings", []):
        extra += f"\nwarning: {w}"
    return (f"onboarded obj {res.templates.obj_id} from {res.n_views} views: NeRF {res.seconds_train:.1f} s, "
            f"{len(res.templates)} templates {res.seconds_templates:.1f} s -> {res.out_dir}{extra}")


def quality_report(model, held: HeldOut, png_path: Path | None = None) -> dict:
    """Render the held-out poses and compare with the ground truth (definitions in opformer_mf.image_metrics).
    With camera refinement the held-out K gets the shared intrinsics correction it found (same camera).
    ``psnr_aligned`` scores each view after the 2D motion that an error of its pose explains
    (``aligned_masked_psnr``): the NeRF's quality apart from the held-out poses', which ``psnr`` holds too."""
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
        psnr_al, shift, _ = aligned_masked_psnr(r["rgb"][i], v.images[i], pm, gm)
        per.append({
            "psnr": masked_psnr(r["rgb"][i], v.images[i], pm, gm),
            "psnr_aligned": psnr_al,
            "aligned_shift_px": shift,
            "ssim": masked_ssim(r["rgb"][i], v.images[i], pm, gm),
            "mask_iou": mask_iou(pm, gm),
            "nocs_error_mm": nocs_error_mm(r["xyz"][i], gt_xyz[i], pm, gm),
            **depth_errors(r["depth"][i], held.depth[i], held.diameter),
        })  # fmt: skip
    report = {k: float(np.nanmean([p[k] for p in per])) for k in per[0]}
    report["views"] = len(per)
    report["diameter_mm"] = held.diameter
    if png_path is not None:
        write_png(png_path, heldout_picture(held, r))
    return report


HELDOUT_COLUMNS = ("GT RGB", "NeRF RGB", "GT depth", "NeRF depth", "GT NOCS", "NeRF NOCS", "depth error")


def heldout_picture(held: HeldOut, r: dict, max_views: int = 6) -> np.ndarray:
    """[h, w, 3] uint8: per held-out view (rows) the ground truth and the NeRF's render side by side (columns
    ``HELDOUT_COLUMNS``), the depth error in mm under its colour scale (0 .. about the 95th percentile)."""
    v = held.views
    H = v.images.shape[1]
    cell = int(np.clip(H, 160, 256))  # small captures are enlarged to a readable size
    n = min(len(v), max_views)
    both = (held.depth[:n] > 0) & (r["depth"][:n] > 0)
    errs = np.abs(r["depth"][:n] - held.depth[:n])[both]
    vmax = _nice_ceil(float(np.percentile(errs, 95)) if errs.size else 1.0)
    rows = []
    for i in range(n):
        gm = held.depth[i] > 0
        pm = r["depth"][i] > 0
        err = np.abs(r["depth"][i] - held.depth[i])
        nerf_nocs = np.clip(held.frame.to_nocs(r["xyz"][i]), 0, 1) * pm[..., None]
        rows.append([
            (v.images[i] * gm[..., None]).astype(np.uint8), (r["rgb"][i] * r["mask"][i][..., None]).astype(np.uint8),
            colorize_depth(held.depth[i]), colorize_depth(r["depth"][i]),
            (np.clip(held.nocs[i], 0, 1) * 255 * gm[..., None]).astype(np.uint8), (nerf_nocs * 255).astype(np.uint8),
            colorize_error(err, vmax, gm & pm),
        ])  # fmt: skip
    grid = titled_grid(rows, HELDOUT_COLUMNS, cell)
    pct = 100 * vmax / held.diameter
    scale = colour_scale(min(grid.shape[1], 2 * cell + 8), vmax, f"depth error, mm ({vmax:g} mm = {pct:.2g}% of "
                                                                   f"the diameter)")  # fmt: skip
    band = np.full((scale.shape[0], grid.shape[1], 3), scale[0, 0], np.uint8)
    band[:, grid.shape[1] - scale.shape[1]:] = scale
    return np.concatenate([grid, band], axis=0)


def _nice_ceil(x: float) -> float:
    """The smallest of 1, 2, 5 x 10^k that is >= x (> 0): a colour scale's round top."""
    x = max(x, 1e-6)
    k = np.floor(np.log10(x))
    for m in (1, 2, 5, 10):
        if m * 10**k >= x:
            return float(m * 10**k)
    return float(10 ** (k + 1))


def onboard_views(views: PosedViews, out_dir: str | Path, config=None, level: int = 1, size: int = 420,
                  heldout: HeldOut | None = None, overwrite: bool = False, progress: bool = True,
                  stage_seconds: dict | None = None, warmup: Warmup | None = None) -> OnboardResult:
    """Train a NeRF on ``views`` and write its templates, contact sheet and (with ``heldout``) a quality report.

    ``stage_seconds``: stages the caller timed before (e.g. ``{"read": s}``); the result's and quality.json's
    ``stage_seconds`` add the NeRF's (setup, compile, train, checkpoints), templates, heldout and write; they add up
    to the call's wall time (the files are written while the held-out views render). The camera refinement's and the
    object frame check's warnings are logged and listed under ``warnings``. ``warmup``: a ``nerf.warmup.Warmup`` the
    caller started (default: one starts here, overlapping the set-up). A call that fails removes ``out_dir`` if it
    made it and no file is in it yet (a ``BudgetError`` comes before any file); a folder that existed is left as it
    was, apart from the NeRF's checkpoints (the same call resumes from them)."""
    from opformer_mf.nerf.config import resolve_preset
    from opformer_mf.nerf.trainer import camera_opt_enabled
    from opformer_mf.nerf.warmup import Warmup
    from opformer_mf.workflows.outputs import output_dir

    out = Path(out_dir)
    if (out / "templates").exists() and not overwrite:
        raise FileExistsError(f"{out / 'templates'}: already onboarded (pass --overwrite to redo the templates)")
    views.validate()
    if config is None:
        config, msg = resolve_preset(None)
        log.info("%s", msg)
    own = warmup is None
    if own:
        warmup = Warmup(config, position_grads=camera_opt_enabled(config, views))
    try:
        with output_dir(out, keep_partial=True):
            out.mkdir(parents=True, exist_ok=True)
            return _onboard_into(views, out, config, level, size, heldout, overwrite, progress,
                                 dict(stage_seconds or {}), warmup)  # fmt: skip
    finally:
        if own:
            warmup.wait()


def _onboard_into(views: PosedViews, out: Path, config, level: int, size: int, heldout: HeldOut | None,
                  overwrite: bool, progress: bool, stages: dict, warmup: Warmup) -> OnboardResult:
    """``onboard_views`` once its arguments are checked and ``out`` exists."""
    from opformer_mf.nerf.trainer import train_nerf
    from opformer_mf.nerf.warmup import short_switch_interval

    t0 = time.perf_counter()
    model = train_nerf(views, config, out_dir=out / "nerf", resume=True, progress=progress, warmup=warmup)
    t1 = time.perf_counter()
    stages.update({k: v for k, v in model.train_stats.get("stage_seconds", {}).items() if k != "total"})
    ts = templates_from_nerf(model, obj_id=views.obj_id, level=level, size=size, source=views.source,
                             progress=progress).with_object(out / "nerf" / "nerf.pt")  # what refinement renders
    t2 = time.perf_counter()
    stages["templates"] = t2 - t1
    frame_warnings = model.check_object_frame(ts.frame)
    for w in frame_warnings:
        log.warning("onboarding: %s", w)
    warnings = list(model.train_stats.get("cameras", {}).get("warnings", [])) + frame_warnings  # cameras: logged
    quality: dict = {"seconds_train": t1 - t0, "seconds_templates": t2 - t1, "templates": len(ts), "size": size,
                     "object_frame": ts.frame.to_dict(), "nerf_config": config.to_dict(),
                     "train": dict(getattr(model, "train_stats", {})), "warnings": warnings,
                     "stage_seconds": stages}  # fmt: skip
    with short_switch_interval(), ThreadPoolExecutor(max_workers=1) as ex:  # PNGs encode while the GPU renders
        writing = ex.submit(_write_templates, ts, out, overwrite)
        if heldout is not None:
            t_h = time.perf_counter()
            quality.update(quality_report(model, heldout, out / "heldout.png"))
            stages["heldout"] = time.perf_counter() - t_h
            # The NeRF's own frame against the CAD one: how well NOCS normalisation is recovered without a model.
            quality["frame_center_error_mm"] = float(np.linalg.norm(ts.frame.center - heldout.frame.center))
            quality["frame_radius_error_pct"] = float(100 * abs(ts.frame.radius - heldout.frame.radius)
                                                      / heldout.frame.radius)  # fmt: skip
        writing.result()
    stages["write"] = time.perf_counter() - t2 - stages.get("heldout", 0.0)
    atomic_write_json(out / "quality.json", quality)
    return OnboardResult(templates=ts, out_dir=out, quality=quality, seconds_train=t1 - t0, seconds_templates=t2 - t1,
                         n_views=len(views), stage_seconds=stages)  # fmt: skip


def _write_templates(ts: TemplateSet, out: Path, overwrite: bool) -> None:
    """The TemplateSet and its contact sheet into ``out``."""
    ts.save(out / "templates", overwrite=overwrite)
    save_contact_sheet(ts, out / "contact_sheet.png")
