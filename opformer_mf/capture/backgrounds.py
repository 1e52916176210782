"""What the object NeRF composites over near a derived mask's edge: the mask field's table and room, less the table
that no view sees.

Within ``NerfConfig.edge_band_px`` of a derived mask's outline the object NeRF's target is the pixel's colour over
the scene behind the object, so the image rather than the mask settles the outline. That works only where the scene
behind is known. The table under the object is not: no view sees it, and the mask field's table layer there takes
the colour of the object's lowest sliver, so the NeRF could leave the base half-transparent at no cost.

``mark_unseen_table`` gives the backgrounds an alpha channel: 0 where the pixel's ray meets the table at a point
that fewer than ``min_views`` views see (outside their masks), 255 elsewhere. The trainer trusts the mask at alpha-0
pixels (``nerf.rays.PixelPool``).
"""

from __future__ import annotations

import numpy as np

from opformer_mf.capture.plane_masks import project_in_view, table_points

__all__ = ["table_seen_counts", "mark_unseen_table"]


def _check(masks: np.ndarray, K: np.ndarray, T: np.ndarray, where: str) -> tuple[int, int, int]:
    if masks.ndim != 3 or K.shape != (len(masks), 3, 3) or T.shape != (len(masks), 4, 4):
        raise ValueError(f"{where}: masks {masks.shape}, K {K.shape} and T_cam_from_obj {T.shape} do not describe "
                         "the same views")  # fmt: skip
    return masks.shape


def table_seen_counts(masks: np.ndarray, K: np.ndarray, T_cam_from_obj: np.ndarray, table_z: float,
                      region: np.ndarray, cells: int = 256, dilate_px: int = 1) -> np.ndarray:  # fmt: skip
    """How many views see each cell of the table plane z = ``table_z`` over ``region``.

    masks: [N, H, W] bool (the object); K: [N, 3, 3]; T_cam_from_obj: [N, 4, 4] (object frame, z up, the unit of
    ``table_z``); region: [2, 2] the (x, y) min and max corners of the gridded patch. A view sees a cell when its
    centre projects into the image, in front of the camera, and outside the view's mask grown by ``dilate_px`` (a
    mask's outline is uncertain by about a pixel). Returns int32 [cells, cells], indexed [iy, ix].
    """
    import cv2

    masks = np.asarray(masks, bool)
    K, T = np.asarray(K, np.float64), np.asarray(T_cam_from_obj, np.float64)
    n, H, W = _check(masks, K, T, "table_seen_counts")
    region = np.asarray(region, np.float64)
    if region.shape != (2, 2) or not np.all(region[1] > region[0]):
        raise ValueError(f"table_seen_counts: region must be [[xmin, ymin], [xmax, ymax]], got {region.tolist()}")
    step = (region[1] - region[0]) / cells
    xs = region[0, 0] + (np.arange(cells) + 0.5) * step[0]
    ys = region[0, 1] + (np.arange(cells) + 0.5) * step[1]
    gx, gy = np.meshgrid(xs, ys)  # [cells, cells], [iy, ix]
    P = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(table_z))], 1)  # [M, 3]
    kernel = np.ones((2 * dilate_px + 1,) * 2, np.uint8)
    seen = np.zeros(len(P), np.int32)
    for i in range(n):
        u, v, ok = project_in_view(K[i], T[i], P, W, H)
        m = cv2.dilate(masks[i].astype(np.uint8), kernel) > 0 if dilate_px > 0 else masks[i]
        vis = np.zeros(len(P), bool)
        vis[ok] = ~m[np.rint(v[ok]).astype(np.int64), np.rint(u[ok]).astype(np.int64)]
        seen += vis
    return seen.reshape(cells, cells)


def mark_unseen_table(backgrounds: np.ndarray, masks: np.ndarray, K: np.ndarray, T_cam_from_obj: np.ndarray,
                      table_z: float, region: np.ndarray, min_views: int = 2, cells: int = 256,
                      dilate_px: int = 1) -> np.ndarray:  # fmt: skip
    """[N, H, W, 4] uint8: ``backgrounds`` ([N, H, W, 3] uint8) with alpha 0 where the pixel's ray meets the table
    inside ``region`` ([2, 2] x, y corners, where the object stands) at a cell fewer than ``min_views`` views see, 255
    elsewhere (the room, the open table, rays that miss the table). Arguments as :func:`table_seen_counts`."""
    backgrounds = np.asarray(backgrounds)
    masks = np.asarray(masks, bool)
    K, T = np.asarray(K, np.float64), np.asarray(T_cam_from_obj, np.float64)
    n, H, W = _check(masks, K, T, "mark_unseen_table")
    if backgrounds.shape != (n, H, W, 3) or backgrounds.dtype != np.uint8:
        raise ValueError(f"mark_unseen_table: backgrounds must be uint8 [{n}, {H}, {W}, 3], got "
                         f"{backgrounds.dtype} {backgrounds.shape}")  # fmt: skip
    region = np.asarray(region, np.float64)
    unseen = table_seen_counts(masks, K, T, table_z, region, cells, dilate_px) < min_views
    step = (region[1] - region[0]) / cells
    vv, uu = np.mgrid[0:H, 0:W]
    uu, vv = uu.ravel(), vv.ravel()
    alpha = np.full((n, H, W), 255, np.uint8)
    for i in range(n):
        hit, on_plane = table_points(K[i], T[i], uu, vv, float(table_z))
        ix = np.floor((hit[:, 0] - region[0, 0]) / step[0])
        iy = np.floor((hit[:, 1] - region[0, 1]) / step[1])
        ok = on_plane & (ix >= 0) & (ix < cells) & (iy >= 0) & (iy < cells)
        hidden = np.zeros(H * W, bool)
        hidden[ok] = unseen[iy[ok].astype(np.int64), ix[ok].astype(np.int64)]
        alpha[i] = np.where(hidden.reshape(H, W), 0, 255)
    return np.concatenate([backgrounds, alpha[..., None]], axis=-1)
