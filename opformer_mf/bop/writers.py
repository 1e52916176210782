"""Writing BOP dataset files (used by tests, the benchmark and the synthetic test-set generator).

Every writer is atomic (temp file + rename) and produces exactly what `opformer_mf.bop.dataset` reads back.
Inputs may be the dataclasses from `dataset.py` or plain dicts already in BOP JSON layout.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from opformer_mf.files import atomic_write_bytes, atomic_write_json, write_png, write_png16

from .dataset import CameraInfo, ContinuousSymmetry, GTInfo, GTPose, ModelInfo, TargetBop19, TargetBop24


def _json(x: Any) -> Any:
    return x.to_json() if hasattr(x, "to_json") else x


def write_scene_camera(path: str | Path, cameras: Mapping[int, CameraInfo | dict]) -> None:
    atomic_write_json(Path(path), {str(int(k)): _json(v) for k, v in cameras.items()}, lines=True)


def write_scene_gt(path: str | Path, scene_gt: Mapping[int, Sequence[GTPose | dict]]) -> None:
    atomic_write_json(Path(path), {str(int(k)): [_json(g) for g in v] for k, v in scene_gt.items()}, lines=True)


def write_scene_gt_info(path: str | Path, scene_gt_info: Mapping[int, Sequence[GTInfo | dict]]) -> None:
    atomic_write_json(Path(path), {str(int(k)): [_json(g) for g in v] for k, v in scene_gt_info.items()}, lines=True)


def write_models_info(path: str | Path, models_info: Mapping[int, ModelInfo | dict]) -> None:
    atomic_write_json(Path(path), {str(int(k)): _json(v) for k, v in models_info.items()}, lines=True)


def write_targets_bop19(path: str | Path, targets: Iterable[TargetBop19 | dict]) -> None:
    rows = []
    for t in targets:
        d = t if isinstance(t, dict) else {"scene_id": t.scene_id, "im_id": t.im_id, "obj_id": t.obj_id,
                                           "inst_count": t.inst_count}
        rows.append({k: int(d[k]) for k in ("im_id", "inst_count", "obj_id", "scene_id")})
    atomic_write_json(Path(path), rows, lines=True)


def write_targets_bop24(path: str | Path, targets: Iterable[TargetBop24 | dict]) -> None:
    rows = []
    for t in targets:
        d = t if isinstance(t, dict) else {"scene_id": t.scene_id, "im_id": t.im_id}
        rows.append({"im_id": int(d["im_id"]), "scene_id": int(d["scene_id"])})
    atomic_write_json(Path(path), rows, lines=True)


def targets_from_gt(scene_id: int, scene_gt: Mapping[int, Sequence[GTPose]],
                    scene_gt_info: Mapping[int, Sequence[GTInfo]], visib_gt_min: float = 0.1,
                    im_ids: Iterable[int] | None = None) -> tuple[list[TargetBop19], list[TargetBop24]]:
    """Targets as the toolkit's scripts/create_test_targets.py builds them (bop19: objects with an instance of
    visib_fract >= visib_gt_min, inst_count = number of such instances; bop24: every image)."""
    t19: list[TargetBop19] = []
    t24: list[TargetBop24] = []
    for im_id in (sorted(scene_gt) if im_ids is None else im_ids):
        counts: dict[int, int] = {}
        for gt, info in zip(scene_gt[im_id], scene_gt_info[im_id]):
            if info.visib_fract < visib_gt_min:
                continue
            counts[gt.obj_id] = counts.get(gt.obj_id, 0) + 1
        t19 += [TargetBop19(int(scene_id), int(im_id), o, c) for o, c in counts.items()]
        t24.append(TargetBop24(int(scene_id), int(im_id)))
    return t19, t24


def write_depth_png(path: str | Path, depth_mm: np.ndarray, depth_scale: float = 1.0) -> None:
    """uint16 PNG with raw = round(depth_mm / depth_scale) (reader: mm = raw * depth_scale)."""
    raw = np.round(np.asarray(depth_mm, np.float64) / depth_scale)
    if raw.size and (raw.min() < 0 or raw.max() > 65535):
        raise ValueError(f"{path}: depth / depth_scale out of the uint16 range; use a larger depth_scale")
    write_png16(Path(path), raw.astype(np.uint16))


def write_mask_png(path: str | Path, mask: np.ndarray) -> None:
    write_png(Path(path), np.asarray(mask, bool))


def write_rgb_png(path: str | Path, rgb: np.ndarray) -> None:
    write_png(Path(path), np.asarray(rgb, np.uint8))


def write_model_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray | None = None) -> None:
    """ASCII PLY (mm) with the vertices in the given order."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.zeros((0, 3), np.int64) if faces is None else np.asarray(faces, np.int64).reshape(-1, 3)
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y",
             "property float z"]
    if len(f):
        lines += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    lines += [f"{a:.6f} {b:.6f} {c:.6f}" for a, b, c in v]
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode("ascii"))


def compute_model_info(obj_id: int, vertices: np.ndarray, symmetries_discrete: Sequence[np.ndarray] = (),
                       symmetries_continuous: Sequence[ContinuousSymmetry] = ()) -> ModelInfo:
    """models_info entry like the toolkit's calc_model_info.py: bbox from the vertices, exact diameter."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    mins, maxs = v.min(0), v.max(0)
    return ModelInfo(int(obj_id), points_diameter(v), mins, maxs - mins,
                     np.asarray(list(symmetries_discrete), np.float64).reshape(-1, 4, 4), list(symmetries_continuous))


def points_diameter(points: np.ndarray) -> float:
    """Max pairwise distance (exact: the farthest pair lies on the convex hull)."""
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    try:
        p = p[ConvexHull(p).vertices]
    except Exception:  # flat or degenerate sets: qhull refuses them, use all points
        pass
    if len(p) > 6000:
        best = 0.0
        for i in range(0, len(p), 2000):
            d = np.sqrt(((p[i:i + 2000, None, :] - p[None, :, :]) ** 2).sum(-1)).max()
            best = max(best, float(d))
        return best
    return float(pdist(p).max())
