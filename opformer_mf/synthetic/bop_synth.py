"""Synthetic BOP test sets: textured meshes rendered into cluttered multi-object scenes with exact BOP ground truth.

What it writes under ``out_dir`` (atomically: everything goes to a temp folder that is renamed at the end):

- ``camera.json``; ``models/`` and ``models_eval/`` (``obj_{id:06d}.ply`` in mm, binary PLY with ``texture_u/v`` and a
  ``comment TextureFile obj_{id:06d}.png`` when the mesh is textured, else vertex colours if it has any; the same mesh
  in both folders) with ``models_info.json`` (no symmetries: the objects are textured and none are declared);
- ``{split}/{scene:06d}/``: ``rgb/`` (PNG), ``depth/`` (uint16 PNG, mm = value * depth_scale), ``mask/`` (amodal:
  each object rendered alone) and ``mask_visib/`` ({im:06d}_{gt:06d}.png, 0/255), ``scene_camera.json``,
  ``scene_gt.json``, ``scene_gt_info.json``;
- ``test_targets_bop19.json`` and ``test_targets_bop24.json`` (as the toolkit's create_test_targets.py builds them);
- ``default_detections/gtjitter_{dataset}-{split}.json``: default detections in the CNOS / BOP 2D-detection format,
  made from the ground-truth visible masks with jitter plus false positives (see `_detections_for_image`);
- ``bop_synth.json``: the settings that made it.

Ground truth follows bop_toolkit's scripts/calc_gt_masks.py and calc_gt_info.py exactly, computed from the depth PNG as
written (quantised) and from each object's own render: visibility = ``dist_gt > 0 and (dist_gt - dist_im <= delta or
dist_im == 0)`` on distance images (delta = 15 mm, 'bop19' mode); px_count_all and bbox_obj count the silhouette on a
3x canvas (the image plus one image size on every side), so truncated objects keep their off-image pixels; bboxes are
``[x_min, y_min, x_max - x_min, y_max - y_min]`` (the toolkit's calc_2d_bbox) and bbox_obj is [-1]*4 when nothing is
visible, as there. ``visib_delta=None`` takes visibility from the renderer's instance map instead.

Scenes: every image draws 3-5 (``objects_per_image``) objects with uniformly random rotations, bounding-box centres
projecting inside the image at 400-1200 mm depth, non-intersecting bounding spheres (so no interpenetration), and about
half of them aimed behind/in front of an earlier object so that occlusions are frequent; a random light and a random
clutter background per image. The camera is fixed (58 deg horizontal field of view, principal point a little off
centre), as in most BOP test sets.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from opformer_mf.templates.mesh import MESH_SUFFIXES, Mesh, load_mesh
from opformer_mf.geometry import random_rotation

from opformer_mf.templates.renderer import Light, Renderer
from opformer_mf.synthetic.capture import random_background

__all__ = ["BopSynthSummary", "make_bop_synth", "synth_camera", "procedural_meshes", "expand_mesh_paths",
           "DETECTIONS_METHOD"]  # fmt: skip

log = logging.getLogger(__name__)

DETECTIONS_METHOD = "gtjitter"  # method part of the default-detections file name
_NAME_RE = re.compile(r"^[A-Za-z0-9]+$")  # BOP result names: dataset and split may not contain '-' or '_'
_MAX_RAW_DEPTH = 65535


@dataclass
class BopSynthSummary:
    root: Path
    split: str
    obj_ids: list[int]
    n_scenes: int
    n_images: int
    n_instances: int  # GT object instances over all images
    n_targets_bop19: int
    n_detections: int  # including the false positives
    n_false_positives: int
    detections_path: Path
    seconds: float

    def __str__(self) -> str:
        return (f"wrote BOP split '{self.split}' to {self.root}: {self.n_scenes} scenes, {self.n_images} images, "
                f"{len(self.obj_ids)} objects, {self.n_instances} instances, {self.n_targets_bop19} bop19 targets, "
                f"{self.n_detections} default detections ({self.n_false_positives} false positives) in "
                f"{self.detections_path.relative_to(self.root)}, {self.seconds:.1f} s")  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------------------------------
def synth_camera(width: int, height: int, hfov_deg: float = 58.0) -> np.ndarray:
    """K [3,3] with square pixels, the given horizontal field of view and the principal point a little off centre."""
    from opformer_mf.geometry import make_K

    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return make_K(f, f, (width - 1) / 2.0 + 0.011 * width, (height - 1) / 2.0 - 0.008 * height)


def procedural_meshes(n: int, seed: int = 0, size_mm: tuple[float, float] = (70.0, 180.0),
                      faces_target: int | None = None, texture_size: int = 512) -> list[Mesh]:
    """n random textured objects (opformer_mf.synthetic.procedural) with bounding-sphere diameters drawn from
    ``size_mm``."""
    from opformer_mf.synthetic.procedural import make_textured_object

    if n < 1:
        raise ValueError(f"need at least one procedural object, got {n}")
    rng = np.random.default_rng(seed)
    sizes = rng.uniform(*size_mm, size=n)
    return [make_textured_object(int(seed) * 1000 + i, size_mm=float(s), faces_target=faces_target,
                                 texture_size=texture_size) for i, s in enumerate(sizes)]  # fmt: skip


def _load_meshes(meshes: Sequence[Mesh | str | os.PathLike], units: str) -> list[Mesh]:
    if isinstance(meshes, (str, os.PathLike, Mesh)):
        meshes = [meshes]
    meshes = list(meshes)
    if not meshes:
        raise ValueError("bop synth: no meshes given")
    out = []
    for i, m in enumerate(meshes):
        if isinstance(m, Mesh):
            if m.num_faces == 0:
                raise ValueError(f"bop synth: mesh {i} ({m.name or 'unnamed'}) has no faces")
            if not np.isfinite(m.vertices).all():
                raise ValueError(f"bop synth: mesh {i} ({m.name or 'unnamed'}) has NaN/inf vertices")
        elif isinstance(m, (str, os.PathLike)):
            m = load_mesh(m, units=units)  # MeshError / MeshFileNotFoundError name the file
        else:
            raise TypeError(f"bop synth: meshes must be Mesh objects or paths, got {type(m).__name__} at index {i}")
        out.append(_centred(m))
    return out


def _centred(mesh: Mesh) -> Mesh:
    """The mesh with its origin at its 3D bounding-box centre (BOP's model convention); the same object if it is."""
    c = mesh.bbox_center()
    if np.abs(c).max() <= 1e-6 * max(mesh.bounding_radius(), 1e-9):
        return mesh
    T = np.eye(4)
    T[:3, 3] = -c
    return mesh.transformed(T)


def _check_obj_ids(obj_ids: Sequence[int] | None, n: int) -> list[int]:
    if obj_ids is None:
        return list(range(1, n + 1))
    ids = [int(o) for o in obj_ids]
    if len(ids) != n:
        raise ValueError(f"bop synth: {len(ids)} obj_ids for {n} meshes")
    if any(o < 1 or o > 999999 for o in ids) or len(set(ids)) != n:
        raise ValueError(f"bop synth: obj_ids must be distinct integers in 1..999999, got {ids}")
    return ids


# ----------------------------------------------------------------------------------------------------------------------
# scene layout
# ----------------------------------------------------------------------------------------------------------------------
def _pick_objects(rng: np.random.Generator, n_meshes: int, n: int, max_instances: int) -> np.ndarray:
    counts = np.zeros(n_meshes, np.int64)
    picks = []
    for _ in range(min(n, n_meshes * max_instances)):
        free = np.flatnonzero(counts < max_instances)
        k = int(rng.choice(free))
        counts[k] += 1
        picks.append(k)
    return np.array(picks, np.int64)


def _layout(rng: np.random.Generator, radii: np.ndarray, K: np.ndarray, width: int, height: int,
            depth_range: tuple[float, float], occlusion_prob: float = 0.5, tries: int = 60) -> np.ndarray:
    """Bounding-sphere centres [n,3] (camera frame, mm): projected inside the image (5% margin), depth in
    depth_range (at least 1.5 radii: the camera stays outside every object), spheres not intersecting. With
    probability occlusion_prob an object is aimed near an earlier one's line of sight, at another depth."""
    Kinv = np.linalg.inv(K)
    f = float(K[0, 0])
    centres: list[np.ndarray] = []
    for j, r in enumerate(radii):
        z_lo = max(depth_range[0], 1.5 * r)
        z_hi = max(depth_range[1], z_lo)
        best, best_gap = None, -np.inf
        for _ in range(tries):
            z = rng.uniform(z_lo, z_hi)
            if centres and rng.random() < occlusion_prob:
                k = int(rng.integers(len(centres)))
                uv = (K @ centres[k])[:2] / centres[k][2]
                uv = uv + rng.normal(0.0, 0.5 * f * radii[k] / centres[k][2], 2)
                uv = np.clip(uv, [0.05 * width, 0.05 * height], [0.95 * (width - 1), 0.95 * (height - 1)])
            else:
                uv = rng.uniform([0.05 * width, 0.05 * height], [0.95 * (width - 1), 0.95 * (height - 1)])
            c = z * (Kinv @ np.array([uv[0], uv[1], 1.0]))
            gap = min((np.linalg.norm(c - ck) - (r + radii[k]) for k, ck in enumerate(centres)), default=np.inf)
            if gap > best_gap:
                best, best_gap = c, gap
            if gap >= 0:
                break
        if best_gap < 0:
            log.debug("bop synth: object %d of an image intersects another's bounding sphere by %.1f mm", j, -best_gap)
        centres.append(best)
    return np.array(centres).reshape(-1, 3)


# ----------------------------------------------------------------------------------------------------------------------
# ground truth (bop_toolkit calc_gt_masks.py / calc_gt_info.py)
# ----------------------------------------------------------------------------------------------------------------------
def _dist_factors(K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(u - cx) / fx and (v - cy) / fy, float64 [H,W]: toolkit misc.Precomputer."""
    xs, ys = np.meshgrid(np.arange(width), np.arange(height))
    return (xs - K[0, 2]) / np.float64(K[0, 0]), (ys - K[1, 2]) / np.float64(K[1, 1])


def _dist(depth: np.ndarray, pre_x: np.ndarray, pre_y: np.ndarray) -> np.ndarray:
    """Distance from the camera centre: toolkit misc.depth_im_to_dist_im_fast (same operations, so same bits);
    works on full images or on matching 1D pixel selections."""
    return np.sqrt(np.multiply(pre_x, depth) ** 2 + np.multiply(pre_y, depth) ** 2 + depth.astype(np.float64) ** 2)


def _bbox_toolkit(xmin: int, ymin: int, xmax: int, ymax: int) -> tuple[int, int, int, int]:
    """calc_2d_bbox (not clipped): width and height are max - min, as in every BOP scene_gt_info.json."""
    return int(xmin), int(ymin), int(xmax - xmin), int(ymax - ymin)


def _projected_bbox(T: np.ndarray, lo: np.ndarray, hi: np.ndarray, K: np.ndarray
                    ) -> tuple[float, float, float, float] | None:
    """Pixel range (u0, v0, u1, v1) that contains the object's silhouette (the projected corners of its 3D box, which
    contains it and is convex); None if a corner is not in front of the camera."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pc = corners @ T[:3, :3].T + T[:3, 3]
    if (pc[:, 2] <= 1e-6).any():
        return None
    uv = (pc @ K.T)[:, :2] / pc[:, 2:3]
    return float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max())


