"""Derived masks refined against the table plane: plane-induced photo-consistency and the object's footprint.

A mask derived from a radiance field errs along its outline (the mask field's voxels) and along the object's base
(the table under the object, which no camera sees, may paint the object's lower sides). Two facts about an object
standing on a table settle most of that near the outline, with no learned model:

* A pixel that shows the table shows a point P of the plane z = ``table_z`` (object frame), which every view that
  sees P sees with the same colour. A pixel that shows the object hides its P, so nearby views see another colour
  there (parallax). The median colour difference to P's projections in nearby views that see P tells them apart.
* A pixel whose P no nearby view sees, and which lands inside most other views' masks, has P under the object (in
  the visual hull's footprint): its ray meets the object first. This recovers the base.

A flat patch matches under any warp, so there photo-consistency is no evidence of table (``texture_min``): such a
pixel goes to the footprint test. The footprint test never claims a hole of the mask (a torus's or a handle's): the
hull fills such holes on the table, but the table seen through a hole is not under the object. Pixels with neither
kind of evidence keep the derived mask. Both tests use the other views' masks, so a few rounds improve on each
other. Exposure differences between views are taken out per pair and channel (the median offset over the outer
band, which is mostly table). Measurements behind the defaults: BENCHMARKS.md, "Phone capture without masks".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opformer_mf.geometry import camera_centers

__all__ = ["PlaneMaskConfig", "refine_masks_on_plane"]


@dataclass
class PlaneMaskConfig:
    # The two distances in px are for 640x480 and scale with the image (square root of its pixel count): the masks'
    # outline errors are the mask field's voxels seen from the camera, a fixed share of the image.
    band_px: int = 6  # pixels within this distance of a mask's outline are decided again
    threshold: float = 0.08  # median colour difference (RGB in [0, 1], mean over channels) above which: object
    footprint_fraction: float = 0.65  # P inside at least this fraction of the other views' masks: under the object
    rounds: int = 3  # each round moves the outline by up to band_px; 3 rounds did as well as 5
    neighbours: int = 8  # nearest views by viewing direction, between min_angle_deg and max_angle_deg away
    min_angle_deg: float = 4.0  # closer views have too little parallax to tell the object from the table
    max_angle_deg: float = 45.0  # farther ones see the table too obliquely differently (texture blur, occlusion)
    visibility_dilate_px: int = 4  # P counts as seen by a view when it projects outside its mask dilated this much
    blur_sigma: float = 0.8  # images are blurred this much (px) first: different views sample the texture differently
    # A patch flatter than this (std of the blurred colour over 7x7 px, mean over channels, RGB in [0, 1]) matches
    # under any warp, so its photo-consistency is no evidence of table: a plain object side stays undecided there
    texture_min: float = 0.04

    def __post_init__(self) -> None:
        if self.band_px < 1 or self.rounds < 0 or self.neighbours < 2:
            raise ValueError(f"PlaneMaskConfig: band_px >= 1, rounds >= 0 and neighbours >= 2 needed, got {self}")
        if not 0.0 < self.footprint_fraction <= 1.0:
            raise ValueError(f"PlaneMaskConfig.footprint_fraction must be in (0, 1], got {self.footprint_fraction}")

    def distances_px(self, height: int, width: int) -> tuple[int, int]:
        """(band, visibility dilation) in px for an image of that size: ``band_px`` and ``visibility_dilate_px``
        scaled from 640x480."""
        scale = float(np.sqrt(height * width / (640.0 * 480.0)))
        return max(1, round(self.band_px * scale)), max(0, round(self.visibility_dilate_px * scale))


def _disk(r: int) -> np.ndarray:
    import cv2

    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _holes(mask: np.ndarray) -> np.ndarray:
    """[H, W] bool: the background that the mask encloses (not 4-connected to the image border)."""
    import cv2

    _, labels = cv2.connectedComponents((~mask).astype(np.uint8), connectivity=4)
    exterior = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    return ~mask & ~np.isin(labels, exterior)


def table_points(K: np.ndarray, T_cam_from_obj: np.ndarray, us: np.ndarray, vs: np.ndarray, table_z: float
                 ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Where the rays of pixels (us, vs: [M]) of one view (K [3, 3], T_cam_from_obj [4, 4]) meet the table plane
    z = ``table_z``: (P [M, 3] object frame, on_plane [M] bool: in front of the camera; P is the centre elsewhere)."""
    R, t = T_cam_from_obj[:3, :3], T_cam_from_obj[:3, 3]
    centre = -R.T @ t
    rays = np.stack([us, vs, np.ones(len(us))], 1).astype(np.float64) @ np.linalg.inv(K).T @ R  # R^T K^-1 [u v 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (table_z - centre[2]) / rays[:, 2]
    on_plane = np.isfinite(s) & (s > 0)
    return centre + np.where(on_plane, s, 0.0)[:, None] * rays, on_plane


