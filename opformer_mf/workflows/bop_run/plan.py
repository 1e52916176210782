"""Checks of a run's inputs, all before any work: the dataset, the object ids, the detections file and RUN_DIR.

A bad input is one ``BopRunError`` line naming the file or argument; nothing under RUN_DIR is written until every
check has passed, so a failed start leaves RUN_DIR as it was (empty, or resumable with the right command).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from opformer_mf.bop.dataset import TARGETS_BOP19, TARGETS_BOP24, BopDataset, ModelInfo
from opformer_mf.bop.results import (Detection, default_detections_file, parse_result_filename, read_detections_json,
                                     result_filename)
from opformer_mf.files import BopFormatError, atomic_write_json, read_json

from .config import BopRunConfig, BopRunError

__all__ = ["RunPlan", "make_plan", "check_run_dir"]

log = logging.getLogger(__name__)

ImageKey = tuple[int, int]  # (scene_id, im_id)


@dataclass
class RunPlan:
    """What a run does: the objects to onboard, the target images and the detections of each."""

    ds: BopDataset
    dataset_name: str  # the dataset part of the CSV name
    csv_path: Path
    obj_ids: list[int]
    images: list[ImageKey]  # target images, sorted
    inst_counts: dict[ImageKey, dict[int, int]]  # localization: {image: {obj_id: inst_count}}; detection: empty
    detections: dict[ImageKey, list[Detection]]  # by decreasing score (stable)
    detections_path: Path
    has_gt: bool  # scene_gt(_info).json for every target scene and models_eval/: the CSV can be scored
    models_info: dict[int, ModelInfo] = field(default_factory=dict)

    def det_time(self, key: ImageKey) -> float:
        """Detection seconds the file reports for the image (0 when it has none or says -1, unknown)."""
        dets = self.detections.get(key, [])
        return max(0.0, float(dets[0].time)) if dets else 0.0


def _models_info(ds: BopDataset, cfg: BopRunConfig) -> tuple[dict[int, ModelInfo], Path]:
    cands = [ds.root / "models" / "models_info.json", ds.root / "models_eval" / "models_info.json"]
    if cfg.onboarding == "static":
        cands.reverse()  # the model-free track's datasets may ship models_eval/ only
    for p in cands:
        if p.is_file():
            from opformer_mf.bop.dataset import load_models_info

            return load_models_info(p), p
    raise BopRunError(f"{ds.root}: not a BOP dataset (no models/models_info.json or models_eval/models_info.json)")


def _dataset(cfg: BopRunConfig) -> BopDataset:
    root = cfg.dataset
    if not root.is_dir():
        raise BopRunError(f"{root}: BOP dataset folder not found")
    ds = BopDataset(root)
    split_dir = ds.split_dir(cfg.split)
    if not split_dir.is_dir() or not ds.scene_ids(cfg.split):
        raise BopRunError(f"{root}: not a BOP dataset with split {cfg.split!r} (no scene folders in {split_dir})")
    if cfg.onboarding == "static" and not (root / "onboarding_static").is_dir():
        raise BopRunError(f"{root}: no onboarding_static/ folder for the model-free track (--onboarding models "
                          "renders templates from models/ instead)")  # fmt: skip
    if cfg.onboarding == "models" and not (root / "models" / "models_info.json").is_file():
        raise BopRunError(f"{root}: no models/models_info.json for the model-based track (--onboarding static "
                          "onboards from onboarding_static/ instead)")  # fmt: skip
    return ds


def _targets(ds: BopDataset, cfg: BopRunConfig) -> tuple[list[ImageKey], dict[ImageKey, dict[int, int]]]:
    name = TARGETS_BOP19 if cfg.task == "localization" else TARGETS_BOP24
    path = ds.root / name
    if not path.is_file():
        raise BopRunError(f"{path}: targets file not found (the {cfg.task} task needs {name})")
    counts: dict[ImageKey, dict[int, int]] = {}
    if cfg.task == "localization":
        for t in ds.targets_bop19():
            counts.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
        images = sorted(counts)
    else:
        images = sorted({(t.scene_id, t.im_id) for t in ds.targets_bop24()})
    scenes = set(ds.scene_ids(cfg.split))
    missing = sorted({s for s, _ in images} - scenes)
    if missing:
        raise BopRunError(f"{path}: targets name scene(s) {missing[:5]} that {ds.split_dir(cfg.split)} does not have")
    for s in sorted({s for s, _ in images}):
        sc = ds.scene(cfg.split, s)
        absent = [i for ss, i in images if ss == s and i not in sc.cameras]
        if absent:
            raise BopRunError(f"{sc.path / 'scene_camera.json'}: target image(s) {absent[:5]} are not in it")
    if cfg.max_images is not None:
        images = images[: cfg.max_images]
    return images, counts


def _default_detections(ds: BopDataset, name: str, split: str) -> Path:
    try:
        return default_detections_file(ds.root, name, split)
    except BopFormatError as e:
        raise BopRunError(str(e)) from None


def _detections(path: Path, name: str, infos: dict[int, ModelInfo], images: list[ImageKey]
                ) -> dict[ImageKey, list[Detection]]:
    if not path.is_file():
        raise BopRunError(f"{path}: detections file not found")
    try:
        rn = parse_result_filename(path)
    except ValueError:
        rn = None  # a user's own file name: the content checks below still apply
    if rn is not None and rn.dataset != name:
        raise BopRunError(f"{path}: detections file for dataset {rn.dataset!r}, not {name!r}")
    dets = read_detections_json(path, decode_check=False)  # masks are decoded per image; a bad one fails that image
    unknown = sorted({d.obj_id for d in dets} - set(infos))
    if unknown:
        raise BopRunError(f"{path}: detections of object id(s) {unknown[:8]} that {name}'s models_info.json does not "
                          "list: a detections file for another dataset?")  # fmt: skip
    by_image: dict[ImageKey, list[Detection]] = {}
    for d in dets:
        by_image.setdefault((d.scene_id, d.im_id), []).append(d)
    for v in by_image.values():
        v.sort(key=lambda d: -d.score)
    if dets and images and not any(k in by_image for k in images):
        raise BopRunError(f"{path}: no detection is for a target image of {name}: a detections file for another "
                          "dataset or split?")  # fmt: skip
    return by_image


def _has_gt(ds: BopDataset, split: str, images: list[ImageKey]) -> bool:
    if not (ds.root / "models_eval" / "models_info.json").is_file():
        return False
    for s in sorted({s for s, _ in images}):
        d = ds.split_dir(split) / f"{s:06d}"
        if not ((d / "scene_gt.json").is_file() and (d / "scene_gt_info.json").is_file()):
            return False
    return bool(images)


def make_plan(cfg: BopRunConfig) -> RunPlan:
    """Every input check of a run (dataset, objects, targets, detections); reads only the small JSON files."""
    from opformer_mf.workflows.evaluation import dataset_name

    ds = _dataset(cfg)
    infos, info_path = _models_info(ds, cfg)
    if cfg.objects is not None:
        bad = [o for o in cfg.objects if o not in infos]
        if bad:
            raise BopRunError(f"--objects: object id(s) {bad} not in {info_path} (it lists {sorted(infos)})")
        obj_ids = sorted(set(cfg.objects))
    else:
        obj_ids = sorted(infos)
    name = dataset_name(ds)
    try:
        csv_name = result_filename(cfg.method, name, cfg.split)
    except ValueError as e:
        raise BopRunError(f"result file name: {e}") from None
    images, counts = _targets(ds, cfg)
    det_path = cfg.detections if cfg.detections is not None else _default_detections(ds, name, cfg.split)
    dets = _detections(det_path, name, infos, images)
    return RunPlan(ds, name, cfg.out / csv_name, obj_ids, images, counts, dets, det_path,
                   _has_gt(ds, cfg.split, images), infos)  # fmt: skip


def check_run_dir(cfg: BopRunConfig, plan: RunPlan, write: bool) -> None:
    """RUN_DIR/run.json holds the settings the results depend on; a resumed run must have the same ones."""
    path = cfg.out / "run.json"
    want = cfg.result_settings()
    want["detections"] = str(plan.detections_path.resolve())
    if cfg.out.exists() and not cfg.out.is_dir():
        raise BopRunError(f"{cfg.out}: run folder is a file")
    if path.is_file():
        have = read_json(path).get("settings", {})
        diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
        if diff:
            k = diff[0]
            raise BopRunError(f"{cfg.out}: run folder was started with other settings ({k}: {have.get(k)!r}, now "
                              f"{want.get(k)!r}); resume with the same ones or use another --out")  # fmt: skip
    elif write:
        atomic_write_json(path, {"format": "opformer-mf-bop-run", "settings": want})