@dataclass
class _Outside:
    """The part of an amodal silhouette outside the image but inside the toolkit's 3x canvas."""

    count: int = 0
    xmin: int = 1 << 30
    ymin: int = 1 << 30
    xmax: int = -(1 << 30)
    ymax: int = -(1 << 30)


def _outside_silhouette(renderer: Renderer, mesh: Mesh, T: np.ndarray, K: np.ndarray, box) -> _Outside:
    """Render the 8 image-sized tiles around the image that the object may reach (shifted principal point: tile
    (dx, dy) holds canvas pixels u + dx W, v + dy H) and count the silhouette there."""
    W, H = renderer.width, renderer.height
    tiles = []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dx == 0 and dy == 0:
                continue
            if box is not None:
                u0, v0, u1, v1 = box
                if u1 + 1 < dx * W or u0 - 1 > dx * W + W - 1 or v1 + 1 < dy * H or v0 - 1 > dy * H + H - 1:
                    continue
            tiles.append((dx, dy))
    out = _Outside()
    if not tiles:
        return out
    Ks = np.repeat(K[None], len(tiles), 0)
    for k, (dx, dy) in enumerate(tiles):
        Ks[k, 0, 2] -= dx * W
        Ks[k, 1, 2] -= dy * H
    depth = renderer.render_depth(mesh, Ks, np.repeat(T[None], len(tiles), 0))
    for (dx, dy), d in zip(tiles, depth):
        m = d > 0
        n = int(m.sum())
        if not n:
            continue
        out.count += n
        rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
        out.xmin, out.xmax = min(out.xmin, cols[0] + dx * W), max(out.xmax, cols[-1] + dx * W)
        out.ymin, out.ymax = min(out.ymin, rows[0] + dy * H), max(out.ymax, rows[-1] + dy * H)
    return out


