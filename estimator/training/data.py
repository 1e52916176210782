"""OPFormer training data: MegaPose-style synthetic crops with exact per-pixel object coordinates, sharded on disk.

Objects come from a folder of meshes (GSO ``*/meshes/model.obj``, ShapeNet ``*/models/model_normalized.obj``, or a
flat folder of mesh files) or are generated procedurally (``make_textured_object`` with one seed per object: boxes,
cylinders, bumpy blobs, tori and composites, each with its own random texture, plus a random tint / contrast /
gamma of that texture as the "material"; the renderer is Lambertian).

One training IMAGE is a scene of 1-4 objects at random poses (uniform rotations, bounding-sphere centres projecting
inside a 640 x 480 camera at depths giving 15-60% of the image height), 0-2 random occluders (procedural objects from
a separate pool placed between the camera and a target), a random light. Its SAMPLES are crops around up to
``crops_per_image`` targets with >= 30% of their silhouette visible (measured on a half-resolution render of the
scene, like the visible-mask box): the box is jittered (centre shift N(0, 0.08) x box size, log-scale N(0, 0.1)),
``geometry.crop_camera`` turns it into an S x S virtual camera (pad 1.2, as inference), and the scene is RENDERED
AGAIN in that camera (exact pixels, no resampling of the NOCS/instance maps) over a random background (procedural
clutter or a random crop of an image of ``--backgrounds``). Crop pixels outside the original image are black, as in
an inference crop of an object at the image border. Per crop we keep the RGB
(uint8), the target's NOCS (float16, its own frame; 0 off the target) and its VISIBLE mask (instance == target), the
crop camera and pose. Appearance augmentation (colour, blur, resolution, noise) happens when samples are read, so the
stored data stay clean.

Per object, 162 templates (icosphere level 2, ``templates_from_mesh``) are rendered once and cached in
``templates/obj_XXXXXX.safetensors``: RGB + mask at full resolution and, per 14 x 14 patch, what training needs: the
model's patch NOCS / foreground (``patchify_template_nocs``, for the 3D RoPE and the key mask) and the supervision
points (``supervision.patch_points``). Full-resolution template NOCS are not kept (49 MB per object at 224 px).

Layout of a data folder (every file written atomically; a rerun of the CLI skips what exists, so it resumes)::

    index.json                      format, settings, shard list (written last)
    objects.json                    object table: source, normalisation frame (mm), diameter
    templates/obj_000000.safetensors
    meshes/obj_000000.npz           the built mesh (mm), so scene rendering does not rebuild / re-read it
    shards/shard_00000.safetensors  N samples: rgb u8 [N,S,S,3], nocs f16 [N,S,S,3], mask bool [N,S,S], obj, K,
                                    pose (T_crop_from_obj), K_scene, R_crop_from_cam, box, visib_fract, image_id

Reading: :class:`ShardedTrainingSet` (an IterableDataset that splits shards, or samples when shards are few, over
distributed ranks x DataLoader workers, and loops forever) yields training items: augmented crop, its patch points,
and K templates of its object (the nearest views plus random others) with their patch data. :class:`OnlineTrainingSet`
renders the same samples on the fly in the workers instead (templates still from the cache).

Generation runs on the CPU (EGL + Mesa llvmpipe) and on a GPU (NVIDIA EGL) with the same code; ``--workers`` renders
in parallel processes (each with its own GL context; ``--egl-devices`` spreads them over GPUs).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
import tempfile
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import IterableDataset, get_worker_info

from opformer_mf.files import atomic_write_bytes
from opformer_mf.geometry import crop_camera, icosphere, make_K, pose_to_crop, random_rotation, warp_to_crop
from opformer_mf.nocs import ObjectFrame

from opformer_mf.estimator.training.supervision import DEFAULT_MIN_FRACTION, DEFAULT_TOL_FACTOR, patch_points

__all__ = [
    "DATA_FORMAT",
    "DataConfig",
    "ItemConfig",
    "ObjectEntry",
    "OnlineTrainingSet",
    "SceneGenerator",
    "ShardedTrainingSet",
    "TemplateStore",
    "TrainDataError",
    "augment_image",
    "build_object_table",
    "find_meshes",
    "generate",
    "load_object_mesh",
    "main",
    "mesh_cache_path",
    "read_mesh_cache",
    "write_mesh_cache",
    "read_index",
    "make_item",
    "read_shard",
    "render_object_templates",
    "select_templates",
]

log = logging.getLogger(__name__)

DATA_FORMAT = "opformer-mf.train-data"
SHARD_FORMAT = "opformer-mf.train-shard"
TEMPLATES_FORMAT = "opformer-mf.train-templates"
FORMAT_VERSION = 1
PATCH = 14
MESH_EXTS = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
OCCLUDER_SEED = 2_000_000  # procedural occluders: seeds disjoint from training (0..) and validation (1e6..) objects


class TrainDataError(ValueError):
    """A training-data folder / file is missing, corrupt or of another format; the message names the file."""


# ==================================================================================================================
# configuration
# ==================================================================================================================
@dataclass
class DataConfig:
    size: int = 224  # crop and template side (px), a multiple of 14
    scene_width: int = 640
    scene_height: int = 480
    focal_range: tuple[float, float] = (500.0, 800.0)  # px at 640 px width (scaled with scene_width)
    objects_per_image: tuple[int, int] = (1, 4)  # inclusive
    occluders_per_image: tuple[int, int] = (0, 2)  # inclusive
    crops_per_image: int = 2  # samples taken from one scene (visible targets, random order)
    min_visib_fract: float = 0.3  # visible / full silhouette of a target
    min_visib_px: int = 150  # visible pixels of a target in the scene image (full resolution)
    visib_scale: float = 0.5  # boxes / visibility are measured on a render at this fraction of the scene size
    apparent_size: tuple[float, float] = (0.15, 0.6)  # bounding-sphere diameter / image height
    box_shift: float = 0.08  # std of the box-centre jitter, x box size
    box_scale: float = 0.1  # std of the log box-size jitter
    crop_pad: float = 1.2  # as EstimatorConfig.crop_pad
    template_level: int = 2  # icosphere level of the templates: 2 = 162 views
    diameter_mm: tuple[float, float] = (60.0, 300.0)  # procedural sizes; meshes outside it are rescaled into it
    backgrounds: str | None = None  # folder of images for backgrounds (default: procedural clutter)
    occluder_pool: int = 16  # procedural occluder meshes per process
    objects_per_shard: int = 32  # distinct objects a shard draws from (mesh / template locality)
    shard_images: int = 128  # scene images per shard
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("focal_range", "objects_per_image", "occluders_per_image", "apparent_size", "diameter_mm"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.size % PATCH or self.size <= 0:
            raise ValueError(f"DataConfig.size {self.size} is not a positive multiple of {PATCH}")
        if self.objects_per_image[0] < 1 or self.objects_per_image[1] < self.objects_per_image[0]:
            raise ValueError(f"DataConfig.objects_per_image {self.objects_per_image} must be 1 <= lo <= hi")
        if self.crops_per_image < 1 or self.shard_images < 1:
            raise ValueError("DataConfig: crops_per_image and shard_images must be >= 1")
        if not 0 <= self.template_level <= 3:
            raise ValueError(f"DataConfig.template_level must be 0..3, got {self.template_level}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DataConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


# ==================================================================================================================
# objects
# ==================================================================================================================
@dataclass
class ObjectEntry:
    index: int  # position in the table (= template file number)
    name: str
    source: str  # "procedural" | "mesh"
    seed: int = 0  # procedural seed / rng seed of the material and scale
    path: str = ""  # mesh file (source "mesh")
    diameter_mm: float = 0.0  # procedural: bounding-sphere diameter asked for; mesh: filled after loading
    scale: float = 1.0  # applied to a loaded mesh (mm after units="auto")
    center: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # normalisation frame (mm), filled at render
    radius: float = 0.0
    failed: str = ""  # why the object is unusable (unreadable mesh, ...); such objects are never sampled

    @property
    def frame(self) -> ObjectFrame:
        return ObjectFrame(np.asarray(self.center, np.float64), float(self.radius))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObjectEntry:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


def find_meshes(folder: str | os.PathLike) -> list[Path]:
    """Mesh files of a model folder: GSO (``*/meshes/model.obj``), ShapeNet (``*/models/model_normalized.obj``,
    also one category level deeper), else every mesh file directly in the folder (or one level down)."""
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: mesh folder not found")
    for pattern in ("*/meshes/model.obj", "*/models/model_normalized.obj", "*/*/models/model_normalized.obj"):
        found = sorted(root.glob(pattern))
        if found:
            return found
    found = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTS)
    if not found:
        found = sorted(p for p in root.glob("*/*") if p.is_file() and p.suffix.lower() in MESH_EXTS)
    if not found:
        raise TrainDataError(f"{root}: no meshes found (looked for GSO */meshes/model.obj, ShapeNet "
                             f"*/models/model_normalized.obj and {'/'.join(MESH_EXTS)} files)")  # fmt: skip
    return found


def build_object_table(n_objects: int, meshes: str | os.PathLike | None = None, seed: int = 0,
                       diameter_mm: tuple[float, float] = (60.0, 300.0)) -> list[ObjectEntry]:  # fmt: skip
    """Object table: ``n_objects`` procedural objects (seeds ``seed .. seed + n - 1``), or a random subset of
    ``n_objects`` meshes of ``meshes`` (all of them when n_objects <= 0 or exceeds the count)."""
    rng = np.random.default_rng([seed, 7])
    if meshes is None:
        if n_objects < 1:
            raise ValueError("need --objects >= 1 for procedural objects")
        return [ObjectEntry(i, f"procedural_{seed + i}", "procedural", seed=seed + i,
                            diameter_mm=float(rng.uniform(*diameter_mm))) for i in range(n_objects)]  # fmt: skip
    paths = find_meshes(meshes)
    if 0 < n_objects < len(paths):
        paths = [paths[i] for i in sorted(rng.choice(len(paths), n_objects, replace=False))]
    root = Path(meshes)
    out = []
    for i, p in enumerate(paths):
        rel = p.relative_to(root)
        name = rel.parts[0] if len(rel.parts) > 1 else p.stem
        out.append(ObjectEntry(i, name, "mesh", seed=seed + i, path=str(p.resolve()),
                               diameter_mm=float(rng.uniform(*diameter_mm))))  # fmt: skip
    return out


def _vary_texture(tex: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-object "material": tint, contrast, gamma and sometimes desaturation of the albedo texture."""
    t = tex.astype(np.float32) / 255.0
    t = t * rng.uniform(0.75, 1.15, 3)[None, None]
    mean = t.mean()
    t = (t - mean) * rng.uniform(0.7, 1.3) + mean
    if rng.random() < 0.2:
        t = 0.5 * t + 0.5 * t.mean(-1, keepdims=True)
    t = np.clip(t, 0, 1) ** rng.uniform(0.7, 1.4)
    return np.clip(t * 255.0 + 0.5, 0, 255).astype(np.uint8)


