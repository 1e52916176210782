"""Synthetic multi-object scenes and their training crops, with exact per-pixel object coordinates (MegaPose-style).

One scene is 1-4 objects at random poses (uniform rotations, bounding-sphere centres projecting inside a 640 x 480
camera at depths giving 15-60% of the image height), 0-2 occluders (procedural objects of a separate seed range
placed between the camera and a target), and a random light (Lambertian, plus a Blinn-Phong highlight in a fraction
of the scenes). Its samples are crops around up to ``crops_per_image`` targets with >= 30% of their silhouette
visible (measured on a reduced render of the scene): the box is jittered (centre N(0, 0.08) x box size, log-scale
N(0, 0.1)), ``geometry.crop_camera`` turns it into an S x S virtual camera (pad 1.2, as inference), and the scene is
rendered AGAIN in that camera (no resampling of the NOCS / instance maps) over a random background (procedural
clutter, a sample photograph, or a random crop of an image of ``--backgrounds``). Crop pixels outside the original
image are black, as in an inference crop at the image border. A sample keeps the RGB (uint8), the target's NOCS
(float16, its own frame; 0 off the target) and VISIBLE mask, the crop camera and pose.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from opformer_mf.bop.results import mask_bbox
from opformer_mf.geometry import crop_camera, make_K, pose_to_crop, random_rotation, warp_to_crop
from opformer_mf.synthetic.objects import (OCCLUDER_SEED, TRAIN_FAMILIES, ObjectEntry, SyntheticDataError,
                                           load_object_mesh, mesh_cache_path, read_mesh_cache)  # fmt: skip

__all__ = ["DataConfig", "PATCH", "SceneGenerator"]

log = logging.getLogger(__name__)

PATCH = 14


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
    diameter_mm: tuple[float, float] = (30.0, 400.0)  # sizes (log-uniform); meshes outside it are rescaled into it
    families: tuple[str, ...] | None = TRAIN_FAMILIES  # procedural shape families; None = the first generator
    specular: float = 0.5  # fraction of scenes lit with a Blinn-Phong highlight
    photo_backgrounds: float = 0.4  # fraction of procedural-background crops that show a sample photograph
    backgrounds: str | None = None  # folder of images for backgrounds (default: procedural clutter)
    occluder_pool: int = 24  # procedural occluder meshes per process
    objects_per_shard: int = 32  # distinct objects a shard draws from (mesh / template locality)
    shard_images: int = 128  # scene images per shard
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("focal_range", "objects_per_image", "occluders_per_image", "apparent_size", "diameter_mm"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.families is not None:
            self.families = tuple(self.families)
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


def _pose(R: np.ndarray, center_obj: np.ndarray, position_cam: np.ndarray) -> np.ndarray:
    """T_cam_from_obj with rotation R that puts the object's frame centre at ``position_cam``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = position_cam - R @ center_obj
    return T


class _Backgrounds:
    """Background images for crops: random crops of a folder's images, or procedural clutter / pattern images."""

    def __init__(self, folder: str | None, rng: np.random.Generator, pool: int = 8, photo_fraction: float = 0.0) -> None:
        self.files: list[Path] = []
        if folder:
            root = Path(folder)
            if not root.is_dir():
                raise FileNotFoundError(f"{root}: backgrounds folder not found")
            self.files = sorted(p for p in root.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
            if not self.files:
                raise SyntheticDataError(f"{root}: no .jpg / .png images for backgrounds")
        self.rng = rng
        self.pool: list[np.ndarray] = []
        self.pool_size = pool
        self.photo_fraction = float(photo_fraction)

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
                raise SyntheticDataError("5 background images in a row could not be read")
            h, w = img.shape[:2]
            s = int(min(h, w) * self.rng.uniform(0.3, 1.0))
            y0, x0 = int(self.rng.integers(h - s + 1)), int(self.rng.integers(w - s + 1))
            return cv2.resize(img[y0 : y0 + s, x0 : x0 + s], (size, size), interpolation=cv2.INTER_AREA)
        if self.rng.random() < self.photo_fraction:
            from opformer_mf.synthetic.textures import photo_crop

            img = photo_crop(self.rng, size, size)
            if img is not None:
                return img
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
            raise SyntheticDataError("no usable object in the object table")
        self.rng = np.random.default_rng([config.seed, seed, 3])
        W, H, S = config.scene_width, config.scene_height, config.size
        self.vs = min(float(config.visib_scale), S / W, S / H)
        self.visib_size = (max(1, int(W * self.vs)), max(1, int(H * self.vs)))
        self.renderer = Renderer(S, S, device_index=egl_device, max_cached_meshes=max_meshes + config.occluder_pool + 8)
        self.backgrounds = _Backgrounds(config.backgrounds, self.rng, photo_fraction=config.photo_backgrounds)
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
        """One of ``occluder_pool`` fixed procedural occluders (the same in every process: seeds 2e6 + k), of the
        training families (the first generator's kinds when ``families`` is None)."""
        from opformer_mf.synthetic.procedural import make_object, make_textured_object

        k = int(self.rng.integers(self.cfg.occluder_pool))
        m = self._occluders.get(k)
        if m is None:
            size = float(np.random.default_rng([OCCLUDER_SEED, k]).uniform(30.0, 200.0))
            if self.cfg.families:
                m = make_object(OCCLUDER_SEED + k, size_mm=size, faces_target=2000, texture_size=256,
                                families=self.cfg.families)  # fmt: skip
            else:
                m = make_textured_object(OCCLUDER_SEED + k, size_mm=size, faces_target=2000, texture_size=256)
            self._occluders[k] = m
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
        if rng.random() < c.specular:
            light.specular = float(rng.uniform(0.15, 0.9))
            light.shininess = float(math.exp(rng.uniform(math.log(8.0), math.log(200.0))))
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
            s = self._crop_sample(meshes, poses, int(j), entries[j], K, np.asarray(mask_bbox(visib), np.float64) / vs, light, vf, image_id)
            if s is not None:
                out.append(s)
        return out

    def _crop_sample(self, meshes, poses, j: int, entry: ObjectEntry, K: np.ndarray, box: np.ndarray, light,
                     visib_fract: float, image_id: int) -> dict[str, Any] | None:  # fmt: skip
        import cv2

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
        light_c = dataclasses.replace(light, direction=R @ light.direction)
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
