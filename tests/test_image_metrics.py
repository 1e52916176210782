"""Image metrics of the onboarding reports (opformer_mf/image_metrics.py): the aligned PSNR undoes a small 2D motion
(what an error of the held-out pose does) and nothing else."""

from __future__ import annotations

import cv2
import numpy as np

from opformer_mf.image_metrics import aligned_masked_psnr, masked_psnr


def _textured(h: int = 128, w: int = 128) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 2.0)
    img = np.clip((noise - noise.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    mask = np.zeros((h, w), bool)
    cv2.circle(mask.view(np.uint8), (w // 2, h // 2), 40, 1, -1)
    return img, mask


def _moved(img: np.ndarray, mask: np.ndarray, dx: float, dy: float, deg: float) -> tuple[np.ndarray, np.ndarray]:
    h, w = mask.shape
    M = cv2.getRotationMatrix2D((w / 2, h / 2), deg, 1.0)
    M[:, 2] += (dx, dy)
    return (cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR),
            cv2.warpAffine(mask.astype(np.float32), M, (w, h)) > 0.5)  # fmt: skip


def test_aligned_psnr_undoes_a_small_motion():
    gt, gm = _textured()
    pred, pm = _moved(gt, gm, 1.5, -1.0, 0.8)
    plain = masked_psnr(pred, gt, pm, gm)
    aligned, shift, rot = aligned_masked_psnr(pred, gt, pm, gm)
    assert aligned > plain + 6.0, (plain, aligned)
    assert 1.0 < shift < 3.0 and 0.4 < abs(rot) < 1.2, (shift, rot)


def test_aligned_psnr_of_an_aligned_image_is_the_plain_one_and_blur_stays_an_error():
    gt, gm = _textured()
    a, shift, _ = aligned_masked_psnr(gt.copy(), gt, gm, gm)
    assert shift < 0.05 and a > 40.0
    blurred = cv2.GaussianBlur(gt, (0, 0), 1.5)  # what a worse NeRF does: no motion undoes it
    plain = masked_psnr(blurred, gt, gm, gm)
    aligned, shift, _ = aligned_masked_psnr(blurred, gt, gm, gm)
    assert abs(aligned - plain) < 0.5 and shift < 0.3, (plain, aligned, shift)
