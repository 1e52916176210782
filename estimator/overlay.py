"""Pose overlays: the projected silhouette contour and the object axes of each estimate, drawn on the test image;
and the refinement overlay: coarse and refined contours side by side, with ground truth and scores when given.

Shapes per object: a ``Mesh`` (triangles rasterised with ``cv2.fillPoly``: exact silhouette), a ``TemplateSet``
(its views' object points, splatted and closed: a silhouette good to a few pixels) or an [N, 3] point array (mm).
Text is drawn with Pillow's bundled font.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from opformer_mf.geometry import check_K

__all__ = ["COARSE_COLOUR", "GT_COLOUR", "REFINED_COLOUR", "draw_pose_overlay", "draw_refinement_overlay",
           "silhouette_mask"]

_AXIS_COLOURS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  # x red, y green, z blue (RGB)
COARSE_COLOUR = (255, 140, 0)  # orange
REFINED_COLOUR = (0, 220, 90)  # green
GT_COLOUR = (255, 255, 255)  # white


def _pose_of(e: Any) -> tuple[int, np.ndarray] | None:
    """(obj_id, T [4, 4]) of a PoseEstimate (skipped when not successful), an (obj_id, T) pair or a dict."""
    if hasattr(e, "R") and hasattr(e, "t"):
        if not getattr(e, "success", True):
            return None
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.asarray(e.R, np.float64), np.asarray(e.t, np.float64).reshape(3)
        return int(e.obj_id), T
    if isinstance(e, Mapping):
        T = np.eye(4)
        T[:3, :3] = np.asarray(e["R"], np.float64).reshape(3, 3)
        T[:3, 3] = np.asarray(e["t"], np.float64).reshape(3)
        return int(e["obj_id"]), T
    obj_id, T = e
    return int(obj_id), np.asarray(T, np.float64).reshape(4, 4)


def _shape_data(shape: Any) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, float]:
    """(points [V, 3] mm, faces [F, 3] or None, centre [3], radius) of a Mesh, TemplateSet or point array."""
    if hasattr(shape, "faces") and hasattr(shape, "vertices"):  # Mesh
        v = np.asarray(shape.vertices, np.float64)
        lo, hi = v.min(0), v.max(0)
        c = (lo + hi) / 2
        return v, np.asarray(shape.faces, np.int64), c, float(np.linalg.norm(v - c, axis=1).max())
    if hasattr(shape, "object_points") and hasattr(shape, "frame"):  # TemplateSet
        pts = []
        rng = np.random.default_rng(0)
        per_view = max(1, 40000 // max(1, len(shape)))
        for i in range(len(shape)):
            p = shape.object_points(i)[shape.mask[i]]
            if len(p) > per_view:
                p = p[rng.choice(len(p), per_view, replace=False)]
            pts.append(p)
        pts = np.concatenate(pts) if pts else np.zeros((0, 3))
        return pts, None, np.asarray(shape.frame.center), float(shape.frame.radius)
    pts = np.asarray(shape, np.float64).reshape(-1, 3)
    c = (pts.min(0) + pts.max(0)) / 2 if len(pts) else np.zeros(3)
    return pts, None, c, float(np.linalg.norm(pts - c, axis=1).max()) if len(pts) else 1.0


def silhouette_mask(shape: Any, K: np.ndarray, T: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """[H, W] bool projected silhouette of ``shape`` at pose T (T_cam_from_obj) in camera K."""
    import cv2

    H, W = hw
    pts, faces, _, radius = _shape_data(shape)
    mask = np.zeros((H, W), np.uint8)
    if len(pts) == 0:
        return mask.astype(bool)
    cam = pts @ T[:3, :3].T + T[:3, 3]
    z = cam[:, 2]
    uv = (cam @ np.asarray(K).T)[:, :2] / np.where(z > 1e-6, z, 1e-6)[:, None]
    # Fixed-point coordinates (shift 4): sub-pixel accurate rasterisation, pixel (u, v) centred as OpenCV's.
    scale = 16.0
    if faces is not None:
        ok = (z[faces] > 1e-6).all(1)
        tri = np.round(uv[faces[ok]] * scale).astype(np.int64)
        lim = 2**20  # keep far-off vertices from overflowing cv2's int32 maths
        tri = np.clip(tri, -lim, lim).astype(np.int32)
        if len(tri):
            cv2.fillPoly(mask, list(tri), 1, lineType=cv2.LINE_8, shift=4)
    else:
        ok = (z > 1e-6) & (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
        ij = np.round(uv[ok]).astype(np.int64)
        mask[ij[:, 1], ij[:, 0]] = 1
        # Close the splats: kernel ~ twice the expected spacing of the points in the image.
        zc = max(float(np.median(z[ok])) if ok.any() else 1.0, 1e-6)
        spacing = np.sqrt(np.pi * (radius * K[0, 0] / zc) ** 2 / max(1, ok.sum() / 2))
        k = int(np.clip(2 * np.ceil(spacing) + 1, 3, 31))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return mask.astype(bool)


def draw_pose_overlay(
    image: np.ndarray,  # [H, W, 3] uint8 RGB
    K: np.ndarray,  # [3, 3]
    estimates: Iterable[Any],  # PoseEstimate (failures skipped), (obj_id, T) pairs or BOP-like dicts
    shapes: Mapping[int, Any],  # obj_id -> Mesh | TemplateSet | [N, 3] points (mm)
    colour: tuple[int, int, int] = (255, 0, 255),
    thickness: int = 2,
    axes: bool = True,
) -> np.ndarray:
    """Copy of ``image`` with each pose's silhouette contour (``colour``) and object axes at the object centre
    (x red, y green, z blue; half a bounding radius long). Objects without a shape are skipped."""
    import cv2

    img = np.ascontiguousarray(np.asarray(image, dtype=np.uint8).copy())
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"draw_pose_overlay: image must be [H, W, 3] uint8, got {img.shape}")
    K = check_K(K, "draw_pose_overlay: K")
    H, W = img.shape[:2]
    for e in estimates:
        pe = _pose_of(e)
        if pe is None:
            continue
        obj_id, T = pe
        shape = shapes.get(obj_id)
        if shape is None:
            continue
        _draw_contour(img, shape, K, T, colour, thickness)
        if axes:
            _, _, centre, radius = _shape_data(shape)
            ends = np.concatenate([centre[None], centre[None] + np.eye(3) * 0.5 * radius])
            cam = ends @ T[:3, :3].T + T[:3, 3]
            if (cam[:, 2] > 1e-6).all():
                uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
                o = tuple(int(round(v)) for v in uv[0])
                for k in range(3):
                    p = tuple(int(round(v)) for v in uv[k + 1])
                    cv2.line(img, o, p, _AXIS_COLOURS[k], int(thickness), lineType=cv2.LINE_AA)
    return img


def _draw_contour(img: np.ndarray, shape: Any, K: np.ndarray, T: np.ndarray, colour: tuple[int, int, int],
                  thickness: int) -> np.ndarray:  # fmt: skip
    """Draw (in place) the silhouette contour of ``shape`` at T; returns its mask [H, W] bool."""
    import cv2

    mask = silhouette_mask(shape, K, T, img.shape[:2])
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, tuple(int(c) for c in colour), int(thickness), lineType=cv2.LINE_AA)
    return mask


def draw_refinement_overlay(
    image: np.ndarray,  # [H, W, 3] uint8 RGB
    K: np.ndarray,  # [3, 3]
    result: Any,  # estimator.refine.RefineResult
    shapes: Mapping[int, Any],  # obj_id -> Mesh | TemplateSet | [N, 3] points (mm)
    gt: Iterable[Any] | None = None,  # ground-truth poses: (obj_id, T) pairs, PoseEstimates or BOP-like dicts
    thickness: int = 2,
) -> np.ndarray:
    """[H + header, 2 W, 3] uint8: the coarse poses' contours (left) and the refined ones (right), each labelled with
    its score, ground truth in white on both when given, and a header naming the panels, the mode and the colours.
    Instances without a coarse pose or a shape are skipped."""
    from PIL import Image, ImageDraw

    img = np.ascontiguousarray(np.asarray(image, dtype=np.uint8))
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"draw_refinement_overlay: image must be [H, W, 3] uint8, got {img.shape}")
    K = check_K(K, "draw_refinement_overlay: K")
    H, W = img.shape[:2]
    left, right = img.copy(), img.copy()
    labels: list[tuple[int, int, str, tuple[int, int, int]]] = []  # (x, y, text, colour) in panel coordinates
    for r in result.instances:
        shape = shapes.get(int(r.obj_id))
        if shape is None or r.reason == "no coarse pose":
            continue
        for x0, panel, T, score, colour in ((0, left, r.T_coarse, r.score_coarse, COARSE_COLOUR),
                                            (W, right, r.T, r.score, REFINED_COLOUR)):  # fmt: skip
            m = _draw_contour(panel, shape, K, T, colour, thickness)
            v, u = np.nonzero(m)
            if len(v) and np.isfinite(score):
                labels.append((x0 + int(u.min()), max(0, int(v.min()) - 14), f"{score:.2f}", colour))
    for obj_id, T in [p for p in (_pose_of(g) for g in (gt or [])) if p is not None]:
        if obj_id in shapes:  # on top: where an estimate is right, its contour shows on both sides of the line
            for panel in (left, right):
                _draw_contour(panel, shapes[obj_id], K, T, GT_COLOUR, 1)
    size = max(10, min(16, H // 24))
    head = size + 8
    canvas = Image.new("RGB", (2 * W, H + head), (0, 0, 0))
    canvas.paste(Image.fromarray(np.concatenate([left, right], axis=1)), (0, head))
    draw = ImageDraw.Draw(canvas)
    from opformer_mf.templates.contact_sheet import font as _font

    font = _font(size)
    changed = sum(r.changed for r in result.instances)
    draw.text((4, 3), "coarse", fill=COARSE_COLOUR, font=font)
    draw.text((W + 4, 3), f"refined ({result.mode}, {changed} changed)", fill=REFINED_COLOUR, font=font)
    if gt is not None:
        draw.text((2 * W - 4 - draw.textlength("ground truth", font=font), 3), "ground truth", fill=GT_COLOUR,
                  font=font)  # fmt: skip
    small = _font(max(9, size - 3))
    for x, y, text, colour in labels:
        draw.text((x, y + head), text, fill=colour, font=small)
    return np.asarray(canvas)
