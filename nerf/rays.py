"""Camera rays in the normalised object frame, and the pool of training pixels.

Pixel (u, v) is the ray K^-1 [u, v, 1] (OpenCV pixel centres). With the work frame x_n = (p - centre) / radius the
ray is o_n + t d_n, d_n = R^T K^-1 [u, v, 1] / |K^-1 [u, v, 1]|; a ray parameter t maps to camera z in mm as
z = radius * t / |K^-1 [u, v, 1]| (K's last row is [0, 0, 1]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from opformer_mf.geometry import camera_centers
from opformer_mf.nocs import ObjectFrame

from .visual_hull import mask_distances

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
        c = camera_centers(T)  # mm, object frame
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
        outside: Tensor | np.ndarray | None = None,
    ) -> "PixelPool":  # fmt: skip
        """The pool of ``images`` / ``masks`` (lists or stacked arrays; sizes may differ), picked on ``device`` from
        the views stacked (padded to the largest size), in view, row, column order. ``outside``: the masks'
        ``visual_hull.mask_distances`` [N, Hmax, Wmax] if the caller has them (the trainer's visual hull does)."""
        dev = torch.device(device)
        known = backgrounds is not None and edge_px > 0
        m = _stacked(masks, dev, bool)  # [N, Hm, Wm], False in the padding
        N, Hm, Wm = m.shape
        dist = torch.as_tensor(mask_distances(masks) if outside is None else outside).to(dev)  # inf in the padding
        area = m.sum(dim=(1, 2)).cpu().numpy().astype(np.float64)
        band = torch.as_tensor([max(band_min_px, band_rel * float(np.sqrt(a))) for a in area], dtype=torch.float32,
                               device=dev)  # fmt: skip
        fg = torch.nonzero(m)  # [n_fg, 3] (view, v, u)
        bg = torch.nonzero((dist > 0) & (dist <= band[:, None, None]))
        both = torch.cat([fg, bg])
        rgb = _stacked(images, dev, np.uint8)
        pool = cls(view=both[:, 0].contiguous(), u=both[:, 2].float(), v=both[:, 1].float(),
                   rgb=rgb[both[:, 0], both[:, 1], both[:, 2]], n_fg=len(fg), n_bg=len(bg))  # fmt: skip
        if known:
            # alpha 0: no view sees what lies behind (capture/backgrounds.py), so the mask is trusted there
            back = _stacked([b[..., :3] for b in backgrounds], dev, np.uint8)
            seen = _stacked([b[..., 3] >= 128 if b.shape[-1] == 4 else np.ones(b.shape[:2], bool) for b in backgrounds],
                            dev, bool)  # fmt: skip
            inside = torch.as_tensor(mask_distances(masks, inside=True)).to(dev)  # distance to the background
            near = torch.where(m, inside, dist) <= edge_px
            idx = (both[:, 0], both[:, 1], both[:, 2])
            pool.bg_rgb, pool.edge = back[idx], near[idx] & seen[idx]
        return pool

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


def _stacked(arrays, device: torch.device, dtype) -> Tensor:
    """Per-view arrays [H_i, W_i, ...] (a list, or one stacked array) as one tensor [N, Hmax, Wmax, ...] on
    ``device``, zero-padded."""
    if isinstance(arrays, np.ndarray):
        return torch.as_tensor(np.asarray(arrays, dtype=dtype)).to(device)
    Hm = max(a.shape[0] for a in arrays)
    Wm = max(a.shape[1] for a in arrays)
    out = np.zeros((len(arrays), Hm, Wm, *arrays[0].shape[2:]), dtype=dtype)
    for i, a in enumerate(arrays):
        out[i, : a.shape[0], : a.shape[1]] = a
    return torch.as_tensor(out).to(device)
