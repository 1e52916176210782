"""OPFormer model files: safetensors weights + JSON metadata in the safetensors header (nothing is ever executed).

Header (``__metadata__``, all strings, as safetensors requires):
  ``format`` = "opformer-mf.model", ``format_version`` = "1", ``config`` = OPFormerConfig as JSON,
  ``meta`` = JSON (caller's: ``trained_on``, ``steps``, ... plus ``date`` (UTC ISO) filled in when absent),
  ``includes_backbone`` = "true" / "false", ``backbone_fingerprint`` = :func:`weights_fingerprint` of the backbone,
  ``backbone_source`` = JSON of where the backbone weights came from (file name) or null.

The frozen DINOv2 ViT-L backbone (1.2 GB) is normally left out: by default (``include_backbone=None``) it is stored
only when it was NOT loaded from a pretrained file (a random or self-trained small backbone must travel with the
model, a public DINOv2 checkpoint need not). A file without backbone needs ``load_model(..., backbone_weights=path)``,
and the loaded backbone must have the recorded fingerprint (else a clear error; ``check_backbone=False`` skips it).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from opformer_mf.files import DataError, atomic_write_bytes, read_safetensors_header

from .backbone import ViTWeightsError, check_state_dict
from .model import OPFormer, OPFormerConfig

__all__ = ["FORMAT", "FORMAT_VERSION", "ModelFileError", "load_model", "read_model_meta", "save_model",
           "weights_fingerprint"]

FORMAT = "opformer-mf.model"
FORMAT_VERSION = 1


class ModelFileError(DataError):
    """A model file is unreadable, of another format / version, or does not match its config."""


def _tensor_bytes(t: Tensor) -> memoryview:
    t = t.detach().to("cpu").contiguous().reshape(-1)
    return memoryview(t.view(torch.uint8).numpy())


def weights_fingerprint(model: nn.Module, *, include_config: bool = True) -> str:
    """SHA-256 (hex) over the config JSON (if the module has ``config.to_dict``) and every state-dict entry's name,
    dtype, shape and bytes, in sorted name order. Any weight change changes it; save/load keeps it."""
    h = hashlib.sha256()
    cfg = getattr(model, "config", None)
    if include_config and cfg is not None and hasattr(cfg, "to_dict"):
        h.update(json.dumps(cfg.to_dict(), sort_keys=True).encode())
    sd = model.state_dict()
    for name in sorted(sd):
        t = sd[name]
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(_tensor_bytes(t))
    return h.hexdigest()


def _atomic_write(path: Path, tensors: dict[str, Tensor], metadata: dict[str, str]) -> None:
    from safetensors.torch import save

    atomic_write_bytes(path, save(tensors, metadata=metadata))


def save_model(
    path: str | Path,
    model: OPFormer,
    meta: Mapping[str, Any] | None = None,
    *,
    include_backbone: bool | None = None,
    dtype: torch.dtype | None = None,
) -> Path:
    """Write ``model`` to ``path`` (``.safetensors``) atomically; ``meta`` must be JSON-serialisable.

    include_backbone: None = only when the backbone was not loaded from a pretrained file (see module doc).
    dtype: cast floating tensors (e.g. torch.bfloat16 to halve the file); None keeps them.
    """
    path = Path(path)
    source = model.backbone.weights_source
    if include_backbone is None:
        include_backbone = source is None
    user_meta = dict(meta or {})
    user_meta.setdefault("date", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    try:
        meta_json = json.dumps(user_meta, sort_keys=True)
    except TypeError as e:
        raise ModelFileError(f"{path}: meta is not JSON-serialisable ({e})") from None
    tensors = {}
    for k, v in model.state_dict().items():
        if not include_backbone and k.startswith("backbone."):
            continue
        v = v.detach().to("cpu")
        if dtype is not None and v.is_floating_point():
            v = v.to(dtype)
        tensors[k] = v.contiguous().clone()
    metadata = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "config": json.dumps(model.config.to_dict(), sort_keys=True),
        "meta": meta_json,
        "includes_backbone": "true" if include_backbone else "false",
        "backbone_fingerprint": weights_fingerprint(model.backbone),
        "backbone_source": json.dumps(source),
    }
    _atomic_write(path, tensors, metadata)
    return path


def read_model_meta(path: str | Path) -> dict[str, Any]:
    """Validated header of a model file: ``format_version``, ``config`` (dict), ``meta`` (dict), ... ."""
    header = read_safetensors_header(path, FORMAT, FORMAT_VERSION, ModelFileError, "an opformer-mf model file")
    try:
        config = json.loads(header["config"])
        meta = json.loads(header.get("meta", "{}"))
        source = json.loads(header.get("backbone_source", "null"))
    except (KeyError, json.JSONDecodeError) as e:
        raise ModelFileError(f"{path}: broken metadata header ({e})") from None
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config,
        "meta": meta,
        "includes_backbone": header.get("includes_backbone") == "true",
        "backbone_fingerprint": header.get("backbone_fingerprint"),
        "backbone_source": source,
    }


def load_model(
    path: str | Path,
    *,
    backbone_weights: str | Path | None = None,
    check_backbone: bool = True,
    device: torch.device | str = "cpu",
) -> tuple[OPFormer, dict[str, Any]]:
    """Read a model file written by :func:`save_model`. Returns (model in eval mode, header dict of
    :func:`read_model_meta` whose ``meta`` holds the training metadata)."""
    from safetensors.torch import load_file

    path = Path(path)
    header = read_model_meta(path)
    try:
        config = OPFormerConfig.from_dict(header["config"])
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"{path}: invalid config ({e})") from None
    tensors = load_file(str(path))
    model = OPFormer(config)
    expected = model.state_dict()
    if not header["includes_backbone"]:
        expected = {k: v for k, v in expected.items() if not k.startswith("backbone.")}
    try:
        check_state_dict(expected, tensors, "model weights")
    except ViTWeightsError as e:
        raise ModelFileError(f"{path}: {e}") from None
    with torch.no_grad():
        for k, t in expected.items():
            t.copy_(tensors[k].to(t.dtype))
    if not header["includes_backbone"]:
        if backbone_weights is None:
            src = header["backbone_source"] or {}
            raise ModelFileError(
                f"{path}: saved without its backbone ({config.backbone.name}, from {src.get('name', 'unknown')}); "
                f"pass backbone_weights=<local DINOv2 / timm checkpoint>"
            )
        model.backbone.load_pretrained(backbone_weights)
        want = header["backbone_fingerprint"]
        if check_backbone and want and weights_fingerprint(model.backbone) != want:
            raise ModelFileError(
                f"{path}: backbone weights {backbone_weights} differ from the ones this model was trained with "
                f"(fingerprint {want[:16]}...); pass the same checkpoint or check_backbone=False"
            )
    else:
        model.backbone.weights_source = header["backbone_source"]
    return model.to(device).eval(), header
