"""2D-3D correspondences from patch matches, and PnP in RANSAC (OpenCV, SQPnP).

Geometry (OpenCV pixel centres: integer pixel k covers [k - 0.5, k + 0.5]):

* Patch (i, j) of a p x p patch grid covers pixel rows p*i .. p*i + p-1 and columns p*j .. p*j + p-1, i.e. the
  continuous interval [p*j - 0.5, p*j + p - 0.5] horizontally, so its centre is ``u = p*j + (p - 1) / 2``,
  ``v = p*i + (p - 1) / 2``: (14 j + 6.5, 14 i + 6.5) for p = 14. The test-side 2D point of a match is that centre in
  crop pixels.
* The 3D point of a template patch is the object point seen at the SAME patch centre of the template (the two ends of
  a correspondence must be the same surface point, so the 3D side uses the centre too, not a median of the patch):
  the centre lies between the four pixels (p*j + 6, p*j + 7) x (p*i + 6, p*i + 7); their depths are interpolated
  bilinearly in INVERSE depth (exact for a planar surface patch, since 1/z is affine in (u, v) on a plane), the
  centre's ray K^-1 [u, v, 1] is scaled to that depth and taken to object coordinates through T_cam_from_obj^-1 (mm).
  Patches whose four centre pixels are not all valid, or straddle a depth jump of more than
  ``max_depth_jump`` object radii (an occluding edge), have no 3D point; their matches are dropped.

PnP: ``cv2.solvePnPRansac`` with ``SOLVEPNP_SQPNP`` (OpenCV draws minimal sets with EPnP/P3P and refits inliers with
the given flag), 800 iterations, 14 px reprojection error in crop pixels, confidence 0.99. The winner's inliers are
refitted with SQPnP and polished with Levenberg-Marquardt (``solvePnPRefineLM``); the inlier set is then recomputed
once at the same threshold and refitted if it changed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from opformer_mf.geometry import invert_pose

__all__ = [
    "PnPConfig",
    "PnPResult",
    "PoseEstimate",
    "patch_centres",
    "template_patch_points",
    "solve_pnp_ransac",
    "refine_on_inliers",
    "pnp_flag",
]

log = logging.getLogger(__name__)
_warned_no_sqpnp = False


def pnp_flag() -> int:
    """``cv2.SOLVEPNP_SQPNP`` when this OpenCV has it, else EPnP (with a one-off warning)."""
    global _warned_no_sqpnp
    import cv2

    if hasattr(cv2, "SOLVEPNP_SQPNP"):
        return int(cv2.SOLVEPNP_SQPNP)
    if not _warned_no_sqpnp:
        log.warning("OpenCV %s has no SOLVEPNP_SQPNP; falling back to SOLVEPNP_EPNP (less accurate)", cv2.__version__)
        _warned_no_sqpnp = True
    return int(cv2.SOLVEPNP_EPNP)


# --------------------------------------------------------------------------------------------------------------------
# 2D-3D
# --------------------------------------------------------------------------------------------------------------------
def patch_centres(grid: tuple[int, int], patch: int = 14) -> np.ndarray:
    """Pixel centres (u, v) [Hp * Wp, 2] float64 of a row-major patch grid: (p*j + (p-1)/2, p*i + (p-1)/2)."""
    hp, wp = grid
    i, j = np.meshgrid(np.arange(hp), np.arange(wp), indexing="ij")
    c = (patch - 1) / 2.0
    return np.stack([patch * j.reshape(-1) + c, patch * i.reshape(-1) + c], axis=1).astype(np.float64)


def template_patch_points(
    depth: np.ndarray,  # [N, H, W] float32 mm, 0 = none
    K: np.ndarray,  # [N, 3, 3] or [3, 3]
    poses: np.ndarray,  # [N, 4, 4] T_cam_from_obj mm
    patch: int = 14,
    max_depth_jump: float | None = None,  # mm; None = no edge test
) -> tuple[np.ndarray, np.ndarray]:
    """Object coordinates of every template patch centre.

    Returns (points [N, Hp * Wp, 3] float64 mm, valid [N, Hp * Wp] bool); invalid points are 0.
    """
    depth = np.asarray(depth, dtype=np.float64)
    N, H, W = depth.shape
    if H % patch or W % patch:
        raise ValueError(f"template size {H}x{W} is not a multiple of the patch size {patch}")
    hp, wp = H // patch, W // patch
    Ks = np.broadcast_to(np.asarray(K, dtype=np.float64), (N, 3, 3))
    uv = patch_centres((hp, wp), patch)  # [Pt, 2]
    c = (patch - 1) / 2.0
    lo, hi = int(np.floor(c)), int(np.ceil(c))  # the pixels around the centre (equal for odd patch sizes)
    frac = c - lo
    i = np.arange(hp)[:, None] * patch
    j = np.arange(wp)[None, :] * patch
    corners = []  # (weight, depth [N, hp, wp])
    for dv, wv in ((lo, 1.0 - frac), (hi, frac)):
        for du, wu in ((lo, 1.0 - frac), (hi, frac)):
            if wv * wu > 0:
                corners.append((wv * wu, depth[:, i + dv, j + du]))
    z_all = np.stack([z for _, z in corners])  # [C, N, hp, wp]
    w_all = np.array([w for w, _ in corners])[:, None, None, None]
    valid = (z_all > 0).all(0)
    if max_depth_jump is not None:
        valid &= (z_all.max(0) - z_all.min(0)) <= max_depth_jump
    inv = np.where(z_all > 0, 1.0 / np.where(z_all > 0, z_all, 1.0), 0.0)
    z = np.where(valid, 1.0 / np.where(valid, (w_all * inv).sum(0), 1.0), 0.0)  # [N, hp, wp]
    z = z.reshape(N, -1)
    valid = valid.reshape(N, -1)
    pts = np.zeros((N, hp * wp, 3), dtype=np.float64)
    for n in range(N):
        fx, fy, cx, cy = Ks[n, 0, 0], Ks[n, 1, 1], Ks[n, 0, 2], Ks[n, 1, 2]
        cam = np.stack([(uv[:, 0] - cx) / fx * z[n], (uv[:, 1] - cy) / fy * z[n], z[n]], axis=1)
        T = invert_pose(np.asarray(poses[n], dtype=np.float64))
        pts[n] = cam @ T[:3, :3].T + T[:3, 3]
    pts[~valid] = 0.0
    return pts, valid


# --------------------------------------------------------------------------------------------------------------------
# PnP
# --------------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PnPConfig:
    iterations: int = 800
    reprojection_error: float = 14.0  # px in the crop (one patch)
    confidence: float = 0.99
    min_correspondences: int = 4  # solvePnPRansac's minimum
    min_inliers: int = 4
    refine: bool = True  # SQPnP refit + LM polish on the inliers
    seed: int | None = 0  # cv2.setRNGSeed before each RANSAC (reproducible runs); None = leave OpenCV's RNG alone
    per_template: bool = True  # paper: each kept template independently, best by inliers; False = pool all matches
    refit_all: bool = True  # per_template: final LM fit on the inliers among ALL kept templates' matches
    # "opencv": solvePnPRansac per problem in a thread pool; "torch": all problems x hypotheses batched on the
    # estimator's device (.pnp_batched: P3P + 4th point, MSAC ranking, LM refit; planar objects fine); "auto"
    # (default): torch on CUDA, where it replaces ~20 ms of CPU RANSAC per instance, OpenCV on the CPU, where its C++
    # RANSAC beats batched tensor ops (the torch LM refines 8 candidates per problem in float64). Both return the
    # same PnPResult contract and agree on synthetic planar and non-planar problems (test_pnp_batched.py).
    backend: str = "auto"

    def __post_init__(self) -> None:
        if self.backend not in ("auto", "opencv", "torch"):
            raise ValueError(f"PnPConfig.backend must be 'auto', 'opencv' or 'torch', got {self.backend!r}")


@dataclass
class PnPResult:
    success: bool
    R: np.ndarray  # [3, 3] float64, camera (crop) from object
    t: np.ndarray  # [3] float64 mm
    inliers: np.ndarray  # [k] int64 indices into the correspondences
    reason: str | None = None
    mean_error_px: float = float("nan")  # mean reprojection error over the inliers

    @property
    def num_inliers(self) -> int:
        return int(len(self.inliers))


def _fail(reason: str) -> PnPResult:
    return PnPResult(False, np.eye(3), np.zeros(3), np.zeros(0, np.int64), reason)


def _reproj(points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    cam = points3d @ R.T + t
    z = cam[:, 2]
    uv = (cam @ K.T)[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None]
    err = np.linalg.norm(uv - points2d, axis=1)
    return np.where(z > 0, err, np.inf), z


def solve_pnp_ransac(points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray, config: PnPConfig | None = None
                     ) -> PnPResult:
    """Pose from 2D-3D correspondences; never raises on bad geometry (returns success=False with a reason).

    points3d [n, 3] object mm, points2d [n, 2] pixels of the camera K.
    """
    import cv2

    cfg = config or PnPConfig()
    X = np.ascontiguousarray(points3d, dtype=np.float64).reshape(-1, 3)
    x = np.ascontiguousarray(points2d, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    n = len(X)
    if len(x) != n:
        raise ValueError(f"solve_pnp_ransac: {n} 3D points but {len(x)} 2D points")
    need = max(4, cfg.min_correspondences)
    if n < need:
        return _fail(f"only {n} correspondences (need {need})")
    if not (np.isfinite(X).all() and np.isfinite(x).all()):
        return _fail("non-finite correspondences")
    flag = pnp_flag()
    if cfg.seed is not None:
        cv2.setRNGSeed(int(cfg.seed))
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X, x, K, None, iterationsCount=int(cfg.iterations), reprojectionError=float(cfg.reprojection_error),
            confidence=float(cfg.confidence), flags=flag,
        )  # fmt: skip
    except cv2.error as e:
        return _fail(f"solvePnPRansac failed: {str(e).strip().splitlines()[-1][:160]}")
    if not ok or inl is None or len(inl) < max(4, cfg.min_inliers):
        k = 0 if inl is None else len(inl)
        return _fail(f"RANSAC found no pose with >= {max(4, cfg.min_inliers)} inliers ({k} inliers, {n} matches)")
    inl = inl.reshape(-1).astype(np.int64)
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3)
    if cfg.refine:
        for _ in range(2):
            try:
                ok2, rv2, tv2 = cv2.solvePnP(X[inl], x[inl], K, None, flags=flag)
                if ok2:
                    rv2, tv2 = cv2.solvePnPRefineLM(X[inl], x[inl], K, None, rv2, tv2)
                    R2, t2 = cv2.Rodrigues(rv2)[0], tv2.reshape(3)
                    if np.isfinite(R2).all() and np.isfinite(t2).all():
                        R, t = R2, t2
            except cv2.error:
                break  # keep the RANSAC pose
            err, _ = _reproj(X, x, K, R, t)
            new = np.nonzero(err < cfg.reprojection_error)[0]
            if np.array_equal(new, inl) or len(new) < max(4, cfg.min_inliers):
                break
            inl = new
    err, z = _reproj(X, x, K, R, t)
    final = np.nonzero(err < cfg.reprojection_error)[0]
    if len(final) >= max(4, cfg.min_inliers):
        inl = final  # report the inliers of the pose actually returned
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        return _fail("PnP returned a non-finite pose")
    if t[2] <= 0 or np.median(z[inl]) <= 0:
        return _fail(f"PnP put the object behind the camera (t_z = {t[2]:.1f} mm)")
    return PnPResult(True, R, t, inl, None, float(np.mean(err[inl])))


def refine_on_inliers(points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                      threshold: float, rounds: int = 2, min_inliers: int = 4
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt polish of a pose on the correspondences it explains (reprojection < threshold).

    Returns (R, t, inliers, mean inlier error px); the input pose comes back unchanged when fewer than
    ``min_inliers`` agree or LM fails.
    """
    import cv2

    X = np.ascontiguousarray(points3d, dtype=np.float64).reshape(-1, 3)
    x = np.ascontiguousarray(points2d, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    err, _ = _reproj(X, x, K, R, t)
    inl = np.nonzero(err < threshold)[0]
    for _ in range(rounds):
        if len(inl) < max(4, min_inliers):
            break
        try:
            rv, tv = cv2.solvePnPRefineLM(X[inl], x[inl], K, None, cv2.Rodrigues(R)[0], t.reshape(3, 1).copy())
        except cv2.error:
            break
        R2, t2 = cv2.Rodrigues(rv)[0], tv.reshape(3)
        if not (np.isfinite(R2).all() and np.isfinite(t2).all()) or t2[2] <= 0:
            break
        R, t = R2, t2
        err, _ = _reproj(X, x, K, R, t)
        new = np.nonzero(err < threshold)[0]
        if np.array_equal(new, inl):
            break
        inl = new
    mean = float(np.mean(err[inl])) if len(inl) else float("nan")
    return R, t, inl, mean


# --------------------------------------------------------------------------------------------------------------------
# result
# --------------------------------------------------------------------------------------------------------------------
@dataclass
class PoseEstimate:
    """One detection's pose in the ORIGINAL camera (T_cam_from_obj, mm).

    score = inliers / foreground test patches (in [0, 1]; the fraction of the detection explained by the pose), the
    value written to BOP results; ``det_score`` keeps the detector's score for callers that want to combine them.
    success=False: R = I, t = 0, and ``reason`` says why (no templates, bad box, too few matches, PnP failure...).
    """

    obj_id: int
    R: np.ndarray  # [3, 3] float64
    t: np.ndarray  # [3] float64 mm
    score: float
    inliers: int
    template_index: int  # view whose correspondences gave the pose (-1 = none / pooled)
    success: bool
    reason: str | None = None
    det_index: int = -1  # position in the detection list
    det_score: float = float("nan")
    num_correspondences: int = 0  # matches with a 3D point, all kept templates
    num_fg_patches: int = 0
    top_template: int = -1  # top-voted view
    kept_templates: list[int] = field(default_factory=list)
    mean_error_px: float = float("nan")  # mean inlier reprojection error (crop px)
    matcher: str = ""  # whose correspondences gave it: "learned" or "classic" ("both": both failed)

    @property
    def T(self) -> np.ndarray:
        """[4, 4] T_cam_from_obj."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @classmethod
    def failure(cls, obj_id: int, reason: str, **kw) -> PoseEstimate:
        return cls(obj_id=int(obj_id), R=np.eye(3), t=np.zeros(3), score=0.0, inliers=0, template_index=-1,
                   success=False, reason=reason, **kw)  # fmt: skip