def _gt_info(amodal_depth: np.ndarray, dist_im: np.ndarray, pre: tuple[np.ndarray, np.ndarray], outside: _Outside,
             delta: float | None, instance_visib: np.ndarray | None):
    """(mask [H,W], mask_visib [H,W], GTInfo) of one GT instance, as calc_gt_masks.py + calc_gt_info.py compute them.

    amodal_depth: the object rendered alone (mm); dist_im: distance image of the depth PNG as read back;
    instance_visib: used instead of the delta test when delta is None."""
    from opformer_mf.bop.dataset import GTInfo

    mask = amodal_depth > 0
    v, u = np.nonzero(mask)
    d_test = dist_im[v, u]
    if delta is None:
        visib_px = instance_visib[v, u]
    else:
        d_gt = _dist(amodal_depth[v, u], pre[0][v, u], pre[1][v, u])
        d_diff = d_gt.astype(np.float32) - d_test.astype(np.float32)
        visib_px = ((d_diff <= delta) | (d_test == 0)) & (d_gt > 0)
    visib = np.zeros_like(mask)
    visib[v[visib_px], u[visib_px]] = True

    px_all = len(v) + outside.count
    px_valid = int((d_test > 0).sum())
    px_visib = int(visib_px.sum())
    bbox_obj = bbox_visib = (-1, -1, -1, -1)
    if px_visib > 0:
        xmin, xmax = min(int(u.min()), outside.xmin), max(int(u.max()), outside.xmax)
        ymin, ymax = min(int(v.min()), outside.ymin), max(int(v.max()), outside.ymax)
        bbox_obj = _bbox_toolkit(xmin, ymin, xmax, ymax)
        uv, vv = u[visib_px], v[visib_px]
        bbox_visib = _bbox_toolkit(uv.min(), vv.min(), uv.max(), vv.max())
    info = GTInfo(bbox_obj, bbox_visib, int(px_all), px_valid, px_visib, px_visib / float(px_all) if px_all else 0.0)
    return mask, visib, info


