"""Training-free matching: OpenCV local features between a test crop and an object's templates, lifted to 3D.

A baseline and a fallback for the learned descriptors (``EstimatorConfig.matcher`` "classic" or "both"): textured
objects get correspondences whether or not the network has generalised to them. Decisions:

* Features (``ClassicConfig.feature``): SIFT by default (float descriptors, L2), ORB or AKAZE (binary, Hamming). Test
  keypoints are detected inside the crop's foreground (the detection mask, else the part of the crop inside the
  image, eroded so the black border's edge gives none); template keypoints inside the template mask.
* Matching: Lowe's ratio test (nearest / second nearest distance < ``ratio``) within ONE template at a time (the same
  surface point in a neighbouring template would otherwise fail the ratio test), and, with ``mutual``, only pairs
  that are each other's nearest neighbour. Distances are one numpy matrix per template.
* Lifting: a template keypoint's 3D point is the object point seen at that sub-pixel position, by the rule the learned
  matches use at patch centres (:func:`.pnp.template_patch_points`): the depths of the up to four pixels around it
  interpolated bilinearly in inverse depth, no point when one of them is background or they straddle a depth jump of
  more than ``max_depth_jump``, the ray scaled to that depth and taken to object coordinates.
* Templates (``ClassicConfig.views``, default "union"): the network's top-voted template and its neighbours (when
  there is a network) together with those of classic retrieval (``retrieve``: every template scored by its number
  of matches, the best one and its icosphere neighbours kept, as the votes keep theirs), so a network that does not
  know the object cannot send the keypoints to the wrong views; "votes", "retrieval" and "auto" (votes with a
  network, else retrieval) choose one source.
* PnP then runs exactly as for the learned matches (per kept template, best by inliers, refit on all), with the
  tighter ``reprojection_error`` of pixel-accurate keypoints and ``min_inliers`` high enough that a few random
  matches do not agree on a pose by chance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from opformer_mf.geometry import invert_pose
from opformer_mf.templates.template_set import TemplateSet

__all__ = ["ClassicConfig", "ClassicMatches", "ClassicTemplates", "CropFeatures", "crop_features",
           "describe_templates", "lift_pixels", "match_views", "retrieve"]  # fmt: skip

FEATURES = ("sift", "orb", "akaze")
VIEW_MODES = ("auto", "votes", "retrieval", "union")


@dataclass(frozen=True)
class ClassicConfig:
    feature: str = "sift"  # "sift" | "orb" | "akaze"
    max_features: int = 1000  # keypoints per image (SIFT, ORB); AKAZE keeps its detector threshold
    # SIFT's contrastThreshold (OpenCV's 0.04; lower = more, weaker keypoints). Half of OpenCV's: crops and templates
    # of a few hundred px, often of low-contrast objects, give too few keypoints at 0.04.
    sift_contrast: float = 0.02
    ratio: float = 0.8  # Lowe's ratio test on descriptor distances
    mutual: bool = True  # keep only mutual nearest neighbours
    border_px: int = 3  # without a detection mask: keypoints this far inside the crop's in-image part
    min_matches: int = 6  # fewer matches over the kept templates: no classic pose (clean failure)
    reprojection_error: float = 4.0  # RANSAC inlier threshold, crop px (keypoints are pixel-accurate)
    min_inliers: int = 8  # a classic pose needs this many inliers (4-5 random matches can agree by chance)
    # One RANSAC over the matches of all matched templates (a keypoint lifts to its exact surface point whichever
    # template it comes from; small objects give too few matches per template) instead of one per template.
    pool_templates: bool = True
    # Templates to match: "votes" (the network's top template + neighbours), "retrieval" (``retrieve``: classic,
    # independent of the network), "union" (both lists; retrieval alone without a network), "auto" = votes with a
    # network, retrieval without one. "union" keeps the fallback working where the network's votes are wrong.
    views: str = "union"

    def __post_init__(self) -> None:
        if self.feature not in FEATURES:
            raise ValueError(f"ClassicConfig.feature must be one of {FEATURES}, got {self.feature!r}")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ClassicConfig.ratio must be in (0, 1], got {self.ratio}")
        if self.max_features < 1 or self.min_matches < 4 or self.min_inliers < 4:
            raise ValueError("ClassicConfig: max_features must be >= 1, min_matches and min_inliers >= 4")
        if self.views not in VIEW_MODES:
            raise ValueError(f"ClassicConfig.views must be one of {VIEW_MODES}, got {self.views!r}")
        if not self.reprojection_error > 0:
            raise ValueError(f"ClassicConfig.reprojection_error must be > 0, got {self.reprojection_error}")


@dataclass
class CropFeatures:
    """Keypoints and descriptors of one image."""

    uv: np.ndarray  # [n, 2] float64 pixel coordinates (OpenCV centres)
    desc: np.ndarray  # [n, D] float32 (SIFT) or uint8 (ORB, AKAZE: packed bits)

    def __len__(self) -> int:
        return len(self.uv)


@dataclass
class ClassicTemplates:
    """Features of every template of one object, keypoints with a 3D point only, flattened over the views."""

    uv: np.ndarray  # [M, 2] float64 template pixels
    points: np.ndarray  # [M, 3] float64 object mm
    desc: np.ndarray  # [M, D]
    offsets: np.ndarray  # [N + 1] int64: view v holds rows offsets[v]:offsets[v + 1]
    neighbours: list[list[int]]  # icosphere neighbours of each view (TemplateSet.neighbours)
    feature: str

    @property
    def n_views(self) -> int:
        return len(self.offsets) - 1


@dataclass
class ClassicMatches:
    """2D-3D correspondences of one test crop."""

    x: np.ndarray  # [k, 2] float64 crop px
    X: np.ndarray  # [k, 3] float64 object mm
    template: np.ndarray  # [k] int64 view of each match
    kept: list[int]  # the views matched (top first)
    scores: np.ndarray | None = None  # [N] matches per view when the views came from classic retrieval


def _detector(cfg: ClassicConfig):
    import cv2

    if cfg.feature == "sift":
        return cv2.SIFT_create(nfeatures=int(cfg.max_features), contrastThreshold=float(cfg.sift_contrast))
    if cfg.feature == "orb":
        return cv2.ORB_create(nfeatures=int(cfg.max_features))
    if not hasattr(cv2, "AKAZE_create"):
        raise ValueError(f"ClassicConfig.feature 'akaze': this OpenCV ({cv2.__version__}) has no AKAZE (OpenCV 5 moved "
                         "it to the contrib modules); use 'sift' or 'orb'")  # fmt: skip
    return cv2.AKAZE_create()


def crop_features(rgb: np.ndarray, mask: np.ndarray | None, cfg: ClassicConfig, detector=None) -> CropFeatures:
    """Keypoints (inside ``mask`` [H, W] bool when given) and descriptors of an RGB image [H, W, 3] uint8."""
    import cv2

    det = detector if detector is not None else _detector(cfg)
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    m = None if mask is None else np.ascontiguousarray(mask, dtype=np.uint8) * 255
    kps, desc = det.detectAndCompute(gray, m)
    if desc is None or not kps:
        d = 128 if cfg.feature == "sift" else 61 if cfg.feature == "akaze" else 32
        return CropFeatures(np.zeros((0, 2)), np.zeros((0, d), np.float32 if cfg.feature == "sift" else np.uint8))
    return CropFeatures(np.array([k.pt for k in kps], dtype=np.float64), desc)


def lift_pixels(depth: np.ndarray, K: np.ndarray, T_cam_from_obj: np.ndarray, uv: np.ndarray,
                max_depth_jump: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Object points [n, 3] mm (0 where invalid) and valid [n] bool of sub-pixel positions uv [n, 2] of one view.

    depth [H, W] float32 mm (0 = none). The rule of :func:`.pnp.template_patch_points` at any position: inverse depth
    interpolated bilinearly over the pixels with non-zero weight around (u, v); invalid when one of them has no depth
    or their spread exceeds ``max_depth_jump`` (mm).
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    u0, v0 = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    fu, fv = uv[:, 0] - u0, uv[:, 1] - v0
    u0, v0 = u0.astype(np.int64), v0.astype(np.int64)
    valid = (u0 >= 0) & (v0 >= 0) & (u0 + (fu > 0) < W) & (v0 + (fv > 0) < H)
    inv_sum = np.zeros(len(uv))
    zmin, zmax = np.full(len(uv), np.inf), np.zeros(len(uv))
    for dv, wv in ((0, 1.0 - fv), (1, fv)):
        for du, wu in ((0, 1.0 - fu), (1, fu)):
            w = wv * wu
            use = w > 0  # as template_patch_points: a zero-weight pixel is not read
            z = depth[np.clip(v0 + dv, 0, H - 1), np.clip(u0 + du, 0, W - 1)]
            valid &= ~use | (z > 0)
            inv_sum += np.where(use & (z > 0), w / np.where(z > 0, z, 1.0), 0.0)
            zmin = np.where(use, np.minimum(zmin, z), zmin)
            zmax = np.where(use, np.maximum(zmax, z), zmax)
    if max_depth_jump is not None:
        valid &= (zmax - zmin) <= max_depth_jump
    z = np.where(valid, 1.0 / np.where(valid, inv_sum, 1.0), 0.0)
    K = np.asarray(K, dtype=np.float64)
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]  # K^-1 [u, v, 1] with skew
    cam = np.stack([x * z, y * z, z], axis=1)
    T = invert_pose(np.asarray(T_cam_from_obj, dtype=np.float64))
    pts = cam @ T[:3, :3].T + T[:3, 3]
    pts[~valid] = 0.0
    return pts, valid


def describe_templates(ts: TemplateSet, cfg: ClassicConfig, max_depth_jump: float | None = None) -> ClassicTemplates:
    """Features of every template of ``ts`` with a 3D point (``lift_pixels``); max_depth_jump in mm."""
    det = _detector(cfg)
    uvs, pts, descs, offsets = [], [], [], [0]
    for v in range(len(ts)):
        f = crop_features(ts.rgb[v], ts.mask[v], cfg, det)
        X, ok = lift_pixels(ts.depth[v], ts.K[v], ts.poses[v], f.uv, max_depth_jump)
        uvs.append(f.uv[ok])
        pts.append(X[ok])
        descs.append(f.desc[ok])
        offsets.append(offsets[-1] + int(ok.sum()))
    return ClassicTemplates(np.concatenate(uvs), np.concatenate(pts), np.concatenate(descs),
                            np.asarray(offsets, np.int64), [list(n) for n in ts.neighbours], cfg.feature)  # fmt: skip


def _distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[n, m] descriptor distances: L2 for float descriptors, Hamming for packed binary ones (uint8)."""
    if a.dtype == np.uint8:
        ab = np.unpackbits(a, axis=1).astype(np.float32)
        bb = np.unpackbits(b, axis=1).astype(np.float32)
        return ab.sum(1)[:, None] + bb.sum(1)[None, :] - 2.0 * (ab @ bb.T)
    a, b = a.astype(np.float32), b.astype(np.float32)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.sqrt(np.maximum(d2, 0.0))


