"""The one template format: RGB, depth, mask and NOCS of an object at icosphere viewpoints.

On disk a TemplateSet is a valid BOP scene plus ``nocs/`` and ``templates.json``::

    rgb/000000.png  depth/000000.png  mask_visib/000000_000000.png  nocs/000000.png
    scene_camera.json  scene_gt.json  scene_gt_info.json  templates.json

CAD- and NeRF-made sets are written and read by the same code; ``source`` says which made it, and
``source["object"]`` (optional) names the object file it was rendered from (a mesh, or the NeRF of onboarding), so
pose refinement can render that object again (``templates.renderable.renderable_for_templates``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opformer_mf.bop.results import mask_bbox
from opformer_mf.files import (
    DataError,
    atomic_dir,
    read_image,
    read_json,
    read_mask,
    read_png16,
    write_png,
    write_png16,
)
from opformer_mf.geometry import check_K, check_pose, icosphere, rescale_K
from opformer_mf.nocs import ObjectFrame

__all__ = ["TemplateSet", "TemplateSetError", "FORMAT_VERSION", "OBJECT_KEY", "read_metadata"]

FORMAT_VERSION = 1
NOCS_SCALE = 65535.0
OBJECT_KEY = "object"  # source[OBJECT_KEY]: the object file (absolute, or relative to the set's directory)


class TemplateSetError(DataError):
    """A TemplateSet on disk is missing, corrupt or inconsistent; the message names the file."""


def read_metadata(path: str | Path) -> dict:
    """The checked ``templates.json`` of a TemplateSet directory (obj_id, num_views, source, ...), without its images.

    For callers that need only the object id or the source of a set; ``TemplateSet.load`` reads it the same way.
    """
    path = Path(path)
    if not path.is_dir():
        raise TemplateSetError(f"{path}: not a TemplateSet directory")
    meta_path = path / "templates.json"
    try:
        meta = read_json(meta_path)
    except FileNotFoundError:
        raise TemplateSetError(f"{meta_path}: missing (not a TemplateSet directory?)") from None
    if not isinstance(meta, dict) or meta.get("format") != "opformer-mf-templates":
        raise TemplateSetError(f"{meta_path}: not an opformer-mf templates.json")
    if meta.get("format_version") != FORMAT_VERSION:
        raise TemplateSetError(
            f"{meta_path}: format version {meta.get('format_version')} is not supported (expected {FORMAT_VERSION})"
        )
    try:
        meta["obj_id"] = int(meta["obj_id"])
    except (KeyError, TypeError, ValueError):
        raise TemplateSetError(f"{meta_path}: missing or invalid obj_id") from None
    return meta


@dataclass
class TemplateSet:
    obj_id: int
    rgb: np.ndarray  # [N, H, W, 3] uint8
    depth: np.ndarray  # [N, H, W] float32 mm, 0 = background
    mask: np.ndarray  # [N, H, W] bool
    nocs: np.ndarray  # [N, H, W, 3] float32 in [0, 1], 0 outside the mask
    K: np.ndarray  # [N, 3, 3] float64
    poses: np.ndarray  # [N, 4, 4] float64 T_cam_from_obj, mm
    frame: ObjectFrame  # normalisation used for NOCS
    level: int  # icosphere level of the viewpoints
    view_vertex: np.ndarray  # [N] int64: icosphere vertex of each view
    source: dict = field(default_factory=dict)  # {"type": "cad" | "nerf", "from": ..., "object": file, ...}
    render_settings: dict = field(default_factory=dict)
    directory: Path | None = field(default=None, compare=False)  # where it was loaded from / saved to, if anywhere

    # ---------------------------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.rgb)

    @property
    def size(self) -> tuple[int, int]:
        """(height, width)"""
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])

    @property
    def neighbours(self) -> list[list[int]]:
        """One-ring neighbours of each view, as view indices (views not present in the set are dropped)."""
        ico = icosphere(self.level)
        index_of = {int(v): i for i, v in enumerate(self.view_vertex)}
        return [[index_of[n] for n in ico.neighbours[int(v)] if n in index_of] for v in self.view_vertex]

    def object_points(self, i: int) -> np.ndarray:
        """Object coordinates (mm) [H, W, 3] of view ``i``, decoded from NOCS (0 outside the mask)."""
        pts = self.frame.from_nocs(self.nocs[i])
        return np.where(self.mask[i][..., None], pts, 0.0)

    def with_object(self, path: str | Path) -> "TemplateSet":
        """The same set recording ``path`` as the object file it was made from (``source["object"]``)."""
        return dataclasses.replace(self, source={**self.source, OBJECT_KEY: str(Path(path).resolve())})

    def fingerprint(self) -> str:
        """Content hash: changes whenever pixels, poses or intrinsics change (for embedding caches)."""
        h = hashlib.sha256()
        for a in (self.rgb, self.mask, self.nocs.astype(np.float16), self.K, self.poses):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(str(self.obj_id).encode())
        return h.hexdigest()[:16]

    def resized(self, size: int) -> "TemplateSet":
        """The same views at ``size`` x ``size`` px (square templates only), as if rendered at that size.

        Colour and mask are area-averaged (mask: coverage > 0.5); depth and NOCS take the source pixel nearest each new
        pixel centre (averaging would invent surface points across depth edges), zeroed outside the new mask. K is
        scaled about pixel centres: u' = (u + 0.5) s - 0.5. For a network trained at another template size (the
        shipped small model: 224 px) given templates made at the default 420 px.
        """
        import cv2

        H, W = self.size
        if H != W:
            raise ValueError(f"TemplateSet.resized: templates of object {self.obj_id} are {H}x{W}, not square")
        if size == H:
            return self
        if size <= 0:
            raise ValueError(f"TemplateSet.resized: size must be positive, got {size}")
        s = size / H
        area = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        n = len(self)
        rgb = np.stack([cv2.resize(self.rgb[i], (size, size), interpolation=area) for i in range(n)])
        cover = np.stack([cv2.resize(self.mask[i].astype(np.float32), (size, size), interpolation=area)
                          for i in range(n)])  # fmt: skip
        mask = cover > 0.5
        src = np.clip(np.floor((np.arange(size) + 0.5) / s).astype(np.int64), 0, H - 1)  # nearest source pixel
        depth = self.depth[:, src][:, :, src] * mask
        nocs = self.nocs[:, src][:, :, src] * mask[..., None]
        mask &= depth > 0
        K = rescale_K(self.K, s)
        return dataclasses.replace(self, rgb=rgb, depth=depth.astype(np.float32), mask=mask,
                                   nocs=nocs.astype(np.float32), K=K,
                                   render_settings={**self.render_settings, "resized_from": [H, W]})  # fmt: skip

    # ---------------------------------------------------------------------------------------------------------------
    def validate(self, where: str = "TemplateSet") -> None:
        n = len(self.rgb)
        if n == 0:
            raise TemplateSetError(f"{where}: no views")
        if self.rgb.dtype != np.uint8 or self.rgb.ndim != 4 or self.rgb.shape[-1] != 3:
            raise TemplateSetError(f"{where}: rgb must be uint8 [N, H, W, 3], got {self.rgb.dtype} {self.rgb.shape}")
        H, W = self.rgb.shape[1:3]
        expect = {
            "depth": ((n, H, W), self.depth),
            "mask": ((n, H, W), self.mask),
            "nocs": ((n, H, W, 3), self.nocs),
            "K": ((n, 3, 3), self.K),
            "poses": ((n, 4, 4), self.poses),
            "view_vertex": ((n,), self.view_vertex),
        }
        for name, (shape, arr) in expect.items():
            if np.asarray(arr).shape != shape:
                raise TemplateSetError(f"{where}: {name} has shape {np.asarray(arr).shape}, expected {shape}")
        if self.mask.dtype != bool:
            raise TemplateSetError(f"{where}: mask must be bool")
        if not np.all(np.isfinite(self.depth)) or (self.depth < 0).any():
            raise TemplateSetError(f"{where}: depth must be finite and >= 0")
        if not np.array_equal(self.mask, self.depth > 0):
            raise TemplateSetError(f"{where}: mask must equal depth > 0")
        if not np.all(np.isfinite(self.nocs)) or self.nocs.min() < 0 or self.nocs.max() > 1:
            raise TemplateSetError(f"{where}: NOCS must lie in [0, 1]")
        if not self.mask.reshape(n, -1).any(axis=1).all():
            empty = np.nonzero(~self.mask.reshape(n, -1).any(axis=1))[0]
            raise TemplateSetError(f"{where}: views {empty.tolist()} have no foreground")
        n_ico = len(icosphere(self.level))
        if self.view_vertex.min() < 0 or self.view_vertex.max() >= n_ico:
            raise TemplateSetError(f"{where}: view_vertex out of range for icosphere level {self.level}")
        for i in range(n):
            check_K(self.K[i], f"{where}: K of view {i}")
            check_pose(self.poses[i], f"{where}: pose of view {i}")

    # ---------------------------------------------------------------------------------------------------------------
    def save(self, out_dir: str | Path, overwrite: bool = False, workers: int | None = None) -> Path:
        """Write the directory format atomically (temp dir, then rename). The views' PNGs are encoded and written on
        ``workers`` threads (default: up to 8 cores; OpenCV's encoder releases the GIL); the files do not depend on
        it."""
        self.validate(str(out_dir))
        out_dir = Path(out_dir)
        n, H, W = self.depth.shape
        max_depth = float(self.depth.max())
        # 0.1 mm steps keep templates exact to well below a pixel's footprint; coarser only for far-away cameras.
        depth_scale = max(0.1, float(np.ceil(max_depth / 65535.0 * 1000.0) / 1000.0))
        with atomic_dir(out_dir, overwrite=overwrite) as tmp:
            for sub in ("rgb", "depth", "mask_visib", "nocs"):
                (tmp / sub).mkdir()
            workers = workers or min(8, os.cpu_count() or 1)
            with ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
                entries = list(ex.map(lambda i: self._write_view(tmp, i, depth_scale), range(n)))
            scene_camera = {str(i): e[0] for i, e in enumerate(entries)}
            scene_gt = {str(i): e[1] for i, e in enumerate(entries)}
            scene_gt_info = {str(i): e[2] for i, e in enumerate(entries)}
            meta = {
                "format": "opformer-mf-templates",
                "format_version": FORMAT_VERSION,
                "obj_id": int(self.obj_id),
                "num_views": int(n),
                "image_size": [int(H), int(W)],
                "source": _source_for(self.source, out_dir),
                "icosphere_level": int(self.level),
                "view_vertex": [int(v) for v in self.view_vertex],
                "neighbours": self.neighbours,
                "normalisation": self.frame.to_dict(),
                "nocs_scale": NOCS_SCALE,
                "depth_scale": depth_scale,
                "render_settings": self.render_settings,
            }
            import json

            (tmp / "scene_camera.json").write_text(json.dumps(scene_camera, indent=1))
            (tmp / "scene_gt.json").write_text(json.dumps(scene_gt, indent=1))
            (tmp / "scene_gt_info.json").write_text(json.dumps(scene_gt_info, indent=1))
            (tmp / "templates.json").write_text(json.dumps(meta, indent=1))
        self.directory = out_dir
        return out_dir

    def _write_view(self, tmp: Path, i: int, depth_scale: float) -> tuple[dict, list, list]:
        """Write view ``i``'s four PNGs into ``tmp``; its (scene_camera, scene_gt, scene_gt_info) entries."""
        write_png(tmp / "rgb" / f"{i:06d}.png", self.rgb[i])
        write_png16(tmp / "depth" / f"{i:06d}.png", np.round(self.depth[i] / depth_scale).astype(np.uint16))
        write_png(tmp / "mask_visib" / f"{i:06d}_000000.png", self.mask[i])
        nocs16 = np.round(self.nocs[i] * NOCS_SCALE).astype(np.uint16) * self.mask[i][..., None]
        write_png16(tmp / "nocs" / f"{i:06d}.png", nocs16.astype(np.uint16))
        camera = {"cam_K": self.K[i].reshape(-1).tolist(), "depth_scale": depth_scale}
        gt = [{"cam_R_m2c": self.poses[i, :3, :3].reshape(-1).tolist(), "cam_t_m2c": self.poses[i, :3, 3].tolist(),
               "obj_id": int(self.obj_id)}]  # fmt: skip
        bbox = list(mask_bbox(self.mask[i]))
        px = int(self.mask[i].sum())
        info = [{"bbox_obj": bbox, "bbox_visib": bbox, "px_count_all": px, "px_count_valid": px, "px_count_visib": px,
                 "visib_fract": 1.0}]  # fmt: skip
        return camera, gt, info

    @classmethod
    def load(cls, path: str | Path) -> "TemplateSet":
        """Read and validate a TemplateSet directory; errors name the offending file."""
        path = Path(path)
        meta = read_metadata(path)
        meta_path = path / "templates.json"
        try:
            n = int(meta["num_views"])
            H, W = (int(v) for v in meta["image_size"])
            view_vertex = np.asarray(meta["view_vertex"], dtype=np.int64)
            frame = ObjectFrame.from_dict(meta["normalisation"])
            level = int(meta["icosphere_level"])
            nocs_scale = float(meta["nocs_scale"])
        except (KeyError, TypeError, ValueError) as e:
            raise TemplateSetError(f"{meta_path}: missing or invalid field ({e})") from None
        cams = read_json(path / "scene_camera.json")
        gts = read_json(path / "scene_gt.json")
        for name, d in (("scene_camera.json", cams), ("scene_gt.json", gts)):
            if len(d) != n or len(view_vertex) != n:
                raise TemplateSetError(f"{path / name}: holds {len(d)} views, templates.json says {n}")
        rgb = np.zeros((n, H, W, 3), np.uint8)
        depth = np.zeros((n, H, W), np.float32)
        mask = np.zeros((n, H, W), bool)
        nocs = np.zeros((n, H, W, 3), np.float32)
        K = np.zeros((n, 3, 3))
        poses = np.tile(np.eye(4), (n, 1, 1))
        for i in range(n):
            key = str(i)
            if key not in cams or key not in gts:
                raise TemplateSetError(f"{path}: view {i} missing from scene_camera.json or scene_gt.json")
            files = {
                "rgb": path / "rgb" / f"{i:06d}.png",
                "depth": path / "depth" / f"{i:06d}.png",
                "mask": path / "mask_visib" / f"{i:06d}_000000.png",
                "nocs": path / "nocs" / f"{i:06d}.png",
            }
            try:
                img = {
                    "rgb": read_image(files["rgb"]),
                    "depth": read_png16(files["depth"]),
                    "mask": read_mask(files["mask"]),
                    "nocs": read_png16(files["nocs"]),
                }
            except (FileNotFoundError, DataError) as e:
                raise TemplateSetError(str(e)) from None
            for name, a in img.items():
                want = (H, W, 3) if name in ("rgb", "nocs") else (H, W)
                if a.shape != want:
                    raise TemplateSetError(f"{files[name]}: shape {a.shape}, expected {want}")
            cam = cams[key]
            try:
                K[i] = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
                depth_scale = float(cam["depth_scale"])
                gt = gts[key][0]
                poses[i, :3, :3] = np.asarray(gt["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
                poses[i, :3, 3] = np.asarray(gt["cam_t_m2c"], dtype=np.float64)
            except (KeyError, IndexError, TypeError, ValueError) as e:
                raise TemplateSetError(f"{path}: view {i}: bad camera or pose entry ({e})") from None
            rgb[i] = img["rgb"]
            depth[i] = img["depth"].astype(np.float32) * depth_scale
            mask[i] = img["mask"]
            nocs[i] = img["nocs"].astype(np.float32) / nocs_scale
            if not np.array_equal(mask[i], depth[i] > 0):
                raise TemplateSetError(
                    f"{files['mask']}: mask disagrees with {files['depth'].name} (mask != depth > 0)"
                )
        ts = cls(
            obj_id=int(meta["obj_id"]), rgb=rgb, depth=depth, mask=mask, nocs=nocs, K=K, poses=poses, frame=frame,
            level=level, view_vertex=view_vertex, source=meta.get("source", {}),
            render_settings=meta.get("render_settings", {}), directory=path,
        )  # fmt: skip
        ts.validate(str(path))
        return ts


def _source_for(source: dict, out_dir: Path) -> dict:
    """``source`` as written into ``out_dir``: an absolute object path inside the folder that holds ``out_dir`` (e.g.
    onboarding's ``OUT/nerf/nerf.pt`` next to ``OUT/templates``) becomes relative, so the folder can move."""
    obj = source.get(OBJECT_KEY)
    if not isinstance(obj, str) or not Path(obj).is_absolute():
        return source
    parent = Path(out_dir).resolve().parent
    try:
        Path(obj).relative_to(parent)
    except ValueError:
        return source
    return {**source, OBJECT_KEY: os.path.relpath(obj, Path(out_dir).resolve())}