def project_in_view(K: np.ndarray, T_cam_from_obj: np.ndarray, P: np.ndarray, W: int, H: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Object-frame points P [M, 3] -> (u [M], v [M], in frame [M] bool: in front of the camera and inside the
    W x H image) in one view (K [3, 3], T_cam_from_obj [4, 4])."""
    p = (P @ T_cam_from_obj[:3, :3].T + T_cam_from_obj[:3, 3]) @ K.T
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = p[:, 0] / z, p[:, 1] / z
    return u, v, (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)


def refine_masks_on_plane(images: np.ndarray, masks: np.ndarray, K: np.ndarray, T_cam_from_obj: np.ndarray,
                          table_z: float, config: PlaneMaskConfig | None = None) -> np.ndarray:  # fmt: skip
    """Masks refined near their outlines (see the module doc).

    images: [N, H, W, 3] uint8; masks: [N, H, W] bool; K: [N, 3, 3]; T_cam_from_obj: [N, 4, 4] (any length unit, the
    same as ``table_z``); table_z: the table plane's height in the object frame (z up). Returns [N, H, W] bool.
    """
    import cv2

    cfg = config or PlaneMaskConfig()
    images, masks = np.asarray(images), np.asarray(masks, bool)
    K, T = np.asarray(K, np.float64), np.asarray(T_cam_from_obj, np.float64)
    n, H, W = masks.shape
    if images.shape != (n, H, W, 3) or K.shape != (n, 3, 3) or T.shape != (n, 4, 4):
        raise ValueError(f"refine_masks_on_plane: images {images.shape}, masks {masks.shape}, K {K.shape} and "
                         f"T_cam_from_obj {T.shape} do not describe the same {n} views")  # fmt: skip
    if n < 3 or cfg.rounds == 0:
        return masks.copy()
    blurred = np.stack([cv2.GaussianBlur(im, (0, 0), cfg.blur_sigma) if cfg.blur_sigma > 0 else im for im in images])
    blurred = blurred.astype(np.float32) / 255.0
    # [N, H, W] the local colour std that texture_min bounds
    texture = np.stack([np.sqrt(np.clip(cv2.blur(b * b, (7, 7)) - cv2.blur(b, (7, 7)) ** 2, 0, None)).mean(-1)
                        for b in blurred])  # fmt: skip
    centres = camera_centers(T)  # object frame
    dirs = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1.0, 1.0)))  # [N, N]
    nearby = [[j for j in np.argsort(angle[i]) if j != i and cfg.min_angle_deg < angle[i, j] < cfg.max_angle_deg]
              [: cfg.neighbours] for i in range(n)]  # fmt: skip
    def project(j: int, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return project_in_view(K[j], T[j], P, W, H)

    def pixel(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.clip(np.nan_to_num(np.round(u)), 0, W - 1).astype(np.int64),
                np.clip(np.nan_to_num(np.round(v)), 0, H - 1).astype(np.int64))  # fmt: skip

    band_px, vis_px = cfg.distances_px(H, W)
    band_k, vis_k = _disk(band_px), _disk(vis_px)
    cur = masks.copy()
    for _ in range(cfg.rounds):
        seen_mask = np.stack([cv2.dilate(m.astype(np.uint8), vis_k) > 0 for m in cur])
        nxt = cur.copy()
        for i in range(n):
            m8 = cur[i].astype(np.uint8)
            outer = cv2.dilate(m8, band_k) > 0
            band = outer & ~(cv2.erode(m8, band_k) > 0)
            ys, xs = np.nonzero(band)
            if len(xs) == 0:
                continue
            P, on_plane = table_points(K[i], T[i], xs, ys, table_z)
            own = blurred[i][ys, xs]  # [M, 3]
            ring = ~cur[i][ys, xs]  # band pixels outside the mask: mostly table, for the exposure offset
            diffs = np.full((len(nearby[i]), len(xs)), np.nan, np.float32)
            for k, j in enumerate(nearby[i]):
                u, v, ok = project(j, P)
                ui, vi = pixel(u, v)
                ok &= on_plane & ~seen_mask[j][vi, ui]
                if not ok.any():
                    continue
                col = cv2.remap(blurred[j], np.nan_to_num(u).astype(np.float32).reshape(1, -1),
                                np.nan_to_num(v).astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR)[0]  # fmt: skip
                d = col - own
                ref = ok & ring
                if ref.sum() >= 20:
                    d = d - np.median(d[ref], axis=0)
                diffs[k, ok] = np.abs(d[ok]).mean(1)
            evidence = np.isfinite(diffs).sum(0) >= 2
            decided = np.zeros(len(xs), bool)
            if evidence.any():
                med = np.nanmedian(diffs[:, evidence], axis=0)
                decided[evidence] = med > cfg.threshold
            evidence &= decided | (texture[i][ys, xs] >= cfg.texture_min)
            # Under the object: P inside most other views' masks (where it is in their frame)
            cnt, inside = np.zeros(len(xs), np.int32), np.zeros(len(xs), np.int32)
            for j in range(n):
                if j == i:
                    continue
                u, v, ok = project(j, P)
                ok &= on_plane
                ui, vi = pixel(u, v)
                cnt += ok
                inside += ok & cur[j][vi, ui]
            under = ~evidence & on_plane & (cnt >= 4) & (inside >= cfg.footprint_fraction * cnt)
            under &= ~_holes(cur[i])[ys, xs]  # table seen through a hole of the object is not under it
            new = cur[i][ys, xs].copy()
            new[evidence] = decided[evidence]
            new[under] = True
            out = cur[i].copy()
            out[ys, xs] = new
            nxt[i] = cv2.medianBlur(out.astype(np.uint8) * 255, 3) > 127  # single-pixel decisions are noise
        cur = nxt
    return cur
