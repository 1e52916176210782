"""BOP evaluation of the pose estimator: a test split + templates + a model -> BOP result CSVs -> BOP19 scores.

What is scored, on objects the network never saw in training:

* ``"model"``: the full pipeline (crops -> descriptors -> matching -> PnP) of the given model file.
* ``"retrieval"``: the same network's votes but no PnP: the pose of the top-voted template, see
  :func:`retrieval_pose`. Tells how much the 2D-3D stage adds over template retrieval.
* ``"random"``: the full pipeline with an untrained (random-init) network of the same config: the floor that says
  whether the training taught anything.

Detections: ``"gt"`` (one per GT instance with visible pixels: its visible mask and ``bbox_visib``, i.e. a perfect
CNOS-like detector) or ``"default"`` (the dataset's ``default_detections/*_{dataset}-{split}.json``, e.g. the jittered
masks plus false positives that ``opformer_mf/synthetic/bop_synth.py`` writes). Only the images listed in
``test_targets_bop19.json`` are run, as the toolkit evaluates only those.

Results are written as ``{out_dir}/{method}_{dataset}-{split}.csv`` with BOP method names (no underscores:
:data:`METHOD_NAMES`) and scored with :func:`opformer_mf.bop.evaluate.evaluate` (VSD through a GL depth renderer when
``use_vsd``). Successful estimates only are written; a detection without a pose simply counts as a miss, as in BOP.
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from opformer_mf.bop.dataset import BopDataset, ImageRecord
from opformer_mf.bop.results import (Detection, default_detections_file, pose_row, read_detections_json, result_filename,
                                     write_pose_csv)
from opformer_mf.estimator.build import build_estimator
from opformer_mf.files import DataError, atomic_write_text, read_json
from opformer_mf.geometry import crop_camera, pose_from_crop
from opformer_mf.templates.template_set import TemplateSet, read_metadata

__all__ = [
    "METHODS",
    "METHOD_NAMES",
    "DETECTIONS",
    "dataset_name",
    "image_detections",
    "cad_templates_for_dataset",
    "nerf_templates_for_dataset",
    "load_template_sets",
    "retrieval_pose",
    "run_methods",
    "evaluate_methods",
    "summary_row",
    "ResultsMismatchError",
    "check_results_match",
    "score_results",
]

log = logging.getLogger(__name__)

METHODS = ("model", "retrieval", "random")
METHOD_NAMES = {"model": "opformer", "retrieval": "retrieval", "random": "randominit"}  # BOP method names
DETECTIONS = ("gt", "default")


# --------------------------------------------------------------------------------------------------------------------
# dataset helpers
# --------------------------------------------------------------------------------------------------------------------
def dataset_name(ds: BopDataset) -> str:
    """The dataset part of result file names: bop_synth.json's ``dataset_name`` if there is one, else the folder's."""
    p = ds.root / "bop_synth.json"
    if p.is_file():
        name = read_json(p).get("dataset_name")
        if name:
            return str(name)
    name = "".join(c for c in ds.name if c.isalnum())
    if not name:
        raise ValueError(f"{ds.root}: cannot derive a BOP dataset name (letters/digits) from the folder name")
    return name


def _target_images(ds: BopDataset) -> list[tuple[int, int]]:
    return sorted({(t.scene_id, t.im_id) for t in ds.targets_bop19()})


def image_detections(rec: ImageRecord, source: str, default_dets: Mapping[tuple[int, int], list] | None = None
                     ) -> list[Detection]:
    """Detections of one image as PoseEstimator inputs (masks decoded)."""
    if source == "gt":
        if rec.gt_infos is None:
            raise FileNotFoundError(f"{rec.scene_dir}: GT detections need scene_gt_info.json")
        out = []
        for k, (gt, info) in enumerate(zip(rec.gts, rec.gt_infos)):
            if info.px_count_visib <= 0 or info.bbox_visib[2] <= 0:
                continue
            out.append(Detection(gt.obj_id, [float(v) for v in info.bbox_visib], float(info.visib_fract),
                                 rec.load_mask(k, visib=True)))  # fmt: skip
        return out
    if source == "default":
        dets = (default_dets or {}).get((rec.scene_id, rec.im_id), [])
        return [d.with_mask() for d in dets]
    raise ValueError(f"detections must be one of {DETECTIONS}, got {source!r}")


# --------------------------------------------------------------------------------------------------------------------
# templates
# --------------------------------------------------------------------------------------------------------------------
def cad_templates_for_dataset(dataset_dir: str | Path, cache_dir: str | Path, level: int = 1, size: int = 224,
                              obj_ids: Sequence[int] | None = None, progress: bool = False) -> dict[int, Path]:
    """CAD TemplateSets of every object of the dataset's ``models/`` folder, rendered once into ``cache_dir``.

    Each lands in ``cache_dir/cad_L{level}_S{size}/obj_{id:06d}``; an existing (loadable) set is reused.
    Returns {obj_id: TemplateSet directory}.
    """
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.templates.mesh import load_mesh
    from opformer_mf.templates.renderer import Renderer

    ds = BopDataset(dataset_dir)
    ids = list(obj_ids) if obj_ids is not None else sorted(ds.models_info(eval=False))
    base = Path(cache_dir) / f"cad_L{level}_S{size}"
    out: dict[int, Path] = {}
    renderer = None
    try:
        for o in ids:
            d = base / f"obj_{int(o):06d}"
            digest = _model_digest(ds, o)
            if _cached_digest(d) == digest:
                out[int(o)] = d
                continue
            renderer = renderer or Renderer(size, size)
            mesh = load_mesh(ds.model_path(o, eval=False))
            ts = templates_from_mesh(mesh, obj_id=int(o), level=level, size=size, source=str(ds.model_path(o, False)),
                                     renderer=renderer, progress=progress)  # fmt: skip
            ts.source["model_sha256"] = digest  # the cache key: a regenerated dataset re-renders its templates
            ts.save(d, overwrite=True)
            out[int(o)] = d
    finally:
        if renderer is not None:
            renderer.close()
    return out


def nerf_templates_for_dataset(dataset_dir: str | Path, cache_dir: str | Path, level: int = 1, size: int = 224,
                               obj_ids: Sequence[int] | None = None, preset: str = "tiny", device: str = "auto",
                               capture_size: int = 128, n_views: int = 24, steps: int | None = None,
                               progress: bool = False) -> dict[int, Path]:
    """NeRF TemplateSets of the same objects: a synthetic phone capture of each model (``n_views`` up + ``n_views``
    down, ``capture_size`` px, random backgrounds), a NeRF of ``preset`` trained on it, its templates.

    Each lands in ``cache_dir/nerf_{preset}_L{level}_S{size}/obj_{id:06d}/templates`` (with the onboarding report
    beside it); existing ones are reused. Returns {obj_id: TemplateSet directory}.
    """
    from opformer_mf.templates.mesh import load_mesh
    from opformer_mf.workflows.onboard import nerf_config, onboard_views, synthetic_views

    ds = BopDataset(dataset_dir)
    ids = list(obj_ids) if obj_ids is not None else sorted(ds.models_info(eval=False))
    base = Path(cache_dir) / f"nerf_{preset}_L{level}_S{size}"
    config = nerf_config(preset, steps, device=device)
    out: dict[int, Path] = {}
    for o in ids:
        root = base / f"obj_{int(o):06d}"
        tdir = root / "templates"
        key = root / "model_sha256.txt"  # written last: its presence means the templates of this model are complete
        digest = _model_digest(ds, o)
        if key.is_file() and key.read_text().strip() == digest and _readable_set(tdir):
            out[int(o)] = tdir
            continue
        if root.exists():  # stale (another model, or an interrupted run): the NeRF must not resume from it
            shutil.rmtree(root)
        mesh = load_mesh(ds.model_path(o, eval=False))
        views, held, _ = synthetic_views(mesh, root / "capture", obj_id=int(o), n_views=n_views, size_px=capture_size,
                                         seed=int(o), overwrite=True)  # fmt: skip
        onboard_views(views, root, config=config, level=level, size=size, heldout=held, overwrite=True,
                      progress=progress)  # fmt: skip
        atomic_write_text(key, digest + "\n")
        out[int(o)] = tdir
    return out


def _model_digest(ds: BopDataset, obj_id: int) -> str:
    h = hashlib.sha256(ds.model_path(obj_id, eval=False).read_bytes())
    tex = ds.model_path(obj_id, eval=False).with_suffix(".png")
    if tex.is_file():
        h.update(tex.read_bytes())
    return h.hexdigest()[:16]


def _readable_set(template_dir: Path) -> bool:
    try:
        read_metadata(template_dir)
        return True
    except (OSError, DataError):
        return False


def _cached_digest(template_dir: Path) -> str | None:
    try:
        return read_metadata(template_dir).get("source", {}).get("model_sha256")
    except (OSError, DataError, AttributeError):  # missing or corrupt: made again
        return None


def load_template_sets(templates: Mapping[int, str | Path | TemplateSet] | Sequence[str | Path | TemplateSet]
                       ) -> list[tuple[TemplateSet, Path | None]]:
    """TemplateSets (with their directory, for the embedding cache) from dirs / sets, as a dict or a list."""
    items = list(templates.values()) if isinstance(templates, Mapping) else list(templates)
    out = []
    for t in items:
        if isinstance(t, TemplateSet):
            out.append((t, None))
        else:
            out.append((TemplateSet.load(t), Path(t)))
    return out


# --------------------------------------------------------------------------------------------------------------------
# retrieval baseline
# --------------------------------------------------------------------------------------------------------------------
def retrieval_pose(ts: TemplateSet, view: int, K: np.ndarray, bbox_xywh: Sequence[float], crop_size: int = 224,
                   crop_pad: float = 1.2) -> np.ndarray:
    """T_cam_from_obj [4, 4] of template ``view`` placed in the detection box, no PnP.

    The template camera looks at the object centre c; the crop camera of the box looks along the ray through the
    box centre. So the object's rotation in the crop camera is the template's (R_crop = R_tmpl), and the object
    centre sits on the crop axis at the depth where the template's projected size matches the box's:
    z = z_tmpl * (s_tmpl / f_tmpl) / (s_box / f_crop), with s the diagonal of the template mask's box / of the
    detection box (both in their camera's pixels; the diagonal is less sensitive than one side to a rotation
    mismatch). Then R = R_crop_from_cam^T R_tmpl, and t follows from c landing at (0, 0, z) in the crop camera.
    """
    crop = crop_camera(K, np.asarray(bbox_xywh, np.float64), size=crop_size, pad=crop_pad)
    T_t = np.asarray(ts.poses[view], np.float64)
    c = np.asarray(ts.frame.center, np.float64)
    z_t = float((T_t[:3, :3] @ c + T_t[:3, 3])[2])
    m = ts.mask[view]
    v, u = np.nonzero(m)
    if len(u) == 0:
        raise ValueError(f"template {view} of object {ts.obj_id} has an empty mask")
    s_t = float(np.hypot(u.max() - u.min() + 1, v.max() - v.min() + 1))
    f_t = float(np.sqrt(ts.K[view][0, 0] * ts.K[view][1, 1]))
    x, y, w, h = (float(a) for a in bbox_xywh)
    corners = np.array([[x - 0.5, y - 0.5], [x + w - 0.5, y + h - 0.5], [x + w - 0.5, y - 0.5], [x - 0.5, y + h - 0.5]])
    cc = crop.orig_to_crop(corners)
    s_b = 0.5 * (np.linalg.norm(cc[1] - cc[0]) + np.linalg.norm(cc[3] - cc[2]))  # both diagonals, in crop px
    f_c = float(crop.K[0, 0])
    z = z_t * (s_t / f_t) / (s_b / f_c)
    T_crop = np.eye(4)
    T_crop[:3, :3] = T_t[:3, :3]
    T_crop[:3, 3] = np.array([0.0, 0.0, z]) - T_t[:3, :3] @ c
    return pose_from_crop(T_crop, crop)


# --------------------------------------------------------------------------------------------------------------------
# running
# --------------------------------------------------------------------------------------------------------------------
def run_methods(dataset_dir: str | Path, templates, model_or_path: Any, methods: Sequence[str] = METHODS,
                detections: str = "gt", out_dir: str | Path = ".", split: str = "test", device: str = "auto",
                crop_size: int | None = None, seed: int = 0, max_images: int | None = None,
                estimator_config=None, progress: bool = False, stats: dict | None = None) -> dict[str, Path]:
    """Run ``methods`` on the target images of ``split``; writes one BOP CSV per method. Returns {method: csv}.

    "model" and "retrieval" share one pass of the trained network; "random" runs its own. ``stats``, when given, gets
    {method: {"n_detections", "n_poses"}} (detections run, and those that got a pose).
    """
    from tqdm.auto import tqdm

    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown methods {bad}; choose from {METHODS}")
    if detections not in DETECTIONS:
        raise ValueError(f"detections must be one of {DETECTIONS}, got {detections!r}")
    ds = BopDataset(dataset_dir)
    name = dataset_name(ds)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sets = load_template_sets(templates)
    by_obj = {int(ts.obj_id): ts for ts, _ in sets}
    missing = sorted(set(ds.obj_ids) - set(by_obj))
    if missing:
        log.warning("no templates for objects %s of %s: their detections give no pose", missing, ds.root)
    default = None
    if detections == "default":
        default = {}
        for d in read_detections_json(default_detections_file(ds.root, dataset_name(ds), split)):
            default.setdefault((d.scene_id, d.im_id), []).append(d)
    images = _target_images(ds)
    if max_images is not None:
        images = images[: int(max_images)]
    passes = []
    if "model" in methods or "retrieval" in methods:
        passes.append((False, [m for m in ("model", "retrieval") if m in methods]))
    if "random" in methods:
        passes.append((True, ["random"]))
    paths: dict[str, Path] = {}
    for random_init, ms in passes:
        est, _ = build_estimator(model_or_path, random_init=random_init, device=device, crop_size=crop_size, seed=seed,
                                 config=estimator_config)
        for ts, _ in sets:
            est.add_templates(ts)
        rows: dict[str, list[dict]] = {m: [] for m in ms}
        n_dets = 0
        for scene_id, im_id in tqdm(images, desc=f"eval {'/'.join(ms)}", unit="img", disable=not progress):
            rec = ds.scene(split, scene_id).image(im_id)
            image = rec.load_rgb()
            K = rec.camera.K
            dets = image_detections(rec, detections, default)
            t0 = time.perf_counter()
            poses = est.estimate(image, K, dets) if dets else []
            t_est = time.perf_counter() - t0
            n_dets += len(dets)
            for p in poses:
                if "random" in rows or "model" in rows:
                    if p.success:
                        rows["random" if random_init else "model"].append(pose_row(scene_id, im_id, p.obj_id, p.score,
                                                                               p.R, p.t, t_est))  # fmt: skip
                if "retrieval" in rows and p.top_template >= 0 and p.obj_id in by_obj:
                    det = dets[p.det_index]
                    T = retrieval_pose(by_obj[p.obj_id], int(p.top_template), K, det.bbox, est.config.crop_size,
                                       est.config.crop_pad)  # fmt: skip
                    rows["retrieval"].append(pose_row(scene_id, im_id, p.obj_id, float(det.score), T[:3, :3], T[:3, 3],
                                                  t_est))  # fmt: skip
        for m, r in rows.items():
            path = out_dir / result_filename(METHOD_NAMES[m], name, split)
            write_pose_csv(path, r)
            paths[m] = path
            if stats is not None:
                stats[m] = {"n_detections": n_dets, "n_poses": len(r)}
    return paths


def evaluate_methods(dataset_dir: str | Path, templates, model_or_path: Any, methods: Sequence[str] = METHODS,
                     detections: str = "gt", out_dir: str | Path = ".", split: str = "test", use_vsd: bool = True,
                     depth_renderer=None, **run_kw) -> dict[str, dict]:
    """:func:`run_methods` then the BOP19 scores of each CSV ({method: scores dict}, also ``{csv}.scores.json``).

    VSD renders with :class:`opformer_mf.templates.bop_depth.DatasetDepthRenderer` unless ``depth_renderer`` is given.
    Each scores dict gets ``"result_csv"`` and ``"detections"`` added.
    """
    stats: dict[str, dict] = {}
    paths = run_methods(dataset_dir, templates, model_or_path, methods, detections, out_dir, split, stats=stats,
                        **run_kw)  # fmt: skip
    from opformer_mf.bop.evaluate import evaluate

    if use_vsd and depth_renderer is None:
        from opformer_mf.templates.bop_depth import DatasetDepthRenderer

        depth_renderer = DatasetDepthRenderer(dataset_dir)
    out = {}
    for m, p in paths.items():
        res = evaluate(dataset_dir, split, p, task="bop19", use_vsd=use_vsd, depth_renderer=depth_renderer,
                       out_json=p.with_suffix(".scores.json"))  # fmt: skip
        res["result_csv"] = str(p)
        res["detections"] = detections
        res.update(stats.get(m, {}))  # n_detections, n_poses
        res["network"] = (f"random-init (seed {run_kw.get('seed', 0)})" if m == "random" else
                          str(model_or_path) if isinstance(model_or_path, (str, Path)) else "given OPFormer")  # fmt: skip
        out[m] = res
    return out


def summary_row(res: Mapping[str, Any]) -> dict[str, float | None]:
    """AR, AR_VSD, AR_MSSD, AR_MSPD of a scores dict (AR = mean(MSSD, MSPD) when VSD was skipped: see ``ar_note``)."""
    ar = res.get("bop19_average_recall")
    return {"AR": ar if ar is not None else res.get("bop19_average_recall_mssd_mspd"),
            "AR_VSD": res.get("bop19_average_recall_vsd"), "AR_MSSD": res.get("bop19_average_recall_mssd"),
            "AR_MSPD": res.get("bop19_average_recall_mspd")}  # fmt: skip



# --------------------------------------------------------------------------------------------------------------------
# scoring a results file (opformer-mf bop evaluate)
# --------------------------------------------------------------------------------------------------------------------
class ResultsMismatchError(ValueError):
    """A results file that does not belong to the dataset, or none of whose rows is a target."""


def check_results_match(dataset_dir: str | Path, results_csv: str | Path, task: str = "localization",
                        targets_filename: str | None = None, strict: bool = False) -> int:
    """Refuse a results file whose name's dataset is not ``dataset_dir``'s (see :func:`dataset_name`); warn (raise
    with ``strict``) when none of its rows is a target of the task. Returns the number of rows that are targets (-1:
    no targets file, which the scoring then reports)."""
    from opformer_mf.bop.dataset import TARGETS_BOP19, TARGETS_BOP24
    from opformer_mf.bop.results import parse_result_filename, read_pose_csv

    ds = BopDataset(dataset_dir)
    name = parse_result_filename(results_csv)
    want = dataset_name(ds)
    if name.dataset not in (want, ds.root.name):
        raise ResultsMismatchError(f"{results_csv}: the file name says dataset {name.dataset!r}, but --dataset "
                                   f"{dataset_dir} is {want!r}: pass the dataset these results are for (or rename "
                                   f"the file {{method}}_{want}-{{split}}.csv)")  # fmt: skip
    bop19 = task in ("localization", "bop19")
    tfile = targets_filename or (TARGETS_BOP19 if bop19 else TARGETS_BOP24)
    try:
        targets = ds.targets_bop19(tfile) if bop19 else ds.targets_bop24(tfile)
    except FileNotFoundError:
        return -1  # evaluate() reports the missing targets file
    est = read_pose_csv(results_csv)
    if bop19:
        keys = {(t.scene_id, t.im_id, t.obj_id) for t in targets}
        rows = zip(est.scene_id.tolist(), est.im_id.tolist(), est.obj_id.tolist())
    else:
        keys = {(t.scene_id, t.im_id) for t in targets}
        rows = zip(est.scene_id.tolist(), est.im_id.tolist())
    n = sum(r in keys for r in rows)
    if n == 0:
        msg = (f"{results_csv}: none of its {len(est.scene_id)} rows matches a target of {tfile} (scene, image"
               f"{', object' if bop19 else ''}): every target counts as missed")  # fmt: skip
        if strict:
            raise ResultsMismatchError(msg + " (--strict)")
        log.warning("%s", msg)
    return n


def score_results(dataset_dir: str | Path, results_csv: str | Path, split: str = "test", task: str = "localization",
                  use_vsd: bool = True, targets_filename: str | None = None, out_json: str | Path | None = None,
                  strict: bool = False) -> tuple[dict, Path]:
    """``opformer-mf bop evaluate``: check the file against the dataset (:func:`check_results_match`), then score
    it. ``task``: "localization" (BOP19 AR; VSD rendered unless ``use_vsd`` is False) or "detection" (BOP24 mAP).
    Returns (scores, the scores JSON path: ``out_json`` or ``{results}_scores_{bop19|bop24}.json``)."""
    from opformer_mf.bop.evaluate import EvalOptions, evaluate

    results_csv = Path(results_csv)
    bop_task = "bop19" if task == "localization" else "bop24"
    out = Path(out_json) if out_json is not None else results_csv.with_name(results_csv.stem + f"_scores_{bop_task}.json")
    check_results_match(dataset_dir, results_csv, task, targets_filename, strict)
    renderer = None
    if bop_task == "bop19" and use_vsd:
        from opformer_mf.templates.bop_depth import DatasetDepthRenderer

        renderer = DatasetDepthRenderer(dataset_dir)
    res = evaluate(dataset_dir, split, results_csv, task=bop_task, use_vsd=use_vsd, depth_renderer=renderer,
                   out_json=out, options=EvalOptions(targets_filename=targets_filename))  # fmt: skip
    return res, out
