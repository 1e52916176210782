"""``BopRunConfig``: every setting of ``opformer-mf bop run``, with defaults that make a valid submission."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from opformer_mf.files import DataError

__all__ = ["BopRunConfig", "BopRunError", "TASKS", "ONBOARDING", "SCORES", "RESULT_FIELDS"]

TASKS = ("localization", "detection")  # BOP19 6D localization, BOP24 6D detection
ONBOARDING = ("static", "models")  # model-free track (onboarding_static) / model-based track (models/)
SCORES = ("product", "detection", "pose")  # score of a CSV row: detection score x pose score, or either alone


class BopRunError(DataError):
    """A bad dataset, detections file, object id or run folder: reported in one line before any work is done."""


@dataclass
class BopRunConfig:
    """One BOP run: dataset + split + task -> ``out/METHOD_DATASET-SPLIT.csv``, scores, summary and overlays.

    Estimator options are one field each here (``matcher``, ``refine``, ``refine_iters``), passed on by
    ``estimation``.
    """

    dataset: Path  # BOP dataset root (models[_eval]/, SPLIT/, test_targets_bop19/24.json, default_detections/)
    out: Path  # RUN_DIR: objects/, journal/, the CSV, scores, summary, overlays
    split: str = "test"
    task: str = "localization"  # "localization" (BOP19 targets, inst_count per object) | "detection" (BOP24)
    detections: Path | None = None  # BOP default-detections JSON; None: the one default_detections/ file of the split
    onboarding: str = "static"  # "static": NeRF from onboarding_static (model-free) | "models": CAD from models/
    objects: tuple[int, ...] | None = None  # None: every object of models_info.json
    method: str = "opformer"  # method part of the CSV name (no '_')
    preset: str = "fast"  # NeRF preset of the model-free track
    nerf_steps: int | None = None  # overrides the preset's steps
    max_views: int | None = None  # onboarding views per object (evenly spread); None: all
    level: int = 1  # icosphere level of the templates (1: 42 views)
    template_size: int = 224  # template px (the shipped model's crop size; others are resampled by the estimator)
    weights: Path | None = None  # model file; None: the shipped model
    random_init: bool = False  # untrained network of the default architecture (timing only)
    max_images: int | None = None  # only the first N target images (sorted by scene, image)
    device: str = "auto"  # auto | cpu | cuda | cuda:N (under torchrun: each rank takes cuda:LOCAL_RANK)
    det_score_threshold: float = 0.1  # detection task: detections scoring below are dropped
    max_dets_per_image: int = 100  # detection task: BOP24 evaluates at most 100 estimates per image
    score: str = "product"  # CSV row score, see SCORES
    matcher: str = "both"  # learned | classic | both (EstimatorConfig.matcher)
    refine: str = "none"  # none | rgb | depth | auto (depth: the test images' depth; estimator.refine)
    refine_iters: int = 3
    use_vsd: bool = True  # BOP19 scoring with VSD (renders the models_eval meshes)
    score_results: bool = True  # score the CSV when the split has ground truth
    retry_failed: bool = False  # redo objects / images that a previous session journaled as failed
    overlay_images: int = 8  # images in the overlay grid PNG (half best, half worst by score with GT)
    dist_timeout_s: float = 6 * 3600.0  # torch.distributed barrier timeout (onboarding of a shard can be long)
    progress: bool = True
    # Called after each journaled object / image with (kind, key); tests raise from it to simulate a kill.
    on_item: Callable[[str, Any], None] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.dataset, self.out = Path(self.dataset), Path(self.out)
        if self.detections is not None:
            self.detections = Path(self.detections)
        if self.weights is not None:
            self.weights = Path(self.weights)
        if self.objects is not None:
            self.objects = tuple(int(o) for o in self.objects)
        from opformer_mf.estimator.pipeline import MATCHERS
        from opformer_mf.estimator.refine import MODES as REFINE_MODES
        from opformer_mf.nerf.config import PRESETS

        for name, val, ok in (("task", self.task, TASKS), ("onboarding", self.onboarding, ONBOARDING),
                              ("score", self.score, SCORES), ("preset", self.preset, sorted(PRESETS)),
                              ("refine", self.refine, REFINE_MODES), ("matcher", self.matcher, MATCHERS)):
            if val not in ok:
                raise BopRunError(f"{name} {val!r}: choose one of {', '.join(ok)}")
        if not self.method or any(c in self.method for c in "_-./\\ "):
            raise BopRunError(f"method {self.method!r}: a BOP method name may not be empty or contain '_', '-', '/', "
                              "'.' or spaces")  # fmt: skip
        if self.max_images is not None and self.max_images < 1:
            raise BopRunError(f"max_images must be >= 1, got {self.max_images}")
        if self.max_dets_per_image < 1:
            raise BopRunError(f"max_dets_per_image must be >= 1, got {self.max_dets_per_image}")
        if not 0 <= self.level <= 3:
            raise BopRunError(f"level must be 0..3, got {self.level}")

    def result_settings(self) -> dict[str, Any]:
        """The settings the CSV depends on: a RUN_DIR resumed with other ones would mix two runs in one file."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for k in ("out", "device", "retry_failed", "overlay_images", "dist_timeout_s", "progress", "on_item",
                  "use_vsd", "score_results"):
            d.pop(k)
        for k in ("dataset", "detections", "weights"):
            d[k] = None if d[k] is None else str(Path(d[k]).resolve())
        d["objects"] = None if d["objects"] is None else list(d["objects"])
        return d
