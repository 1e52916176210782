"""On-disk training data: the folder index, per-object template caches and sample shards (all safetensors + JSON).

Per object, the templates (icosphere level 2 = 162 views by default, ``templates_from_mesh``) are rendered once and
cached in ``templates/obj_XXXXXX.safetensors``: RGB + mask at full resolution and, per 14 x 14 patch, what training
needs: the model's patch NOCS / foreground (``patchify_template_nocs``, for the 3D RoPE and the key mask) and the
supervision points (``supervision.patch_points``). Full-resolution template NOCS are not kept.

Layout of a data folder (every file written atomically; a rerun of the generator skips what exists)::

    index.json                      format, settings, shard list (written last)
    objects.json                    object table: source, family, normalisation frame (mm), diameter
    templates/obj_000000.safetensors
    meshes/obj_000000.npz           the built mesh (mm), so scene rendering does not rebuild / re-read it
    shards/shard_00000.safetensors  N samples: rgb u8 [N,S,S,3], nocs f16 [N,S,S,3], mask bool [N,S,S], obj, K,
                                    pose (T_crop_from_obj), K_scene, R_crop_from_cam, box, visib_fract, image_id
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from opformer_mf.files import atomic_write_bytes, read_json, read_safetensors_header
from opformer_mf.geometry import camera_centers, icosphere
from opformer_mf.synthetic.objects import ObjectEntry, SyntheticDataError
from opformer_mf.synthetic.scenes import PATCH, DataConfig

from opformer_mf.estimator.training.supervision import patch_points

__all__ = ["DATA_FORMAT", "FORMAT_VERSION", "SAMPLE_KEYS", "SHARD_FORMAT", "TEMPLATES_FORMAT", "TemplateStore",
           "TrainDataError", "read_header", "read_index", "read_shard", "render_object_templates", "shard_path",
           "template_path", "write_shard", "write_templates"]

DATA_FORMAT = "opformer-mf.train-data"
SHARD_FORMAT = "opformer-mf.train-shard"
TEMPLATES_FORMAT = "opformer-mf.train-templates"
FORMAT_VERSION = 1


class TrainDataError(SyntheticDataError):
    """A training-data folder / file is missing, corrupt or of another format; the message names the file."""


def _view_dirs(poses: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Unit directions from the object centre to each camera centre, in the object frame.  # [N, 3]"""
    d = camera_centers(poses) - center[None]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def render_object_templates(mesh, entry: ObjectEntry, level: int, size: int, renderer=None) -> dict[str, np.ndarray]:
    """Templates of one object + per-patch training data (see module doc). Fills ``entry.center/radius``."""
    from opformer_mf.templates.cad import templates_from_mesh

    from opformer_mf.estimator.model import patchify_template_nocs

    ts = templates_from_mesh(mesh, obj_id=entry.index + 1, level=level, size=size, renderer=renderer, progress=False)
    entry.center = [float(v) for v in ts.frame.center]
    entry.radius = float(ts.frame.radius)
    n = len(ts)
    nocs_t = torch.from_numpy(np.ascontiguousarray(ts.nocs))  # [N, H, W, 3]
    mask_t = torch.from_numpy(np.ascontiguousarray(ts.mask))
    pn, fg = patchify_template_nocs(nocs_t.permute(0, 3, 1, 2), mask_t, PATCH)
    pts, valid, _ = patch_points(nocs_t, mask_t, ts.frame.center, ts.frame.radius, PATCH)
    p = (size // PATCH) ** 2
    return {
        "rgb": np.ascontiguousarray(ts.rgb),
        "mask": np.ascontiguousarray(ts.mask),
        "patch_nocs": pn.reshape(n, p, 3).numpy().astype(np.float32),
        "patch_fg": fg.reshape(n, p).numpy(),
        "patch_points": pts.numpy().astype(np.float32),
        "patch_valid": valid.numpy(),
        "poses": ts.poses.astype(np.float64),
        "K": ts.K[0].astype(np.float64),
        "view_dirs": _view_dirs(ts.poses, ts.frame.center),
        "neighbours": icosphere(level).neighbour_array(),
    }


def _atomic_safetensors(path: Path, arrays: dict[str, np.ndarray], metadata: dict[str, str]) -> None:
    from safetensors.numpy import save

    atomic_write_bytes(path, save({k: np.ascontiguousarray(v) for k, v in arrays.items()}, metadata=metadata))


def template_path(root: str | os.PathLike, index: int) -> Path:
    return Path(root) / "templates" / f"obj_{index:06d}.safetensors"


def write_templates(path: Path, arrays: dict[str, np.ndarray], entry: ObjectEntry, level: int, size: int) -> None:
    meta = {"format": TEMPLATES_FORMAT, "format_version": str(FORMAT_VERSION),
            "object": json.dumps(dataclasses.asdict(entry)), "level": str(level), "size": str(size),
            "patch": str(PATCH)}  # fmt: skip
    _atomic_safetensors(path, arrays, meta)


def read_header(path: Path, fmt: str) -> dict[str, str]:
    return read_safetensors_header(path, fmt, FORMAT_VERSION, TrainDataError)


class TemplateStore:
    """Reads an object's templates from the cache, only the views asked for (safetensors slices, memory-mapped)."""

    def __init__(self, root: str | os.PathLike, max_open: int = 64) -> None:
        self.root = Path(root)
        self._meta: dict[int, dict[str, Any]] = {}
        self._handles: OrderedDict[int, Any] = OrderedDict()
        self.max_open = int(max_open)

    def _handle(self, obj: int):
        from safetensors import safe_open

        h = self._handles.get(obj)
        if h is None:
            path = template_path(self.root, obj)
            read_header(path, TEMPLATES_FORMAT)
            h = safe_open(str(path), framework="np")
            self._handles[obj] = h
            while len(self._handles) > self.max_open:
                self._handles.popitem(last=False)
        else:
            self._handles.move_to_end(obj)
        return h

    def meta(self, obj: int) -> dict[str, Any]:
        """Small per-object arrays: view_dirs [N, 3], poses [N, 4, 4], K, neighbours, frame, level, size."""
        m = self._meta.get(obj)
        if m is None:
            h = self._handle(obj)
            md = h.metadata()
            entry = ObjectEntry.from_dict(json.loads(md["object"]))
            m = {"view_dirs": h.get_tensor("view_dirs"), "poses": h.get_tensor("poses"), "K": h.get_tensor("K"),
                 "neighbours": h.get_tensor("neighbours"), "entry": entry, "frame": entry.frame,
                 "level": int(md["level"]), "size": int(md["size"])}  # fmt: skip
            m["n"] = len(m["view_dirs"])
            self._meta[obj] = m
        return m

    def load(self, obj: int, views: Sequence[int]) -> dict[str, np.ndarray]:
        h = self._handle(obj)
        out: dict[str, list[np.ndarray]] = {k: [] for k in ("rgb", "patch_nocs", "patch_fg", "patch_points",
                                                               "patch_valid")}  # fmt: skip
        for v in views:
            v = int(v)
            for k in out:
                out[k].append(h.get_slice(k)[v : v + 1])
        return {k: np.concatenate(v) for k, v in out.items()}


SAMPLE_KEYS = ("rgb", "nocs", "mask", "obj", "K", "pose", "K_scene", "R_crop_from_cam", "box", "visib_fract",
               "image_id")  # fmt: skip


def shard_path(root: str | os.PathLike, j: int) -> Path:
    return Path(root) / "shards" / f"shard_{j:05d}.safetensors"


def write_shard(path: Path, samples: list[dict[str, Any]], n_images: int, size: int) -> None:
    if samples:
        arrays = {k: np.stack([s[k] for s in samples]) for k in SAMPLE_KEYS}
    else:  # a shard whose scenes gave nothing still marks its images as done
        arrays = {"rgb": np.zeros((0, size, size, 3), np.uint8), "nocs": np.zeros((0, size, size, 3), np.float16),
                  "mask": np.zeros((0, size, size), bool), "obj": np.zeros(0, np.int64), "K": np.zeros((0, 3, 3)),
                  "pose": np.zeros((0, 4, 4)), "K_scene": np.zeros((0, 3, 3)), "R_crop_from_cam": np.zeros((0, 3, 3)),
                  "box": np.zeros((0, 4)), "visib_fract": np.zeros(0, np.float32),
                  "image_id": np.zeros(0, np.int64)}  # fmt: skip
    meta = {"format": SHARD_FORMAT, "format_version": str(FORMAT_VERSION), "samples": str(len(samples)),
            "images": str(n_images), "size": str(size)}  # fmt: skip
    _atomic_safetensors(path, arrays, meta)


def read_shard(path: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    read_header(path, SHARD_FORMAT)
    arrays = load_file(str(path))
    missing = [k for k in SAMPLE_KEYS if k not in arrays]
    if missing:
        raise TrainDataError(f"{path}: missing arrays {missing}")
    n = len(arrays["rgb"])
    bad = [k for k in SAMPLE_KEYS if len(arrays[k]) != n]
    if bad:
        raise TrainDataError(f"{path}: arrays {bad} do not hold {n} samples")
    return arrays


def read_index(root: str | os.PathLike) -> dict[str, Any]:
    """index.json of a data folder (validated), with ``objects`` (list of ObjectEntry) attached."""
    root = Path(root)
    path = root / "index.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a training-data folder (no index.json; run opformer-mf "
                                f"train-data --out {root} ...)")  # fmt: skip
    index = read_json(path, "training-data index")
    if index.get("format") != DATA_FORMAT or index.get("format_version") != FORMAT_VERSION:
        raise TrainDataError(f"{path}: format {index.get('format')!r} v{index.get('format_version')}, expected "
                             f"{DATA_FORMAT!r} v{FORMAT_VERSION}")  # fmt: skip
    objs = read_json(root / "objects.json", "training-data object table")["objects"]
    index["objects"] = [ObjectEntry.from_dict(o) for o in objs]
    index["config"] = DataConfig.from_dict(index["config"])
    return index
