"""Reading BOP datasets: models_info, models, test scenes, targets and model-free onboarding sequences.

Layout and field names follow the BOP toolkit (`docs/bop_datasets_format.md`, `bop_toolkit_lib/inout.py`).
Everything is parsed eagerly from the small JSON files; images are only decoded when a `load_*` method is called,
after a header-only size check. Units: mm, OpenCV camera, `T_cam_from_obj` = [cam_R_m2c | cam_t_m2c].
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Iterator, Literal

import numpy as np

from opformer_mf.files import (
    BopFormatError,
    image_size,
    join_inside,
    read_depth_mm,
    read_image,
    read_json,
    read_mask,
    safe_relpath,
)

log = logging.getLogger(__name__)

RGB_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
DEPTH_EXTS = (".png", ".tif", ".tiff")
TARGETS_BOP19 = "test_targets_bop19.json"
TARGETS_BOP24 = "test_targets_bop24.json"


# ---------------------------------------------------------------------------------------------------------------------
# Small parsing helpers
# ---------------------------------------------------------------------------------------------------------------------


def int_key(key: Any, path: Path, what: str) -> int:
    """BOP JSON dicts are keyed by decimal id strings; reject anything else."""
    if isinstance(key, bool):
        raise BopFormatError(f"{path}: {what} {key!r} is not an integer id")
    if isinstance(key, int):
        k = key
    elif isinstance(key, str) and key.strip().isdigit():
        k = int(key)
    else:
        raise BopFormatError(f"{path}: {what} {key!r} is not a non-negative integer id")
    if k < 0:
        raise BopFormatError(f"{path}: {what} {k} is negative")
    return k


def _floats(value: Any, n: int, path: Path, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise BopFormatError(f"{path}: {what} is not a list of numbers: {e}") from e
    if arr.size != n:
        raise BopFormatError(f"{path}: {what} has {arr.size} values, expected {n}")
    if not np.all(np.isfinite(arr)):
        raise BopFormatError(f"{path}: {what} contains non-finite values")
    return arr


def _int(value: Any, path: Path, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
        raise BopFormatError(f"{path}: {what} = {value!r} is not an integer")
    return int(value)


def _dict(content: Any, path: Path, what: str) -> dict:
    if not isinstance(content, dict):
        raise BopFormatError(f"{path}: {what} must be a JSON object keyed by id, got {type(content).__name__}")
    return content


def _find_file(folder: Path, stem: str, exts: tuple[str, ...]) -> Path | None:
    for ext in exts:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


# ---------------------------------------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ContinuousSymmetry:
    axis: np.ndarray  # [3] rotation axis in the model frame (any length; the toolkit normalises it)
    offset: np.ndarray  # [3] mm, a point on the axis


@dataclass
class ModelInfo:
    """One entry of models_info.json."""

    obj_id: int
    diameter: float  # mm, max vertex-to-vertex distance
    min_xyz: np.ndarray  # [3] mm
    size_xyz: np.ndarray  # [3] mm
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))  # [D, 4, 4], identity excluded
    symmetries_continuous: list[ContinuousSymmetry] = field(default_factory=list)
    extra: dict = field(default_factory=dict)  # any other keys, kept for round trips

    def to_json(self) -> dict:
        d: dict[str, Any] = dict(self.extra)
        d["diameter"] = float(self.diameter)
        for i, a in enumerate("xyz"):
            d[f"min_{a}"] = float(self.min_xyz[i])
            d[f"size_{a}"] = float(self.size_xyz[i])
        if len(self.symmetries_discrete):
            d["symmetries_discrete"] = [np.asarray(s, np.float64).reshape(16).tolist()
                                        for s in self.symmetries_discrete]
        if self.symmetries_continuous:
            d["symmetries_continuous"] = [
                {"axis": np.asarray(s.axis, np.float64).tolist(), "offset": np.asarray(s.offset, np.float64).tolist()}
                for s in self.symmetries_continuous
            ]
        return d


def parse_model_info(obj_id: int, entry: Any, path: Path) -> ModelInfo:
    what = f"object {obj_id}"
    if not isinstance(entry, dict):
        raise BopFormatError(f"{path}: {what}: entry must be an object")
    if "diameter" not in entry:
        raise BopFormatError(f"{path}: {what}: missing 'diameter'")
    diameter = float(_floats([entry["diameter"]], 1, path, f"{what} diameter")[0])
    if diameter <= 0:
        raise BopFormatError(f"{path}: {what}: diameter must be > 0, got {diameter}")
    mins, sizes = np.zeros(3), np.zeros(3)
    for i, a in enumerate("xyz"):
        mins[i] = _floats([entry.get(f"min_{a}", 0.0)], 1, path, f"{what} min_{a}")[0]
        sizes[i] = _floats([entry.get(f"size_{a}", 0.0)], 1, path, f"{what} size_{a}")[0]
    disc = entry.get("symmetries_discrete", [])
    if not isinstance(disc, list):
        raise BopFormatError(f"{path}: {what}: symmetries_discrete must be a list")
    sym_d = np.stack([_floats(s, 16, path, f"{what} symmetries_discrete[{i}]").reshape(4, 4)
                      for i, s in enumerate(disc)]) if disc else np.zeros((0, 4, 4))
    for i, s in enumerate(sym_d):
        R = s[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise BopFormatError(f"{path}: {what}: symmetries_discrete[{i}] rotation part is not a rotation")
    cont = entry.get("symmetries_continuous", [])
    if not isinstance(cont, list):
        raise BopFormatError(f"{path}: {what}: symmetries_continuous must be a list")
    sym_c = []
    for i, s in enumerate(cont):
        if not isinstance(s, dict) or "axis" not in s or "offset" not in s:
            raise BopFormatError(f"{path}: {what}: symmetries_continuous[{i}] needs 'axis' and 'offset'")
        axis = _floats(s["axis"], 3, path, f"{what} symmetries_continuous[{i}].axis")
        if np.linalg.norm(axis) == 0:
            raise BopFormatError(f"{path}: {what}: symmetries_continuous[{i}].axis is zero")
        offset = _floats(s["offset"], 3, path, f"{what} symmetries_continuous[{i}].offset")
        sym_c.append(ContinuousSymmetry(axis, offset))
    known = {"diameter", "symmetries_discrete", "symmetries_continuous"}
    known |= {f"{k}_{a}" for k in ("min", "size") for a in "xyz"}
    extra = {k: v for k, v in entry.items() if k not in known}
    return ModelInfo(obj_id, diameter, mins, sizes, sym_d, sym_c, extra)


def load_models_info(path: Path) -> dict[int, ModelInfo]:
    path = Path(path)
    content = _dict(read_json(path, "models_info.json"), path, "models_info")
    return {int_key(k, path, "object id"): parse_model_info(int_key(k, path, "object id"), v, path)
            for k, v in content.items()}


@dataclass
class ObjectModel:
    obj_id: int
    path: Path
    vertices: np.ndarray  # [N, 3] float64 mm, every vertex of the file in file order (as bop_toolkit.inout.load_ply)
    faces: np.ndarray  # [F, 3] int64 (empty for point clouds)

    @property
    def mesh(self):
        """A trimesh.Trimesh view (no processing, so vertex order is kept)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def load_model(path: Path, obj_id: int = -1) -> ObjectModel:
    """PLY via trimesh without merging/unmerging vertices, so MSSD/MSPD see exactly the file's vertices."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"object model not found: {path}")
    try:
        geom = trimesh.load(path, file_type=path.suffix.lstrip(".").lower() or "ply", process=False,
                            maintain_order=True, fix_texture=False, skip_materials=True)
    except Exception as e:
        raise BopFormatError(f"{path}: cannot load the model: {e}") from e
    if isinstance(geom, trimesh.Scene):
        geoms = list(geom.geometry.values())
        if len(geoms) != 1:
            raise BopFormatError(f"{path}: expected one mesh, found {len(geoms)} geometries")
        geom = geoms[0]
    verts = np.asarray(geom.vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(geom, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if len(verts) == 0:
        raise BopFormatError(f"{path}: model has no vertices")
    if not np.all(np.isfinite(verts)):
        raise BopFormatError(f"{path}: model has non-finite vertices")
    return ObjectModel(obj_id, path, verts, faces)


# ---------------------------------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------------------------------


@dataclass
class CameraInfo:
    """One entry of scene_camera.json."""

    K: np.ndarray  # [3, 3] float64
    depth_scale: float | None = None  # depth mm = raw * depth_scale
    R_w2c: np.ndarray | None = None  # [3, 3]
    t_w2c: np.ndarray | None = None  # [3] mm
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d: dict[str, Any] = dict(self.extra)
        d["cam_K"] = np.asarray(self.K, np.float64).reshape(9).tolist()
        if self.depth_scale is not None:
            d["depth_scale"] = float(self.depth_scale)
        if self.R_w2c is not None:
            d["cam_R_w2c"] = np.asarray(self.R_w2c, np.float64).reshape(9).tolist()
        if self.t_w2c is not None:
            d["cam_t_w2c"] = np.asarray(self.t_w2c, np.float64).reshape(3).tolist()
        return d


@dataclass
class GTPose:
    """One entry of scene_gt.json."""

    obj_id: int
    R: np.ndarray  # [3, 3] cam_R_m2c
    t: np.ndarray  # [3] cam_t_m2c, mm

    @property
    def T_cam_from_obj(self) -> np.ndarray:  # [4, 4]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def to_json(self) -> dict:
        return {"cam_R_m2c": np.asarray(self.R, np.float64).reshape(9).tolist(),
                "cam_t_m2c": np.asarray(self.t, np.float64).reshape(3).tolist(), "obj_id": int(self.obj_id)}


@dataclass
class GTInfo:
    """One entry of scene_gt_info.json."""

    bbox_obj: tuple[int, int, int, int] = (-1, -1, -1, -1)  # x, y, w, h
    bbox_visib: tuple[int, int, int, int] = (-1, -1, -1, -1)
    px_count_all: int = 0
    px_count_valid: int = 0
    px_count_visib: int = 0
    visib_fract: float = 0.0
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d: dict[str, Any] = dict(self.extra)
        d.update(bbox_obj=[int(v) for v in self.bbox_obj], bbox_visib=[int(v) for v in self.bbox_visib],
                 px_count_all=int(self.px_count_all), px_count_valid=int(self.px_count_valid),
                 px_count_visib=int(self.px_count_visib), visib_fract=float(self.visib_fract))
        return d


def parse_camera_entry(entry: Any, path: Path, what: str) -> CameraInfo:
    if not isinstance(entry, dict):
        raise BopFormatError(f"{path}: {what}: entry must be an object")
    if "cam_K" not in entry:
        raise BopFormatError(f"{path}: {what}: missing 'cam_K' (non-pinhole 'cam_model' cameras are not supported)")
    K = _floats(entry["cam_K"], 9, path, f"{what} cam_K").reshape(3, 3)
    ds = entry.get("depth_scale")
    ds = None if ds is None else float(_floats([ds], 1, path, f"{what} depth_scale")[0])
    R = entry.get("cam_R_w2c")
    t = entry.get("cam_t_w2c")
    R = None if R is None else _floats(R, 9, path, f"{what} cam_R_w2c").reshape(3, 3)
    t = None if t is None else _floats(t, 3, path, f"{what} cam_t_w2c")
    extra = {k: v for k, v in entry.items() if k not in ("cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c")}
    return CameraInfo(K, ds, R, t, extra)


def load_scene_camera(path: Path) -> dict[int, CameraInfo]:
    path = Path(path)
    content = _dict(read_json(path, "scene_camera.json"), path, "scene_camera")
    out = {}
    for k, v in content.items():
        im_id = int_key(k, path, "image id")
        out[im_id] = parse_camera_entry(v, path, f"image {im_id}")
    return out


def _per_image_lists(path: Path, name: str, parse: Callable[[dict, str], Any]) -> dict[int, list]:
    """``{"im_id": [entry, ...]}`` files (scene_gt, scene_gt_info): every entry parsed, errors naming image and gt."""
    path = Path(path)
    content = _dict(read_json(path, f"{name}.json"), path, name)
    out: dict[int, list] = {}
    for k, entries in content.items():
        im_id = int_key(k, path, "image id")
        if not isinstance(entries, list):
            raise BopFormatError(f"{path}: image {im_id}: value must be a list of GT entries")
        out[im_id] = [parse(g, f"image {im_id} gt {i}") for i, g in enumerate(entries)]
    return out


def load_scene_gt(path: Path) -> dict[int, list[GTPose]]:
    def parse(g: Any, what: str) -> GTPose:
        if not isinstance(g, dict) or not {"obj_id", "cam_R_m2c", "cam_t_m2c"} <= set(g):
            raise BopFormatError(f"{path}: {what}: needs obj_id, cam_R_m2c, cam_t_m2c")
        return GTPose(_int(g["obj_id"], path, f"{what} obj_id"),
                      _floats(g["cam_R_m2c"], 9, path, f"{what} cam_R_m2c").reshape(3, 3),
                      _floats(g["cam_t_m2c"], 3, path, f"{what} cam_t_m2c"))

    return _per_image_lists(path, "scene_gt", parse)


def load_scene_gt_info(path: Path) -> dict[int, list[GTInfo]]:
    known = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract")

    def parse(g: Any, what: str) -> GTInfo:
        if not isinstance(g, dict) or "visib_fract" not in g:
            raise BopFormatError(f"{path}: {what}: missing 'visib_fract'")
        bo = tuple(int(v) for v in _floats(g.get("bbox_obj", [-1] * 4), 4, path, f"{what} bbox_obj"))
        bv = tuple(int(v) for v in _floats(g.get("bbox_visib", [-1] * 4), 4, path, f"{what} bbox_visib"))
        visib = float(_floats([g["visib_fract"]], 1, path, f"{what} visib_fract")[0])
        return GTInfo(bo, bv, int(g.get("px_count_all", 0)), int(g.get("px_count_valid", 0)),
                      int(g.get("px_count_visib", 0)), visib, {kk: vv for kk, vv in g.items() if kk not in known})

    return _per_image_lists(path, "scene_gt_info", parse)


@dataclass
class ImageRecord:
    """One image of a scene, with its camera and annotations; pixels are read on demand."""

    scene_id: int
    im_id: int
    scene_dir: Path
    camera: CameraInfo
    gts: list[GTPose]
    gt_infos: list[GTInfo] | None
    sensor: str | None = None  # BOP-H3 style suffix of the image folders (rgb_{sensor}/ ...)

    def _dir(self, name: str) -> Path:
        return self.scene_dir / (name if self.sensor is None else f"{name}_{self.sensor}")

    @property
    def stem(self) -> str:
        return f"{self.im_id:06d}"

    @cached_property
    def rgb_path(self) -> Path | None:
        """rgb/ or, for gray datasets such as ITODD, gray/."""
        return _find_file(self._dir("rgb"), self.stem, RGB_EXTS) or _find_file(self._dir("gray"), self.stem, RGB_EXTS)

    @cached_property
    def depth_path(self) -> Path | None:
        return _find_file(self._dir("depth"), self.stem, DEPTH_EXTS)

    def mask_path(self, gt_idx: int, visib: bool = True) -> Path:
        return self._dir("mask_visib" if visib else "mask") / f"{self.im_id:06d}_{gt_idx:06d}.png"

    def size(self) -> tuple[int, int]:
        """(width, height) from the header of the rgb/gray (else depth) image."""
        p = self.rgb_path or self.depth_path
        if p is None:
            raise FileNotFoundError(f"{self.scene_dir}: no rgb/gray/depth image for image {self.im_id}")
        return image_size(p)

    def load_rgb(self, expect_wh: tuple[int, int] | None = None) -> np.ndarray:  # [H, W, 3] uint8
        if self.rgb_path is None:
            raise FileNotFoundError(f"{self.scene_dir}: no rgb/ or gray/ image {self.stem}.*")
        return read_image(self.rgb_path, expect_wh)

    def load_depth(self, expect_wh: tuple[int, int] | None = None) -> np.ndarray:  # [H, W] float32 mm
        if self.depth_path is None:
            raise FileNotFoundError(f"{self.scene_dir}: no depth/ image {self.stem}.*")
        if self.camera.depth_scale is None:
            raise BopFormatError(f"{self.scene_dir}: image {self.im_id} has no depth_scale in scene_camera.json")
        return read_depth_mm(self.depth_path, self.camera.depth_scale, expect_wh)

    def load_mask(self, gt_idx: int, visib: bool = True, expect_wh: tuple[int, int] | None = None) -> np.ndarray:
        if not 0 <= gt_idx < len(self.gts):
            raise IndexError(f"{self.scene_dir}: image {self.im_id} has {len(self.gts)} GTs, asked for {gt_idx}")
        return read_mask(self.mask_path(gt_idx, visib), expect_wh)


@dataclass
class Scene:
    scene_id: int
    path: Path
    cameras: dict[int, CameraInfo]
    gts: dict[int, list[GTPose]]
    gt_infos: dict[int, list[GTInfo]] | None
    sensor: str | None = None

    @property
    def im_ids(self) -> list[int]:
        return sorted(self.cameras)

    def image(self, im_id: int) -> ImageRecord:
        if im_id not in self.cameras:
            raise KeyError(f"{self.path}: image {im_id} is not in scene_camera.json")
        infos = None if self.gt_infos is None else self.gt_infos.get(im_id)
        return ImageRecord(self.scene_id, im_id, self.path, self.cameras[im_id], self.gts.get(im_id, []), infos,
                           self.sensor)

    def __iter__(self) -> Iterator[ImageRecord]:
        return (self.image(i) for i in self.im_ids)


def _scene_file(folder: Path, name: str, sensor: str | None) -> Path:
    return folder / (f"{name}.json" if sensor is None else f"{name}_{sensor}.json")


def load_scene(scene_dir: Path, scene_id: int, sensor: str | None = None, require_gt: bool = False) -> Scene:
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise FileNotFoundError(f"scene folder not found: {scene_dir}")
    cameras = load_scene_camera(_scene_file(scene_dir, "scene_camera", sensor))
    gt_path, info_path = _scene_file(scene_dir, "scene_gt", sensor), _scene_file(scene_dir, "scene_gt_info", sensor)
    if gt_path.is_file():
        gts = load_scene_gt(gt_path)
    elif require_gt:
        raise FileNotFoundError(f"scene_gt.json not found: {gt_path}")
    else:
        gts = {}
    infos = load_scene_gt_info(info_path) if info_path.is_file() else None
    if require_gt and infos is None:
        raise FileNotFoundError(f"scene_gt_info.json not found: {info_path}")
    if infos is not None:
        for im_id, lst in gts.items():
            n_info = len(infos.get(im_id, []))
            if n_info != len(lst):
                raise BopFormatError(f"{info_path}: image {im_id} has {n_info} entries but scene_gt.json has "
                                     f"{len(lst)}")
    for im_id in gts:
        if im_id not in cameras:
            raise BopFormatError(f"{gt_path}: image {im_id} is missing from scene_camera.json")
    return Scene(scene_id, scene_dir, cameras, gts, infos, sensor)


# ---------------------------------------------------------------------------------------------------------------------
# Targets
# ---------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetBop19:
    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass(frozen=True)
class TargetBop24:
    scene_id: int
    im_id: int


def _load_target_list(path: Path, keys: tuple[str, ...]) -> list[dict[str, int]]:
    path = Path(path)
    content = read_json(path, "targets file")
    if not isinstance(content, list):
        raise BopFormatError(f"{path}: targets must be a JSON list")
    out = []
    for i, t in enumerate(content):
        if not isinstance(t, dict) or not set(keys) <= set(t):
            raise BopFormatError(f"{path}: entry {i} must have keys {', '.join(keys)}")
        row = {k: _int(t[k], path, f"entry {i} {k}") for k in keys}
        if any(v < 0 for v in row.values()):
            raise BopFormatError(f"{path}: entry {i} has a negative id/count")
        out.append(row)
    return out


def load_targets_bop19(path: Path) -> list[TargetBop19]:
    return [TargetBop19(**r) for r in _load_target_list(path, ("scene_id", "im_id", "obj_id", "inst_count"))]


def load_targets_bop24(path: Path) -> list[TargetBop24]:
    return [TargetBop24(**r) for r in _load_target_list(path, ("scene_id", "im_id"))]


# ---------------------------------------------------------------------------------------------------------------------
# Dataset
# ---------------------------------------------------------------------------------------------------------------------


class BopDataset:
    """A BOP dataset folder (e.g. .../ycbv). Parsed files are cached on the instance."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"BOP dataset folder not found: {self.root}")
        self._models_info: dict[bool, dict[int, ModelInfo]] = {}
        self._models: dict[tuple[int, bool], ObjectModel] = {}
        self._scenes: dict[tuple[str, int, str | None], Scene] = {}

    @property
    def name(self) -> str:
        return self.root.name

    # models --------------------------------------------------------------------------------------------------------
    def models_dir(self, eval: bool = True, model_type: str | None = None) -> Path:
        name = "models" + (f"_{model_type}" if model_type else "") + ("_eval" if eval else "")
        return join_inside(self.root, name, what="models folder")

    def models_info(self, eval: bool = True) -> dict[int, ModelInfo]:
        if eval not in self._models_info:
            self._models_info[eval] = load_models_info(self.models_dir(eval) / "models_info.json")
        return self._models_info[eval]

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.models_info(eval=True))

    def model_path(self, obj_id: int, eval: bool = True) -> Path:
        return self.models_dir(eval) / f"obj_{int(obj_id):06d}.ply"

    def model(self, obj_id: int, eval: bool = True) -> ObjectModel:
        key = (int(obj_id), eval)
        if key not in self._models:
            self._models[key] = load_model(self.model_path(obj_id, eval), int(obj_id))
        return self._models[key]

    # scenes --------------------------------------------------------------------------------------------------------
    def split_dir(self, split: str, split_type: str | None = None) -> Path:
        name = split if split_type is None else f"{split}_{split_type}"
        if "/" in name or "\\" in name:
            raise BopFormatError(f"split name {name!r} must be a single folder name")
        return join_inside(self.root, name, what="split")

    def scene_ids(self, split: str, split_type: str | None = None) -> list[int]:
        d = self.split_dir(split, split_type)
        if not d.is_dir():
            raise FileNotFoundError(f"split folder not found: {d}")
        return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())

    def scene(self, split: str, scene_id: int, split_type: str | None = None, sensor: str | None = None,
              require_gt: bool = False) -> Scene:
        key = (split if split_type is None else f"{split}_{split_type}", int(scene_id), sensor)
        if key not in self._scenes:
            if sensor is not None:
                safe_relpath(sensor, "sensor")
            path = self.split_dir(split, split_type) / f"{int(scene_id):06d}"
            self._scenes[key] = load_scene(path, int(scene_id), sensor, require_gt)
        return self._scenes[key]

    def camera(self, cam_type: str | None = None) -> dict | None:
        """camera[_TYPE].json at the dataset root (width, height, fx, ...), or None if absent."""
        name = "camera.json" if cam_type is None else f"camera_{cam_type}.json"
        p = join_inside(self.root, name, what="camera file")
        if not p.is_file():
            return None
        c = read_json(p, "camera file")
        if not isinstance(c, dict):
            raise BopFormatError(f"{p}: must be a JSON object")
        return c

    # targets -------------------------------------------------------------------------------------------------------
    def targets_bop19(self, filename: str = TARGETS_BOP19) -> list[TargetBop19]:
        return load_targets_bop19(join_inside(self.root, filename, what="targets file"))

    def targets_bop24(self, filename: str = TARGETS_BOP24) -> list[TargetBop24]:
        return load_targets_bop24(join_inside(self.root, filename, what="targets file"))

    # onboarding ----------------------------------------------------------------------------------------------------
    def onboarding_obj_ids(self, kind: Literal["static", "dynamic"]) -> list[int]:
        d = self.root / f"onboarding_{kind}"
        if not d.is_dir():
            return []
        ids = set()
        for p in d.iterdir():
            parts = p.name.split("_")
            if p.is_dir() and len(parts) >= 2 and parts[0] == "obj" and parts[1].isdigit():
                ids.add(int(parts[1]))
        return sorted(ids)