# ----------------------------------------------------------------------------------------------------------------------
# default detections
# ----------------------------------------------------------------------------------------------------------------------
def _jitter_mask(rng: np.random.Generator, mask: np.ndarray, jitter: float, min_iou: float = 0.6) -> np.ndarray:
    """The mask warped by a random shift (~ jitter x its bbox size) and per-axis scale (~ 1 +- jitter) about its bbox
    centre, both clipped at 2 jitter. A draw whose IoU with the mask falls below min_iou (thin or tiny visible parts)
    is redrawn with half the jitter, so the result stays a correct detection; the mask itself after 4 tries."""
    import cv2

    from opformer_mf.bop.results import mask_bbox

    if jitter <= 0:
        return mask.copy()
    x, y, w, h = mask_bbox(mask)
    # Work in a crop that holds every warped pixel: a bbox point moves at most 2j (w/2) + 2j w = 3 j w.
    pad = int(np.ceil(3 * jitter * max(w, h))) + 2
    H, W = mask.shape
    x0, y0, x1, y1 = max(0, x - pad), max(0, y - pad), min(W, x + w + pad), min(H, y + h + pad)
    crop = mask[y0:y1, x0:x1]
    src = crop.astype(np.uint8)
    cx, cy = x - x0 + (w - 1) / 2.0, y - y0 + (h - 1) / 2.0
    for _ in range(4):
        sx, sy, tx, ty = np.clip(rng.normal(0.0, jitter, 4), -2 * jitter, 2 * jitter)
        sx, sy = 1.0 + sx, 1.0 + sy
        M = np.array([[sx, 0.0, (1 - sx) * cx + tx * w], [0.0, sy, (1 - sy) * cy + ty * h]])
        warped = cv2.warpAffine(src, M, (x1 - x0, y1 - y0), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0) > 0  # fmt: skip
        if _iou(warped, crop) >= min_iou:
            out = np.zeros_like(mask)
            out[y0:y1, x0:x1] = warped
            return out
        jitter *= 0.5
    return mask.copy()


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / u) if u else 0.0


def _detections_for_image(rng: np.random.Generator, scene_id: int, im_id: int, gt_obj_ids: Sequence[int],
                          visib_masks: Sequence[np.ndarray], visib_fracts: Sequence[float], all_obj_ids: Sequence[int],
                          jitter: float, fp_rate: float) -> list:
    """Detections of one image, by decreasing score.

    True positives: one per GT instance with visible pixels, segmentation = its visible mask jittered (`_jitter_mask`:
    IoU >= 0.6 with the GT visible mask, i.e. always a correct detection),
    bbox = that mask's tight COCO box [x, y, w, h] (w = x_max - x_min + 1, as pycoco_utils.bbox_from_binary_mask),
    score in [0.3, 1] growing with the visible fraction. False positives: Poisson(fp_rate x true positives) per image,
    score in [0.05, 0.5); half are a real object under another object's label (if there are several objects), the
    rest an ellipse somewhere in the image labelled with an object that is not there. Every entry carries
    ``synth_gt_id`` (index in scene_gt, -1 for false positives) and ``synth_kind`` (tp / fp_label / fp_background)
    on top of the CNOS fields, so detector-quality studies can be made; readers ignore unknown keys."""
    import cv2

    from opformer_mf.bop.results import make_detection, mask_bbox

    H, W = visib_masks[0].shape if len(visib_masks) else (0, 0)
    dets = []
    visible = [k for k, m in enumerate(visib_masks) if m.any()]
    for k in visible:
        m = _jitter_mask(rng, visib_masks[k], jitter)
        score = float(np.clip(0.55 + 0.45 * np.sqrt(visib_fracts[k]) - rng.uniform(0.0, 0.2), 0.3, 1.0))
        d = make_detection(scene_id, im_id, gt_obj_ids[k], score, mask=m, time=0.0)
        d.extra.update(synth_gt_id=int(k), synth_kind="tp")
        dets.append(d)
    n_fp = int(rng.poisson(fp_rate * max(len(visible), 1))) if fp_rate > 0 and H > 0 else 0
    ids = list(all_obj_ids)
    for _ in range(n_fp):
        score = float(rng.uniform(0.05, 0.5))
        if visible and len(ids) > 1 and rng.random() < 0.5:
            k = int(rng.choice(visible))
            label = int(rng.choice([o for o in ids if o != gt_obj_ids[k]]))
            m, kind = _jitter_mask(rng, visib_masks[k], jitter), "fp_label"
        else:
            if visible:
                _, _, bw, bh = mask_bbox(visib_masks[int(rng.choice(visible))])
                bw, bh = bw * rng.uniform(0.6, 1.4), bh * rng.uniform(0.6, 1.4)
            else:
                bw, bh = W * rng.uniform(0.08, 0.3), H * rng.uniform(0.08, 0.3)
            bw, bh = float(np.clip(bw, 4, W)), float(np.clip(bh, 4, H))
            cx, cy = rng.uniform(bw / 2, max(W - bw / 2, bw / 2)), rng.uniform(bh / 2, max(H - bh / 2, bh / 2))
            img = np.zeros((H, W), np.uint8)
            cv2.ellipse(img, (int(round(cx)), int(round(cy))), (max(1, int(bw / 2)), max(1, int(bh / 2))),
                        float(rng.uniform(0, 180)), 0, 360, 1, -1)  # fmt: skip
            m, kind = img > 0, "fp_background"
            # A label no object under the box has, where one exists.
            hit = {gt_obj_ids[j] for j in visible
                   if _iou(m, visib_masks[j]) > 0.05 or (m & visib_masks[j]).sum() > 0.3 * visib_masks[j].sum()}
            free = [o for o in ids if o not in hit] or ids
            label = int(rng.choice(free))
        if not m.any():
            continue
        d = make_detection(scene_id, im_id, label, score, mask=m, time=0.0)
        d.extra.update(synth_gt_id=-1, synth_kind=kind)
        dets.append(d)
    dets.sort(key=lambda d: -d.score)
    return dets


