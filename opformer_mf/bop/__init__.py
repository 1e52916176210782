"""BOP benchmark support: dataset reading/writing, result files and the BOP19 / BOP24 metrics.

Conventions follow the BOP toolkit (thodan/bop_toolkit: docs/bop_datasets_format.md and its scripts).

    from opformer_mf.bop import evaluate, format_table
    res = evaluate("/data/bop/hopev2", "test", "opf_hopev2-test.csv", task="bop24")
    print(format_table(res))
"""

from opformer_mf.files import BopFormatError

from .dataset import (
    BopDataset, CameraInfo, ContinuousSymmetry, GTInfo, GTPose, ImageRecord, ModelInfo, ObjectModel, Scene, TargetBop19,
    TargetBop24, load_model, load_models_info, load_scene_camera, load_scene_gt, load_scene_gt_info, load_targets_bop19,
    load_targets_bop24,
)
from .errors import (
    DepthRenderer, PreparedModel, mspd, mspd_batch, mssd, mssd_batch, prepare_model, vsd, vsd_from_depths,
)
from .evaluate import EvalOptions, evaluate, format_table
from .results import (
    Detection, PoseEstimates, make_detection, parse_result_filename, read_detections_json, read_pose_csv,
    result_filename, rle_decode, rle_encode, write_detections_json, write_pose_csv,
)
from .symmetry import symmetry_transformations

__all__ = [
    "BopDataset", "BopFormatError", "CameraInfo", "ContinuousSymmetry", "DepthRenderer", "Detection", "EvalOptions",
    "GTInfo", "GTPose", "ImageRecord", "ModelInfo", "ObjectModel", "PoseEstimates", "PreparedModel", "Scene",
    "TargetBop19", "TargetBop24", "evaluate", "format_table", "load_model", "load_models_info", "load_scene_camera",
    "load_scene_gt", "load_scene_gt_info", "load_targets_bop19", "load_targets_bop24", "make_detection", "mspd",
    "mspd_batch", "mssd", "mssd_batch", "parse_result_filename", "prepare_model", "read_detections_json",
    "read_pose_csv", "result_filename", "rle_decode", "rle_encode", "symmetry_transformations", "vsd",
    "vsd_from_depths", "write_detections_json", "write_pose_csv"
]
