"""Camera rays in the normalised object frame, and the pool of training pixels.

Pixel (u, v) is the ray K^-1 [u, v, 1] (OpenCV pixel centres). With the work frame x_n = (p - centre) / radius the
ray is o_n + t d_n, d_n = R^T K^-1 [u, v, 1] / |K^-1 [u, v, 1]|; a ray parameter t maps to camera z in mm as
z = radius * t / |K^-1 [u, v, 1]| (K's last row is [0, 0, 1]).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from opformer_mf.nocs import ObjectFrame

__all__ = ["Cameras", "PixelPool"]


@dataclass
class Cameras:
    Kinv: Tensor  # [N, 3, 3] float32
    R_obj_from_cam: Tensor  # [N, 3, 3] float32
    origin: Tensor  # [N, 3] float32, camera centres in the normalised frame

    @classmethod
    def create(cls, K: np.ndarray, T: np.ndarray, frame: ObjectFrame, device: torch.device | str) -> "Cameras":
        K = np.asarray(K, dtype=np.float64).reshape(-1, 3, 3)
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        R = T[:, :3, :3]
        c = -np.einsum("nji,nj->ni", R, T[:, :3, 3])  # camera centres, mm, object frame
        f32 = dict(dtype=torch.float32, device=device)
        return cls(
            Kinv=torch.as_tensor(np.linalg.inv(K), **f32),
            R_obj_from_cam=torch.as_tensor(np.transpose(R, (0, 2, 1)), **f32),
            origin=torch.as_tensor((c - frame.center) / frame.radius, **f32),
        )

    def rays(self, view: Tensor, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """view [B] long, u, v [B] float pixels -> (origins [B, 3], unit dirs [B, 3], |K^-1 [u, v, 1]| [B])."""
        uv1 = torch.stack([u, v, torch.ones_like(u)], dim=-1)
        d_cam = torch.einsum("bij,bj->bi", self.Kinv[view], uv1)
        norm = torch.linalg.norm(d_cam, dim=-1)
        d = torch.einsum("bij,bj->bi", self.R_obj_from_cam[view], d_cam) / norm[:, None]
        return self.origin[view], d, norm


@dataclass
class PixelPool:
    """Training pixels of all views: every foreground pixel first, then a band of background pixels around each
    mask (width max(band_min_px, band_rel * sqrt(mask area)), where the field must learn empty space)."""

    view: Tensor  # [P] int64
    u: Tensor  # [P] float32
    v: Tensor  # [P] float32
    rgb: Tensor  # [P, 3] uint8
    n_fg: int
    n_bg: int
    # With known backgrounds: the scene's colour behind the object at each pixel, and whether the pixel lies within
    # edge_px of its mask's boundary (either side), where a derived mask is least sure and the real colour over the
    # known background supervises instead (see NerfConfig.edge_band_px); not where an RGBA background's alpha is 0.
    bg_rgb: Tensor | None = None  # [P, 3] uint8
    edge: Tensor | None = None  # [P] bool

    @classmethod
    def build(
        cls, images: list[np.ndarray], masks: list[np.ndarray], device: torch.device | str, band_rel: float = 0.3,
        band_min_px: float = 4.0, backgrounds: list[np.ndarray] | None = None, edge_px: float = 0.0,
    ) -> "PixelPool":  # fmt: skip
        keys = ("fv", "fu", "fvv", "frgb", "fbg", "fedge", "bv", "bu", "bvv", "brgb", "bbg", "bedge")
        known = backgrounds is not None and edge_px > 0

        def one(i: int) -> dict[str, np.ndarray]:
            img, m = images[i], masks[i]
            p: dict[str, np.ndarray] = {}
            vs, us = np.nonzero(m)
            p["fv"], p["fu"], p["fvv"], p["frgb"] = np.full(len(us), i), us, vs, img[vs, us]
            if known:
                bg = backgrounds[i]
                # alpha 0: no view sees what lies behind (capture/backgrounds.py), so the mask is trusted there
                seen = bg[..., 3] >= 128 if bg.shape[-1] == 4 else np.ones(m.shape, bool)
                inside = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 5)  # distance to the background
                p["fbg"], p["fedge"] = bg[vs, us, :3], (inside[vs, us] <= edge_px) & seen[vs, us]
            band = max(band_min_px, band_rel * float(np.sqrt(m.sum())))
            dist = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 5)
            vs, us = np.nonzero((dist > 0) & (dist <= band))
            p["bv"], p["bu"], p["bvv"], p["brgb"] = np.full(len(us), i), us, vs, img[vs, us]
            if known:
                p["bbg"], p["bedge"] = bg[vs, us, :3], (dist[vs, us] <= edge_px) & seen[vs, us]
            return p

        # Per view on a thread pool (OpenCV and numpy's copies release the GIL): 100 views of 512 px are ~1 s of
        # one core's time before training can start.
        with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
            per_view = list(ex.map(one, range(len(images))))
        parts = {k: [p[k] for p in per_view if k in p] for k in keys}
        cat = {k: np.concatenate(v) if v else None for k, v in parts.items()}
        n_fg, n_bg = len(cat["fu"]), len(cat["bu"])
        both = lambda a, b, dt: torch.as_tensor(np.concatenate([cat[a], cat[b]]), dtype=dt, device=device)  # noqa: E731
        return cls(
            view=both("fv", "bv", torch.int64),
            u=both("fu", "bu", torch.float32),
            v=both("fvv", "bvv", torch.float32),
            rgb=both("frgb", "brgb", torch.uint8),
            n_fg=n_fg,
            n_bg=n_bg,
            bg_rgb=both("fbg", "bbg", torch.uint8) if known else None,
            edge=both("fedge", "bedge", torch.bool) if known else None,
        )

    def sample(self, n: int, fg_fraction: float, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """n pixel indices (about fg_fraction from the foreground) -> (indices [n] int64, is_fg [n] bool)."""
        dev = self.u.device
        n_fg = n if self.n_bg == 0 else int(round(n * fg_fraction))
        n_bg = n - n_fg
        i_fg = torch.randint(self.n_fg, (n_fg,), device=dev, generator=generator)
        i_bg = self.n_fg + torch.randint(max(self.n_bg, 1), (n_bg,), device=dev, generator=generator)
        idx = torch.cat([i_fg, i_bg])
        is_fg = torch.arange(n, device=dev) < n_fg
        return idx, is_fg