# ----------------------------------------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------------------------------------
def _write_models(root: Path, meshes: list[Mesh], obj_ids: list[int]) -> None:
    from opformer_mf.bop.writers import compute_model_info, write_models_info
    from opformer_mf.files import write_png

    from opformer_mf.synthetic.capture import _write_ply

    models, models_eval = root / "models", root / "models_eval"
    infos = {}
    for mesh, obj_id in zip(meshes, obj_ids):
        models.mkdir(parents=True, exist_ok=True)
        tex_name = f"obj_{obj_id:06d}.png" if mesh.is_textured else None
        if tex_name:
            write_png(models / tex_name, mesh.texture)
        _write_ply(models / f"obj_{obj_id:06d}.ply", mesh, tex_name)
        # The toolkit's calc_model_info reads the vertices from the file: the float32 ones we wrote.
        infos[obj_id] = compute_model_info(obj_id, mesh.vertices.astype(np.float64))
    write_models_info(models / "models_info.json", infos)
    shutil.copytree(models, models_eval)


class _Writer:
    """Encodes and writes PNGs on a few threads (OpenCV releases the GIL); at most 2 x workers images in flight.
    Per-file atomicity is not needed: the whole dataset is renamed into place at the end."""

    def __init__(self, workers: int) -> None:
        self.pool = ThreadPoolExecutor(max_workers=workers) if workers > 0 else None
        self.limit = max(1, 2 * workers)
        self.pending: deque[Future] = deque()

    def submit(self, fn, *args) -> None:
        if self.pool is None:
            fn(*args)
            return
        self.pending.append(self.pool.submit(fn, *args))
        while len(self.pending) > self.limit:
            self.pending.popleft().result()

    def finish(self) -> None:
        while self.pending:
            self.pending.popleft().result()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def _write_image_files(scene_dir: Path, im_id: int, rgb: np.ndarray, depth_raw: np.ndarray, masks: list[np.ndarray],
                       visibs: list[np.ndarray]) -> None:
    from opformer_mf.files import write_png, write_png16

    stem = f"{im_id:06d}"
    write_png(scene_dir / "rgb" / f"{stem}.png", rgb)
    write_png16(scene_dir / "depth" / f"{stem}.png", depth_raw)
    for k, (m, v) in enumerate(zip(masks, visibs)):
        write_png(scene_dir / "mask" / f"{stem}_{k:06d}.png", m)
        write_png(scene_dir / "mask_visib" / f"{stem}_{k:06d}.png", v)


