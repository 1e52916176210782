"""Phone capture -> PosedViews: frames, SfM, the object found automatically, metric scale, masks.

``run_capture`` is the whole chain up to posed, masked views in the object frame; the NeRF and templates are
downstream. Where the masks come from:

* ``masks_dir``: the user's masks, one per input frame (see ``_find_mask``), warped like the frames.
* ``train_nerf``: a callable ``train_nerf(views, box [2, 3], table_z, out_dir) -> model`` that fits a radiance field
  of the whole scene to the *unmasked* views (their ``masks`` are all True and must not be used as supervision),
  with the object's density confined to ``box`` (the object frame's box, grown by ``nerf_box_pad`` on the sides and
  top, its bottom cut just above the table plane z = ``table_z``) and the table and surroundings explained outside
  it; the masks are then the model's rendered object opacity (``masks_from_opacity``: > 0.5, specks and pinholes
  cleaned). When the model can say which box faces its object runs into (``cut_faces()``, as the layered mask
  field can), those faces move out and the field is fitted again (``mask_box_grow``, ``mask_box_rounds``): the box
  from sparse points can miss a part of the object that carries few points. Last, the masks are refined near their
  outlines against the table plane (``plane_masks.refine_masks_on_plane``, ``CaptureConfig.plane_masks``) and
  snapped to the images' colour edges (``edge_masks.snap_masks_to_edges``, ``CaptureConfig.edge_snap``). The
  model's table and surroundings behind the object come along as ``backgrounds`` for the object NeRF's edge band,
  with alpha 0 on the table no view sees (``backgrounds.mark_unseen_table``).
  ``opformer_mf.nerf.object_masks.capture_mask_trainer`` is one such trainer. The core package never imports
  ``opformer_mf.nerf`` (docs/ARCHITECTURE.md: capture sits below nerf): the workflow passes the trainer in.
* neither: NotImplementedError before any work, unless ``poses_only`` (SfM poses + object box, no masks).

A box projected into the views is *not* used as a mask: it is far larger than the object in most views, and a NeRF
supervised with it would learn the box. Nor may the box reach below the table: whatever the box holds counts as
object, so a box through the table top puts a slab of table into every mask.

Scale: SfM has none. ``object_size_mm`` = the largest side of the found box in mm (measure the object's longest
side), or ``scale_mm`` = millimetres per SfM unit (known from elsewhere, e.g. a previous capture of the same scene).
With neither, everything stays in SfM units, with a warning, and ``PosedViews.validate`` (which expects mm) is
skipped.

Output folder (written atomically: a failed run leaves nothing)::

    images/000000.png ...      undistorted frames (pinhole K), registered frames the object box is in front of
    masks/000000.png ...       when masks are known
    masks_overview.png         a few frames with their masks, to check at a glance (when masks are known)
    cameras_overview.png       the registered cameras around the object box, top and side views
    capture.json               per view: source frame, K, T_cam_from_obj; units, scale, box, plane, SfM and frame
                               reports, warnings
    sparse_points.npz          SfM points in the object frame (xyz, rgb, is_object)
    onboarding/obj_XXXXXX_up/  BOP onboarding scene (when masks are known and the units are mm)
    nerf/                      what the mask trainer saved (derived masks only)
    colmap.log                 COLMAP's own log lines (they stay off the terminal)
    sfm/                       COLMAP database and model (only with keep_sfm)
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from opformer_mf.capture.backgrounds import mark_unseen_table
from opformer_mf.capture.edge_masks import EdgeSnapConfig, snap_masks_to_edges
from opformer_mf.capture.frames import (
    IMAGE_SUFFIXES,
    CaptureInputError,
    FrameSelection,
    FrameSelectionConfig,
    select_frames,
)
from opformer_mf.capture.object_roi import ObjectROI, RoiConfig, box_corners, find_object
from opformer_mf.capture.plane_masks import PlaneMaskConfig, refine_masks_on_plane
from opformer_mf.capture.sfm import SfmConfig, SfmResult, run_sfm
from opformer_mf.files import DataError, atomic_dir, read_mask, write_png
from opformer_mf.posed_views import PosedViews

__all__ = [
    "CaptureConfig", "CaptureResult", "NerfTrainer", "add_masks", "cameras_overview", "clean_mask", "mask_box",
    "masks_from_opacity", "masks_overview", "metric_scale", "reconstruct", "run_capture", "write_capture",
]  # fmt: skip

log = logging.getLogger(__name__)

# (views with all-True masks, box [[xmin, ymin, zmin], [xmax, ymax, zmax]] in the object frame, table plane height z in
# the object frame, out_dir or None) -> a model with render(K, T_cam_from_obj, width, height)["opacity"]; mm, or the
# capture's units scaled so that the cameras are ~1000 units away when it has no metric scale.
NerfTrainer = Callable[[PosedViews, np.ndarray, float, Path | None], Any]


@dataclass
class CaptureConfig:
    frames: FrameSelectionConfig = field(default_factory=FrameSelectionConfig)
    sfm: SfmConfig = field(default_factory=SfmConfig)
    roi: RoiConfig = field(default_factory=RoiConfig)
    # The NeRF's box = the object box grown by this fraction of its size on the sides and top: the box from sparse
    # points can be ~10% short of the object (percentiles; few points on a curved side)
    nerf_box_pad: float = 0.2
    # Derived masks: when the fitted field's object runs into a side or the top of its box (the trainer's model has
    # ``cut_faces()``), that face moves out by this fraction of the box's extent and the field is fitted again, up to
    # mask_box_rounds times (a box from few sparse points can miss part of the object).
    mask_box_grow: float = 0.3
    mask_box_rounds: int = 2
    table_cut: float = 0.015  # ... and its bottom this fraction of the box height above the table (>= plane rms)
    opacity_threshold: float = 0.5
    mask_min_component: float = 0.1  # derived masks: drop blobs smaller than this fraction of the largest
    mask_max_hole: float = 0.02  # ... and fill holes smaller than this fraction of the mask
    # ... then refined near their outlines against the table plane (plane_masks.py: photo-consistency of the table
    # across views, the object's footprint); None keeps the field's masks as they are
    plane_masks: PlaneMaskConfig | None = field(default_factory=PlaneMaskConfig)
    # ... and last snapped to the images' colour edges within a thin band (edge_masks.py: the base and the rim of
    # table the plane tests leave); None skips it
    edge_snap: EdgeSnapConfig | None = field(default_factory=EdgeSnapConfig)
    min_views: int = 8  # fewer usable views at the end is an error


@dataclass
class CaptureResult:
    images: np.ndarray  # [N, H, W, 3] uint8, undistorted
    K: np.ndarray  # [N, 3, 3]
    T_cam_from_obj: np.ndarray  # [N, 4, 4], in `units`
    names: list[str]  # source frame of each view
    masks: np.ndarray | None  # [N, H, W] bool, or None (poses only)
    box_size: np.ndarray  # [3] object box sides along the object's x, y, z, in `units`; the box is centred at 0
    units: str  # "mm" or "sfm"
    scale: float  # mm per SfM unit (1.0 when units == "sfm")
    sfm: SfmResult
    roi: ObjectROI
    frames: FrameSelection
    view_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [N] into sfm's registered frames
    out_dir: Path | None = None
    warnings: list[str] = field(default_factory=list)
    mask_source: str = "none"  # "user" | "nerf" | "none"
    nerf_box: np.ndarray | None = None  # [2, 3] the box the NeRF was trained in (object frame, `units`)
    # [N, H, W, 4] uint8: the mask field's table + room behind the object, alpha 0 on the table no view sees
    backgrounds: np.ndarray | None = None
    field_masks: np.ndarray | None = None  # [N, H, W] bool: derived masks as the field gave them (not written)

    def posed_views(self, obj_id: int = 1) -> PosedViews:
        if self.masks is None:
            raise ValueError("this capture has no masks (poses_only); PosedViews need masks")
        return PosedViews(images=self.images, masks=self.masks, K=self.K, T_cam_from_obj=self.T_cam_from_obj,
                          names=list(self.names), obj_id=obj_id, source=f"capture:{self.frames.source}",
                          backgrounds=self.backgrounds, poses_estimated=True)  # fmt: skip

    def summary(self) -> str:
        s = self.box_size
        u = "mm" if self.units == "mm" else "SfM units"
        return (f"{len(self.images)} posed views ({self.sfm.n_registered} / {self.sfm.n_input} frames registered, "
                f"reprojection error {self.sfm.mean_reprojection_error:.2f} px); object box {s[0]:.1f} x {s[1]:.1f} x "
                f"{s[2]:.1f} {u}; masks: {self.mask_source}")  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------------
def metric_scale(box_size: np.ndarray, scale_mm: float | None = None, object_size_mm: float | None = None
                 ) -> tuple[float, str, str | None]:
    """(mm per SfM unit, units, warning or None) from the user's scale hint.

    ``object_size_mm``: the object's largest side in mm, matched to the largest side of the found box.
    ``scale_mm``: millimetres per SfM unit.
    """
    if scale_mm is not None and object_size_mm is not None:
        raise ValueError("give either scale_mm (mm per SfM unit) or object_size_mm (largest box side), not both")
    for name, v in (("scale_mm", scale_mm), ("object_size_mm", object_size_mm)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number, got {v}")
    if scale_mm is not None:
        return float(scale_mm), "mm", None
    if object_size_mm is not None:
        return float(object_size_mm) / float(np.max(box_size)), "mm", None
    return 1.0, "sfm", ("no scale given (object_size_mm or scale_mm): poses and box are in arbitrary SfM units, "
                        "not millimetres; templates and poses estimated from them will not be metric")  # fmt: skip


def clean_mask(mask: np.ndarray, min_component: float = 0.1, max_hole: float = 0.02) -> np.ndarray:
    """A thresholded opacity mask [H, W] without specks (8-connected blobs under ``min_component`` of the largest)
    and pinholes (holes under ``max_hole`` of the mask's area; a real hole, like a mug handle's, is larger)."""
    from scipy import ndimage

    m = np.asarray(mask, bool)
    if not m.any():
        return m.copy()
    lab, k = ndimage.label(m, structure=np.ones((3, 3), bool))
    if k > 1:
        sizes = np.bincount(lab.ravel())[1:]
        m = np.isin(lab, 1 + np.nonzero(sizes >= min_component * sizes.max())[0])
    holes, k = ndimage.label(~m)  # 4-connected background: the outside plus the holes
    if k > 1:
        sizes = np.bincount(holes.ravel())
        border = np.unique(np.concatenate([holes[0], holes[-1], holes[:, 0], holes[:, -1]]))
        small = sizes <= max_hole * m.sum()
        small[0] = False
        small[border] = False
        m = m | small[holes]
    return m


def masks_from_opacity(model, views: PosedViews, threshold: float = 0.5, clean: bool = False,
                       min_component: float = 0.1, max_hole: float = 0.02) -> np.ndarray:
    """[N, H, W] bool masks: the NeRF's rendered opacity > ``threshold`` in each view (``clean``: ``clean_mask``).

    ``model.render(K, T_cam_from_obj, width, height)`` must return a mapping with ``'opacity'`` [H, W] (numpy or
    torch); a field whose object density lives only in the object box gives the object's silhouette.
    """
    return masks_and_backgrounds(model, views, threshold, clean, min_component, max_hole)[0]


def masks_and_backgrounds(model, views: PosedViews, threshold: float = 0.5, clean: bool = False,
                          min_component: float = 0.1, max_hole: float = 0.02
                          ) -> tuple[np.ndarray, np.ndarray | None]:  # fmt: skip
    """:func:`masks_from_opacity`, plus the scene behind the object ([N, H, W, 3] uint8) where the model renders one
    (``'background'``, as the layered mask field does), else None."""
    if model is None:
        raise NotImplementedError("masks from NeRF opacity need a trained NeRF model; none is available")
    if not hasattr(model, "render"):
        raise TypeError(f"{type(model).__name__} has no render(K, T, w, h) method")
    n, H, W = len(views), views.images.shape[1], views.images.shape[2]
    out = np.zeros((n, H, W), bool)
    bgs: list[np.ndarray] | None = []
    for i in range(n):
        r = model.render(views.K[i], views.T_cam_from_obj[i], W, H)
        if bgs is not None and "background" in r and np.asarray(r["background"]).shape == (H, W, 3):
            bgs.append(np.asarray(r["background"], dtype=np.uint8))
        else:
            bgs = None
        if "opacity" not in r:
            raise KeyError(f"{type(model).__name__}.render returned no 'opacity' (keys: {sorted(r)})")
        op = r["opacity"]
        op = op.detach().cpu().numpy() if hasattr(op, "detach") else np.asarray(op)
        op = op.reshape(H, W) if op.size == H * W else op
        if op.shape != (H, W):
            raise ValueError(f"{views.name(i)}: rendered opacity has shape {op.shape}, expected {(H, W)}")
        out[i] = op > threshold
        if clean:
            out[i] = clean_mask(out[i], min_component, max_hole)
    return out, (np.stack(bgs) if bgs else None)


def mask_box(box_size: np.ndarray, pad: float = 0.2, table_cut: float = 0.015, plane_noise: float = 0.0
             ) -> tuple[np.ndarray, float]:
    """(box [2, 3], table z) for derived masks, in the object frame (z up, the object box centred at 0 and standing
    on the table z = -size_z / 2): the object box grown by ``pad`` times its size on the sides and top, with its
    bottom ``max(table_cut * size_z, plane_noise)`` above the table, so that no table lies inside it. The cut costs
    the object's lowest sliver; the box's own percentile fit already trims about as much."""
    size = np.asarray(box_size, np.float64)
    table_z = -0.5 * float(size[2])
    lo, hi = -size / 2 - pad * size, size / 2 + pad * size
    lo[2] = table_z + max(table_cut * float(size[2]), plane_noise)
    if lo[2] >= hi[2]:
        raise ValueError(f"mask_box: the table cut ({lo[2] - table_z:.3g}) leaves nothing of the box "
                         f"(height {size[2]:.3g})")  # fmt: skip
    return np.stack([lo, hi]), table_z


# ----------------------------------------------------------------------------------------------------------------------
def _find_mask(masks_dir: Path, frame_name: str, index: int) -> Path:
    """The user's mask of one input frame: same file stem as the frame (image folders), or the frame index
    (``000123.png``, ``123.png``; videos, whose frames have no files)."""
    if "#frame=" in frame_name:
        stems = [f"{index:06d}", f"{index:05d}", f"{index:04d}", str(index), f"frame_{index:06d}"]
    else:
        stems = [Path(frame_name).stem]
    for stem in stems:
        for ext in (".png", *IMAGE_SUFFIXES):
            p = masks_dir / f"{stem}{ext}"
            if p.is_file():
                return p
    raise FileNotFoundError(f"{masks_dir}: no mask for frame {frame_name} (looked for {stems[0]}.png and other "
                            "image types)")  # fmt: skip


def _user_masks(masks_dir: Path, res: CaptureResult) -> np.ndarray:
    import cv2

    sel, sfm = res.frames, res.sfm
    H, W = sel.images.shape[1:3]
    out = np.zeros((len(res.view_index), H, W), bool)
    for j, k in enumerate(res.view_index):
        i = int(sfm.image_index[k])  # index among the selected frames
        p = _find_mask(masks_dir, sel.names[i], int(sel.source_index[i]))
        m = read_mask(p)
        if m.shape != (H, W):
            h0, w0 = m.shape
            if abs(h0 / w0 - H / W) > 0.01:
                raise DataError(f"{p}: mask is {w0}x{h0}, its frame {W}x{H} (a different aspect ratio)")
            m = cv2.resize(m.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
        out[j] = sfm.undistort(m)
    return out


def _box_in_front(T_cam_from_obj: np.ndarray, K: np.ndarray, W: int, H: int) -> np.ndarray:
    """[N] bool: the box centre is in front of the camera and projects into the image (with a margin)."""
    t = T_cam_from_obj[:, :3, 3]
    z = t[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * t[:, 0] / z + K[0, 2]
        v = K[1, 1] * t[:, 1] / z + K[1, 2]
    return (z > 0) & (u > -0.1 * W) & (u < 1.1 * W) & (v > -0.1 * H) & (v < 1.1 * H)


def reconstruct(input: str | os.PathLike, scale_mm: float | None = None, object_size_mm: float | None = None,
                config: CaptureConfig | None = None, sfm_dir: str | os.PathLike | None = None,
                log_path: str | os.PathLike | None = None) -> CaptureResult:
    """Frames -> SfM -> object box -> metric scale: a CaptureResult without masks, nothing written.

    ``sfm_dir``: keep COLMAP's database and model there (a new or empty folder); by default they go to a temporary
    folder that is removed. ``log_path``: COLMAP's own log lines go to this file (default: the terminal).
    """
    import tempfile

    cfg = config or CaptureConfig()
    src = Path(input)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such video file or image folder")
    metric_scale(np.ones(3), scale_mm, object_size_mm)  # validate the scale arguments before any work
    sel = select_frames(src, cfg.frames)
    scratch = Path(tempfile.mkdtemp(prefix=".capture-"))
    try:
        img_dir = scratch / "frames"
        names = [f"{j:06d}.png" for j in range(len(sel))]
        for name, img in zip(names, sel.images):
            write_png(img_dir / name, img)
        sfm = run_sfm(img_dir, Path(sfm_dir) if sfm_dir is not None else scratch / "sfm", names, cfg.sfm, name=str(src),
                      log_path=log_path)  # fmt: skip
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    roi = find_object(sfm.T_cam_from_world, sfm.points, sfm.point_track_length, sfm.point_errors, cfg.roi)
    scale, units, scale_warning = metric_scale(roi.box_size, scale_mm, object_size_mm)
    warnings = list(sel.warnings) + list(sfm.warnings) + list(roi.warnings)
    if scale_warning:
        log.warning("%s", scale_warning)
        warnings.append(scale_warning)

    T = sfm.T_cam_from_world @ roi.T_world_from_obj[None]
    T[:, :3, 3] *= scale
    size = roi.box_size * scale
    keep = np.nonzero(_box_in_front(T, sfm.K, sfm.width, sfm.height))[0]
    if len(keep) < len(T):
        msg = f"{len(T) - len(keep)} registered frames do not see the object box; dropped"
        log.warning("%s", msg)
        warnings.append(msg)
    if len(keep) < cfg.min_views:
        raise CaptureInputError(f"{src}: only {len(keep)} registered frames see the object (need {cfg.min_views})")
    return CaptureResult(
        images=sfm.images[keep], K=np.repeat(sfm.K[None], len(keep), 0), T_cam_from_obj=T[keep],
        names=[sel.names[int(sfm.image_index[k])] for k in keep], masks=None, box_size=size, units=units,
        scale=scale, sfm=sfm, roi=roi, frames=sel, view_index=keep, warnings=warnings,
    )  # fmt: skip


def add_masks(res: CaptureResult, masks_dir: str | os.PathLike | None = None, train_nerf: NerfTrainer | None = None,
              nerf_dir: str | os.PathLike | None = None, config: CaptureConfig | None = None,
              obj_id: int = 1) -> CaptureResult:
    """Fill ``res.masks`` from the user's masks, else from the object opacity of a radiance field fitted to the
    unmasked views by ``train_nerf`` (see the module doc), in place. Views whose mask ends up empty or full are
    dropped, with a warning."""
    cfg = config or CaptureConfig()
    if masks_dir is not None:
        res.masks = _user_masks(Path(masks_dir), res)
        res.mask_source = "user"
    elif train_nerf is not None:
        noise = res.roi.plane_rms * res.roi.camera_distance * res.scale  # rms of the table's SfM points, res.units
        box, table_z = mask_box(res.box_size, cfg.nerf_box_pad, cfg.table_cut, noise)
        # Without a metric scale, hand the trainer mm-like numbers (PosedViews checks mm); masks do not depend on it.
        dist = float(np.median(np.linalg.norm(res.T_cam_from_obj[:, :3, 3], axis=1)))
        f = 1.0 if res.units == "mm" else 1000.0 / dist
        T = res.T_cam_from_obj.copy()
        T[:, :3, 3] *= f
        unmasked = PosedViews(images=res.images, masks=np.ones(res.images.shape[:3], bool), K=res.K,
                              T_cam_from_obj=T, names=list(res.names), obj_id=obj_id,
                              source=f"capture:{res.frames.source} (unmasked)")  # fmt: skip
        for attempt in range(cfg.mask_box_rounds + 1):
            model = train_nerf(unmasked, box * f, table_z * f, Path(nerf_dir) if nerf_dir is not None else None)
            cut = model.cut_faces() if hasattr(model, "cut_faces") and attempt < cfg.mask_box_rounds else []
            if not cut:
                break
            ext = box[1] - box[0]
            for axis, side in cut:
                box[side, axis] += (1.0 if side else -1.0) * cfg.mask_box_grow * ext[axis]
            msg = (f"the object runs into the mask box's {', '.join('xyz'[a] + '-+'[s] for a, s in cut)} side(s): "
                   f"grown by {cfg.mask_box_grow:.0%} there and fitted again")  # fmt: skip
            log.warning("%s", msg)
            res.warnings.append(msg)
        res.masks, res.backgrounds = masks_and_backgrounds(model, unmasked, cfg.opacity_threshold, clean=True,
                                                           min_component=cfg.mask_min_component,
                                                           max_hole=cfg.mask_max_hole)  # fmt: skip
        res.field_masks = res.masks
        if cfg.plane_masks is not None:
            res.masks = refine_masks_on_plane(res.images, res.masks, res.K, T, table_z * f, cfg.plane_masks)
            changed = float((res.masks != res.field_masks).mean())
            log.info("derived masks refined on the table plane: %.2f%% of the pixels changed", 100 * changed)
        if cfg.edge_snap is not None:
            before = res.masks
            res.masks = snap_masks_to_edges(res.images, res.masks, cfg.edge_snap)
            log.info("derived masks snapped to the images' edges: %.2f%% of the pixels changed",
                     100 * float((res.masks != before).mean()))  # fmt: skip
        if res.backgrounds is not None:
            res.backgrounds = mark_unseen_table(res.backgrounds, res.masks, res.K, T, table_z * f, box[:, :2] * f)
        res.mask_source = "nerf"
        res.nerf_box = box
    else:
        raise NotImplementedError(_NO_MASKS)
    # Views whose mask is empty (object hidden or out of frame) or full cannot train anything: drop them.
    frac = res.masks.reshape(len(res.masks), -1).mean(1)
    ok = (frac >= 1e-4) & (frac <= 0.98)
    if not ok.all():
        bad = [res.names[i] for i in np.nonzero(~ok)[0]]
        msg = f"{len(bad)} views have an empty or full {res.mask_source} mask and were dropped: {bad[:5]}"
        log.warning("%s", msg)
        res.warnings.append(msg)
        if ok.sum() < cfg.min_views:
            raise CaptureInputError(f"{res.frames.source}: only {int(ok.sum())} views have a usable mask "
                                    f"(need {cfg.min_views})")  # fmt: skip
        keep = np.nonzero(ok)[0]
        res.images, res.K, res.T_cam_from_obj = res.images[keep], res.K[keep], res.T_cam_from_obj[keep]
        res.masks, res.view_index = res.masks[keep], res.view_index[keep]
        if res.field_masks is not None:
            res.field_masks = res.field_masks[keep]
        if res.backgrounds is not None:
            res.backgrounds = res.backgrounds[keep]
        res.names = [res.names[i] for i in keep]
    return res


_NO_MASKS = ("run_capture needs object masks: give masks_dir (one mask per frame), or a trainer (train_nerf, e.g. "
             "opformer_mf.nerf.object_masks.capture_mask_trainer()) whose rendered object opacity gives them. "
             "poses_only=True stops after SfM and the object box.")


def run_capture(input: str | os.PathLike, out_dir: str | os.PathLike | None, scale_mm: float | None = None,
                object_size_mm: float | None = None, masks_dir: str | os.PathLike | None = None, obj_id: int = 1,
                config: CaptureConfig | None = None, train_nerf: NerfTrainer | None = None, poses_only: bool = False,
                keep_sfm: bool = False, overwrite: bool = False) -> CaptureResult:
    """A video file or an image folder -> posed views of the object in its own frame (see the module doc).

    ``out_dir=None`` writes nothing. Raises CaptureInputError (a ValueError) naming the problem for unusable input,
    FileExistsError for an existing ``out_dir`` without ``overwrite``, NotImplementedError when masks can come from
    nowhere: all before any slow work where possible, and never leaving a partial ``out_dir``.
    """
    cfg = config or CaptureConfig()
    t0 = time.perf_counter()
    src = Path(input)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such video file or image folder")
    if out_dir is not None and Path(out_dir).exists() and not overwrite:
        raise FileExistsError(f"{out_dir}: output directory exists (pass --overwrite to replace it)")
    if masks_dir is not None and not Path(masks_dir).is_dir():
        raise FileNotFoundError(f"{masks_dir}: mask folder not found")
    if masks_dir is None and train_nerf is None and not poses_only:
        raise NotImplementedError(_NO_MASKS)
    if keep_sfm and out_dir is None:
        raise ValueError("keep_sfm needs an out_dir")
    metric_scale(np.ones(3), scale_mm, object_size_mm)

    if out_dir is None:
        res = reconstruct(src, scale_mm, object_size_mm, cfg)
        if not poses_only:
            add_masks(res, masks_dir, train_nerf, None, cfg, obj_id)
            if res.units == "mm":
                res.posed_views(obj_id).validate()
    else:
        final = Path(out_dir)
        with atomic_dir(final, overwrite=overwrite) as tmp:
            res = reconstruct(src, scale_mm, object_size_mm, cfg, sfm_dir=tmp / "sfm" if keep_sfm else None,
                              log_path=tmp / "colmap.log")  # fmt: skip
            if not poses_only:
                add_masks(res, masks_dir, train_nerf, tmp / "nerf", cfg, obj_id)
            _write_contents(tmp, res, obj_id)
        res.out_dir = final
    log.info("%s (%.1f s)", res.summary(), time.perf_counter() - t0)
    return res


def write_capture(res: CaptureResult, out_dir: str | os.PathLike, obj_id: int = 1, overwrite: bool = False) -> Path:
    """Write a CaptureResult (see the module doc for the layout), atomically; returns ``out_dir``."""
    final = Path(out_dir)
    with atomic_dir(final, overwrite=overwrite) as tmp:
        _write_contents(tmp, res, obj_id)
    res.out_dir = final
    return final


def masks_overview(images: np.ndarray, masks: np.ndarray, n: int = 6, cols: int = 3) -> np.ndarray:
    """[h, w, 3] uint8: ``n`` evenly spread views, outside their mask dimmed and the mask's outline drawn."""
    import cv2

    idx = np.unique(np.linspace(0, len(images) - 1, min(n, len(images))).round().astype(int))
    tiles = []
    for i in idx:
        img = images[i].astype(np.float32)
        m = masks[i]
        out = np.where(m[..., None], img, 0.35 * img).astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, (0, 255, 0), 1)
        tiles.append(out)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[r : r + cols], axis=1) for r in range(0, len(tiles), cols)]
    return np.concatenate(rows, axis=0)


