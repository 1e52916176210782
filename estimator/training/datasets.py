"""Reading training data: items of one crop, its patch points and K templates of its object, as torch tensors.

:class:`ShardedTrainingSet` (an IterableDataset) splits shards, or samples when shards are few, over distributed
ranks x DataLoader workers and loops forever; its order depends only on (seed, rank, worker, pass), and each item
draws from its own generator, so a resumed run can skip exactly the items it already used
(``resume_batches``). :class:`OnlineTrainingSet` renders the same samples on the fly in the workers instead
(templates still from the cache). Appearance augmentation (colour, blur, resolution, sensor noise, motion blur,
JPEG) happens here, when samples are read, so the stored data stay clean.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import IterableDataset, get_worker_info

from opformer_mf.geometry import icosphere
from opformer_mf.nocs import ObjectFrame
from opformer_mf.synthetic.scenes import PATCH, DataConfig, SceneGenerator

from opformer_mf.estimator.training.shards import SAMPLE_KEYS, TemplateStore, TrainDataError, read_index, read_shard
from opformer_mf.estimator.training.supervision import DEFAULT_MIN_FRACTION, DEFAULT_TOL_FACTOR, patch_points

__all__ = ["ItemConfig", "OnlineTrainingSet", "ShardedTrainingSet", "augment_image", "camera_effects", "make_item",
           "select_templates"]


def augment_image(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Photometric + resolution augmentation of a crop (uint8 [S, S, 3]): per-channel gain, brightness, contrast,
    saturation, gamma; sometimes Gaussian blur, a down-up resampling (a small object's crop), sensor noise.

    The loader's hot spot: the four linear colour steps are folded into one 3 x 4 colour matrix and the rest runs in
    float32, in place; the random draws are the same, in the same order, as the former step-by-step float64 version,
    whose output it reproduces up to 1 grey level on ~1e-6 of the pixels (float rounding at the .5 boundaries;
    tests/estimator/training/test_data.py keeps that version as the reference).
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


def camera_effects(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """What a phone camera adds after the optics (uint8 [S, S, 3]): sometimes motion blur along a random direction,
    sometimes JPEG compression at quality 30-90. Black (outside-the-image) pixels stay black."""
    import cv2

    if strength <= 0:
        return rgb
    out = rgb
    if rng.random() < 0.15 * strength:
        n = int(rng.integers(3, 10))
        k = np.zeros((n, n), np.float32)
        a = rng.uniform(0, np.pi)
        c = (n - 1) / 2
        for t in np.linspace(-c, c, 2 * n):
            k[int(round(c + t * np.sin(a))), int(round(c + t * np.cos(a)))] = 1.0
        out = cv2.filter2D(out, -1, k / k.sum())
    if rng.random() < 0.3 * strength:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 91))])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    if out is not rgb:
        out = np.ascontiguousarray(out)
        out[(rgb == 0).all(-1)] = 0
    return out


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
    rgb = camera_effects(augment_image(np.asarray(sample["rgb"]), rng, cfg.augment), rng, cfg.augment)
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
                 rank: int | None = None, world_size: int | None = None, epochs: int | None = None,
                 resume_batches: int = 0, batch_size: int = 1) -> None:  # fmt: skip
        super().__init__()
        self.resume_batches, self.batch_size = int(resume_batches), int(batch_size)
        self.root = Path(root)
        self.index = read_index(self.root)
        kept = [s for s in self.index["shards"] if s["samples"] > 0]
        self.shards = [self.root / s["file"] for s in kept]
        # Global sample numbering (folder order): the first sample number of each shard, for the sample-level split.
        self._counts = np.array([int(s["samples"]) for s in kept], np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(self._counts)[:-1]]).astype(np.int64)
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

    def _skip(self) -> int:
        """Items this stream produced before the resume point: DataLoader workers take batches in turn."""
        wi = get_worker_info()
        wid, nw = (wi.id, wi.num_workers) if wi is not None else (0, 1)
        return len(range(wid, self.resume_batches, nw)) * self.batch_size

    def __iter__(self) -> Iterator[dict[str, Tensor]]:
        gid, total = self._split()
        store = TemplateStore(self.root)
        by_shard = len(self.shards) >= total
        mine = list(range(gid, len(self.shards), total)) if by_shard else list(range(len(self.shards)))
        skip = self._skip()
        epoch = 0
        while self.epochs is None or epoch < self.epochs:
            rng = np.random.default_rng([self.seed, gid, epoch])
            pos = 0
            for si in rng.permutation(mine):
                idx = np.arange(self._counts[si])
                if not by_shard:
                    idx = idx[(idx + self._offsets[si]) % total == gid]
                order = rng.permutation(idx)
                if skip >= len(order):  # the whole shard was used before the resume point: not even read
                    skip -= len(order)
                    pos += len(order)
                    continue
                arrays = read_shard(self.shards[si])
                for i in order:
                    pos += 1
                    if skip:
                        skip -= 1
                        continue
                    sample = {k: arrays[k][i] for k in SAMPLE_KEYS}
                    sample["sample_id"] = int(self._offsets[si] + i)  # position in the folder's sample order
                    item_rng = np.random.default_rng([self.seed, gid, epoch, pos])
                    yield make_item(sample, store, self.item, item_rng)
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
                    subset = [objects[i] for i in rng.choice(len(objects),
                                                             min(len(objects), self.cfg.objects_per_shard),
                                                             replace=False)]  # fmt: skip
                for s in gen.samples(subset, image_id=image):
                    yield make_item(s, store, self.item, rng)
                image += 1
        finally:
            gen.close()