def _quantise_depth(depth: np.ndarray, depth_scale: float, pre: tuple[np.ndarray, np.ndarray]
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(raw uint16 [H,W] for the depth PNG, float64 [H,W] distance image of that PNG as a reader gets it back)."""
    raw = np.round(depth.astype(np.float64) / depth_scale)
    if raw.max(initial=0) > _MAX_RAW_DEPTH:
        raise ValueError(f"bop synth: depth {depth.max():.0f} mm overflows the 16-bit PNG (depth_scale {depth_scale})")
    raw = raw.astype(np.uint16)
    depth_im = raw.astype(np.float32)  # exactly what a reader (and the toolkit) gets back from the PNG
    depth_im *= np.float32(depth_scale)
    return raw, _dist(depth_im, *pre)


@dataclass
class _Image:
    idx: np.ndarray  # [n] mesh index of each GT instance
    poses: np.ndarray  # [n, 4, 4] T_cam_from_obj, mm
    rgb: np.ndarray  # [H, W, 3] uint8
    depth_raw: np.ndarray  # [H, W] uint16, mm = raw * depth_scale
    masks: list[np.ndarray]  # amodal, [H, W] bool each
    visibs: list[np.ndarray]
    infos: list  # GTInfo


def _render_image(renderer: Renderer, meshes: list[Mesh], boxes: list, radii: np.ndarray, K: np.ndarray, pre, n: int,
                  max_instances: int, depth_range: tuple[float, float], depth_scale: float, visib_delta: float | None,
                  rng_layout: np.random.Generator, rng_look: np.random.Generator) -> _Image:
    """One test image: layout, scene render, each object alone (amodal masks), the depth PNG and the GT info."""
    W, H = renderer.width, renderer.height
    idx = _pick_objects(rng_layout, len(meshes), n, max_instances)
    centres = _layout(rng_layout, radii[idx], K, W, H, depth_range)
    poses = np.tile(np.eye(4), (len(idx), 1, 1))
    for j in range(len(idx)):
        poses[j, :3, :3] = random_rotation(rng_layout)
        poses[j, :3, 3] = centres[j]  # meshes are centred: origin = bbox centre
    light = Light.random(rng_look)
    bg = random_background(rng_look, H, W)
    scene = renderer.render_scene([meshes[k] for k in idx], list(poses), K, light=light, background=bg)

    raw, dist_im = _quantise_depth(scene.depth, depth_scale, pre)

    amodal = np.empty((len(idx), H, W), np.float32)
    for k in np.unique(idx):  # instances of one mesh in one batched call
        sel = np.flatnonzero(idx == k)
        amodal[sel] = renderer.render_depth(meshes[k], K, poses[sel])
    masks, visibs, infos = [], [], []
    for j, k in enumerate(idx):
        box = _projected_bbox(poses[j], *boxes[k], K)
        # Covered pixel centres lie in the box; half a pixel of slack for the rasteriser's rounding.
        inside = box is not None and box[0] >= -0.5 and box[1] >= -0.5 and box[2] <= W - 0.5 and box[3] <= H - 0.5
        outside = _Outside() if inside else _outside_silhouette(renderer, meshes[k], poses[j], K, box)
        m, v, info = _gt_info(amodal[j], dist_im, pre, outside, visib_delta,
                              scene.instance == j if visib_delta is None else None)  # fmt: skip
        masks.append(m)
        visibs.append(v)
        infos.append(info)
    return _Image(idx, poses, scene.rgb, raw, masks, visibs, infos)


# ----------------------------------------------------------------------------------------------------------------------
# the generator
# ----------------------------------------------------------------------------------------------------------------------
@dataclass
class _Settings:
    K: np.ndarray  # [3, 3]
    pre: tuple[np.ndarray, np.ndarray]  # _dist_factors(K)
    n_range: tuple[int, int]  # objects per image, inclusive
    max_instances: int
    depth_range: tuple[float, float]
    depth_scale: float
    visib_delta: float | None
    jitter: float
    fp_rate: float


def _check_args(n_scenes, images_per_scene, n_range, width, height, split, dataset_name, detections_jitter,
                false_positive_rate, depth_range_mm, depth_scale, max_instances, hfov_deg, visib_delta) -> None:
    checks = [
        (n_scenes >= 1 and images_per_scene >= 1,
         f"need n_scenes >= 1 and images_per_scene >= 1, got {n_scenes}, {images_per_scene}"),
        (1 <= n_range[0] <= n_range[1], f"objects_per_image must be 1 <= min <= max, got {n_range}"),
        (width >= 8 and height >= 8, f"image size must be at least 8x8, got {width}x{height}"),
        (bool(_NAME_RE.match(str(split))), f"split {split!r} must be letters and digits only (BOP file naming)"),
        (bool(_NAME_RE.match(str(dataset_name))), f"dataset_name {dataset_name!r} must be letters and digits only"),
        (detections_jitter >= 0 and false_positive_rate >= 0, "detections_jitter and false_positive_rate must be >= 0"),
        (0 < depth_range_mm[0] <= depth_range_mm[1], f"depth_range_mm must be 0 < near <= far, got {depth_range_mm}"),
        (depth_scale > 0, f"depth_scale must be > 0, got {depth_scale}"),
        (max_instances >= 1, f"max_instances must be >= 1, got {max_instances}"),
        (0 < hfov_deg < 170, f"hfov_deg must be in (0, 170), got {hfov_deg}"),
        (visib_delta is None or visib_delta >= 0, f"visib_delta must be >= 0 or None, got {visib_delta}"),
    ]  # fmt: skip
    for ok, msg in checks:
        if not ok:
            raise ValueError(f"bop synth: {msg}")


RenderImage = Callable[[int, np.random.Generator, np.random.Generator], _Image]  # (n objects, rng_layout, rng_look)


def _write_scene(scene_dir: Path, scene_id: int, n_images: int, render: RenderImage, obj_ids: list[int],
                 cfg: _Settings, rngs: tuple, writer: _Writer, bar) -> tuple[list, list, list, int]:
    """Render (with ``render``) and write one scene; returns (bop19 targets, bop24 targets, detections, instances)."""
    from opformer_mf.bop.dataset import CameraInfo, GTPose
    from opformer_mf.bop.writers import targets_from_gt, write_scene_camera, write_scene_gt, write_scene_gt_info

    rng_layout, rng_look, rng_det = rngs
    cams, gts, infos, dets = {}, {}, {}, []
    for im_id in range(n_images):
        n = int(rng_layout.integers(cfg.n_range[0], cfg.n_range[1] + 1))
        im = render(n, rng_layout, rng_look)
        cams[im_id] = CameraInfo(cfg.K.copy(), float(cfg.depth_scale))
        gts[im_id] = [GTPose(obj_ids[k], T[:3, :3].copy(), T[:3, 3].copy()) for k, T in zip(im.idx, im.poses)]
        infos[im_id] = im.infos
        dets += _detections_for_image(rng_det, scene_id, im_id, [g.obj_id for g in gts[im_id]], im.visibs,
                                      [i.visib_fract for i in im.infos], obj_ids, cfg.jitter, cfg.fp_rate)  # fmt: skip
        writer.submit(_write_image_files, scene_dir, im_id, im.rgb, im.depth_raw, im.masks, im.visibs)
        bar.update(1)
    write_scene_camera(scene_dir / "scene_camera.json", cams)
    write_scene_gt(scene_dir / "scene_gt.json", gts)
    write_scene_gt_info(scene_dir / "scene_gt_info.json", infos)
    t19, t24 = targets_from_gt(scene_id, gts, infos)
    return t19, t24, dets, sum(len(g) for g in gts.values())


def _begin(meshes, out_dir: Path, obj_ids, objects_per_image, camera: Callable[[int, int, float], np.ndarray], *,
           n_scenes: int, images_per_scene: int, width: int, height: int, split: str, dataset_name: str,
           detections_jitter: float, false_positive_rate: float, overwrite: bool, depth_range_mm, depth_scale: float,
           hfov_deg: float, max_instances: int, visib_delta: float | None, units: str
           ) -> tuple[list[Mesh], list[int], str, _Settings]:  # fmt: skip
    """What every generator of a split starts with: the arguments checked (ValueError naming the problem), the meshes
    loaded, the default detections file's name and the split's settings with ``camera(width, height, hfov_deg)``'s
    K (OpenCV pixel centres)."""
    from opformer_mf.bop.results import result_filename

    n_range = _n_range(objects_per_image)
    _check_args(n_scenes, images_per_scene, n_range, width, height, split, dataset_name, detections_jitter,
                false_positive_rate, depth_range_mm, depth_scale, max_instances, hfov_deg, visib_delta)  # fmt: skip
    meshes, obj_ids = _check_inputs(meshes, out_dir, obj_ids, n_range, overwrite, units, depth_range_mm, depth_scale,
                                    max_instances)  # fmt: skip
    det_name = result_filename(DETECTIONS_METHOD, dataset_name, split, ext="json")
    K = camera(width, height, hfov_deg)
    cfg = _Settings(K, _dist_factors(K, height, width), n_range, max_instances, tuple(map(float, depth_range_mm)),
                    float(depth_scale), visib_delta, float(detections_jitter), float(false_positive_rate))  # fmt: skip
    return meshes, obj_ids, det_name, cfg


def make_bop_synth(meshes: Sequence[Mesh | str | os.PathLike], out_dir: str | os.PathLike,
                   obj_ids: Sequence[int] | None = None, n_scenes: int = 2, images_per_scene: int = 10,
                   objects_per_image: int | tuple[int, int] = (3, 5), width: int = 640, height: int = 480,
                   split: str = "test", dataset_name: str = "synth", seed: int = 0, detections_jitter: float = 0.05,
                   false_positive_rate: float = 0.1, overwrite: bool = False, *,
                   depth_range_mm: tuple[float, float] = (400.0, 1200.0), depth_scale: float = 0.1,
                   hfov_deg: float = 58.0, max_instances: int = 2, visib_delta: float | None = 15.0,
                   units: str = "mm", renderer: Renderer | None = None, progress: bool = True,
                   write_workers: int = 4) -> BopSynthSummary:
    """Render a BOP test split of ``meshes`` (Mesh objects or mesh files in ``units``) under ``out_dir``.

    obj_ids: one per mesh (default 1..N). objects_per_image: (min, max) inclusive, or one number; each object appears at
    most ``max_instances`` times per image. Meshes whose origin is not their bbox centre are re-centred (BOP models
    are), and the poses refer to the models as written. depth_scale: mm per raw depth unit (0.1 -> up to 6.5 m).
    visib_delta: the toolkit's visibility tolerance (15 mm; 5 for ITODD-like data) or None for the instance map.
    renderer: an open Renderer of width x height to reuse (it is not closed). write_workers: PNG-writing threads.
    Raises ValueError / FileNotFoundError / FileExistsError naming the problem; a failed run leaves nothing behind.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    meshes, obj_ids, det_name, cfg = _begin(
        meshes, out_dir, obj_ids, objects_per_image, synth_camera, n_scenes=n_scenes,
        images_per_scene=images_per_scene, width=width, height=height, split=split, dataset_name=dataset_name,
        detections_jitter=detections_jitter, false_positive_rate=false_positive_rate, overwrite=overwrite,
        depth_range_mm=depth_range_mm, depth_scale=depth_scale, hfov_deg=hfov_deg, max_instances=max_instances,
        visib_delta=visib_delta, units=units)  # fmt: skip
    K, n_range = cfg.K, cfg.n_range
    settings = {
        "generator": "opformer_mf.synthetic.bop_synth", "dataset_name": dataset_name, "split": split,
        "obj_ids": obj_ids, "meshes": [m.name for m in meshes], "n_scenes": n_scenes,
        "images_per_scene": images_per_scene, "objects_per_image": list(n_range), "max_instances": max_instances,
        "width": width, "height": height, "hfov_deg": hfov_deg, "cam_K": K.reshape(9).tolist(),
        "depth_range_mm": list(cfg.depth_range), "depth_scale": depth_scale, "visib_delta": visib_delta,
        "seed": seed, "detections": f"default_detections/{det_name}", "detections_jitter": detections_jitter,
        "false_positive_rate": false_positive_rate,
    }  # fmt: skip

    own = renderer is None
    if not own:
        if (renderer.width, renderer.height) != (width, height):
            raise ValueError(f"bop synth: renderer is {renderer.width}x{renderer.height}, images are {width}x{height}")
        if getattr(renderer, "max_cached_meshes", len(meshes)) < len(meshes):
            log.warning("bop synth: the renderer caches %d meshes, fewer than the %d objects: meshes will be "
                        "re-uploaded all the time", renderer.max_cached_meshes, len(meshes))  # fmt: skip
    else:  # every mesh stays on the GPU: re-uploading costs normals + mipmaps each time
        renderer = Renderer(width, height, max_cached_meshes=max(16, len(meshes)))
    boxes = [m.bbox() for m in meshes]
    radii = np.array([m.bounding_radius() for m in meshes])

    def render(n: int, rng_layout: np.random.Generator, rng_look: np.random.Generator) -> _Image:
        return _render_image(renderer, meshes, boxes, radii, cfg.K, cfg.pre, n, cfg.max_instances, cfg.depth_range,
                             cfg.depth_scale, cfg.visib_delta, rng_layout, rng_look)  # fmt: skip

    try:
        return _write_split(out_dir, overwrite, meshes, obj_ids, cfg, seed, n_scenes, images_per_scene, split,
                            det_name, _camera_json(K, width, height, depth_scale), settings, render, progress,
                            write_workers, t0, "bop synth")  # fmt: skip
    finally:
        if own:
            renderer.close()


def _n_range(objects_per_image: int | tuple[int, int]) -> tuple[int, int]:
    n_range = (objects_per_image,) * 2 if np.isscalar(objects_per_image) else tuple(objects_per_image)
    return int(n_range[0]), int(n_range[1])


def _check_inputs(meshes, out_dir: Path, obj_ids, n_range: tuple[int, int], overwrite: bool, units: str,
                  depth_range_mm: tuple[float, float], depth_scale: float, max_instances: int
                  ) -> tuple[list[Mesh], list[int]]:
    """(centred meshes, obj_ids) after the checks that need the meshes: output folder, ids, depth PNG range."""
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir}: output directory exists (pass overwrite=True / --overwrite to replace it)")
    meshes = _load_meshes(meshes, units)
    obj_ids = _check_obj_ids(obj_ids, len(meshes))
    r_max = max(m.bounding_radius() for m in meshes)
    far = max(depth_range_mm[1], 1.5 * r_max) + r_max
    if far / depth_scale > _MAX_RAW_DEPTH:
        raise ValueError(f"bop synth: depths up to {far:.0f} mm do not fit a 16-bit PNG with depth_scale "
                         f"{depth_scale}; use depth_scale >= {far / _MAX_RAW_DEPTH:.3g}")  # fmt: skip
    if n_range[1] > len(meshes) * max_instances:
        log.warning("bop synth: at most %d objects per image with %d meshes x max_instances %d",
                    len(meshes) * max_instances, len(meshes), max_instances)  # fmt: skip
    return meshes, obj_ids