CAMERA_COLOUR = (40, 90, 230)  # RGB of the camera dots in cameras_overview
BOX_COLOUR = (0, 170, 0)


def cameras_overview(T_cam_from_obj: np.ndarray, box_size: np.ndarray, points: np.ndarray | None = None,
                     is_object: np.ndarray | None = None, size: int = 420) -> np.ndarray:
    """[size, 2 size, 3] uint8: the registered cameras around the object box, from the top (left: x right, y up) and
    from the side (right: x right, z up), in the object frame.

    T_cam_from_obj: [N, 4, 4]; box_size: [3] (the box is centred at 0, standing on the table z = -size_z / 2);
    points: [M, 3] sparse SfM points in the object frame (object points orange, the rest grey). Cameras are blue
    dots with a tick along their optical axis; the box is green, the table line brown.
    """
    import cv2

    T = np.asarray(T_cam_from_obj, np.float64)
    R, t = T[:, :3, :3], T[:, :3, 3]
    centres = -np.einsum("nji,nj->ni", R, t)  # [N, 3] = -R^T t
    axes = R[:, 2, :]  # [N, 3] optical axis (camera z) in the object frame
    half = np.asarray(box_size, np.float64) / 2
    extent = max(float(np.abs(centres).max()), float(half.max())) * 1.15
    scale = (size / 2) / extent
    tick = 0.08 * extent

    def px(a: np.ndarray, b: np.ndarray, x0: int) -> np.ndarray:  # plane coordinates -> pixel (up = +b)
        return np.stack([x0 + size / 2 + a * scale, size / 2 - b * scale], -1).round().astype(np.int32)

    img = np.full((size, 2 * size, 3), 255, np.uint8)
    cv2.line(img, (size, 0), (size, size - 1), (200, 200, 200), 1)
    for x0, (i, j) in ((0, (0, 1)), (size, (0, 2))):
        if points is not None and len(points):
            pts = np.asarray(points, np.float64)
            obj = np.zeros(len(pts), bool) if is_object is None else np.asarray(is_object, bool)
            for sel, colour in ((~obj, (170, 170, 170)), (obj, (255, 140, 0))):
                q = px(pts[sel, i], pts[sel, j], x0)
                ok = (q[:, 0] >= x0) & (q[:, 0] < x0 + size) & (q[:, 1] >= 0) & (q[:, 1] < size)
                img[q[ok, 1], q[ok, 0]] = colour
        if j == 2:  # side view: the table
            y = int(px(np.zeros(1), np.array([-half[2]]), x0)[0, 1])
            cv2.line(img, (x0, y), (x0 + size - 1, y), (150, 100, 50), 1)
        lo = px(np.array([-half[i]]), np.array([-half[j]]), x0)[0]
        hi = px(np.array([half[i]]), np.array([half[j]]), x0)[0]
        cv2.rectangle(img, (int(lo[0]), int(hi[1])), (int(hi[0]), int(lo[1])), BOX_COLOUR, 2)
        c = px(centres[:, i], centres[:, j], x0)
        e = px(centres[:, i] + tick * axes[:, i], centres[:, j] + tick * axes[:, j], x0)
        for a, b in zip(c, e):
            cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (90, 90, 90), 1, cv2.LINE_AA)
        for a in c:
            cv2.circle(img, (int(a[0]), int(a[1])), 3, CAMERA_COLOUR, -1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, f"top (x, y): {len(T)} cameras", (8, 18), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "side (x, z)", (size + 8, 18), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _write_contents(tmp: Path, res: CaptureResult, obj_id: int) -> None:
    views = None
    if res.masks is not None and res.units == "mm":
        views = res.posed_views(obj_id)
        views.validate()  # before anything is written: a bad result fails without output
    for i, img in enumerate(res.images):
        write_png(tmp / "images" / f"{i:06d}.png", img)
    if res.masks is not None:
        for i, m in enumerate(res.masks):
            write_png(tmp / "masks" / f"{i:06d}.png", m)
        write_png(tmp / "masks_overview.png", masks_overview(res.images, res.masks))
    T_obj_from_world = res.roi.T_obj_from_world
    pts_obj = (res.sfm.points @ T_obj_from_world[:3, :3].T + T_obj_from_world[:3, 3]) * res.scale
    is_obj = np.zeros(len(pts_obj), bool)
    is_obj[res.roi.object_points] = True
    np.savez_compressed(tmp / "sparse_points.npz", xyz=pts_obj.astype(np.float32), rgb=res.sfm.point_colors,
                        is_object=is_obj)  # fmt: skip
    write_png(tmp / "cameras_overview.png", cameras_overview(res.T_cam_from_obj, res.box_size, pts_obj, is_obj))
    if views is not None:
        try:
            from opformer_mf.readers import write_bop_onboarding
        except ImportError:  # the readers module is optional for capture
            write_bop_onboarding = None
        if write_bop_onboarding is not None:
            T_cw = res.sfm.T_cam_from_world[res.view_index].copy()
            T_cw[:, :3, 3] *= res.scale
            write_bop_onboarding(views, tmp / "onboarding", obj_id=obj_id, T_cam_from_world=T_cw)
    report = {
        "format": "opformer-mf capture v1",
        "source": res.frames.source,
        "units": res.units,
        "scale_mm_per_sfm_unit": res.scale if res.units == "mm" else None,
        "obj_id": obj_id,
        "mask_source": res.mask_source,
        "image_size": [int(res.images.shape[2]), int(res.images.shape[1])],
        "object_box": {"size": res.box_size.tolist(), "center": [0.0, 0.0, 0.0],
                       "frame": "origin at the box centre, z = table normal (up), x along the longer horizontal side",
                       "corners": box_corners(res.box_size).tolist()},  # fmt: skip
        "nerf_box": res.nerf_box.tolist() if res.nerf_box is not None else None,
        "T_obj_from_sfm_world": T_obj_from_world.tolist(),
        "views": [{"file": f"images/{i:06d}.png", "source": res.names[i], "K": res.K[i].tolist(),
                   "T_cam_from_obj": res.T_cam_from_obj[i].tolist()} for i in range(len(res.images))],  # fmt: skip
        "frames": {"input": res.frames.n_input, "selected": len(res.frames), "black_or_blank": res.frames.n_black,
                   "near_duplicates": res.frames.n_duplicates, "resize": res.frames.scale},  # fmt: skip
        "sfm": {"registered": res.sfm.n_registered, "input": res.sfm.n_input,
                "mean_reprojection_error_px": res.sfm.mean_reprojection_error, "points": len(res.sfm.points),
                "models": res.sfm.model_sizes, "camera_model": res.sfm.camera_model,
                "camera_params": res.sfm.camera_params, "seconds": res.sfm.seconds},  # fmt: skip
        "roi": {"convergence_point_sfm": res.roi.convergence_point.tolist(),
                "camera_distance_sfm": res.roi.camera_distance, "axis_residual": res.roi.axis_residual,
                "plane_normal_sfm": res.roi.plane_normal.tolist(), "plane_offset_sfm": res.roi.plane_offset,
                "plane_rms": res.roi.plane_rms, "plane_points": res.roi.n_plane_points,
                "object_points": int(len(res.roi.object_points))},  # fmt: skip
        "warnings": res.warnings,
    }
    (tmp / "capture.json").write_text(json.dumps(report, indent=2))