def load_object_mesh(entry: ObjectEntry, diameter_mm: tuple[float, float] = (60.0, 300.0)):
    """The entry's Mesh in mm. Procedural: ``make_textured_object(seed, size_mm=diameter)`` with a varied texture.
    Mesh files: ``load_mesh(units="auto")``, rescaled to the entry's diameter when its size is outside the range
    (ShapeNet's unit-size models, broken units); records ``scale`` / ``diameter_mm`` on the entry."""
    from opformer_mf.templates.mesh import Mesh, load_mesh
    from opformer_mf.synthetic.procedural import make_textured_object

    rng = np.random.default_rng([entry.seed, 11])
    if entry.source == "procedural":
        faces = int(rng.integers(2000, 9000))
        m = make_textured_object(entry.seed, size_mm=entry.diameter_mm, faces_target=faces, texture_size=512)
        return Mesh(m.vertices, m.faces, None, m.uvs, _vary_texture(m.texture, rng), name=m.name)
    if entry.source != "mesh":
        raise TrainDataError(f"object {entry.index}: unknown source {entry.source!r}")
    mesh = load_mesh(entry.path, units="auto")
    d = 2.0 * mesh.bounding_radius()
    lo, hi = diameter_mm
    scale = entry.scale if entry.scale != 1.0 else (1.0 if lo <= d <= hi else entry.diameter_mm / d)
    if scale != 1.0:
        S = np.diag([scale, scale, scale, 1.0])
        mesh = mesh.transformed(S)
    entry.scale = float(scale)
    entry.diameter_mm = float(2.0 * mesh.bounding_radius())
    return mesh


