"""``run_bop``: a BOP dataset -> onboarded objects -> per-image poses -> ``METHOD_DATASET-SPLIT.csv`` -> scores.

RUN_DIR layout::

    run.json                       the settings the results depend on (a resumed run must match them)
    objects/obj_XXXXXX/            templates/ (+ nerf/, quality.json for the model-free track), onboarding.json
    embeddings/                    template embeddings (per TemplateSet and weights), shared by the ranks
    journal/rank{R}.jsonl          one fsynced line per finished object, embedding and image (append-only)
    METHOD_DATASET-SPLIT.csv       written from the journals at the end, atomically
    scores_bop19.json | scores_bop24.json, summary.json, time_table.txt, overlays.png

Started again with the same settings after a kill at any point, a run redoes nothing that the journals or the object
markers say is finished and ends with the CSV an uninterrupted run writes (the ``time`` column aside).
"""

from __future__ import annotations

import logging
import time
from typing import Any

from opformer_mf.files import atomic_write_bytes, atomic_write_json

from .config import BopRunConfig
from opformer_mf.distributed import Ranks, init_ranks, rank_device
from .estimation import add_all_templates, build_run_estimator, run_estimation
from .journal import Journal, latest_records, object_key
from .onboarding import load_complete, onboard_objects, onboarding_todo
from .plan import RunPlan, check_run_dir, make_plan
from .report import (
    format_time_table,
    image_scores,
    onboarding_seconds,
    overlay_grid,
    score_csv,
    time_table,
    write_csv,
)

__all__ = ["run_bop"]

log = logging.getLogger(__name__)


def run_bop(config: BopRunConfig) -> dict[str, Any]:
    """Run (or resume) a BOP submission; returns the summary (rank 0; other ranks get ``{"rank": R}``).

    Raises BopRunError for a bad dataset / detections file / object id / run folder before any work is done.
    """
    cfg = config
    t_start = time.perf_counter()
    rank_device(cfg.device)  # a bad --device is refused before any work
    plan = make_plan(cfg)
    check_run_dir(cfg, plan, write=False)
    ranks = init_ranks(cfg.device, cfg.dist_timeout_s)
    try:
        if ranks.is_main:
            cfg.out.mkdir(parents=True, exist_ok=True)
            check_run_dir(cfg, plan, write=True)
        ranks.barrier()
        device = rank_device(cfg.device, ranks.local_rank, ranks.world)
        with Journal(cfg.out / "journal", ranks.rank) as journal:
            stages = _work(cfg, plan, ranks, journal, device)
        ranks.barrier()
        if not ranks.is_main:
            return {"rank": ranks.rank}
        return _finish(cfg, plan, stages, t_start)
    finally:
        ranks.close()


def _work(cfg: BopRunConfig, plan: RunPlan, ranks: Ranks, journal: Journal, device: str) -> dict[str, Any]:
    done = latest_records(journal.path.parent)
    sets, todo = onboarding_todo(cfg, plan, done)
    ranks.barrier()  # every rank has listed the work before any rank changes it
    t0 = time.perf_counter()
    onboard_objects(cfg, plan, ranks, journal, todo, device)
    ranks.barrier()
    t1 = time.perf_counter()
    for o in plan.obj_ids:
        if o not in sets and (ts := load_complete(cfg, o)) is not None:
            sets[o] = ts
    est, meta = build_run_estimator(cfg, device)
    add_all_templates(est, sets, ranks, journal)
    t2 = time.perf_counter()
    n = run_estimation(est, plan, cfg, ranks, journal, done, sets)
    t3 = time.perf_counter()
    return {"sets": sets, "weights": meta["weights"], "device": device, "world": ranks.world,
            "images_this_session": n,
            "wall": {"onboarding (this session)": t1 - t0, "templates + estimator (this session)": t2 - t1,
                     "estimation (this session, rank 0)": t3 - t2}}  # fmt: skip


