"""Image-quality numbers for onboarding reports: masked PSNR, SSIM, depth and NOCS errors.

Definitions are stated so figures in BENCHMARKS.md mean one thing: PSNR and SSIM are over the union of the true and
predicted masks with both images composited over black (what a template shows), depth errors over pixels where both
have a surface, NOCS errors as 3D distances in mm after decoding.
"""

from __future__ import annotations

import numpy as np

__all__ = ["masked_psnr", "aligned_masked_psnr", "masked_ssim", "depth_errors", "nocs_error_mm", "mask_iou"]


def _over_black(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64) / 255.0 * mask[..., None]


def masked_psnr(pred: np.ndarray, gt: np.ndarray, pred_mask: np.ndarray, gt_mask: np.ndarray) -> float:
    """PSNR (dB) over the union of masks; uint8 RGB [H, W, 3] inputs, each composited over black by its mask."""
    union = pred_mask | gt_mask
    if not union.any():
        raise ValueError("masked_psnr: both masks are empty")
    d = (_over_black(pred, pred_mask) - _over_black(gt, gt_mask))[union]
    mse = float(np.mean(d**2))
    return float("inf") if mse == 0 else float(-10.0 * np.log10(mse))


def aligned_masked_psnr(pred: np.ndarray, gt: np.ndarray, pred_mask: np.ndarray, gt_mask: np.ndarray,
                        max_shift_px: float = 8.0) -> tuple[float, float, float]:
    """(masked PSNR after moving ``pred`` onto ``gt`` by the in-plane rotation and shift that OpenCV's ECC finds
    near the masks, the motion at the masks' centre in px, the rotation in degrees). A held-out view whose pose is
    estimated (as every view of a phone or SfM capture is) is off by what the estimate is off; BARF aligns test
    poses before scoring for that reason, and a 2D Euclidean motion is what a small pose error does to the image.
    Falls back to the unaligned PSNR (and zeros) when ECC does not converge or moves more than ``max_shift_px``."""
    import cv2

    def plain() -> tuple[float, float, float]:
        return masked_psnr(pred, gt, pred_mask, gt_mask), 0.0, 0.0

    def grey(img: np.ndarray, m: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0 * m

    near = cv2.dilate((gt_mask | pred_mask).astype(np.uint8), np.ones((9, 9), np.uint8))
    warp = np.eye(2, 3, dtype=np.float32)
    stop = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-5)
    try:
        _, warp = cv2.findTransformECC(grey(gt, gt_mask), grey(pred, pred_mask), warp, cv2.MOTION_EUCLIDEAN, stop,
                                       near, 5)  # fmt: skip
    except cv2.error:
        return plain()
    ys, xs = np.nonzero(gt_mask | pred_mask)
    c = np.array([xs.mean(), ys.mean()], np.float64) if xs.size else np.zeros(2)
    shift = float(np.linalg.norm(warp[:, :2].astype(np.float64) @ c + warp[:, 2] - c))  # at the masks' centre
    if not np.isfinite(warp).all() or shift > max_shift_px:
        return plain()
    h, w = gt_mask.shape
    flags = cv2.INTER_LINEAR + cv2.WARP_INVERSE_MAP
    moved = cv2.warpAffine(np.ascontiguousarray(pred), warp, (w, h), flags=flags)
    moved_mask = cv2.warpAffine(pred_mask.astype(np.float32), warp, (w, h), flags=flags) > 0.5
    if not (moved_mask | gt_mask).any():
        return plain()
    rot = float(np.degrees(np.arctan2(warp[1, 0], warp[0, 0])))
    return masked_psnr(moved, gt, moved_mask, gt_mask), shift, rot


def masked_ssim(pred: np.ndarray, gt: np.ndarray, pred_mask: np.ndarray, gt_mask: np.ndarray) -> float:
    """Mean SSIM (Gaussian window 11, sigma 1.5, on luminance-free RGB mean) over the union of masks."""
    import cv2

    a, b = _over_black(pred, pred_mask), _over_black(gt, gt_mask)
    c1, c2 = 0.01**2, 0.03**2

    def blur(x):
        return cv2.GaussianBlur(x, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    ssim = np.zeros(a.shape[:2])
    for c in range(3):
        x, y = a[..., c], b[..., c]
        mx, my = blur(x), blur(y)
        vx, vy, cxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
        ssim += ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    union = pred_mask | gt_mask
    return float((ssim / 3.0)[union].mean())


def depth_errors(pred: np.ndarray, gt: np.ndarray, diameter_mm: float) -> dict:
    """MAE (mm and % of diameter) and median over pixels where both depths [H, W] (mm) are > 0."""
    both = (pred > 0) & (gt > 0)
    if not both.any():
        return {"depth_mae_mm": float("nan"), "depth_mae_pct_diameter": float("nan"), "depth_median_mm": float("nan")}
    err = np.abs(pred[both].astype(np.float64) - gt[both])
    return {
        "depth_mae_mm": float(err.mean()),
        "depth_mae_pct_diameter": float(100.0 * err.mean() / diameter_mm),
        "depth_median_mm": float(np.median(err)),
    }


def nocs_error_mm(pred_xyz: np.ndarray, gt_xyz: np.ndarray, pred_mask: np.ndarray, gt_mask: np.ndarray) -> float:
    """Mean 3D distance (mm) between predicted and true object coordinates [H, W, 3] where both have a surface."""
    both = pred_mask & gt_mask
    if not both.any():
        return float("nan")
    return float(np.linalg.norm(pred_xyz[both].astype(np.float64) - gt_xyz[both], axis=1).mean())


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0