def _camera_json(K: np.ndarray, width: int, height: int, depth_scale: float) -> dict:
    """camera.json of a BOP dataset (OpenCV K)."""
    return {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": float(depth_scale), "fx": float(K[0, 0]),
            "fy": float(K[1, 1]), "height": int(height), "width": int(width)}  # fmt: skip


def _write_split(out_dir: Path, overwrite: bool, meshes: list[Mesh], obj_ids: list[int], cfg: _Settings, seed: int,
                 n_scenes: int, images_per_scene: int, split: str, det_name: str, camera: dict, settings: dict,
                 render: RenderImage, progress: bool, write_workers: int, t0: float, desc: str) -> BopSynthSummary:
    """Write the whole dataset (models, scenes made by ``render``, targets, default detections, settings) into a
    temp folder renamed to ``out_dir`` at the end; shared by every generator that writes this layout."""
    from tqdm.auto import tqdm

    from opformer_mf.bop.results import write_detections_json
    from opformer_mf.bop.writers import write_targets_bop19, write_targets_bop24
    from opformer_mf.files import atomic_dir, atomic_write_json

    # Independent streams: the layouts (and so the GT) do not depend on the look or on the detections.
    rngs = tuple(np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(3))
    t19, t24, dets, n_inst = [], [], [], 0
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        writer = _Writer(write_workers)
        try:  # the writer's threads must be done before atomic_dir removes the temp folder on an error
            _write_models(tmp, meshes, obj_ids)
            atomic_write_json(tmp / "camera.json", camera, lines=True)
            with tqdm(total=n_scenes * images_per_scene, desc=desc, unit="img", disable=not progress) as bar:
                for scene_id in range(n_scenes):
                    a, b, c, n = _write_scene(tmp / split / f"{scene_id:06d}", scene_id, images_per_scene, render,
                                              obj_ids, cfg, rngs, writer, bar)  # fmt: skip
                    t19, t24, dets, n_inst = t19 + a, t24 + b, dets + c, n_inst + n
            write_targets_bop19(tmp / "test_targets_bop19.json", t19)
            write_targets_bop24(tmp / "test_targets_bop24.json", t24)
            write_detections_json(tmp / "default_detections" / det_name, dets)
            atomic_write_json(tmp / "bop_synth.json", settings, lines=True)
            writer.finish()
        finally:
            writer.close()
    n_fp = sum(1 for d in dets if d.extra.get("synth_gt_id", -1) < 0)
    return BopSynthSummary(out_dir, split, obj_ids, n_scenes, n_scenes * images_per_scene, n_inst, len(t19), len(dets),
                           n_fp, out_dir / "default_detections" / det_name, time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------------------------------
# command line (wired into `opformer-mf bop` by opformer_mf/cli.py)
# ----------------------------------------------------------------------------------------------------------------------


def expand_mesh_paths(paths: Sequence[Path]) -> tuple[list[Path], list[int] | None]:
    """Files as given; a folder contributes its obj_XXXXXX.ply files (a BOP models folder; ids from the names) or
    else every mesh file in it. Returns (files, obj_ids or None when the ids cannot all be read from BOP names)."""
    files: list[Path] = []
    ids: list[int | None] = []
    for p in map(Path, paths):
        if p.is_dir():
            bop = sorted(q for q in p.glob("obj_*.ply") if re.fullmatch(r"obj_\d+\.ply", q.name))
            found = bop or sorted(q for q in p.iterdir() if q.suffix.lower() in MESH_SUFFIXES and q.is_file())
            if not found:
                raise FileNotFoundError(f"{p}: folder holds no mesh files ({', '.join(MESH_SUFFIXES)})")
            files += found
            ids += [int(q.stem[4:]) if bop else None for q in found]
        else:
            files.append(p)
            m = re.fullmatch(r"obj_(\d+)\.ply", p.name)
            ids.append(int(m.group(1)) if m else None)
    known = [i for i in ids if i is not None]
    return files, (known if len(known) == len(ids) and len(set(known)) == len(known) else None)
