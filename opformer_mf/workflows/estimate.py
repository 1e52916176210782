"""``opformer-mf estimate``: templates + an image + its K + detections -> poses.json and an overlay PNG.

``run_estimate`` checks every input (device, templates, image, K, the box and its object, the output path) before
the model is built, so a bad argument costs nothing and writes nothing.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opformer_mf.estimator.refine import RefineConfig
from opformer_mf.files import DataError, atomic_write_json, read_image, read_json, write_png
from opformer_mf.bop.results import Detection, read_detections_json
from opformer_mf.estimator.build import build_estimator
from opformer_mf.estimator.embedding_cache import EmbeddingCache, default_cache_dir
from opformer_mf.estimator.pipeline import EstimatorConfig
from opformer_mf.geometry import check_K, make_K
from opformer_mf.templates.renderer import RendererError
from opformer_mf.templates.template_set import TemplateSet, read_metadata

__all__ = ["RefineRequest", "parse_K", "parse_bbox", "check_box_in_image", "load_detections", "estimate_image",
           "run_estimate"]

log = logging.getLogger(__name__)


def _scene_camera_entry(d: dict, p: Path, im_id: int | None) -> dict:
    """The entry of image ``im_id`` in a BOP scene_camera.json ({"im_id": {"cam_K": ...}}); the only one if one."""
    if im_id is None:
        if len(d) != 1:
            raise ValueError(f"{p}: a BOP scene_camera.json of {len(d)} images: pass --im-id to choose one")
        return next(iter(d.values()))
    if str(im_id) not in d:
        ids = sorted(int(k) for k in d)
        raise ValueError(f"{p}: no image {im_id} in this scene_camera.json (it holds images {ids[0]} .. {ids[-1]})")
    return d[str(im_id)]


def parse_K(spec: str, im_id: int | None = None) -> np.ndarray:
    """``fx,fy,cx,cy`` or a JSON file holding ``cam_K`` (9 numbers, BOP) / ``K`` (3x3) / fx, fy, cx, cy, or a BOP
    ``scene_camera.json`` (one entry per image id: ``im_id`` chooses one)."""
    p = Path(spec)
    if p.suffix == ".json" or p.is_file():
        d = read_json(p)
        if not isinstance(d, dict):
            raise ValueError(f"{p}: a camera file must hold a JSON object")
        if d and all(k.isdigit() and isinstance(v, dict) for k, v in d.items()):
            d = _scene_camera_entry(d, p, im_id)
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


def parse_bbox(spec: str) -> list[float]:
    """``x,y,w,h`` (pixels) -> 4 floats; refuses another count, non-numbers and a box of no positive size."""
    try:
        box = [float(v) for v in spec.split(",")]
    except ValueError:
        box = []
    if len(box) != 4 or not np.isfinite(box).all():
        raise ValueError(f"--bbox {spec!r}: expected four numbers x,y,w,h")
    if box[2] <= 0 or box[3] <= 0:
        raise ValueError(f"--bbox {spec!r}: width and height must be positive (the box is x,y,w,h)")
    return box


def check_box_in_image(box, width: int, height: int, what: str = "--bbox") -> None:
    """Refuse a box [x, y, w, h] that lies wholly outside a ``width`` x ``height`` image."""
    x, y, w, h = (float(v) for v in box)
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        raise ValueError(f"{what} {x:g},{y:g},{w:g},{h:g}: lies wholly outside the {width}x{height} image")


def load_detections(path: Path, scene_id: int | None = None, im_id: int | None = None) -> list[Detection]:
    """A BOP default-detections JSON (filtered to one image when ids are given) or a list of {obj_id, bbox[, score]}."""
    raw = read_json(path)
    if not isinstance(raw, list):
        raise ValueError(f"{path}: detections must be a JSON list")
    if raw and "category_id" in raw[0]:
        out = []
        for d in read_detections_json(path):
            if (scene_id is None or d.scene_id == scene_id) and (im_id is None or d.im_id == im_id):
                out.append(d)
        return out
    out = []
    for i, d in enumerate(raw):
        if not isinstance(d, dict) or "obj_id" not in d or "bbox" not in d:
            raise ValueError(f"{path}: entry {i} needs obj_id and bbox [x, y, w, h]")
        out.append(Detection(int(d["obj_id"]), [float(v) for v in d["bbox"]], float(d.get("score", 1))))
    return out


@dataclass(frozen=True)
class RefineRequest:
    """What ``estimate`` refines with: the mode and iterations (RefineConfig), an optional depth image and an
    optional object file (default: the object each TemplateSet records)."""

    config: RefineConfig = field(default_factory=lambda: RefineConfig(mode="none"))
    depth: Path | None = None  # 16-bit depth PNG of the test image
    depth_scale: float | None = None  # mm per depth unit
    object_file: Path | None = None  # a NeRF (nerf.pt) or a mesh


def _refine(image: np.ndarray, K: np.ndarray, detections: list[dict], poses: list, sets: dict, est,
            req: RefineRequest, device: str):
    """(poses, RefineResult or None, summary dict); refinement errors keep the coarse poses and are reported."""
    from opformer_mf.estimator.refine import load_depth, refine
    from opformer_mf.templates.renderable import renderables_for

    depth = None if req.depth is None else load_depth(req.depth, req.depth_scale, image.shape[:2])
    objs = renderables_for(sets, req.object_file, device=device)
    cfg = dataclasses.replace(req.config, crop_size=est.config.crop_size)
    res = refine(image, K, detections, poses, objs, depth=depth, config=cfg, provider=est.provider)
    return res.apply(poses), res, res.summary()


def estimate_image(template_dirs: list[Path], image_path: Path, K: np.ndarray, detections: list[dict], out: Path,
                   weights: Path | None = None, random_init: bool = False, device: str = "auto",
                   cache_dir: Path | None = None, refinement: RefineRequest | None = None,
                   matcher: str = "both") -> dict:
    """Run the estimator (and the refinement asked for) on one image; writes ``out`` (poses JSON), ``out``'s stem
    + ``_overlay.png`` and, when refined, + ``_refine_overlay.png``. A refinement input that cannot be used (depth
    of another size, NaN depth, an object file that is no NeRF or mesh) raises after the coarse poses are written."""
    from opformer_mf.estimator.overlay import draw_pose_overlay, draw_refinement_overlay

    t_start = time.perf_counter()
    image = read_image(image_path)
    est, meta = build_estimator(weights, random_init=random_init, device=device,
                                config=EstimatorConfig(matcher=matcher),
                                cache=EmbeddingCache(cache_dir or default_cache_dir()))
    sets = {}
    for d in template_dirs:
        ts = TemplateSet.load(d)
        est.add_templates(ts)
        sets[ts.obj_id] = ts
    detections = [Detection.coerce(d) for d in detections]
    unknown = sorted({d.obj_id for d in detections} - set(sets))
    if unknown:
        log.warning("no templates for objects %s: their detections are reported as failures", unknown)
    t0 = time.perf_counter()
    poses = est.estimate(image, K, detections)
    seconds = time.perf_counter() - t0
    req = refinement or RefineRequest()
    res, refine_info, error = None, {"mode": "none", "requested": req.config.mode}, None
    if req.config.mode != "none":
        try:
            poses, res, refine_info = _refine(image, K, detections, poses, sets, est, req, device)
            refine_info["requested"] = req.config.mode
        except (DataError, RendererError) as e:  # bad depth, object file or mesh; no GL: the coarse poses are kept
            error = e
            refine_info["error"] = str(e)
    seconds_total = time.perf_counter() - t_start  # with loading the model and embedding the templates
    records = []
    for i, p in enumerate(poses):
        rec = {"obj_id": p.obj_id, "success": p.success, "score": p.score, "inliers": p.inliers}
        if p.success:
            rec.update({"R": p.R.tolist(), "t": p.t.tolist(), "matcher": p.matcher})
        else:
            rec["reason"] = p.reason
        if res is not None:
            rec["refine"] = res.instances[i].record()
        records.append(rec)
    result = {"image": str(image_path), "K": K.tolist(), "weights": meta["weights"], "matcher": matcher,
              "seconds": seconds, "seconds_total": seconds_total, "timings": est.last_timings,
              "refine": refine_info, "poses": records}  # fmt: skip
    atomic_write_json(out, result)
    overlay = draw_pose_overlay(image, K, [p for p in poses if p.success], sets)
    write_png(out.with_name(out.stem + "_overlay.png"), overlay)
    if res is not None:
        write_png(out.with_name(out.stem + "_refine_overlay.png"), draw_refinement_overlay(image, K, res, sets))
    if error is not None:
        raise error
    return result


def run_estimate(template_dirs: list[Path], image_path: Path, K: str, out: Path, bbox: str | None = None,
                 obj_id: int | None = None, detections: Path | None = None, scene_id: int | None = None,
                 im_id: int | None = None, weights: Path | None = None, random_init: bool = False,
                 device: str = "auto", cache_dir: Path | None = None, refinement: RefineRequest | None = None,
                 matcher: str = "both") -> dict:
    """``opformer-mf estimate``: every input checked first (see the module doc), then :func:`estimate_image`.

    ``K``: the --K string (fx,fy,cx,cy or a camera JSON / BOP scene_camera.json with ``im_id``). Either ``bbox``
    (x,y,w,h, of ``obj_id``: default the only template set's object) or a ``detections`` file. ``cache_dir``: where
    template embeddings are kept (default ``default_cache_dir()``).
    """
    from opformer_mf.devices import resolve_device

    resolve_device(device)
    out = Path(out)
    if out.is_dir():
        raise IsADirectoryError(f"--out {out}: is a folder; give the poses JSON file to write")
    objs = {}
    for d in template_dirs:
        o = read_metadata(d)["obj_id"]
        if o in objs:
            raise ValueError(f"--templates {d}: object {o} again (also {objs[o]})")
        objs[o] = d
    image = read_image(image_path)
    K_ = parse_K(K, im_id)
    if (bbox is None) == (detections is None):
        raise ValueError("give one of --bbox or --detections")
    if bbox is not None:
        box = parse_bbox(bbox)
        check_box_in_image(box, image.shape[1], image.shape[0])
        if obj_id is None:
            if len(objs) != 1:
                raise ValueError("--bbox with several template sets needs --obj-id")
            obj_id = next(iter(objs))
        if obj_id not in objs:
            raise ValueError(f"--obj-id {obj_id}: no template set of this object (the templates hold "
                             f"{', '.join(str(o) for o in sorted(objs))})")  # fmt: skip
        dets = [{"obj_id": int(obj_id), "bbox": box, "score": 1.0}]
    else:
        dets = load_detections(detections, scene_id, im_id)
    if weights is not None and not random_init and not Path(weights).is_file():
        raise FileNotFoundError(f"--weights {weights}: model file not found")
    _check_refinement(refinement)
    return estimate_image(template_dirs, image_path, K_, dets, out, weights=weights, random_init=random_init,
                          device=device, cache_dir=cache_dir, refinement=refinement, matcher=matcher)  # fmt: skip


def _check_refinement(req: RefineRequest | None) -> None:
    """The flags' combinations, before any work (the files themselves are read when refining)."""
    if req is None:
        return
    if req.depth is not None and req.depth_scale is None:
        raise ValueError(f"--depth {req.depth}: give --depth-scale S (mm per depth unit; BOP: scene_camera's "
                         "depth_scale)")
    if req.depth is not None and not Path(req.depth).is_file():
        raise FileNotFoundError(f"--depth {req.depth}: file not found")
    if req.config.mode == "depth" and req.depth is None:
        raise ValueError("--refine depth needs --depth PNG and --depth-scale S")
    if req.object_file is not None and not Path(req.object_file).is_file():
        raise FileNotFoundError(f"--object {req.object_file}: file not found")
