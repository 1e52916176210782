"""The one way to build a `PoseEstimator`: from the shipped model, a model file or an OPFormer in memory.

``random_init`` gives the same architecture untrained (every weight random, the backbone too, from ``seed``): the
baseline of evaluations and a network to time without weights.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from opformer_mf.devices import resolve_device
from opformer_mf.files import DataError

from .checkpoint import load_model, read_model_meta
from .embedding_cache import EmbeddingCache
from .model import OPFormer, OPFormerConfig
from .pipeline import EstimatorConfig, PoseEstimator

__all__ = ["SHIPPED_WEIGHTS", "build_estimator", "resolve_device"]

SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "opformer_small.safetensors"


def _load(weights: str | Path | OPFormer | None, device: torch.device) -> tuple[OPFormer, dict[str, Any]]:
    if isinstance(weights, OPFormer):
        return weights, {"weights": "in-memory model"}
    path = Path(weights) if weights is not None else SHIPPED_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(f"{path}: model file not found")
    model, meta = load_model(path, device=device)
    return model, {**meta, "weights": str(path)}


def build_estimator(weights: str | Path | OPFormer | None = None, *, random_init: bool = False,
                    device: str | torch.device | None = "auto", crop_size: int | None = None, seed: int = 0,
                    config: EstimatorConfig | None = None, cache: EmbeddingCache | None = None
                    ) -> tuple[PoseEstimator, dict[str, Any]]:
    """(PoseEstimator, metadata). ``weights``: a model file, an OPFormer, or None for the shipped model.

    ``random_init``: the same architecture with random weights from ``seed`` (the caller's RNG is left alone).
    ``crop_size``: test crop side in px (default: the model's training size). ``cache``: where template embeddings
    are kept (default: memory only).
    """
    dev = resolve_device(device)
    if random_init:
        if isinstance(weights, OPFormer):
            cfg = weights.config
        else:
            path = Path(weights) if weights is not None else SHIPPED_WEIGHTS
            try:
                cfg = OPFormerConfig.from_dict(read_model_meta(path)["config"])
            except (FileNotFoundError, KeyError, DataError, ValueError) as e:
                raise DataError(f"{path}: cannot read the architecture for --random-init ({e})") from None
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            model = OPFormer(cfg)
        meta: dict[str, Any] = {"weights": "random-init"}
    else:
        model, meta = _load(weights, dev)
    model = model.to(dev).eval()
    size = int(crop_size or model.config.image_size)
    return PoseEstimator(model, crop_size=size, device=dev, config=config, cache=cache), meta
