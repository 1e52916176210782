"""Per-image estimation of a run: the task's detection rules, one PoseEstimator per rank, one journal line per image.

Rules (as the BOP challenges define the tasks):

* localization (BOP19): for every (image, object) target, the ``inst_count`` highest-scored detections of that object;
* detection (BOP24): every detection scoring at least ``det_score_threshold``, at most ``max_dets_per_image`` (100)
  per image, highest first.

A row's ``time`` is the image's estimation wall time (image decoding, masks, network, PnP) plus the detection time
that the detections file reports for the image, the same for all rows of the image as BOP requires.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from opformer_mf.bop.results import Detection
from opformer_mf.files import DataError
from opformer_mf.templates.template_set import TemplateSet

from .config import BopRunConfig
from opformer_mf.distributed import Ranks
from .journal import Journal, image_key, object_key
from .plan import ImageKey, RunPlan

__all__ = ["build_run_estimator", "select_detections", "estimate_image_record", "add_all_templates", "run_estimation"]

log = logging.getLogger(__name__)


def build_run_estimator(cfg: BopRunConfig, device: str):
    """The run's PoseEstimator (the place where estimator options of BopRunConfig are passed on)."""
    from opformer_mf.estimator.build import build_estimator
    from opformer_mf.estimator.embedding_cache import EmbeddingCache
    from opformer_mf.estimator.pipeline import EstimatorConfig

    # The run's own embedding cache: ranks read from it what the others embedded.
    return build_estimator(cfg.weights, random_init=cfg.random_init, device=device,
                           config=EstimatorConfig(matcher=cfg.matcher),
                           cache=EmbeddingCache(cfg.out / "embeddings"))  # fmt: skip


def select_detections(plan: RunPlan, cfg: BopRunConfig, key: ImageKey) -> list[Detection]:
    """The detections of one image that the task estimates, by decreasing score."""
    objs = set(plan.obj_ids)
    dets = [d for d in plan.detections.get(key, []) if d.obj_id in objs]
    if cfg.task == "localization":
        left = dict(plan.inst_counts.get(key, {}))
        out = []
        for d in dets:
            if left.get(d.obj_id, 0) > 0:
                out.append(d)
                left[d.obj_id] -= 1
        return out
    return [d for d in dets if d.score >= cfg.det_score_threshold][: cfg.max_dets_per_image]


def _row_score(cfg: BopRunConfig, det_score: float, pose_score: float) -> float:
    if cfg.score == "detection":
        return float(det_score)
    if cfg.score == "pose":
        return float(pose_score)
    return float(det_score) * float(pose_score)


def _refine(est, rec, image: np.ndarray, inputs: list[dict], poses: list, objects: dict, cfg: BopRunConfig):
    """The coarse poses refined as ``cfg.refine`` asks (depth from the test image when the mode wants it)."""
    from opformer_mf.estimator.refine import RefineConfig, refine

    depth = rec.load_depth() if cfg.refine in ("depth", "auto") and rec.depth_path is not None else None
    res = refine(image, rec.camera.K, inputs, poses, objects, depth=depth,
                 config=RefineConfig(mode=cfg.refine, iterations=cfg.refine_iters, crop_size=est.config.crop_size),
                 provider=est.provider)  # fmt: skip
    return res.apply(poses), res.summary()


def estimate_image_record(est, plan: RunPlan, cfg: BopRunConfig, key: ImageKey,
                          objects: dict | None = None) -> dict[str, Any]:
    """Estimate (and refine, with ``objects``: {obj_id: Renderable}) one image; the journal record (rows without
    time, timings, failure reasons of detections, the refinement's summary)."""
    scene_id, im_id = key
    dets = select_detections(plan, cfg, key)
    t0 = time.perf_counter()
    rec = plan.ds.scene(cfg.split, scene_id).image(im_id)
    image = rec.load_rgb()
    inputs = [d.with_mask() for d in dets]
    poses = est.estimate(image, rec.camera.K, inputs) if inputs else []
    refined = None
    if inputs and cfg.refine != "none":
        try:
            poses, refined = _refine(est, rec, image, inputs, poses, objects or {}, cfg)
        except (DataError, RuntimeError) as e:  # no depth, nothing renders, no GL: the image keeps its coarse poses
            log.warning("image %s: refinement skipped: %s", key, e)
            refined = {"mode": "none", "requested": cfg.refine, "error": str(e)}
    wall = time.perf_counter() - t0
    rows, reasons = [], {}
    for p in poses:
        if p.success:
            rows.append({"obj_id": int(p.obj_id), "score": _row_score(cfg, dets[p.det_index].score, p.score),
                         "R": p.R.reshape(9).tolist(), "t": p.t.reshape(3).tolist()})  # fmt: skip
        else:
            r = str(p.reason).split(":")[0]
            reasons[r] = reasons.get(r, 0) + 1
    det_s = plan.det_time(key)
    return {"kind": "image", "scene_id": scene_id, "im_id": im_id, "status": "ok", "n_dets": len(dets),
            "rows": rows, "est_s": wall, "det_s": det_s, "time": wall + det_s, "pose_failures": reasons,
            "timings": dict(est.last_timings) if inputs else {}, "refine": refined}  # fmt: skip


def add_all_templates(est, sets: dict[int, TemplateSet], ranks: Ranks, journal: Journal) -> None:
    """Register every object's templates. Each rank first embeds its share (written to the run's embedding cache
    and journaled with the time it took), then, after a barrier, reads the others' from the cache."""
    mine = ranks.shard(sorted(sets))
    for o in mine:
        t0 = time.perf_counter()
        est.add_templates(sets[o])
        journal.append(object_key(o, "embed"), {"kind": "embed", "obj_id": o, "seconds": time.perf_counter() - t0,
                                                 "templates": len(sets[o])})  # fmt: skip
    ranks.barrier()
    for o in sorted(set(sets) - set(mine)):
        est.add_templates(sets[o])


def run_estimation(est, plan: RunPlan, cfg: BopRunConfig, ranks: Ranks, journal: Journal,
                   done: dict[str, dict], sets: dict[int, TemplateSet] | None = None) -> int:
    """Estimate this rank's share of the images not journaled yet; returns how many it did. ``sets``: the objects'
    TemplateSets, whose recorded objects (NeRF or mesh) the refinement renders."""
    from tqdm.auto import tqdm

    objects = None
    if cfg.refine != "none":
        from opformer_mf.templates.renderable import renderables_for

        objects = renderables_for(sets or {}, device=str(est.device))

    todo = []
    for key in plan.images:
        rec = done.get(image_key(*key))
        if rec is None or (rec.get("status") == "failed" and cfg.retry_failed):
            todo.append(key)
    mine = ranks.shard(todo)
    for key in tqdm(mine, desc=f"bop run (rank {ranks.rank})" if ranks.world > 1 else "bop run", unit="img",
                    disable=not cfg.progress):  # fmt: skip
        try:
            rec = estimate_image_record(est, plan, cfg, key, objects)
        except Exception as e:  # one bad image must not stop the run: journaled, counted, no rows
            log.warning("image %s: estimation failed: %s: %s", key, type(e).__name__, e)
            rec = {"kind": "image", "scene_id": key[0], "im_id": key[1], "status": "failed",
                   "reason": f"{type(e).__name__}: {e}", "rows": []}  # fmt: skip
        journal.append(image_key(*key), rec)
        if cfg.on_item is not None:
            cfg.on_item("image", key)
    return len(mine)