def _counts(plan: RunPlan, records: dict[str, dict], sets: dict) -> dict[str, Any]:
    obj_failed = {str(o): records.get(object_key(o), {}).get("reason", "not onboarded")
                  for o in plan.obj_ids if o not in sets}  # fmt: skip
    img_failed, no_pose, n_ok, pose_failures = {}, 0, 0, {}
    for s, i in plan.images:
        rec = records.get(f"image:{s}:{i}")
        if rec is None:
            img_failed[f"{s}/{i}"] = "not estimated"
        elif rec.get("status") != "ok":
            img_failed[f"{s}/{i}"] = rec.get("reason", "?")
        else:
            n_ok += 1
            no_pose += not rec["rows"]
            for k, v in rec.get("pose_failures", {}).items():
                pose_failures[k] = pose_failures.get(k, 0) + v
    return {"objects": len(plan.obj_ids), "objects_ok": len(plan.obj_ids) - len(obj_failed),
            "objects_failed": obj_failed, "images": len(plan.images), "images_ok": n_ok,
            "images_failed": img_failed, "images_without_pose": no_pose,
            "detection_failures": pose_failures}  # fmt: skip


def _finish(cfg: BopRunConfig, plan: RunPlan, stages: dict[str, Any], t_start: float) -> dict[str, Any]:
    records = latest_records(cfg.out / "journal")
    t0 = time.perf_counter()
    n_rows = write_csv(plan, records)
    scores, score_error = None, None
    try:
        scores = score_csv(plan, cfg)
    except (OSError, ValueError, RuntimeError) as e:  # the CSV stands; a scoring problem is reported, not fatal
        score_error = f"{type(e).__name__}: {e}"
        log.warning("scoring failed: %s", score_error)
    t1 = time.perf_counter()
    sets = stages["sets"]
    try:
        per_image = image_scores(plan, cfg, records)
        png = overlay_grid(plan, cfg, records, sets, per_image)
    except (OSError, ValueError, RuntimeError) as e:  # the CSV and scores stand; the picture is reported, not fatal
        log.warning("overlay grid failed: %s: %s", type(e).__name__, e)
        per_image, png = {}, None
    t2 = time.perf_counter()
    wall = dict(stages["wall"], **{"CSV + scoring": t1 - t0, "overlays": t2 - t1,
                                   "whole run (this session)": t2 - t_start})  # fmt: skip
    table = time_table(plan, cfg, records, wall)
    summary: dict[str, Any] = {
        "csv": str(plan.csv_path), "rows": n_rows, "dataset": str(plan.ds.root), "dataset_name": plan.dataset_name,
        "split": cfg.split, "task": cfg.task, "onboarding": cfg.onboarding, "method": cfg.method,
        "detections": str(plan.detections_path), "weights": stages["weights"], "device": stages["device"],
        "ranks": stages["world"], "images_this_session": stages["images_this_session"],
        **_counts(plan, records, sets), "scores": _score_summary(scores), "score_error": score_error,
        "scores_file": None if scores is None else str(cfg.out / f"scores_{scores['task']}.json"),
        "overlays": png, "times": table,
        "onboarding_s_per_object": {str(o): v for o, v in onboarding_seconds(plan, cfg).items()},
    }  # fmt: skip
    atomic_write_json(cfg.out / "summary.json", summary)
    atomic_write_bytes(cfg.out / "time_table.txt", (format_time_table(table) + "\n").encode())
    return summary


def _score_summary(res: dict | None) -> dict | None:
    if res is None:
        return None
    keys = ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
            "bop19_average_recall_mspd", "bop19_average_recall_mssd_mspd", "bop24_mAP", "bop24_mAP_mssd",
            "bop24_mAP_mspd", "n_targets", "n_gt_visible", "n_estimates_evaluated")  # fmt: skip
    return {k: res[k] for k in keys if k in res}
