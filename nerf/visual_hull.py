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

__all__ = ["HullViews", "estimate_center_radius", "carve", "work_frame_and_hull", "VisualHullError"]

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
        Hm = max(m.shape[0] for m in masks)
        Wm = max(m.shape[1] for m in masks)
        dist = np.full((len(masks), Hm, Wm), np.inf, dtype=np.float32)

        def one(i: int) -> None:  # threads: OpenCV releases the GIL
            m = masks[i]
            dist[i, : m.shape[0], : m.shape[1]] = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 5)

        with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
            list(ex.map(one, range(len(masks))))
        sizes = np.array([m.shape[:2] for m in masks], dtype=np.int64)
        return cls(
            dist=torch.from_numpy(dist).to(device), sizes=torch.from_numpy(sizes).to(device),
            K=torch.as_tensor(K, dtype=torch.float64, device=device),
            T=torch.as_tensor(T, dtype=torch.float64, device=device),
        )  # fmt: skip


def estimate_center_radius(masks: list[np.ndarray], K: np.ndarray, T: np.ndarray, names: list[str]) -> tuple[np.ndarray, float]:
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
                f"{names[i]}: the object (centre triangulated from the masks at {np.round(p, 1).tolist()} mm) is behind "
                f"this camera (z = {X[2]:.1f} mm); poses must be T_cam_from_obj in OpenCV convention"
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
    """bool [res, res, res] over the box [lo, hi] (mm, object frame), cells indexed (x, y, z) like OccupancyGrid."""
    dev = hv.dist.device
    lo_t = torch.as_tensor(lo, dtype=torch.float64, device=dev)
    h = torch.as_tensor((np.asarray(hi) - np.asarray(lo)) / res, dtype=torch.float64, device=dev)  # [3] cell size
    half_diag = 0.5 * float(torch.linalg.norm(h))
    N, Hm, Wm = hv.dist.shape
    R = hv.T[:, :3, :3]
    t = hv.T[:, :3, 3]
    fx, fy = hv.K[:, 0, 0], hv.K[:, 1, 1]
    f = torch.maximum(fx, fy)
    H = hv.sizes[:, 0].to(torch.float64)
    W = hv.sizes[:, 1].to(torch.float64)
    dist_flat = hv.dist.reshape(-1)
    out = torch.empty(res**3, dtype=torch.bool, device=dev)
    n_chunk = max(1, chunk_points // N)
    for s in range(0, res**3, n_chunk):
        idx = torch.arange(s, min(res**3, s + n_chunk), device=dev)
        ijk = torch.stack([idx // (res * res), (idx // res) % res, idx % res], dim=-1)
        p = lo_t + (ijk.to(torch.float64) + 0.5) * h  # [C, 3]
        X = torch.einsum("nij,cj->nci", R, p) + t[:, None, :]  # [N, C, 3]
        z = X[..., 2]
        zs = z.clamp(min=1e-9)
        uvw = torch.einsum("nij,ncj->nci", hv.K, X)
        u = uvw[..., 0] / zs
        v = uvw[..., 1] / zs
        seen = (z > 0) & (u >= -0.5) & (u < W[:, None] - 0.5) & (v >= -0.5) & (v < H[:, None] - 0.5)
        ui = torch.round(u).clamp(0, Wm - 1).long()
        vi = torch.round(v).clamp(0, Hm - 1).long()
        flat = (torch.arange(N, device=dev)[:, None] * Hm + vi) * Wm + ui
        d = dist_flat[flat].to(torch.float64)
        r_px = half_diag * f[:, None] / zs
        outside = seen & (d > r_px + dilate_px)
        n_seen = seen.sum(0)
        keep = (n_seen > 0) & (outside.sum(0) <= tolerance * n_seen)
        out[idx] = keep
    return out.view(res, res, res)


def _touches_border(occ: Tensor) -> bool:
    return bool(
        occ[0].any() or occ[-1].any() or occ[:, 0].any() or occ[:, -1].any() or occ[:, :, 0].any() or occ[:, :, -1].any()
    )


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
) -> tuple[ObjectFrame, Tensor]:
    """Normalised work frame (centre, radius mm) and the hull (bool [R, R, R] on ``device``) over its box."""
    center, r0 = estimate_center_radius(masks, K, T, names)
    hv = HullViews.from_masks(masks, K, T, device)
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