# ==================================================================================================================
# templates
# ==================================================================================================================
def _view_dirs(poses: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Unit directions from the object centre to each camera centre, in the object frame.  # [N, 3]"""
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    cam = -np.einsum("nji,nj->ni", R, t)  # -R^T t
    d = cam - center[None]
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


def mesh_cache_path(root: str | os.PathLike, index: int) -> Path:
    """``<root>/obj_XXXXXX.npz``; ``root`` is a data folder's ``meshes/``."""
    return Path(root) / f"obj_{index:06d}.npz"


def write_mesh_cache(path: Path, mesh) -> None:
    """The built mesh (mm, after scaling / material variation) as a plain .npz, written atomically."""
    arrays = {"vertices": mesh.vertices, "faces": mesh.faces}
    for k in ("vertex_colors", "uvs", "texture"):
        if getattr(mesh, k) is not None:
            arrays[k] = getattr(mesh, k)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_mesh_cache(path: Path):
    """Mesh from :func:`write_mesh_cache`, or None when the file is unreadable (the caller rebuilds it)."""
    from opformer_mf.templates.mesh import Mesh

    try:
        with np.load(path, allow_pickle=False) as z:
            return Mesh(z["vertices"], z["faces"], z["vertex_colors"] if "vertex_colors" in z else None,
                        z["uvs"] if "uvs" in z else None, z["texture"] if "texture" in z else None, name=path.stem)  # fmt: skip
    except (OSError, ValueError, KeyError) as e:
        log.warning("%s: unreadable mesh cache (%s); rebuilding the mesh", path, e)
        return None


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


def _read_header(path: Path, fmt: str) -> dict[str, str]:
    from safetensors import safe_open

    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        with safe_open(str(path), framework="np") as f:
            meta = f.metadata() or {}
    except Exception as e:
        raise TrainDataError(f"{path}: not a readable safetensors file ({e})") from None
    if meta.get("format") != fmt:
        raise TrainDataError(f"{path}: format {meta.get('format')!r}, expected {fmt!r}")
    if meta.get("format_version") != str(FORMAT_VERSION):
        raise TrainDataError(f"{path}: format version {meta.get('format_version')!r}, this code reads {FORMAT_VERSION}")
    return meta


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
            _read_header(path, TEMPLATES_FORMAT)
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


def select_templates(view_dir: np.ndarray, view_dirs: np.ndarray, k: int, n_near: int,
                     rng: np.random.Generator) -> np.ndarray:  # fmt: skip
    """``n_near`` views nearest to ``view_dir`` (object frame) plus ``k - n_near`` random others, shuffled. # [k]"""
    n = len(view_dirs)
    if k > n:
        raise ValueError(f"select_templates: {k} templates asked for, the object has {n}")
    n_near = min(max(int(n_near), 0), k)
    order = np.argsort(-(view_dirs @ np.asarray(view_dir, np.float64)), kind="stable")
    near = order[:n_near]
    rest = rng.choice(order[n_near:], k - n_near, replace=False) if k > n_near else np.zeros(0, np.int64)
    sel = np.concatenate([near, rest]).astype(np.int64)
    return sel[rng.permutation(k)]


# ==================================================================================================================
# scenes
# ==================================================================================================================
def _pose(R: np.ndarray, center_obj: np.ndarray, position_cam: np.ndarray) -> np.ndarray:
    """T_cam_from_obj with rotation R that puts the object's frame centre at ``position_cam``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = position_cam - R @ center_obj
    return T


def _mask_box(mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask)
    return np.array([u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1], np.float64)


class _Backgrounds:
    """Background images for crops: random crops of a folder's images, or procedural clutter / pattern images."""

    def __init__(self, folder: str | None, rng: np.random.Generator, pool: int = 8) -> None:
        self.files: list[Path] = []
        if folder:
            root = Path(folder)
            if not root.is_dir():
                raise FileNotFoundError(f"{root}: backgrounds folder not found")
            self.files = sorted(p for p in root.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
            if not self.files:
                raise TrainDataError(f"{root}: no .jpg / .png images for backgrounds")
        self.rng = rng
        self.pool: list[np.ndarray] = []
        self.pool_size = pool

    def _new(self, size: int) -> np.ndarray:
        import cv2

        if self.files:
            from opformer_mf.files import read_image

            for _ in range(5):
                try:
                    img = read_image(self.files[int(self.rng.integers(len(self.files)))])
                    break
                except (ValueError, OSError) as e:  # a broken file must not stop generation
                    log.warning("background skipped: %s", e)
            else:
                raise TrainDataError("5 background images in a row could not be read")
            h, w = img.shape[:2]
            s = int(min(h, w) * self.rng.uniform(0.3, 1.0))
            y0, x0 = int(self.rng.integers(h - s + 1)), int(self.rng.integers(w - s + 1))
            return cv2.resize(img[y0 : y0 + s, x0 : x0 + s], (size, size), interpolation=cv2.INTER_AREA)
        if self.rng.random() < 0.6:
            from opformer_mf.synthetic.capture import random_background

            return random_background(self.rng, size, size)
        from opformer_mf.synthetic.procedural import make_texture

        return cv2.resize(make_texture(self.rng, 256), (size, size), interpolation=cv2.INTER_LINEAR)

    def get(self, size: int) -> np.ndarray:
        """[size, size, 3] uint8; procedural ones are reused from a small pool with random flips / rolls / tints."""
        if self.files:
            return self._new(size)
        if len(self.pool) < self.pool_size or self.rng.random() < 0.25:
            img = self._new(size)
            if len(self.pool) < self.pool_size:
                self.pool.append(img)
            else:
                self.pool[int(self.rng.integers(len(self.pool)))] = img
        img = self.pool[int(self.rng.integers(len(self.pool)))]
        if img.shape[0] != size:
            import cv2

            img = cv2.resize(img, (size, size))
        img = np.rot90(img, int(self.rng.integers(4)))
        if self.rng.random() < 0.5:
            img = img[:, ::-1]
        img = np.roll(img, (int(self.rng.integers(size)), int(self.rng.integers(size))), axis=(0, 1))
        tint = self.rng.uniform(0.7, 1.2, 3)
        return np.clip(img.astype(np.float32) * tint, 0, 255).astype(np.uint8)


class SceneGenerator:
    """Renders scenes and their training crops. One per process (it owns a GL context).

    One S x S renderer does both renders: the visibility pass draws the whole scene camera shrunk into its top-left
    ``visib_scale`` x (W, H) corner (at most S x S), so every mesh is uploaded once. ``mesh_dir``: a cache of built
    meshes (``meshes/obj_XXXXXX.npz``, written by the CLI's template pass), much faster than rebuilding a procedural
    object or re-reading a textured mesh file.
    """

    def __init__(self, objects: Sequence[ObjectEntry], config: DataConfig, seed: int = 0, egl_device: int = 0,
                 max_meshes: int = 48, mesh_dir: str | os.PathLike | None = None) -> None:  # fmt: skip
        from opformer_mf.templates.renderer import Renderer

        self.cfg = config
        self.objects = [o for o in objects if not o.failed]
        if not self.objects:
            raise TrainDataError("no usable object in the object table")
        self.rng = np.random.default_rng([config.seed, seed, 3])
        W, H, S = config.scene_width, config.scene_height, config.size
        self.vs = min(float(config.visib_scale), S / W, S / H)
        self.visib_size = (max(1, int(W * self.vs)), max(1, int(H * self.vs)))
        self.renderer = Renderer(S, S, device_index=egl_device, max_cached_meshes=max_meshes + config.occluder_pool + 8)
        self.backgrounds = _Backgrounds(config.backgrounds, self.rng)
        self._meshes: OrderedDict[int, Any] = OrderedDict()
        self.max_meshes = int(max_meshes)
        self.mesh_dir = Path(mesh_dir) if mesh_dir is not None else None
        self._occluders: dict[int, Any] = {}
        self.gl_renderer = self.renderer.gl_renderer

    def close(self) -> None:
        self.renderer.close()

    def mesh(self, entry: ObjectEntry):
        m = self._meshes.get(entry.index)
        if m is None:
            path = mesh_cache_path(self.mesh_dir, entry.index) if self.mesh_dir is not None else None
            m = read_mesh_cache(path) if path is not None and path.is_file() else None
            if m is None:
                m = load_object_mesh(entry, self.cfg.diameter_mm)
            self._meshes[entry.index] = m
            while len(self._meshes) > self.max_meshes:
                self.renderer.forget(self._meshes.popitem(last=False)[1])
        else:
            self._meshes.move_to_end(entry.index)
        return m

    def occluder(self):
        """One of ``occluder_pool`` fixed procedural occluders (the same in every process: seeds 2e6 + k)."""
        from opformer_mf.synthetic.procedural import make_textured_object

        k = int(self.rng.integers(self.cfg.occluder_pool))
        m = self._occluders.get(k)
        if m is None:
            size = float(np.random.default_rng([OCCLUDER_SEED, k]).uniform(30.0, 200.0))
            m = self._occluders[k] = make_textured_object(OCCLUDER_SEED + k, size_mm=size, faces_target=2000,
                                                          texture_size=256)  # fmt: skip
        return m

    def scene_camera(self) -> np.ndarray:
        c, r = self.cfg, self.rng
        f = r.uniform(*c.focal_range) * c.scene_width / 640.0
        return make_K(f, f, (c.scene_width - 1) / 2 + r.uniform(-10, 10), (c.scene_height - 1) / 2 + r.uniform(-10, 10))

    def samples(self, objects: Sequence[ObjectEntry] | None = None, image_id: int = 0) -> list[dict[str, Any]]:
        """One scene -> up to ``crops_per_image`` training samples (possibly none: every target too occluded)."""
        from opformer_mf.templates.renderer import Light

        c, rng = self.cfg, self.rng
        pool = list(objects) if objects is not None else self.objects
        W, H, S = c.scene_width, c.scene_height, c.size
        K = self.scene_camera()
        f = K[0, 0]
        n = int(rng.integers(c.objects_per_image[0], c.objects_per_image[1] + 1))
        chosen = [pool[i] for i in rng.choice(len(pool), min(n, len(pool)), replace=False)]
        meshes, poses, entries, radii = [], [], [], []
        for e in chosen:
            m = self.mesh(e)
            center, radius = m.bbox_center(), m.bounding_radius()
            z = f * 2 * radius / (rng.uniform(*c.apparent_size) * H)
            u, v = rng.uniform(0.1 * W, 0.9 * W), rng.uniform(0.1 * H, 0.9 * H)
            p = np.array([(u - K[0, 2]) / f * z, (v - K[1, 2]) / f * z, z])
            meshes.append(m)
            poses.append(_pose(random_rotation(rng), center, p))
            entries.append(e)
            radii.append(radius)
        n_targets = len(meshes)
        for _ in range(int(rng.integers(c.occluders_per_image[0], c.occluders_per_image[1] + 1))):
            j = int(rng.integers(n_targets))
            occ = self.occluder()
            oc, orad = occ.bbox_center(), occ.bounding_radius()
            tgt = poses[j][:3, :3] @ meshes[j].bbox_center() + poses[j][:3, 3]
            target_px = f * 2 * radii[j] / tgt[2]
            z = f * 2 * orad / max(target_px * rng.uniform(0.3, 0.9), 1.0)
            z = min(z, tgt[2] - radii[j] - orad)
            if z < max(4 * orad, 50.0):
                continue  # would have to sit on the camera
            off = rng.normal(0, 0.5, 2) * target_px
            u, v = f * tgt[0] / tgt[2] + K[0, 2] + off[0], f * tgt[1] / tgt[2] + K[1, 2] + off[1]
            p = np.array([(u - K[0, 2]) / f * z, (v - K[1, 2]) / f * z, z])
            meshes.append(occ)
            poses.append(_pose(random_rotation(rng), oc, p))
        light = Light.random(rng)
        # Visibility / boxes at reduced resolution: pixel i there covers full-resolution pixels [i / vs, (i + 1) / vs),
        # drawn into the top-left Wv x Hv corner of the S x S renderer (the rest, outside the image, is dropped).
        vs = self.vs
        Wv, Hv = self.visib_size
        Kv = K.copy()
        Kv[:2] *= vs
        Kv[0, 2], Kv[1, 2] = (K[0, 2] + 0.5) * vs - 0.5, (K[1, 2] + 0.5) * vs - 0.5
        instance = self.renderer.render_scene(meshes, poses, Kv).instance[:Hv, :Wv]
        order = rng.permutation(n_targets)
        out: list[dict[str, Any]] = []
        for j in order:
            if len(out) >= c.crops_per_image:
                break
            visib = instance == j
            n_vis = int(visib.sum())
            if n_vis < c.min_visib_px * vs * vs:
                continue
            full = int((self.renderer.render_depth(meshes[j], Kv, poses[j])[0, :Hv, :Wv] > 0).sum())
            vf = n_vis / max(full, 1)
            if vf < c.min_visib_fract:
                continue
            s = self._crop_sample(meshes, poses, int(j), entries[j], K, _mask_box(visib) / vs, light, vf, image_id)
            if s is not None:
                out.append(s)
        return out

    def _crop_sample(self, meshes, poses, j: int, entry: ObjectEntry, K: np.ndarray, box: np.ndarray, light,
                     visib_fract: float, image_id: int) -> dict[str, Any] | None:  # fmt: skip
        import cv2

        from opformer_mf.templates.renderer import Light

        c, rng = self.cfg, self.rng
        S, W, H = c.size, c.scene_width, c.scene_height
        x, y, w, h = box
        cx, cy = x + w / 2 + rng.normal(0, c.box_shift) * w, y + h / 2 + rng.normal(0, c.box_shift) * h
        s = math.exp(rng.normal(0, c.box_scale))
        w2, h2 = w * s * math.exp(rng.normal(0, 0.03)), h * s * math.exp(rng.normal(0, 0.03))
        jbox = np.array([cx - w2 / 2, cy - h2 / 2, w2, h2])
        crop = crop_camera(K, jbox, size=S, pad=c.crop_pad)
        R = crop.R_crop_from_cam
        poses_c = [pose_to_crop(T, crop) for T in poses]
        light_c = Light(R @ light.direction, light.ambient, light.diffuse, light.colour)
        bg = self.backgrounds.get(S)
        out = self.renderer.render_scene(meshes, poses_c, crop.K, light=light_c, background=bg)
        inside = warp_to_crop(np.ones((H, W), np.uint8), crop, interpolation=cv2.INTER_NEAREST) > 0
        rgb = np.where(inside[..., None], out.rgb, 0).astype(np.uint8)
        mask = (out.instance == j) & inside
        if mask.sum() < 0.02 * S * S:
            return None
        # The templates' normalisation (templates_from_mesh: bbox centre, bounding radius of the same mesh).
        center, radius = meshes[j].bbox_center(), meshes[j].bounding_radius()
        nocs = np.clip((out.xyz - center) / (2 * radius) + 0.5, 0.0, 1.0) * mask[..., None]
        return {
            "rgb": rgb,
            "nocs": nocs.astype(np.float16),
            "mask": mask,
            "obj": np.int64(entry.index),
            "K": crop.K.astype(np.float64),
            "pose": poses_c[j].astype(np.float64),
            "K_scene": K.astype(np.float64),
            "R_crop_from_cam": R.astype(np.float64),
            "box": jbox.astype(np.float64),
            "visib_fract": np.float32(visib_fract),
            "image_id": np.int64(image_id),
        }


# ==================================================================================================================
# shards
# ==================================================================================================================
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
                  "box": np.zeros((0, 4)), "visib_fract": np.zeros(0, np.float32), "image_id": np.zeros(0, np.int64)}  # fmt: skip
    meta = {"format": SHARD_FORMAT, "format_version": str(FORMAT_VERSION), "samples": str(len(samples)),
            "images": str(n_images), "size": str(size)}  # fmt: skip
    _atomic_safetensors(path, arrays, meta)


def read_shard(path: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    _read_header(path, SHARD_FORMAT)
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
        raise FileNotFoundError(f"{path}: not a training-data folder (no index.json; run python -m "
                                f"opformer_mf.estimator.training.data --out {root} ...)")  # fmt: skip
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise TrainDataError(f"{path}: not valid JSON ({e})") from None
    if index.get("format") != DATA_FORMAT or index.get("format_version") != FORMAT_VERSION:
        raise TrainDataError(f"{path}: format {index.get('format')!r} v{index.get('format_version')}, expected "
                             f"{DATA_FORMAT!r} v{FORMAT_VERSION}")  # fmt: skip
    objs = json.loads((root / "objects.json").read_text())["objects"]
    index["objects"] = [ObjectEntry.from_dict(o) for o in objs]
    index["config"] = DataConfig.from_dict(index["config"])
    return index


# ==================================================================================================================
# reading: items for training
# ==================================================================================================================
def augment_image(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Photometric + resolution augmentation of a crop (uint8 [S, S, 3]): per-channel gain, brightness, contrast,
    saturation, gamma; sometimes Gaussian blur, a down-up resampling (a small object's crop), sensor noise.

    The loader's hot spot (it ran 23 of a 31 ms item): the four linear colour steps are folded into one 3 x 4 colour
    matrix and the rest runs in float32, in place; the random draws are the same, in the same order, as the former
    step-by-step float64 version, whose output it reproduces up to 1 grey level on ~1e-6 of the pixels (float
    rounding at the .5 boundaries; tests/estimator/test_train.py keeps that version as the reference).
    """
    import cv2

    if strength <= 0:
        return rgb
    S = rgb.shape[0]
    outside = cv2.inRange(rgb, (0, 0, 0), (0, 0, 0)) > 0  # all three channels 0 (numpy's .all(-1): 10x slower)
    img = rgb
    if rng.random() < 0.3 * strength:
        f = rng.uniform(1.5, 3.5)
        small = max(8, int(S / f))
        img = cv2.resize(cv2.resize(img, (small, small), interpolation=cv2.INTER_AREA), (S, S),
                         interpolation=cv2.INTER_LINEAR)  # fmt: skip
    if rng.random() < 0.3 * strength:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.5))
    gain = rng.uniform(1 - 0.2 * strength, 1 + 0.2 * strength, 3)
    bright = rng.uniform(-0.1, 0.1) * strength
    contrast = rng.uniform(1 - 0.3 * strength, 1 + 0.3 * strength)
    sat = rng.uniform(1 - 0.4 * strength, 1 + 0.3 * strength)
    gamma = rng.uniform(1 - 0.25 * strength, 1 + 0.25 * strength)
    # gain, brightness, contrast (about the image mean) and saturation (about the per-pixel grey) are one affine
    # colour map x -> M x + t: one pass instead of eight.
    ch_mean = np.asarray(cv2.mean(img)[:3]) / 255.0
    m = float((gain * ch_mean).mean() + bright)
    M = sat * contrast * np.diag(gain) + (1 - sat) * contrast / 3.0 * np.outer(np.ones(3), gain)
    t = contrast * bright + (1 - contrast) * m
    x = cv2.transform(img.astype(np.float32), np.concatenate([M / 255.0, np.full((3, 1), t)], 1).astype(np.float32))
    np.clip(x, 0, 1, out=x)
    np.power(x, np.float32(gamma), out=x)
    if rng.random() < 0.3 * strength:
        x += rng.normal(0, rng.uniform(0.005, 0.03), x.shape).astype(np.float32)
    x *= 255.0
    x += 0.5
    np.clip(x, 0, 255, out=x)
    out = x.astype(np.uint8)
    out[outside] = 0
    return out


@dataclass
class ItemConfig:
    templates_per_step: int = 8  # K
    near_templates: int | None = None  # nearest views among the K (default ceil(K / 2)); the rest random
    augment: float = 1.0  # augmentation strength, 0 = off
    tol_factor: float = DEFAULT_TOL_FACTOR
    min_fraction: float = DEFAULT_MIN_FRACTION


def make_item(sample: dict[str, Any], store: TemplateStore, cfg: ItemConfig, rng: np.random.Generator
              ) -> dict[str, Tensor]:  # fmt: skip
    """One training item: the (augmented) crop, its patch points, and K templates of its object."""
    from opformer_mf.estimator.training.supervision import patch_footprint_mm

    obj = int(sample["obj"])
    meta = store.meta(obj)
    frame: ObjectFrame = meta["frame"]
    T = np.asarray(sample["pose"], np.float64)
    cam_in_obj = -T[:3, :3].T @ T[:3, 3]
    vd = cam_in_obj - frame.center
    vd = vd / max(np.linalg.norm(vd), 1e-9)
    k = int(cfg.templates_per_step)
    n_near = (k + 1) // 2 if cfg.near_templates is None else cfg.near_templates
    views = select_templates(vd, meta["view_dirs"], k, n_near, rng)
    t = store.load(obj, views)
    nocs = torch.from_numpy(np.asarray(sample["nocs"])).float()
    mask = torch.from_numpy(np.asarray(sample["mask"])).bool()
    pts, valid, _ = patch_points(nocs, mask, frame.center, frame.radius, PATCH, cfg.min_fraction)
    fp_img = patch_footprint_mm(sample["K"], T, frame.center, PATCH)
    fp_tmpl = patch_footprint_mm(meta["K"], meta["poses"][0], frame.center, PATCH)
    rgb = augment_image(np.asarray(sample["rgb"]), rng, cfg.augment)
    return {
        "image": torch.from_numpy(np.ascontiguousarray(rgb)),  # [S, S, 3] uint8
        "img_points": pts[0],  # [P, 3] mm
        "img_valid": valid[0],  # [P] bool
        "tmpl_rgb": torch.from_numpy(t["rgb"]),  # [K, S, S, 3] uint8
        "tmpl_nocs": torch.from_numpy(t["patch_nocs"]),  # [K, P, 3]
        "tmpl_fg": torch.from_numpy(t["patch_fg"]),  # [K, P]
        "tmpl_points": torch.from_numpy(t["patch_points"]),  # [K, P, 3] mm
        "tmpl_valid": torch.from_numpy(t["patch_valid"]),  # [K, P]
        "tol": torch.tensor(cfg.tol_factor * max(fp_img, fp_tmpl), dtype=torch.float32),
        "obj": torch.tensor(obj, dtype=torch.int64),
        "views": torch.from_numpy(views),  # [K] template (view) indices
        "sample_id": torch.tensor(int(sample.get("sample_id", -1)), dtype=torch.int64),
    }


def _dist_rank_world() -> tuple[int, int]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class ShardedTrainingSet(IterableDataset):
    """Streams training items from a data folder, endlessly, each (rank, DataLoader worker) its own part.

    Split: with at least as many shards as ranks x workers, each takes every (ranks x workers)-th shard; with fewer,
    each reads every shard and keeps every (ranks x workers)-th sample. Order: shards and samples in a random order
    per pass, seeded by (seed, rank, worker, pass). ``epochs`` None = endless.
    """

    def __init__(self, root: str | os.PathLike, item: ItemConfig | None = None, seed: int = 0,
                 rank: int | None = None, world_size: int | None = None, epochs: int | None = None) -> None:  # fmt: skip
        super().__init__()
        self.root = Path(root)
        self.index = read_index(self.root)
        kept = [s for s in self.index["shards"] if s["samples"] > 0]
        self.shards = [self.root / s["file"] for s in kept]
        # Global sample numbering (folder order): the first sample number of each shard, for the sample-level split.
        self._offsets = np.concatenate([[0], np.cumsum([int(s["samples"]) for s in kept])[:-1]]).astype(np.int64)
        if not self.shards:
            raise TrainDataError(f"{self.root}: the data folder holds no samples")
        self.n_samples = sum(s["samples"] for s in self.index["shards"])
        self.item = item or ItemConfig()
        self.seed = int(seed)
        self._rank, self._world = rank, world_size
        self.epochs = epochs
        self.size = int(self.index["config"].size)
        n_views = len(icosphere(self.index["config"].template_level))
        if self.item.templates_per_step > n_views:
            raise ValueError(f"templates_per_step {self.item.templates_per_step} > {n_views} templates per object")

    def _split(self) -> tuple[int, int]:
        rank, world = _dist_rank_world()
        rank = self._rank if self._rank is not None else rank
        world = self._world if self._world is not None else world
        wi = get_worker_info()
        wid, nw = (wi.id, wi.num_workers) if wi is not None else (0, 1)
        return rank * nw + wid, world * nw

    def __iter__(self) -> Iterator[dict[str, Tensor]]:
        gid, total = self._split()
        store = TemplateStore(self.root)
        by_shard = len(self.shards) >= total
        mine = list(range(gid, len(self.shards), total)) if by_shard else list(range(len(self.shards)))
        epoch = 0
        while self.epochs is None or epoch < self.epochs:
            rng = np.random.default_rng([self.seed, gid, epoch])
            for si in rng.permutation(mine):
                arrays = read_shard(self.shards[si])
                idx = np.arange(len(arrays["rgb"]))
                if not by_shard:
                    idx = idx[(idx + self._offsets[si]) % total == gid]
                for i in rng.permutation(idx):
                    sample = {k: arrays[k][i] for k in SAMPLE_KEYS}
                    sample["sample_id"] = int(self._offsets[si] + i)  # position in the folder's sample order
                    yield make_item(sample, store, self.item, rng)
            epoch += 1


class OnlineTrainingSet(IterableDataset):
    """Renders training samples on the fly in each DataLoader worker (no shards), templates from the data folder's
    cache (run the CLI with ``--images 0`` to make only objects + templates). Endless; each worker draws objects from
    a random subset of ``objects_per_shard`` objects, renewed every ``shard_images`` scenes (mesh locality)."""

    def __init__(self, root: str | os.PathLike, item: ItemConfig | None = None, seed: int = 0,
                 config: DataConfig | None = None, egl_device: int | None = None) -> None:  # fmt: skip
        super().__init__()
        self.root = Path(root)
        self.index = read_index(self.root)
        self.cfg = config or self.index["config"]
        self.item = item or ItemConfig()
        self.seed = int(seed)
        self.egl_device = egl_device
        self.size = int(self.cfg.size)

    def __iter__(self) -> Iterator[dict[str, Tensor]]:
        rank, world = _dist_rank_world()
        wi = get_worker_info()
        wid, nw = (wi.id, wi.num_workers) if wi is not None else (0, 1)
        gid = rank * nw + wid
        dev = self.egl_device if self.egl_device is not None else int(os.environ.get("LOCAL_RANK", 0))
        objects = [o for o in self.index["objects"] if not o.failed]
        gen = SceneGenerator(objects, self.cfg, seed=self.seed * 1000 + gid, egl_device=dev,
                             mesh_dir=self.root / "meshes")  # fmt: skip
        store = TemplateStore(self.root)
        rng = np.random.default_rng([self.seed, gid, 99])
        image = 0
        try:
            while True:
                if image % self.cfg.shard_images == 0:
                    subset = [objects[i] for i in rng.choice(len(objects), min(len(objects), self.cfg.objects_per_shard),
                                                             replace=False)]  # fmt: skip
                for s in gen.samples(subset, image_id=image):
                    yield make_item(s, store, self.item, rng)
                image += 1
        finally:
            gen.close()


# ==================================================================================================================
# generation (CLI)
# ==================================================================================================================
_WORKER: dict[str, Any] = {}


def _worker_init(objects: list[dict], cfg: dict, root: str, egl_devices: list[int], pooled: bool = True) -> None:
    import multiprocessing as mp

    ident = mp.current_process()._identity
    k = (ident[0] - 1) if ident else 0
    _WORKER.update(objects=[ObjectEntry.from_dict(o) for o in objects], cfg=DataConfig.from_dict(cfg), root=root,
                   egl=egl_devices[k % len(egl_devices)] if egl_devices else 0, gen=None, trenderer=None)  # fmt: skip
    if pooled:
        from threading import RLock

        from tqdm.auto import tqdm

        torch.set_num_threads(1)  # many render processes: no thread oversubscription
        tqdm.set_lock(RLock())  # templates_from_mesh's (disabled) bars would leave a multiprocessing semaphore


def _task_templates(index: int) -> dict[str, Any]:
    from opformer_mf.templates.renderer import Renderer

    cfg: DataConfig = _WORKER["cfg"]
    entry: ObjectEntry = _WORKER["objects"][index]
    path = template_path(_WORKER["root"], index)
    t0 = time.perf_counter()
    if path.is_file():
        try:
            meta = _read_header(path, TEMPLATES_FORMAT)
            done = ObjectEntry.from_dict(json.loads(meta["object"]))
            if int(meta["size"]) == cfg.size and int(meta["level"]) == cfg.template_level:
                return {"entry": dataclasses.asdict(done), "skipped": True, "seconds": 0.0}
        except TrainDataError:
            pass  # re-render a broken / foreign file
    if _WORKER.get("trenderer") is None:
        _WORKER["trenderer"] = Renderer(cfg.size, cfg.size, device_index=_WORKER["egl"])
    try:
        mesh = load_object_mesh(entry, cfg.diameter_mm)
        arrays = render_object_templates(mesh, entry, cfg.template_level, cfg.size, _WORKER["trenderer"])
        _WORKER["trenderer"].forget(mesh)
        write_mesh_cache(mesh_cache_path(Path(_WORKER["root"]) / "meshes", index), mesh)
    except Exception as e:  # one bad mesh file must not stop a 1000-object run
        log.warning("object %d (%s) skipped: %s", index, entry.path or entry.name, e)
        entry.failed = f"{type(e).__name__}: {e}"
        return {"entry": dataclasses.asdict(entry), "skipped": False, "seconds": time.perf_counter() - t0}
    write_templates(path, arrays, entry, cfg.template_level, cfg.size)
    return {"entry": dataclasses.asdict(entry), "skipped": False, "seconds": time.perf_counter() - t0}


def _task_shard(job: tuple[int, int, int]) -> dict[str, Any]:
    j, first, count = job
    cfg: DataConfig = _WORKER["cfg"]
    path = shard_path(_WORKER["root"], j)
    if path.is_file():
        try:
            meta = _read_header(path, SHARD_FORMAT)
            if int(meta["images"]) == count and int(meta["size"]) == cfg.size:
                return {"shard": j, "samples": int(meta["samples"]), "images": count, "skipped": True, "seconds": 0.0}
        except TrainDataError:
            pass
    t0 = time.perf_counter()
    if _WORKER.get("gen") is None:
        _WORKER["gen"] = SceneGenerator(_WORKER["objects"], cfg, seed=os.getpid(), egl_device=_WORKER["egl"],
                                        mesh_dir=Path(_WORKER["root"]) / "meshes")  # fmt: skip
    gen: SceneGenerator = _WORKER["gen"]
    # A shard's content depends on (seed, shard) only, not on which worker made it or what it made before.
    gen.rng = np.random.default_rng([cfg.seed, j, 5])
    gen.backgrounds.rng, gen.backgrounds.pool = gen.rng, []
    usable = gen.objects
    subset = [usable[i] for i in gen.rng.choice(len(usable), min(len(usable), cfg.objects_per_shard), replace=False)]
    samples: list[dict[str, Any]] = []
    for i in range(count):
        samples += gen.samples(subset, image_id=first + i)
    write_shard(path, samples, count, cfg.size)
    return {"shard": j, "samples": len(samples), "images": count, "skipped": False, "seconds": time.perf_counter() - t0,
            "gl": gen.gl_renderer}  # fmt: skip


def _run_tasks(fn, jobs: list, workers: int, init_args: tuple, desc: str, progress: bool,
               deadline: float | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Run jobs inline or in a spawn pool; past ``deadline`` (perf_counter) no further result is taken (the pool's
    jobs in flight are killed; their files were never renamed into place)."""
    from tqdm.auto import tqdm

    results = []
    if workers <= 1 or len(jobs) <= 1:
        _worker_init(*init_args, pooled=False)
        try:
            for job in tqdm(jobs, desc=desc, disable=not progress, unit="job"):
                if deadline is not None and time.perf_counter() > deadline:
                    break
                results.append(fn(job))
        finally:
            for key in ("gen", "trenderer"):
                if _WORKER.get(key) is not None:
                    _WORKER[key].close()
                    _WORKER[key] = None
        return results
    import multiprocessing as mp
    from threading import RLock

    tqdm.set_lock(RLock())  # tqdm's default multiprocessing lock would leak a semaphore with a spawn pool
    ctx = mp.get_context("spawn")  # fresh processes: no inherited GL / CUDA state
    with ctx.Pool(min(workers, len(jobs)), initializer=_worker_init, initargs=init_args) as pool:
        for r in tqdm(pool.imap_unordered(fn, jobs), total=len(jobs), desc=desc, disable=not progress, unit="job"):
            results.append(r)
            if deadline is not None and time.perf_counter() > deadline:
                log.warning("%s: time budget reached after %d of %d jobs", desc, len(results), len(jobs))
                break
    return results


def generate(out: str | os.PathLike, n_objects: int, n_images: int, config: DataConfig | None = None,
             meshes: str | os.PathLike | None = None, workers: int = 1, egl_devices: Sequence[int] = (0,),
             progress: bool = True, object_seed: int | None = None,
             max_minutes: float | None = None) -> dict[str, Any]:  # fmt: skip
    """Make (or complete) a training-data folder; returns the index dict. See the module doc.

    max_minutes: stop taking shards after this wall time; the index then lists the shards done so far (a rerun
    completes the rest).
    """
    cfg = config or DataConfig()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    deadline = t0 + 60.0 * max_minutes if max_minutes is not None else None
    for stale in [p for sub in ("shards", "templates", "meshes") for p in (root / sub).glob(".*.tmp")]:
        stale.unlink(missing_ok=True)  # left by a killed run
    seed_objects = cfg.seed if object_seed is None else object_seed
    objects_path = root / "objects.json"
    if objects_path.is_file():
        table = [ObjectEntry.from_dict(o) for o in json.loads(objects_path.read_text())["objects"]]
        if len(table) != (n_objects if meshes is None else len(table)):
            raise TrainDataError(f"{objects_path}: holds {len(table)} objects, asked for {n_objects}; use another "
                                 f"--out folder or delete it")  # fmt: skip
    else:
        table = build_object_table(n_objects, meshes, seed_objects, cfg.diameter_mm)
    init = ([dataclasses.asdict(o) for o in table], cfg.to_dict(), str(root), list(egl_devices))
    res = _run_tasks(_task_templates, list(range(len(table))), workers, init, "templates", progress)
    for r in res:
        e = ObjectEntry.from_dict(r["entry"])
        table[e.index] = e
    t_templates = time.perf_counter() - t0
    from opformer_mf.files import atomic_write_json

    atomic_write_json(objects_path, {"format": "opformer-mf.train-objects", "format_version": FORMAT_VERSION,
                                     "objects": [dataclasses.asdict(o) for o in table]})  # fmt: skip
    usable = [o for o in table if not o.failed]
    if not usable:
        raise TrainDataError(f"{root}: no object could be loaded ({table[0].failed if table else 'empty table'})")
    n_shards = math.ceil(n_images / cfg.shard_images) if n_images > 0 else 0
    jobs = [(j, j * cfg.shard_images, min(cfg.shard_images, n_images - j * cfg.shard_images)) for j in range(n_shards)]
    init = ([dataclasses.asdict(o) for o in table], cfg.to_dict(), str(root), list(egl_devices))
    t1 = time.perf_counter()
    shard_res = sorted(_run_tasks(_task_shard, jobs, workers, init, "shards", progress, deadline),
                       key=lambda r: r["shard"])  # fmt: skip
    t_shards = time.perf_counter() - t1
    index = {
        "format": DATA_FORMAT, "format_version": FORMAT_VERSION, "config": cfg.to_dict(), "patch": PATCH,
        "n_objects": len(table), "n_usable_objects": len(usable), "n_images": int(sum(r["images"] for r in shard_res)),
        "n_images_requested": int(n_images),
        "n_samples": int(sum(r["samples"] for r in shard_res)),
        "shards": [{"file": str(shard_path(root, r["shard"]).relative_to(root)), "samples": r["samples"],
                    "images": r["images"]} for r in shard_res],
        "timing_s": {"templates": round(t_templates, 2), "shards": round(t_shards, 2)},
        "gl_renderer": next((r.get("gl") for r in shard_res if r.get("gl")), None),
    }  # fmt: skip
    atomic_write_json(root / "index.json", index)
    new_images = sum(r["images"] for r in shard_res if not r["skipped"])
    new_samples = sum(r["samples"] for r in shard_res if not r["skipped"])
    index["summary"] = {"templates_s": t_templates, "shards_s": t_shards, "new_images": new_images,
                        "new_samples": new_samples,
                        "new_objects": sum(1 for r in res if not r["skipped"])}  # fmt: skip
    return index


def _dir_size(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def build_parser() -> argparse.ArgumentParser:
    d = DataConfig()
    p = argparse.ArgumentParser(
        prog="python -m opformer_mf.estimator.training.data",
        description="Generate OPFormer training data: objects (procedural or a mesh folder) -> 162 cached templates "
        "each -> multi-object scenes -> crops with exact NOCS + visibility, in safetensors shards. Rerunning with the "
        "same --out completes a partial folder.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )  # fmt: skip
    p.add_argument("--out", required=True, help="data folder to write (index.json, objects.json, templates/, shards/)")
    p.add_argument("--objects", type=int, required=True, help="procedural objects to make, or meshes to use from "
                   "--meshes (<= 0: all of them)")  # fmt: skip
    p.add_argument("--images", type=int, required=True, help="scene images to render (0: objects and templates only, "
                   "e.g. for --online training)")  # fmt: skip
    p.add_argument("--size", type=int, default=d.size, help="crop and template side in px (multiple of 14)")
    p.add_argument("--meshes", default=None, help="folder of meshes (GSO, ShapeNet or flat); default: procedural")
    p.add_argument("--backgrounds", default=None, help="folder of .jpg/.png background images; default: procedural")
    p.add_argument("--crops-per-image", type=int, default=d.crops_per_image, help="samples (targets) per scene")
    p.add_argument("--template-level", type=int, default=d.template_level, help="icosphere level of the templates "
                   "(2 = 162 views, 1 = 42, 0 = 12)")  # fmt: skip
    p.add_argument("--shard-images", type=int, default=d.shard_images, help="scene images per shard file")
    p.add_argument("--scene-size", type=int, nargs=2, default=(d.scene_width, d.scene_height), metavar=("W", "H"),
                   help="scene camera image size (boxes and visibility are measured there)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of scenes and, unless --object-seed, of the objects")
    p.add_argument("--object-seed", type=int, default=None, help="first procedural object seed (validation sets "
                   "use a disjoint range, e.g. 1000000)")  # fmt: skip
    p.add_argument("--workers", type=int, default=max(1, min(8, (os.cpu_count() or 1))),
                   help="render processes (each its own EGL context)")  # fmt: skip
    p.add_argument("--egl-devices", type=int, nargs="*", default=[0], help="EGL device index per worker (round "
                   "robin), e.g. 0 1 2 3 on a 4-GPU host")  # fmt: skip
    p.add_argument("--max-minutes", type=float, default=None, help="stop rendering shards after this wall time; the "
                   "index lists what is done (rerun to complete)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = DataConfig(size=args.size, crops_per_image=args.crops_per_image, template_level=args.template_level,
                     shard_images=args.shard_images, scene_width=args.scene_size[0], scene_height=args.scene_size[1],
                     backgrounds=args.backgrounds, seed=args.seed)  # fmt: skip
    t0 = time.perf_counter()
    index = generate(args.out, args.objects, args.images, cfg, meshes=args.meshes, workers=args.workers,
                     egl_devices=args.egl_devices, progress=not args.no_progress, object_seed=args.object_seed,
                     max_minutes=args.max_minutes)  # fmt: skip
    dt = time.perf_counter() - t0
    s = index["summary"]
    rate = s["new_images"] / s["shards_s"] if s["shards_s"] > 0 and s["new_images"] else 0.0
    srate = s["new_samples"] / s["shards_s"] if s["shards_s"] > 0 and s["new_samples"] else 0.0
    size_gb = _dir_size(Path(args.out)) / 1e9
    print(f"train_data: {index['n_samples']} samples from {index['n_images']} images of {index['n_usable_objects']}/"
          f"{index['n_objects']} objects at {cfg.size} px in {args.out} ({size_gb:.2f} GB); this run: "
          f"{s['new_objects']} template sets in {s['templates_s']:.1f} s, {s['new_images']} images / "
          f"{s['new_samples']} samples in {s['shards_s']:.1f} s ({rate:.1f} img/s, {srate:.1f} samples/s), total "
          f"{dt:.1f} s, GL: {index.get('gl_renderer')}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