def _match_one(dist: np.ndarray, cfg: ClassicConfig) -> tuple[np.ndarray, np.ndarray]:
    """Test / template row indices of the pairs of one template's distance matrix [n_test, n_tmpl] that pass."""
    n, m = dist.shape
    if n == 0 or m == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    j = dist.argmin(1)
    d1 = dist[np.arange(n), j]
    if m > 1:
        d2 = np.partition(dist, 1, axis=1)[:, 1]
        ok = d1 < cfg.ratio * d2
    else:
        ok = np.ones(n, bool)
    if cfg.mutual:
        ok &= dist.argmin(0)[j] == np.arange(n)
    i = np.nonzero(ok)[0]
    return i, j[i]


def match_views(test: CropFeatures, templates: ClassicTemplates, views: Sequence[int], cfg: ClassicConfig
                ) -> ClassicMatches:
    """Correspondences between the test crop and each of ``views`` (matched independently), lifted to 3D."""
    xs, Xs, vs = [np.zeros((0, 2))], [np.zeros((0, 3))], [np.zeros(0, np.int64)]
    for v in views:
        a, b = templates.offsets[v], templates.offsets[v + 1]
        if b == a or len(test) == 0:
            continue
        i, j = _match_one(_distances(test.desc, templates.desc[a:b]), cfg)
        xs.append(test.uv[i])
        Xs.append(templates.points[a + j])
        vs.append(np.full(len(i), int(v), np.int64))
    return ClassicMatches(np.concatenate(xs), np.concatenate(Xs), np.concatenate(vs), [int(v) for v in views])


def retrieve(test: CropFeatures, templates: ClassicTemplates, cfg: ClassicConfig) -> tuple[list[int], np.ndarray]:
    """Views to match without a network: the template with most matches (ties: the lower index) and its neighbours.

    Returns (kept views, top first; [] when no template has a match) and the matches per view [N].
    """
    N = templates.n_views
    scores = np.zeros(N, np.int64)
    if len(test) and len(templates.desc):
        dist = _distances(test.desc, templates.desc)  # [n, M]: one matrix, sliced per view
        for v in range(N):
            a, b = templates.offsets[v], templates.offsets[v + 1]
            scores[v] = len(_match_one(dist[:, a:b], cfg)[0])
    if scores.max(initial=0) == 0:
        return [], scores
    top = int(np.argmax(scores))
    return [top] + [int(n) for n in templates.neighbours[top]], scores
