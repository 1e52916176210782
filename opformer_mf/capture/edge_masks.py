"""Derived masks snapped to the image's own colour edges, in a thin band around their outlines.

After the plane refinement (plane_masks.py) a derived mask can still err where the plane tests cannot decide: along
the base, where the object's lowest millimetres and the table under them look alike from every nearby view, and as
a thin rim of table along the outline. The image still shows where the object ends: a colour edge. A graph cut over
colour models (GrabCut, Rother et al. 2004, as OpenCV implements it) restricted to a band of ``band_px`` around the
outline puts the outline on that edge; outside the band the mask is kept, so the outline moves by at most
``band_px``.

By default the cut only adds to the mask: trimming also removes the outline's mixed pixels, which true masks
(coverage >= 0.5) hold, and an object NeRF trained on trimmed masks scores lower (BENCHMARKS.md, "Phone capture
without masks").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

__all__ = ["EdgeSnapConfig", "snap_masks_to_edges"]

log = logging.getLogger(__name__)


@dataclass
class EdgeSnapConfig:
    band_px: int = 3  # for 640x480, scaled with the image (square root of its pixel count), like PlaneMaskConfig's
    margin_bands: int = 4  # the colour models learn from a crop this many bands beyond the outline
    iterations: int = 3  # GrabCut's alternations of colour-model fit and cut (1 and 10 gave the same on the orbits)
    # Also take away what the cut puts outside. Off: the cut trims the outline's mixed pixels (which the true masks,
    # coverage >= 0.5, hold), and an object NeRF on trimmed masks scored lower (module doc).
    trim: bool = False

    def __post_init__(self) -> None:
        if self.band_px < 1 or self.margin_bands < 1 or self.iterations < 1:
            raise ValueError(f"EdgeSnapConfig: band_px, margin_bands and iterations must be >= 1, got {self}")

    def band(self, height: int, width: int) -> int:
        return max(1, round(self.band_px * float(np.sqrt(height * width / (640.0 * 480.0)))))


def snap_masks_to_edges(images: np.ndarray, masks: np.ndarray, config: EdgeSnapConfig | None = None) -> np.ndarray:
    """Each mask's outline moved onto its image's colour edges, within the band (see the module doc).

    images: [N, H, W, 3] uint8 RGB; masks: [N, H, W] bool. Returns [N, H, W] bool; pixels farther than the band from
    a mask's outline keep their value, and an empty or full mask comes back unchanged.
    """
    import cv2

    cfg = config or EdgeSnapConfig()
    images, masks = np.asarray(images), np.asarray(masks, bool)
    if images.ndim != 4 or images.shape[:3] != masks.shape or images.shape[3] != 3 or images.dtype != np.uint8:
        raise ValueError(f"snap_masks_to_edges: images {images.shape} {images.dtype} (uint8 RGB needed) and masks "
                         f"{masks.shape} do not describe the same views")  # fmt: skip
    _, H, W = masks.shape
    r = cfg.band(H, W)
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    out = masks.copy()
    for i, (image, mask) in enumerate(zip(images, masks)):
        if not mask.any() or mask.all():
            continue
        m8 = mask.astype(np.uint8)
        labels = np.where(mask, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
        labels[cv2.erode(m8, disk) > 0] = cv2.GC_FGD
        labels[cv2.dilate(m8, disk) == 0] = cv2.GC_BGD
        ys, xs = np.nonzero(cv2.dilate(m8, disk, iterations=cfg.margin_bands))
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        crop = labels[y0:y1, x0:x1].copy()
        if not ((crop == cv2.GC_FGD).any() and (crop == cv2.GC_BGD).any()):
            continue  # a mask thinner than the band, or one that fills its crop: no colour model to learn
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        bgr = np.ascontiguousarray(image[y0:y1, x0:x1, ::-1])
        try:
            cv2.grabCut(bgr, crop, None, bgd, fgd, cfg.iterations, cv2.GC_INIT_WITH_MASK)
        except cv2.error as e:  # e.g. too few pixels of one kind for its colour model: keep the mask
            log.warning("snap_masks_to_edges: view %d kept as it was (%s)", i, str(e).strip().splitlines()[-1])
            continue
        cut = (crop == cv2.GC_FGD) | (crop == cv2.GC_PR_FGD)
        out[i, y0:y1, x0:x1] = cut if cfg.trim else cut | mask[y0:y1, x0:x1]
    return out
