"""Visual hull of posed masks: the initial object frame of the NeRF and the occupancy grid's hull mask.

1. Centre guess: the least-squares point nearest to the rays through every mask's centroid.
2. Radius guess: per view, the mask's extent around that point's projection, back-projected at its depth.
3. Carve a coarse voxel grid around the guess (growing the box until the hull no longer touches it): a voxel is kept
   unless its centre lies farther than (its projected half-diagonal + ``dilate_px``) from every mask pixel in more than
   ``tolerance`` of the views that see it (views where it projects outside the image or behind the camera abstain).
   The per-view distance transform makes this conservative: a voxel partly inside a mask is never carved.
4. Work frame: centre = bbox centre of the surviving voxels, radius = their bounding-sphere radius * ``pad``, so the
   object lies inside the unit sphere of the normalised frame x_n = (p - centre) / radius.
5. The hull mask of the occupancy grid: the same carving at the grid's resolution over the box [-1, 1]^3 of that frame.
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from opformer_mf.files import DataError
from opformer_mf.nocs import ObjectFrame

__all__ = ["HullViews", "estimate_center_radius", "carve", "mask_distances", "work_frame_and_hull",
           "VisualHullError"]

log = logging.getLogger("opformer_mf.nerf")


class VisualHullError(DataError):
    pass


@dataclass
class HullViews:
    """Masks as distance maps on a device: dist[i, v, u] = px distance to the nearest mask pixel (0 inside), padded
    with +inf to the largest image size; per-view sizes, K and poses."""

    dist: Tensor  # [N, Hmax, Wmax] float32
    sizes: Tensor  # [N, 2] int64 (H, W)
    K: Tensor  # [N, 3, 3] float64
    T: Tensor  # [N, 4, 4] float64 T_cam_from_obj, mm

    @classmethod
    def from_masks(cls, masks: list[np.ndarray], K: np.ndarray, T: np.ndarray, device: torch.device) -> "HullViews":
        sizes = np.array([m.shape[:2] for m in masks], dtype=np.int64)
        return cls(
            dist=torch.from_numpy(mask_distances(masks)).to(device), sizes=torch.from_numpy(sizes).to(device),
            K=torch.as_tensor(K, dtype=torch.float64, device=device),
            T=torch.as_tensor(T, dtype=torch.float64, device=device),
        )  # fmt: skip


def mask_distances(masks: list[np.ndarray], inside: bool = False) -> np.ndarray:
    """float32 [N, Hmax, Wmax]: per pixel the distance (px, OpenCV's 5x5 L2) to the nearest mask pixel (0 inside),
    or with ``inside`` to the nearest background pixel (0 outside); padded with +inf to the largest image size."""
    Hm = max(m.shape[0] for m in masks)
    Wm = max(m.shape[1] for m in masks)
    dist = np.full((len(masks), Hm, Wm), np.inf, dtype=np.float32)

    def one(i: int) -> None:  # threads: OpenCV releases the GIL
        m = masks[i]
        src = m if inside else ~m
        dist[i, : m.shape[0], : m.shape[1]] = cv2.distanceTransform(src.astype(np.uint8), cv2.DIST_L2, 5)

    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
        list(ex.map(one, range(len(masks))))
    return dist


def estimate_center_radius(
    masks: list[np.ndarray], K: np.ndarray, T: np.ndarray, names: list[str]
) -> tuple[np.ndarray, float]:
    """Centre (mm, object frame) nearest to the mask-centroid rays, and a generous radius (mm)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    rays = []
    for i, m in enumerate(masks):
        vs, us = np.nonzero(m)
        uv1 = np.array([us.mean(), vs.mean(), 1.0])
        R, t = T[i][:3, :3], T[i][:3, 3]
        d = R.T @ (np.linalg.inv(K[i]) @ uv1)
        d /= np.linalg.norm(d)
        c = -R.T @ t
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
        rays.append((c, d))
    ev = np.linalg.eigvalsh(A)
    if ev[0] < 1e-6 * max(ev[-1], 1e-12):
        raise VisualHullError(
            "views do not triangulate an object centre: all mask-centroid rays are parallel "
            "(one view, or identical viewing directions)"
        )
    p = np.linalg.solve(A, b)
    radii = []
    for i, m in enumerate(masks):
        R, t = T[i][:3, :3], T[i][:3, 3]
        X = R @ p + t
        if X[2] <= 0:
            raise VisualHullError(
                f"{names[i]}: the object (centre triangulated from the masks at {np.round(p, 1).tolist()} mm) is "
                f"behind this camera (z = {X[2]:.1f} mm); poses must be T_cam_from_obj in OpenCV convention"
            )
        uv = (K[i] @ X)[:2] / X[2]
        vs, us = np.nonzero(m)
        ext_px = np.sqrt(((us - uv[0]) ** 2 + (vs - uv[1]) ** 2).max()) + 1.0
        radii.append(X[2] * ext_px / min(K[i][0, 0], K[i][1, 1]))
    return p, float(np.median(radii))


@torch.no_grad()
def carve(
    hv: HullViews,
    lo: np.ndarray,
    hi: np.ndarray,
    res: int,
    dilate_px: float = 2.0,
    tolerance: float = 0.0,
    chunk_points: int = 2**22,
) -> Tensor:
    """bool [res, res, res] over the box [lo, hi] (mm, object frame), cells indexed (x, y, z) like OccupancyGrid.

    The projection K (R p + t) of a cell centre p = lo + (ijk + 0.5) h is separable in i, j, k (K's last row is
    [0, 0, 1]), so it is summed from per-axis terms for whole x-slabs of cells: no per-cell matrix products."""
    dev = hv.dist.device
    f64 = dict(dtype=torch.float64, device=dev)
    h = (np.asarray(hi, np.float64) - np.asarray(lo, np.float64)) / res  # [3] cell size
    half_diag = 0.5 * float(np.linalg.norm(h))
    N, Hm, Wm = hv.dist.shape
    KR = hv.K @ hv.T[:, :3, :3]  # [N, 3, 3]
    Kt = (hv.K @ hv.T[:, :3, 3:4])[..., 0]  # [N, 3]
    centres = [torch.as_tensor(lo[a] + (np.arange(res) + 0.5) * h[a], **f64) for a in range(3)]  # [res] per axis
    # per image row c (u, v, z): the x term [N, res, 1] of every slab, the y + z + t term [N, 1, res^2] of a slab
    ax = [(KR[:, c, 0, None] * centres[0])[:, :, None] for c in range(3)]
    yz = [(KR[:, c, 1, None, None] * centres[1][:, None] + KR[:, c, 2, None, None] * centres[2]
           + Kt[:, c, None, None]).reshape(N, 1, res * res) for c in range(3)]  # fmt: skip
    hf = half_diag * torch.maximum(hv.K[:, 0, 0], hv.K[:, 1, 1])[:, None, None]  # [N, 1, 1]
    H = hv.sizes[:, 0].to(torch.float64)[:, None, None]
    W = hv.sizes[:, 1].to(torch.float64)[:, None, None]
    base = (torch.arange(N, device=dev) * (Hm * Wm))[:, None, None]
    dist_flat = hv.dist.reshape(-1)
    out = torch.empty(res, res * res, dtype=torch.bool, device=dev)
    slabs = max(1, chunk_points // (N * res * res))
    for s in range(0, res, slabs):
        sl = slice(s, s + slabs)
        z = yz[2] + ax[2][:, sl]  # [N, S, res^2]
        zs = z.clamp(min=1e-9)
        u = (yz[0] + ax[0][:, sl]).div_(zs)
        v = (yz[1] + ax[1][:, sl]).div_(zs)
        seen = (z > 0) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
        flat = base + torch.round(v).clamp_(0, Hm - 1).long() * Wm + torch.round(u).clamp_(0, Wm - 1).long()
        outside = seen & (dist_flat[flat] > hf / zs + dilate_px)
        n_seen = seen.sum(0)
        out[sl] = (n_seen > 0) & (outside.sum(0) <= tolerance * n_seen)
    return out.view(res, res, res)


def _touches_border(occ: Tensor) -> bool:
    return bool(
        occ[0].any() or occ[-1].any() or occ[:, 0].any() or occ[:, -1].any()
        or occ[:, :, 0].any() or occ[:, :, -1].any()
    )  # fmt: skip


def work_frame_and_hull(
    masks: list[np.ndarray],
    K: np.ndarray,
    T: np.ndarray,
    names: list[str],
    grid_resolution: int,
    device: torch.device,
    dilate_px: float = 2.0,
    tolerance: float = 0.05,
    pad: float = 1.1,
    coarse_resolution: int = 64,
    hull_views: HullViews | None = None,
) -> tuple[ObjectFrame, Tensor]:
    """Normalised work frame (centre, radius mm) and the hull (bool [R, R, R] on ``device``) over its box.
    ``hull_views``: the masks' HullViews when the caller made them already (the trainer shares their distances)."""
    center, r0 = estimate_center_radius(masks, K, T, names)
    hv = hull_views if hull_views is not None else HullViews.from_masks(masks, K, T, device)
    half = 1.5 * r0
    for _ in range(6):
        lo, hi = center - half, center + half
        occ = carve(hv, lo, hi, coarse_resolution, dilate_px, tolerance)
        if not occ.any():
            raise VisualHullError(
                "the visual hull of the masks is empty: masks and poses disagree (poses must be T_cam_from_obj in mm, "
                "OpenCV convention, masks must show the object)"
            )
        if not _touches_border(occ):
            break
        half *= 2.0
    else:
        raise VisualHullError(
            f"the visual hull is unbounded (still touches a {2 * half:.0f} mm box): masks and poses disagree, the "
            "views do not surround the object, or masks touch the image borders in every view"
        )
    h = (hi - lo) / coarse_resolution
    ijk = torch.nonzero(occ).cpu().numpy().astype(np.float64)
    pts = lo + (ijk + 0.5) * h
    bb_lo, bb_hi = pts.min(0) - h / 2, pts.max(0) + h / 2
    c = (bb_lo + bb_hi) / 2
    radius = (np.linalg.norm(pts - c, axis=1).max() + 0.5 * np.linalg.norm(h)) * pad
    frame = ObjectFrame(center=c, radius=float(radius))
    hull = carve(hv, c - radius, c + radius, grid_resolution, dilate_px, tolerance)
    log.info(
        "visual hull: centre %s mm, radius %.1f mm, %.1f%% of %d^3 cells", np.round(c, 1).tolist(), radius,
        100.0 * float(hull.float().mean()), grid_resolution,
    )  # fmt: skip
    return frame, hull
