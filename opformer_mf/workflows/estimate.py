"""``opformer-mf estimate``: templates + an image + its K + detections -> poses.json and an overlay PNG."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from opformer_mf.files import atomic_write_json, read_image, read_json, write_png
from opformer_mf.estimator.build import build_estimator
from opformer_mf.estimator.embedding_cache import EmbeddingCache, default_cache_dir
from opformer_mf.geometry import check_K, make_K
from opformer_mf.templates.template_set import TemplateSet

__all__ = ["parse_K", "load_detections", "estimate_image"]

log = logging.getLogger(__name__)


def parse_K(spec: str) -> np.ndarray:
    """``fx,fy,cx,cy`` or a JSON file holding ``cam_K`` (9 numbers, BOP) / ``K`` (3x3) / fx, fy, cx, cy."""
    p = Path(spec)
    if p.suffix == ".json" or p.is_file():
        d = read_json(p)
        if "cam_K" in d:
            K = np.asarray(d["cam_K"], dtype=np.float64).reshape(3, 3)
        elif "K" in d:
            K = np.asarray(d["K"], dtype=np.float64).reshape(3, 3)
        elif all(k in d for k in ("fx", "fy", "cx", "cy")):
            K = make_K(d["fx"], d["fy"], d["cx"], d["cy"])
        else:
            raise ValueError(f"{p}: no cam_K, K or fx/fy/cx/cy in the camera file")
        return check_K(K, str(p))
    try:
        fx, fy, cx, cy = (float(v) for v in spec.split(","))
    except ValueError:
        raise ValueError(f"--K {spec!r}: expected fx,fy,cx,cy or a JSON camera file") from None
    return check_K(make_K(fx, fy, cx, cy), "--K")


def load_detections(path: Path, scene_id: int | None = None, im_id: int | None = None,
                    min_score: float = 0.0) -> list[dict]:
    """A BOP default-detections JSON (filtered to one image when ids are given) or a list of {obj_id, bbox[, score]}."""
    raw = read_json(path)
    if not isinstance(raw, list):
        raise ValueError(f"{path}: detections must be a JSON list")
    if raw and "category_id" in raw[0]:
        from opformer_mf.bop.results import read_detections_json

        out = []
        for d in read_detections_json(path):
            if (scene_id is not None and d.scene_id != scene_id) or (im_id is not None and d.im_id != im_id):
                continue
            if d.score < min_score:
                continue
            out.append({"obj_id": d.obj_id, "bbox": list(d.bbox), "score": d.score,
                        "mask": d.mask() if d.segmentation is not None else None})  # fmt: skip
        return out
    out = []
    for i, d in enumerate(raw):
        if not isinstance(d, dict) or "obj_id" not in d or "bbox" not in d:
            raise ValueError(f"{path}: entry {i} needs obj_id and bbox [x, y, w, h]")
        out.append({"obj_id": int(d["obj_id"]), "bbox": [float(v) for v in d["bbox"]], "score": float(d.get("score", 1))})
    return out


def estimate_image(template_dirs: list[Path], image_path: Path, K: np.ndarray, detections: list[dict], out: Path,
                   weights: Path | None = None, random_init: bool = False, device: str = "auto",
                   cache_dir: Path | None = None) -> dict:
    """Run the estimator on one image; writes ``out`` (poses JSON) and ``out``'s stem + ``_overlay.png``."""
    from opformer_mf.estimator.overlay import draw_pose_overlay

    image = read_image(image_path)
    est, meta = build_estimator(weights, random_init=random_init, device=device,
                                cache=EmbeddingCache(cache_dir or default_cache_dir()))
    sets = {}
    for d in template_dirs:
        ts = TemplateSet.load(d)
        est.add_templates(ts)
        sets[ts.obj_id] = ts
    unknown = sorted({int(d["obj_id"]) for d in detections} - set(sets))
    if unknown:
        log.warning("no templates for objects %s: their detections are reported as failures", unknown)
    t0 = time.perf_counter()
    poses = est.estimate(image, K, detections)
    seconds = time.perf_counter() - t0
    records = []
    for p in poses:
        rec = {"obj_id": p.obj_id, "success": p.success, "score": p.score, "inliers": p.inliers}
        if p.success:
            rec.update({"R": p.R.tolist(), "t": p.t.tolist()})
        else:
            rec["reason"] = p.reason
        records.append(rec)
    result = {"image": str(image_path), "K": K.tolist(), "weights": meta["weights"],
              "seconds": seconds, "timings": est.last_timings, "poses": records}  # fmt: skip
    atomic_write_json(out, result)
    overlay = draw_pose_overlay(image, K, [p for p in poses if p.success], sets)
    write_png(out.with_name(out.stem + "_overlay.png"), overlay)
    return result
