"""Perspective crops on the device: the torch twin of :func:`opformer_mf.geometry.warp_to_crop`.

The geometry (the virtual crop camera of a detection box, ``CropCamera`` and its homography
``H_crop_from_orig = K_crop R K_orig^-1``) lives in :mod:`opformer_mf.geometry` and is used as is; only the resampling
moves: the image is uploaded once per ``estimate`` call (uint8, then float on the device) and all crops of a chunk come
out of ONE ``grid_sample`` instead of one ``cv2.warpPerspective`` per detection followed by an upload of the crops
(B x 529 KB of uint8 at 420 px, in pageable memory).

Same sampling as the OpenCV path: crop pixel (u, v) (OpenCV pixel centres, integers) reads the original image at
``H_crop_from_orig^-1 [u, v, 1]``, bilinear, with pixels outside the image taken as 0 (``cv2.BORDER_CONSTANT``; the
bilinear footprint of a sample near the edge blends with that 0 in both). Differences are OpenCV's fixed point:
coordinates quantised to 1/32 px, weights to 1/2^15 and the result rounded to uint8, i.e. below one grey level on
average (tested). One deliberate departure: a crop pixel whose ray points behind the original camera (homogeneous
w <= 0, only for crops wider than the half-space in front of the camera) is 0 here, where OpenCV samples its mirror
point; it sees nothing either way.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from opformer_mf.geometry import CropCamera

__all__ = ["CROP_BACKENDS", "crop_sampling_matrices", "image_to_tensor", "resolve_crop_backend", "warp_to_crops"]

CROP_BACKENDS = ("auto", "opencv", "torch")


def resolve_crop_backend(backend: str, device: torch.device | str) -> str:
    """"auto" -> "torch" on CUDA (crops where the network runs), "opencv" elsewhere (no upload to save on the CPU)."""
    if backend not in CROP_BACKENDS:
        raise ValueError(f"crop backend must be one of {CROP_BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "torch" if torch.device(device).type == "cuda" else "opencv"
    return backend


def image_to_tensor(image: np.ndarray, device: torch.device | str) -> Tensor:
    """uint8 [H, W, 3] -> float32 [1, 3, H, W] in [0, 1] on ``device``; uploaded as uint8 (4x fewer bytes)."""
    x = torch.from_numpy(np.ascontiguousarray(image)).to(device)  # [H, W, 3] uint8
    return x.permute(2, 0, 1)[None].float().div_(255.0)


def crop_sampling_matrices(crops: Sequence[CropCamera], image_hw: tuple[int, int]) -> np.ndarray:
    """[B, 3, 3] float64: crop pixel (u, v, 1) -> homogeneous ``grid_sample`` coordinates of the original image.

    ``H_crop_from_orig^-1`` (crop px -> original px), then original px -> normalised [-1, 1] for
    ``align_corners=False`` (x_n = (2 x + 1) / W - 1, so pixel centre x lands on pixel x: OpenCV's convention), folded
    into one matrix in float64 on the host so the device does a single [3, 3] product per pixel.
    """
    H, W = image_hw
    A = np.array([[2.0 / W, 0.0, 1.0 / W - 1.0], [0.0, 2.0 / H, 1.0 / H - 1.0], [0.0, 0.0, 1.0]])
    return np.stack([A @ np.linalg.inv(c.H_crop_from_orig) for c in crops])


def warp_to_crops(image: Tensor, crops: Sequence[CropCamera]) -> Tensor:
    """All crops of one image in one bilinear ``grid_sample``: image [1, 3, H, W] float -> [B, 3, S, S] (same dtype).

    Every crop must have the same ``size`` (one estimator config). ``image`` is what :func:`image_to_tensor` gives
    (values in [0, 1]); any float [1, C, H, W] works, the sampling is linear in the values.
    """
    if image.dim() != 4 or image.shape[0] != 1:
        raise ValueError(f"warp_to_crops: image must be [1, C, H, W], got {tuple(image.shape)}")
    if not crops:
        return image.new_zeros(0, image.shape[1], 0, 0)
    S = int(crops[0].size)
    if any(int(c.size) != S for c in crops):
        raise ValueError(f"warp_to_crops: crops of different sizes {sorted({int(c.size) for c in crops})}")
    B = len(crops)
    dev = image.device
    Hh, Wh = int(image.shape[-2]), int(image.shape[-1])
    # float32 on the device is ample: original-pixel coordinates of ~1e3 carry ~1e-4 px of rounding, OpenCV itself
    # quantises to 1/32 px.
    M = torch.from_numpy(crop_sampling_matrices(crops, (Hh, Wh))).to(dev, torch.float32)  # [B, 3, 3]
    r = torch.arange(S, device=dev, dtype=torch.float32)
    v, u = torch.meshgrid(r, r, indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])  # [3, S * S]
    g = M @ pix  # [B, 3, S * S] homogeneous normalised coordinates
    w = g[:, 2]
    # w <= 0: behind the original camera; send it far outside so zeros padding gives 0 (see the module notes).
    ok = w > 0
    xy = g[:, :2] / torch.where(ok, w, torch.ones_like(w))[:, None]  # [B, 2, S * S]
    xy = torch.where(ok[:, None], xy, torch.full_like(xy, -4.0))
    grid = xy.transpose(1, 2).reshape(1, B * S, S, 2)  # [1, B * S, S, 2]: all crops stacked along the rows
    # One image, B crops: sample them as one tall [B * S, S] output of the single image rather than expanding the
    # image to a batch of B, so no kernel ever sees a stride-0 batch.
    out = F.grid_sample(image, grid.to(image.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.view(image.shape[1], B, S, S).transpose(0, 1).contiguous()  # [B, C, S, S]
