"""Test oracle: descriptors that encode each patch's true object coordinate, in place of a trained network.

``OracleProvider`` is a :class:`.pipeline.DescriptorProvider` whose descriptors are random Fourier features of the
NOCS of each patch centre (test side: from ``Detection.nocs``; template side: lifted from template depth as the
pipeline lifts matches), so cosine similarity peaks at equal coordinates. It makes the geometric chain (crop camera,
patch centres, template lifting, PnP, pose back to the original camera) testable without a trained network; tests and
benchmarks use it, the inference pipeline does not import it.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from opformer_mf.geometry import CropCamera, warp_to_crop
from opformer_mf.templates.template_set import TemplateSet

from .model import Descriptors
from .pnp import template_patch_points

__all__ = [
    "OracleConfig",
    "OracleInputs",
    "OracleProvider",
    "OracleTemplates",
    "crop_nocs",
    "oracle_descriptors",
    "random_fourier_features",
    "viewpoint_of",
]


def random_fourier_features(x: Tensor, dim: int, sigma: float, seed: int) -> Tensor:
    """Unit-norm random Fourier features [..., dim] of 3-vectors [..., 3].

    cos(W x + b) with W ~ N(0, 1 / sigma^2): the inner product of two feature vectors approximates the Gaussian
    kernel exp(-|x - y|^2 / (2 sigma^2)), so cosine similarity is 1 at equal inputs and falls with distance.
    """
    g = torch.Generator().manual_seed(int(seed))
    W = torch.randn(3, dim, generator=g, dtype=torch.float64) / float(sigma)
    b = torch.rand(dim, generator=g, dtype=torch.float64) * (2 * np.pi)
    f = torch.cos(x.double().cpu() @ W + b)
    return torch.nn.functional.normalize(f, dim=-1).float().to(x.device)


def _random_unit(shape: tuple[int, ...], seed: int) -> Tensor:
    g = torch.Generator().manual_seed(int(seed))
    return torch.nn.functional.normalize(torch.randn(*shape, generator=g), dim=-1)


@dataclass
class OracleInputs:
    """Ground truth the oracle reads for a batch of test crops."""

    nocs: Tensor  # [B, S, S, 3] NOCS of the crop pixels, NaN where there is no object
    viewpoint: Tensor | None = None  # [B, 3] unit vector object centre -> camera centre (object frame), or None


@dataclass
class OracleTemplates:
    coords: Tensor  # [N * Pt, 3] float32 NOCS of each template patch centre (0 where none)
    fg: Tensor  # [N * Pt] bool, the patch centre has a surface point
    viewpoint: Tensor  # [N, 3] unit vector object centre -> template camera centre (object frame)
    n_templates: int
    grid: tuple[int, int]
    center: np.ndarray  # [3] object frame centre (mm), for the test side's viewpoint
    features: Tensor | None = None  # [1, L, N * Pt, D] template descriptors, filled on first use


@dataclass(frozen=True)
class OracleConfig:
    """Oracle descriptor = normalise([RFF(patch NOCS; sigma), w * RFF(viewpoint; sigma_view)]).

    The coordinate part makes cosine similarity peak at the same surface point. The viewpoint part stands in for
    view-dependent appearance: it is CONSTANT over the patches of one image, so it cancels in both softmaxes of the
    dual-softmax matching (which compares patches of one template) and acts only on voting (which compares
    templates): among templates that see a point, the one whose viewpoint is closest to the test's wins.
    """

    dim: int = 128  # features per part (RFF noise ~ 1 / sqrt(dim) on similarities)
    sigma: float = 0.04  # NOCS units (0.08 object radii)
    view_weight: float = 1.5  # w
    sigma_view: float = 0.3  # chord length on the unit sphere (~17 deg)
    n_layers: int = 3
    seed: int = 0


def oracle_descriptors(
    test_coords: Tensor,  # [B, P, 3] NOCS at the test patch centres
    test_valid: Tensor,  # [B, P] bool
    templates: OracleTemplates,
    image_grid: tuple[int, int],
    test_viewpoint: Tensor | None = None,  # [B, 3]
    config: OracleConfig | None = None,
) -> Descriptors:
    """Descriptors that encode each patch's true object coordinate (one RFF draw per layer), see ``OracleConfig``.

    Patches without a coordinate get random unit vectors (near-orthogonal to everything), so they neither vote
    consistently nor survive the mutual-nearest-neighbour test. Without ``test_viewpoint`` the test side carries the
    coordinate part only (similarities shrink by sqrt(1 + w^2); voting then ignores viewpoint).
    """
    cfg = config or OracleConfig()
    B, P, _ = test_coords.shape
    M = templates.coords.shape[0]
    N = templates.n_templates
    Pt = M // N
    dev = test_coords.device
    w = float(cfg.view_weight)
    norm = (1.0 + w * w) ** 0.5
    feats = templates.features
    if feats is None or feats.shape != (1, cfg.n_layers, M, 2 * cfg.dim):
        layers = []
        for layer in range(cfg.n_layers):
            s = cfg.seed * 1000 + layer
            fc = random_fourier_features(templates.coords.to(dev), cfg.dim, cfg.sigma, s)
            fc = torch.where(templates.fg.to(dev)[..., None], fc, _random_unit((M, cfg.dim), s + 104729).to(dev))
            fv = random_fourier_features(templates.viewpoint.to(dev), cfg.dim, cfg.sigma_view, s + 500)
            fv = fv.repeat_interleave(Pt, dim=0)  # [M, dim]: one viewpoint per template
            layers.append(torch.cat([fc, w * fv], dim=-1) / norm)
        feats = templates.features = torch.stack(layers)[None]
    img = []
    for layer in range(cfg.n_layers):
        s = cfg.seed * 1000 + layer
        fc = random_fourier_features(torch.nan_to_num(test_coords), cfg.dim, cfg.sigma, s)
        # One code per patch position (not per batch element) so a crop's descriptors do not depend on its batch.
        junk = _random_unit((P, cfg.dim), s + 7919 + P).to(dev)
        fc = torch.where(test_valid[..., None], fc, junk.expand(B, P, cfg.dim))
        if test_viewpoint is None:
            img.append(torch.cat([fc, torch.zeros_like(fc)], dim=-1))
        else:
            fv = random_fourier_features(test_viewpoint.to(dev).float(), cfg.dim, cfg.sigma_view, s + 500)
            img.append(torch.cat([fc, w * fv[:, None].expand(B, P, cfg.dim)], dim=-1) / norm)
    return Descriptors(
        image=torch.stack(img, dim=1),
        templates=feats.to(dev).index_select(2, templates.fg.to(dev).nonzero().squeeze(1)),
        template_fg=templates.fg.to(dev),
        image_grid=tuple(image_grid),
        template_grid=templates.grid,
        n_templates=templates.n_templates,
        layers=tuple(range(2, 2 + cfg.n_layers)),
    )


def viewpoint_of(T_cam_from_obj: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Unit vector from the object centre to the camera centre, in the object frame. T [..., 4, 4] -> [..., 3]."""
    T = np.asarray(T_cam_from_obj, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    C = -np.einsum("...ji,...j->...i", R, t)  # camera centre in the object frame
    d = C - np.asarray(center, dtype=np.float64)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


class OracleProvider:
    """Oracle descriptors from ground truth of the test crop and of the templates (see ``oracle_descriptors``).

    Test side: ``Detection.nocs`` (the object's NOCS image) and optionally ``Detection.pose`` (GT T_cam_from_obj,
    for the viewpoint part). Template side: the coordinate of the same patch-centre surface point that the pipeline
    lifts from template depth, so a perfect match is an exact 2D-3D pair up to the patch-grid quantisation.
    """

    def __init__(self, config: OracleConfig | None = None, patch_size: int = 14, device: torch.device | str = "cpu",
                 max_depth_jump: float = 0.1) -> None:  # fmt: skip
        self.config = config or OracleConfig()
        self.patch_size = int(patch_size)
        self.device = torch.device(device)
        self.max_depth_jump = float(max_depth_jump)

    def fingerprint(self) -> str:
        c = self.config
        return (f"oracle2-d{c.dim}-s{c.sigma:g}-w{c.view_weight:g}-sv{c.sigma_view:g}-l{c.n_layers}-seed{c.seed}"
                f"-p{self.patch_size}")  # fmt: skip

    def encode_templates(self, ts: TemplateSet) -> OracleTemplates:
        H, W = ts.size
        pts, valid = template_patch_points(ts.depth, ts.K, ts.poses, self.patch_size,
                                           self.max_depth_jump * ts.frame.radius)  # fmt: skip
        coords = ts.frame.to_nocs(pts).reshape(-1, 3)
        coords[~valid.reshape(-1)] = 0.0
        vp = viewpoint_of(ts.poses, ts.frame.center)
        return OracleTemplates(torch.from_numpy(coords).float().to(self.device),
                               torch.from_numpy(valid.reshape(-1)).to(self.device),
                               torch.from_numpy(vp).float().to(self.device), len(ts),
                               (H // self.patch_size, W // self.patch_size),
                               np.asarray(ts.frame.center, np.float64))  # fmt: skip

    def embedding_to_tensors(self, emb: OracleTemplates) -> Mapping[str, Tensor]:
        return {"coords": emb.coords, "fg": emb.fg, "viewpoint": emb.viewpoint,
                "n_templates": torch.tensor(emb.n_templates), "grid": torch.tensor(emb.grid),
                "center": torch.from_numpy(np.asarray(emb.center, np.float64))}  # fmt: skip

    def embedding_from_tensors(self, t: Mapping[str, Tensor]) -> OracleTemplates:
        g = tuple(int(v) for v in t["grid"].tolist())
        return OracleTemplates(t["coords"].float().to(self.device), t["fg"].bool().to(self.device),
                               t["viewpoint"].float().to(self.device), int(t["n_templates"]), (g[0], g[1]),
                               t["center"].double().numpy())  # fmt: skip

    def template_fg(self, emb: OracleTemplates) -> Tensor:
        return emb.fg

    def inputs(self, views: Sequence[tuple[Any, CropCamera]], center: np.ndarray) -> OracleInputs:
        """Ground truth of a batch of crops from their (Detection, CropCamera): the crop NOCS, and the viewpoint when
        every detection carries its GT pose."""
        if any(det.nocs is None for det, _ in views):
            raise ValueError("OracleProvider needs ground truth of the test crop: pass Detection(nocs=...) "
                             "(and optionally pose=...) for every detection")  # fmt: skip
        nocs = torch.from_numpy(np.stack([crop_nocs(det.nocs, crop) for det, crop in views])).to(self.device)
        vp = None
        if all(det.pose is not None for det, _ in views):
            vp = torch.from_numpy(np.stack([viewpoint_of(det.pose, center) for det, _ in views])).float()
            vp = vp.to(self.device)
        return OracleInputs(nocs, vp)

    def describe(self, crops: Tensor, views: Sequence[tuple[Any, CropCamera]], emb: OracleTemplates,
                 timings: dict[str, float]) -> Descriptors:  # fmt: skip
        """Descriptors of the crops from the ground truth their detections carry (the pixels are not read)."""
        t0 = time.perf_counter()
        oracle = self.inputs(views, emb.center)
        nc = oracle.nocs  # [B, S, S, 3]
        B, S = nc.shape[0], nc.shape[1]
        p = self.patch_size
        hp = S // p
        c = (p - 1) / 2.0
        lo, hi = int(np.floor(c)), int(np.ceil(c))
        idx = torch.arange(hp, device=nc.device) * p
        # The patch centre lies between pixels lo and hi of the patch: average them (bilinear at the centre).
        samples = [nc[:, (idx + dv)[:, None], (idx + du)[None, :]] for dv in {lo, hi} for du in {lo, hi}]
        stack = torch.stack(samples)  # [C, B, hp, hp, 3]
        valid = torch.isfinite(stack).all(-1).all(0)  # [B, hp, hp]
        coords = torch.nan_to_num(stack).mean(0)
        desc = oracle_descriptors(coords.reshape(B, -1, 3), valid.reshape(B, -1), emb, (hp, hp), oracle.viewpoint,
                                  self.config)  # fmt: skip
        timings["descriptors"] = timings.get("descriptors", 0.0) + time.perf_counter() - t0
        return desc


def crop_nocs(nocs: np.ndarray, crop: CropCamera) -> np.ndarray:
    """An object's NOCS image [H, W, 3] (0 or NaN off the object) warped into the crop: [S, S, 3] float32, NaN where
    the bilinear footprint touches a pixel off the object (no blend with the background)."""
    import cv2

    nocs = np.asarray(nocs, dtype=np.float32)
    if nocs.ndim != 3 or nocs.shape[2] != 3:
        raise ValueError(f"Detection.nocs must be [H, W, 3], got {nocs.shape}")
    ok = np.isfinite(nocs).all(-1) & (nocs.sum(-1) > 0)
    nc = warp_to_crop(np.where(ok[..., None], nocs, 0.0).astype(np.float32), crop, cv2.INTER_LINEAR)
    okc = warp_to_crop(ok.astype(np.float32), crop, cv2.INTER_LINEAR)
    return np.where((okc > 1.0 - 1e-4)[..., None], nc, np.nan).astype(np.float32)
