"""End-to-end BOP evaluation of a pose CSV: BOP19 average recall (6D localization) and BOP24 mAP (6D detection).

Reproduces scripts/eval_bop19_pose.py and scripts/eval_bop24_pose.py of the BOP toolkit (eval_calc_errors.py +
eval_calc_scores.py), in one process and without writing per-scene error files:

BOP19 (targets test_targets_bop19.json, visib_gt_min = -1):
  - only images and objects listed in the targets are evaluated; estimates for anything else are ignored;
  - per target (image, object) the top `inst_count` estimates by score are evaluated against every GT of the object;
  - valid GTs: the `inst_count` most visible GTs of each target object (others can be neither matched nor missed);
  - VSD (taus 0.05..0.5, thresholds 0.05..0.5), MSSD / diameter (0.05..0.5), MSPD x 640/width (5..50 px);
  - recall per threshold = matched valid GTs / valid GTs; AR per error = mean recall; AR = mean of the three.
BOP24 (targets test_targets_bop24.json, visib_gt_min = 0.1):
  - top 100 estimates per image (200 for xyzibd); every GT of the listed images is a possible match, estimates of
    objects without a GT in the image are ignored;
  - MSSD / diameter, MSPD (and MSSD in mm, 2..20 mm, the toolkit's "bop25_mAP_mm");
  - AP per (object, threshold) with GTs of visib_fract < 0.1 and the estimates matched to them ignored;
    mAP per error = mean over objects with GT of the mean over thresholds; bop24_mAP = mean(mAP_MSSD, mAP_MSPD).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .dataset import BopDataset, TARGETS_BOP19, TARGETS_BOP24
from .errors import (
    VSD_DELTA,
    VSD_DELTA_PER_DATASET,
    VSD_TAUS,
    DepthRenderer,
    PreparedModel,
    mspd_batch,
    mssd_batch,
    nonzero_box,
    overlapping_sphere_projections,
    prepare_model,
    vsd_from_depths,
)
from opformer_mf.files import BopFormatError, atomic_write_json, image_size
from .results import PoseEstimates, average_time_per_image, parse_result_filename, read_pose_csv
from .scoring import MatchInput, detection_scores, localization_scores, match_greedy, mean_ap
from .symmetry import MAX_SYM_DISC_STEP

log = logging.getLogger(__name__)

CORRECT_TH_VSD = np.arange(0.05, 0.51, 0.05)
CORRECT_TH_MSSD = np.arange(0.05, 0.51, 0.05)
CORRECT_TH_MSPD = np.arange(5, 51, 5).astype(np.float64)
CORRECT_TH_MSSD_MM = np.arange(2, 21, 2).astype(np.float64)
VISIB_GT_MIN_BOP24 = 0.1


@dataclass
class EvalOptions:
    split_type: str | None = None  # e.g. "primesense" for tless test_primesense
    targets_filename: str | None = None  # default test_targets_bop19.json / test_targets_bop24.json
    vsd_delta: float | None = None  # default: 15 mm, 5 mm for ITODD (from the dataset name in the file name)
    vsd_taus: np.ndarray = field(default_factory=lambda: VSD_TAUS.copy())
    max_sym_disc_step: float = MAX_SYM_DISC_STEP
    max_estimates_per_image: int | None = None  # BOP24 default: 100 (200 for xyzibd)
    im_width: int | None = None  # width for the MSPD normalisation; default: image header, else camera.json
    check_split: bool = True  # the split in the file name must equal `split`


# ---------------------------------------------------------------------------------------------------------------------
# Flattened problem
# ---------------------------------------------------------------------------------------------------------------------


@dataclass
class _Problem:
    images: list[tuple[int, int]] = field(default_factory=list)  # (scene_id, im_id)
    im_K: list[np.ndarray] = field(default_factory=list)
    im_width: list[int] = field(default_factory=list)
    gt_img: list[int] = field(default_factory=list)
    gt_group: list[int] = field(default_factory=list)
    gt_obj: list[int] = field(default_factory=list)
    gt_valid: list[bool] = field(default_factory=list)
    gt_visib: list[float] = field(default_factory=list)
    gt_R: list[np.ndarray] = field(default_factory=list)
    gt_t: list[np.ndarray] = field(default_factory=list)
    est_row: list[int] = field(default_factory=list)  # row in the PoseEstimates
    est_group: list[int] = field(default_factory=list)
    est_img: list[int] = field(default_factory=list)
    pair_est: list[int] = field(default_factory=list)
    pair_gt: list[int] = field(default_factory=list)


def _task(task: str) -> str:
    t = task.lower().replace("-", "").replace("_", "")
    if t in ("bop19", "localization", "6dloc", "loc"):
        return "bop19"
    if t in ("bop24", "detection", "6ddet", "det"):
        return "bop24"
    raise ValueError(f"unknown task {task!r}: use 'bop19' (6D localization) or 'bop24' (6D detection)")


def _scene_width(ds: BopDataset, scene, opts: EvalOptions) -> int:
    if opts.im_width is not None:
        return int(opts.im_width)
    for im_id in scene.im_ids:
        rec = scene.image(im_id)
        p = rec.rgb_path or rec.depth_path
        if p is not None:
            return image_size(p)[0]
    cam = ds.camera(opts.split_type)
    if cam is not None and "width" in cam:
        return int(cam["width"])
    raise FileNotFoundError(f"{scene.path}: no image to read the width from and no camera.json; pass im_width")


def _build(ds: BopDataset, split: str, task: str, est: PoseEstimates, targets: list, opts: EvalOptions) -> _Problem:
    infos = ds.models_info(eval=True)
    # Targets organised as the toolkit does: scenes and images in order of first appearance.
    org: dict[int, dict[int, dict[int, int]]] = {}
    for t in targets:
        ims = org.setdefault(t.scene_id, {}).setdefault(t.im_id, {})
        if task == "bop19":
            if t.obj_id not in infos:
                raise BopFormatError(f"targets file: object {t.obj_id} (scene {t.scene_id}, image {t.im_id}) is not in "
                                     f"{ds.models_dir(True) / 'models_info.json'}")
            ims[t.obj_id] = t.inst_count
    # Estimates per (scene, image, object), in load order.
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for k, key in enumerate(zip(est.scene_id.tolist(), est.im_id.tolist(), est.obj_id.tolist())):
        by_key.setdefault(key, []).append(k)
    known = set(infos)
    unknown = sorted(set(est.obj_id.tolist()) - known)
    if unknown:
        log.warning("Estimates for %d object id(s) not in models_info.json are ignored: %s", len(unknown), unknown[:20])

    P = _Problem()
    used: set[tuple[int, int, int]] = set()
    n_groups = 0
    for scene_id, ims in org.items():
        scene = ds.scene(split, scene_id, opts.split_type, require_gt=True)
        width = _scene_width(ds, scene, opts)
        for im_id, im_targets in ims.items():
            if im_id not in scene.gts or im_id not in scene.cameras:
                raise BopFormatError(f"{scene.path}: image {im_id} is listed in the targets file but has no entry in "
                                     "scene_gt.json / scene_camera.json")
            gts, ginfo = scene.gts[im_id], scene.gt_infos[im_id]  # type: ignore[index]
            for g in gts:
                if g.obj_id not in known:
                    raise BopFormatError(f"{scene.path / 'scene_gt.json'}: image {im_id} has object {g.obj_id}, which "
                                         "is not in models_eval/models_info.json")
            if task == "bop24":  # inout.get_im_targets(eval_mode="detection"): every GT object of the image
                im_targets = {}
                for g in gts:
                    im_targets[g.obj_id] = im_targets.get(g.obj_id, 0) + 1
            img = len(P.images)
            P.images.append((scene_id, im_id))
            P.im_K.append(scene.cameras[im_id].K)
            P.im_width.append(width)
            # GT validity (eval_calc_scores.py): localization with visib_gt_min < 0 -> the inst_count most visible.
            valid = [True] * len(gts)
            if task == "bop19":
                valid = [False] * len(gts)
                to_add = dict(im_targets)
                for gi in sorted(range(len(gts)), key=lambda i: ginfo[i].visib_fract, reverse=True):
                    o = gts[gi].obj_id
                    if to_add.get(o, 0) > 0:
                        valid[gi] = True
                        to_add[o] -= 1
            group_of_obj = {}
            for o in im_targets:
                group_of_obj[o] = n_groups
                n_groups += 1
            gt_base = len(P.gt_group)
            for gi, g in enumerate(gts):
                P.gt_img.append(img)
                P.gt_group.append(group_of_obj.get(g.obj_id, -1))
                P.gt_obj.append(g.obj_id)
                P.gt_valid.append(valid[gi])
                P.gt_visib.append(ginfo[gi].visib_fract)
                P.gt_R.append(g.R)
                P.gt_t.append(g.t)
            for o, inst_count in im_targets.items():
                rows = by_key.get((scene_id, im_id, o), [])
                used.add((scene_id, im_id, o))
                rows = sorted(rows, key=lambda r: est.score[r], reverse=True)
                if task == "bop19":
                    rows = rows[:inst_count]
                gt_ids = [gt_base + gi for gi, g in enumerate(gts) if g.obj_id == o and (task == "bop24" or valid[gi])]
                for r in rows:
                    e = len(P.est_row)
                    P.est_row.append(r)
                    P.est_group.append(group_of_obj[o])
                    P.est_img.append(img)
                    for gidx in gt_ids:
                        P.pair_est.append(e)
                        P.pair_gt.append(gidx)
    n_ignored = sum(len(v) for k, v in by_key.items() if k not in used)
    if n_ignored:
        log.info("%d estimates are not evaluated (image/object not among the %s targets).", n_ignored, task)
    return P


# ---------------------------------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------------------------------


def _prepared_models(ds: BopDataset, obj_ids: list[int], opts: EvalOptions) -> dict[int, PreparedModel]:
    infos = ds.models_info(eval=True)
    return {o: prepare_model(o, ds.model(o, eval=True).vertices, infos[o], opts.max_sym_disc_step) for o in obj_ids}


def _pose_errors(P: _Problem, est: PoseEstimates, models: dict[int, PreparedModel],
                 task: str) -> tuple[np.ndarray, np.ndarray]:
    """Raw MSSD (mm) and MSPD (px) per pair; values above the largest threshold only need to be above it."""
    pe, pg = np.asarray(P.pair_est, np.int64), np.asarray(P.pair_gt, np.int64)
    rows = np.asarray(P.est_row, np.int64)[pe]
    gt_obj = np.asarray(P.gt_obj, np.int64)[pg]
    R_e, t_e = est.R[rows], est.t[rows]
    R_g = np.asarray(P.gt_R).reshape(-1, 3, 3)[pg] if len(pg) else np.zeros((0, 3, 3))
    t_g = np.asarray(P.gt_t).reshape(-1, 3)[pg] if len(pg) else np.zeros((0, 3))
    K = np.asarray(P.im_K).reshape(-1, 3, 3)[np.asarray(P.est_img, np.int64)[pe]] if len(pe) else np.zeros((0, 3, 3))
    width = np.asarray(P.im_width, np.float64)[np.asarray(P.est_img, np.int64)[pe]] if len(pe) else np.zeros(0)
    e_mssd, e_mspd = np.zeros(len(pe)), np.zeros(len(pe))
    for o in np.unique(gt_obj):
        sel = np.flatnonzero(gt_obj == o)
        m = models[int(o)]
        cap_mm = CORRECT_TH_MSSD.max() * m.diameter
        if task == "bop24":
            cap_mm = max(cap_mm, CORRECT_TH_MSSD_MM.max())
        # error * 640 / width < th  <=>  error < th * width / 640 (a margin keeps float rounding out of it)
        cap_px = CORRECT_TH_MSPD.max() * width[sel] / 640.0 * (1 + 1e-9)
        e_mssd[sel] = mssd_batch(R_e[sel], t_e[sel], R_g[sel], t_g[sel], m, cap=cap_mm * (1 + 1e-9))
        e_mspd[sel] = mspd_batch(R_e[sel], t_e[sel], R_g[sel], t_g[sel], K[sel], m, cap=cap_px)
    return e_mssd, e_mspd


def _render_many(renderer: DepthRenderer, obj_id: int, K: np.ndarray, Rs: list, ts: list, w: int, h: int) -> list:
    many = getattr(renderer, "render_many", None)
    if many is not None and len(Rs) > 1:
        out = np.asarray(many(int(obj_id), K, np.stack(Rs), np.stack(ts), w, h), np.float32)
        return list(out)
    return [np.asarray(renderer(int(obj_id), K, R, t, w, h), np.float32) for R, t in zip(Rs, ts)]


def _vsd_errors(ds: BopDataset, split: str, P: _Problem, est: PoseEstimates, renderer: DepthRenderer, delta: float,
                taus: np.ndarray, opts: EvalOptions, timing: dict | None = None) -> np.ndarray:
    infos = ds.models_info(eval=True)
    pe, pg = np.asarray(P.pair_est, np.int64), np.asarray(P.pair_gt, np.int64)
    out = np.ones((len(pe), len(taus)))
    if len(pe) == 0:
        return out
    est_img = np.asarray(P.est_img, np.int64)
    rows = np.asarray(P.est_row, np.int64)
    gt_obj = np.asarray(P.gt_obj, np.int64)
    pair_img = est_img[pe]
    t_io = t_render = 0.0
    n_render = 0
    order = np.argsort(pair_img, kind="stable")
    cuts = np.r_[0, np.flatnonzero(np.diff(pair_img[order])) + 1, len(order)]
    for a, b in zip(cuts[:-1], cuts[1:]):
        idx = order[a:b]
        img = int(pair_img[idx[0]])
        scene_id, im_id = P.images[img]
        K = P.im_K[img]
        # Sphere-projection shortcut of eval_calc_errors.py: VSD = 1 without rendering.
        todo = []
        for p in idx:
            o = int(gt_obj[pg[p]])
            radius = 0.5 * infos[o].diameter
            if overlapping_sphere_projections(radius, est.t[rows[pe[p]]], P.gt_t[pg[p]]):
                todo.append(p)
        if not todo:
            continue
        rec = ds.scene(split, scene_id, opts.split_type).image(im_id)
        t0 = time.perf_counter()
        depth = rec.load_depth()
        t_io += time.perf_counter() - t0
        h, w = depth.shape
        cache: dict[tuple[str, int], tuple[np.ndarray, Any]] = {}
        need: dict[int, list[tuple[str, int]]] = {}
        for p in todo:
            o = int(gt_obj[pg[p]])
            for key in (("e", int(pe[p])), ("g", int(pg[p]))):
                if key not in cache and key not in need.setdefault(o, []):
                    need[o].append(key)
        for o, keys in need.items():
            Rs = [est.R[rows[i]] if kind == "e" else P.gt_R[i] for kind, i in keys]
            ts = [est.t[rows[i]] if kind == "e" else P.gt_t[i] for kind, i in keys]
            t0 = time.perf_counter()
            rendered = _render_many(renderer, o, K, Rs, ts, w, h)
            t_render += time.perf_counter() - t0
            n_render += len(rendered)
            for key, d in zip(keys, rendered):
                if d.shape != (h, w):
                    raise ValueError(f"depth_renderer returned shape {d.shape} for object {o}, expected {(h, w)}")
                cache[key] = (d, nonzero_box(d))
        for p in todo:
            o = int(gt_obj[pg[p]])
            de, be = cache[("e", int(pe[p]))]
            dg, bg = cache[("g", int(pg[p]))]
            out[p] = vsd_from_depths(depth, de, dg, K, delta, taus, infos[o].diameter, True, "step", be, bg)
    if timing is not None:
        timing.update(vsd_depth_io_s=t_io, vsd_render_s=t_render, vsd_renders=n_render)
    return out


def _bop19_scores(res: dict, m: MatchInput, n_mssd: np.ndarray, n_mspd: np.ndarray, obj_ids: list[int],
                  use_vsd: bool, vsd_inputs: tuple, name, opts: EvalOptions, timing: dict) -> dict[str, dict]:
    """BOP19 average recalls into ``res``; returns the per-object rows."""
    per_object: dict[str, dict[str, Any]] = {}
    recalls = {}
    for err_name, err, th in (("mssd", n_mssd, CORRECT_TH_MSSD), ("mspd", n_mspd, CORRECT_TH_MSPD)):
        gt_match, _ = match_greedy(m, err, th)
        recalls[err_name] = localization_scores(m, gt_match, obj_ids)
    if use_vsd:
        delta = opts.vsd_delta if opts.vsd_delta is not None else VSD_DELTA_PER_DATASET.get(name.dataset, VSD_DELTA)
        t3 = time.perf_counter()
        e_vsd = _vsd_errors(*vsd_inputs, delta, np.asarray(opts.vsd_taus, np.float64), opts, timing)
        timing["vsd_s"] = time.perf_counter() - t3
        n_tau, n_th = e_vsd.shape[1], len(CORRECT_TH_VSD)
        err = np.repeat(e_vsd, n_th, axis=1)  # thread (tau i, th j) -> column i * n_th + j
        gt_match, _ = match_greedy(m, err, np.tile(CORRECT_TH_VSD, n_tau))
        recalls["vsd"] = localization_scores(m, gt_match, obj_ids)
        res["vsd_delta"] = float(delta)
    ar = {k: float(np.mean(v.recall)) for k, v in recalls.items()}
    res["bop19_average_recall_vsd"] = ar.get("vsd")
    res["bop19_average_recall_mssd"] = ar["mssd"]
    res["bop19_average_recall_mspd"] = ar["mspd"]
    res["bop19_average_recall"] = float(np.mean([ar["vsd"], ar["mssd"], ar["mspd"]])) if use_vsd else None
    if not use_vsd:
        res["bop19_average_recall_mssd_mspd"] = float(np.mean([ar["mssd"], ar["mspd"]]))
    res["n_targets"] = recalls["mssd"].n_targets
    res["recalls"] = {k: v.recall.tolist() for k, v in recalls.items()}
    for o in obj_ids:
        n = recalls["mssd"].obj_targets[o]
        if n == 0:
            continue
        row = {f"ar_{k}": float(np.mean(v.obj_recall[o])) for k, v in recalls.items()}
        row["ar"] = float(np.mean([row["ar_vsd"], row["ar_mssd"], row["ar_mspd"]])) if use_vsd else None
        row["n_targets"] = n
        per_object[str(o)] = row
    return per_object


def _bop24_scores(res: dict, m: MatchInput, n_mssd: np.ndarray, n_mspd: np.ndarray, e_mssd: np.ndarray,
                  obj_ids: list[int]) -> dict[str, dict]:
    """BOP24 mAPs into ``res``; returns the per-object rows."""
    per_object: dict[str, dict[str, Any]] = {}
    rank_order = np.arange(m.n_est)  # P lists estimates in the toolkit's order
    aps = {}
    for err_name, err, th in (("mssd", n_mssd, CORRECT_TH_MSSD), ("mspd", n_mspd, CORRECT_TH_MSPD),
                              ("mssd_mm", e_mssd, CORRECT_TH_MSSD_MM)):
        _, est_match = match_greedy(m, err, th)
        aps[err_name] = detection_scores(m, est_match, rank_order, obj_ids, VISIB_GT_MIN_BOP24)
    maps = {k: mean_ap(v) for k, v in aps.items()}
    res["bop24_mAP_mssd"] = maps["mssd"][0]
    res["bop24_mAP_mspd"] = maps["mspd"][0]
    res["bop24_mAP"] = float(np.mean([maps["mssd"][0], maps["mspd"][0]]))
    res["bop24_mAP_mssd_mm"] = maps["mssd_mm"][0]
    res["bop25_mAP"] = maps["mssd"][0]
    res["bop25_mAP_mm"] = maps["mssd_mm"][0]
    res["n_gt_visible"] = int(sum(aps["mssd"].obj_targets.values()))
    for o in obj_ids:
        n = aps["mssd"].obj_targets[o]
        if n == 0:
            continue
        row = {f"ap_{k}": maps[k][1][o] for k in maps}
        row["ap"] = float(np.mean([row["ap_mssd"], row["ap_mspd"]]))
        row["n_gt"] = n
        per_object[str(o)] = row
    return per_object


# ---------------------------------------------------------------------------------------------------------------------
# Public entry point
# ---------------------------------------------------------------------------------------------------------------------


def evaluate(dataset_dir: str | Path, split: str, results_csv: str | Path, task: str = "bop19", use_vsd: bool = True,
             depth_renderer: DepthRenderer | None = None, out_json: str | Path | None = None,
             options: EvalOptions | None = None) -> dict:
    """Score `results_csv` ({method}_{dataset}-{split}.csv) on `dataset_dir`/`split`.

    task: "bop19" (6D localization, average recall) or "bop24" (6D detection, mAP).
    use_vsd: BOP19 only; needs `depth_renderer(obj_id, K, R, t, width, height) -> depth [H, W] float32 mm`
      (optionally with a `render_many(obj_id, K, R[B], t[B], width, height) -> [B, H, W]` method). Without VSD,
      bop19_average_recall is None (the official score needs all three errors) and
      bop19_average_recall_mssd_mspd holds the mean of the other two.
    Returns the scores as a dict (also written atomically to `out_json` if given).
    """
    t_start = time.perf_counter()
    opts = options or EvalOptions()
    task = _task(task)
    results_csv = Path(results_csv)
    name = parse_result_filename(results_csv)
    if name.ext != "csv":
        raise ValueError(f"{results_csv}: pose results must be a .csv file named {{method}}_{{dataset}}-{{split}}.csv")
    if opts.check_split and name.split != split:
        raise ValueError(f"{results_csv}: file name says split {name.split!r} but split {split!r} was requested")
    if task == "bop19" and use_vsd and depth_renderer is None:
        raise ValueError("VSD needs a depth_renderer; pass one or use_vsd=False")
    ds = BopDataset(dataset_dir)
    infos = ds.models_info(eval=True)
    obj_ids = sorted(infos)
    tfile = opts.targets_filename or (TARGETS_BOP19 if task == "bop19" else TARGETS_BOP24)
    try:
        targets = ds.targets_bop19(tfile) if task == "bop19" else ds.targets_bop24(tfile)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{e} (needed for {task} evaluation)") from e

    max_per_im = None
    if task == "bop24":
        max_per_im = opts.max_estimates_per_image or (200 if name.dataset == "xyzibd" else 100)
    est = read_pose_csv(results_csv, max_per_image=max_per_im)
    avg_time = average_time_per_image(est)

    t0 = time.perf_counter()
    P = _build(ds, split, task, est, targets, opts)
    m = MatchInput(np.asarray(P.gt_group, np.int64), np.asarray(P.gt_obj, np.int64), np.asarray(P.gt_valid, bool),
                   np.asarray(P.gt_visib, np.float64), np.asarray(P.est_group, np.int64),
                   est.obj_id[np.asarray(P.est_row, np.int64)], est.score[np.asarray(P.est_row, np.int64)],
                   np.asarray(P.pair_est, np.int64), np.asarray(P.pair_gt, np.int64))
    pair_obj = m.gt_obj[m.pair_gt]
    models = _prepared_models(ds, sorted(set(pair_obj.tolist())), opts)
    t1 = time.perf_counter()
    e_mssd, e_mspd = _pose_errors(P, est, models, task)
    diam = np.array([infos[int(o)].diameter for o in pair_obj]) if len(pair_obj) else np.zeros(0)
    width = (np.asarray(P.im_width, np.float64)[np.asarray(P.est_img, np.int64)[m.pair_est]] if len(m.pair_est)
             else np.zeros(0))
    n_mssd = e_mssd / diam
    n_mspd = (640.0 / width) * e_mspd
    t2 = time.perf_counter()

    res: dict[str, Any] = {
        "task": task, "dataset": name.dataset, "method": name.method, "split": split,
        "result_file": str(results_csv), "n_images": len(P.images), "n_estimates_in_file": int(len(est)),
        "n_estimates_evaluated": m.n_est, "n_gt": m.n_gt,
    }
    timing = {"build_s": t1 - t0, "mssd_mspd_s": t2 - t1}
    if task == "bop19":
        per_object = _bop19_scores(res, m, n_mssd, n_mspd, obj_ids, use_vsd, (ds, split, P, est, depth_renderer), name,
                                   opts, timing)
        res["bop19_average_time_per_image"] = avg_time
    else:
        per_object = _bop24_scores(res, m, n_mssd, n_mspd, e_mssd, obj_ids)
        res["bop24_average_time_per_image"] = avg_time
    res["per_object"] = per_object
    timing["total_s"] = time.perf_counter() - t_start
    res["timing"] = timing
    if out_json is not None:
        atomic_write_json(Path(out_json), res, lines=True)
    return res


def format_table(res: dict) -> str:
    """Per-object + overall table as plain text."""

    def f(v: Any) -> str:
        return "    -" if v is None else f"{100.0 * v:6.2f}"

    lines = [f"{res.get('method', '?')} on {res.get('dataset', '?')}-{res.get('split', '?')} ({res['task']}, "
             f"{res.get('n_images', 0)} images, {res.get('n_estimates_evaluated', 0)} estimates evaluated)"]
    if res["task"] == "bop19":
        lines.append(f"{'obj':>6} {'AR_VSD':>7} {'AR_MSSD':>7} {'AR_MSPD':>7} {'AR':>7} {'targets':>8}")
        for o, r in sorted(res["per_object"].items(), key=lambda kv: int(kv[0])):
            lines.append(f"{o:>6} {f(r.get('ar_vsd')):>7} {f(r['ar_mssd']):>7} {f(r['ar_mspd']):>7} "
                         f"{f(r.get('ar')):>7} {r['n_targets']:>8}")
        lines.append(f"{'all':>6} {f(res['bop19_average_recall_vsd']):>7} {f(res['bop19_average_recall_mssd']):>7} "
                     f"{f(res['bop19_average_recall_mspd']):>7} {f(res['bop19_average_recall']):>7} "
                     f"{res.get('n_targets', 0):>8}")
        if res.get("bop19_average_recall_mssd_mspd") is not None:
            lines.append("VSD skipped: mean of AR_MSSD and AR_MSPD = "
                         f"{f(res['bop19_average_recall_mssd_mspd']).strip()} (not the BOP19 score)")
        t = res.get("bop19_average_time_per_image", -1)
    else:
        lines.append(f"{'obj':>6} {'AP_MSSD':>7} {'AP_MSPD':>7} {'AP':>7} {'AP_mm':>7} {'GT':>8}")
        for o, r in sorted(res["per_object"].items(), key=lambda kv: int(kv[0])):
            lines.append(f"{o:>6} {f(r['ap_mssd']):>7} {f(r['ap_mspd']):>7} {f(r['ap']):>7} {f(r['ap_mssd_mm']):>7} "
                         f"{r['n_gt']:>8}")
        lines.append(f"{'mAP':>6} {f(res['bop24_mAP_mssd']):>7} {f(res['bop24_mAP_mspd']):>7} {f(res['bop24_mAP']):>7} "
                     f"{f(res['bop24_mAP_mssd_mm']):>7} {res.get('n_gt_visible', 0):>8}")
        t = res.get("bop24_average_time_per_image", -1)
    lines.append(f"average time per image: {t:.3f} s" if t >= 0 else "average time per image: n/a")
    return "\n".join(lines)
