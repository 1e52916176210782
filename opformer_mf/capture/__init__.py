"""Phone capture: a video or image folder -> sharp, distinct frames -> pycolmap SfM -> the object found
automatically (where the cameras look, standing on the dominant plane) -> masks (the user's, or a radiance field's
object opacity) -> PosedViews in the object frame.

``run_capture`` (pipeline.py) chains it all; the pieces are usable alone: ``select_frames`` (frames.py),
``run_sfm`` (sfm.py, needs pycolmap), ``find_object`` (object_roi.py), ``umeyama`` (align.py).
"""

from opformer_mf.capture.align import Sim3, align_cameras, camera_errors, umeyama
from opformer_mf.capture.edge_masks import EdgeSnapConfig, snap_masks_to_edges
from opformer_mf.capture.frames import CaptureInputError, FrameSelection, FrameSelectionConfig, select_frames
from opformer_mf.capture.object_roi import ObjectROI, ObjectRoiError, RoiConfig, axes_convergence_point, find_object
from opformer_mf.capture.pipeline import (
    CaptureConfig,
    CaptureResult,
    add_masks,
    clean_mask,
    mask_box,
    masks_from_opacity,
    metric_scale,
    reconstruct,
    run_capture,
    write_capture,
)
from opformer_mf.capture.sfm import SfmConfig, SfmError, SfmResult, run_sfm

__all__ = [
    "CaptureConfig", "CaptureInputError", "CaptureResult", "EdgeSnapConfig", "FrameSelection", "FrameSelectionConfig",
    "ObjectROI", "ObjectRoiError", "RoiConfig", "SfmConfig", "SfmError", "SfmResult", "Sim3", "align_cameras",
    "axes_convergence_point", "camera_errors", "find_object", "masks_from_opacity", "metric_scale", "run_capture",
    "run_sfm", "select_frames", "umeyama", "reconstruct", "add_masks", "write_capture", "clean_mask", "mask_box",
    "snap_masks_to_edges",
]  # fmt: skip
