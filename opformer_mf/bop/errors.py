"""Pose errors of the BOP benchmark: MSSD, MSPD (batched, symmetry-aware) and VSD.

Definitions follow bop_toolkit_lib.pose_error / visibility / misc:
- MSSD = min_s max_p || (R_e p + t_e) - (R_g (S_R p + S_t) + t_g) ||  (mm)
- MSPD = min_s max_p || proj(R_e p + t_e) - proj(R_g (S_R p + S_t) + t_g) ||  (px, not yet x 640/width)
- VSD  = per tau: (#{visible-in-both px with |dist_gt - dist_est| >= tau} + #{px visible in only one}) / #union,
         1 when the union is empty.

The min over S symmetries (630 for a continuous x 2 discrete set) of a max over N vertices is found by an exact
branch and bound instead of evaluating all S x N distances. Every symmetry s gets a lower bound L_s of its exact
value M_s = max over all vertices; symmetries are then evaluated exactly in increasing L_s until the next bound is
>= the best exact value, so the result is the exact minimum. Bounds, from cheap to tight:
1. the max over a subset of 32 spread-out convex-hull vertices, computed on every 8th angle of each continuous
   symmetry;
2. for the angles in between, a Lipschitz bound: rotating the GT by d(theta) about the symmetry axis moves every
   vertex by at most the chord 2 rho sin(d(theta) / 2) (rho = largest vertex distance from the axis; for MSPD the
   chord is mapped to pixels with the pinhole derivative), so M(theta') >= M(theta) - chord;
3. the subset max of (1) for the symmetries whose Lipschitz bound is below the best value found so far.
Exact MSSD values are taken over the convex-hull vertices only: |(R_e - R_g S_R) p + c| is convex in p, so its max
over the model is reached at a hull vertex (up to qhull's round-off, ~1e-12 mm). MSPD (not convex) uses all
vertices. Kernels are plain numpy broadcasting (no small-matrix BLAS calls, whose threading misbehaves on busy
machines).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .dataset import ModelInfo
from .symmetry import MAX_SYM_DISC_STEP, continuous_steps, symmetry_transformations

# depth_renderer(obj_id, K [3,3], R [3,3], t [3] mm, width, height) -> depth [H, W] float32 mm (0 = no surface)
DepthRenderer = Callable[[int, np.ndarray, np.ndarray, np.ndarray, int, int], np.ndarray]

VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # eval_bop19_pose.py (diameter-normalised)
VSD_DELTA = 15.0  # mm; 5 mm for ITODD
VSD_DELTA_PER_DATASET = {"itodd": 5.0, "itoddmv": 5.0}

_CHUNK = 1 << 18  # (combination, point) elements per temporary array
_COARSE = 8  # continuous-symmetry angles evaluated on the first pass: every 8th of 315
_SUBSET = 32  # vertices of the lower-bound subset


@dataclass
class PreparedModel:
    """Everything MSSD/MSPD need for one object."""

    obj_id: int
    points: np.ndarray  # [N, 3] mm (models_eval vertices)
    hull: np.ndarray  # [H, 3] convex-hull vertices: MSSD is exact on these
    subset: np.ndarray  # [h, 3] spread-out hull vertices: lower bounds
    sym_R: np.ndarray  # [S, 3, 3]
    sym_t: np.ndarray  # [S, 3]
    diameter: float  # mm (models_info)
    n_disc: int  # D = 1 + #symmetries_discrete
    n_axes: int  # A = #symmetries_continuous; S = D * A * steps (or D without continuous symmetries)
    steps: int  # angles per continuous symmetry (315)
    rho: np.ndarray  # [D, A] max distance from axis a of the vertices moved by discrete symmetry d
    r_all: float  # every vertex of every symmetric copy lies within r_all of the model origin


def prepare_model(obj_id: int, points: np.ndarray, info: ModelInfo,
                  max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> PreparedModel:
    pts = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
    R, t = symmetry_transformations(info, max_sym_disc_step)
    D = 1 + len(info.symmetries_discrete)
    A = len(info.symmetries_continuous)
    steps = continuous_steps(max_sym_disc_step) if A else 1
    rho = np.zeros((D, max(A, 1)))
    disc_R = R[:: A * steps] if A else R  # the continuous angle 0 of each discrete block is the identity
    disc_t = t[:: A * steps] if A else t
    q = np.einsum("dij,nj->dni", disc_R, pts) + disc_t[:, None, :]  # [D, N, 3] discrete copies
    r_all = float(np.sqrt((q ** 2).sum(-1)).max())
    for a, sym in enumerate(info.symmetries_continuous):
        axis = np.asarray(sym.axis, np.float64) / np.linalg.norm(sym.axis)
        rel = q - np.asarray(sym.offset, np.float64)
        radial = rel - (rel @ axis)[..., None] * axis
        rho[:, a] = np.sqrt((radial ** 2).sum(-1)).max(axis=1)
        # R_c (q - o) + o stays within |q - o| + |o| of the origin
        r_all = max(r_all, float(np.sqrt((rel ** 2).sum(-1)).max() + np.linalg.norm(sym.offset)))
    hull = hull_points(pts)
    return PreparedModel(int(obj_id), pts, hull, farthest_points(hull, _SUBSET), R, t, float(info.diameter), D, A,
                         steps, rho, r_all)


def hull_points(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    if len(points) <= 64:
        return points
    try:
        return np.ascontiguousarray(points[ConvexHull(points).vertices])
    except Exception:  # planar / degenerate models: no hull, bound with every point
        return points


def farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """Greedy farthest-point subset (deterministic: starts from the point farthest from the centroid)."""
    if len(points) <= k:
        return points
    d = ((points - points.mean(0)) ** 2).sum(1)
    idx = [int(np.argmax(d))]
    dmin = ((points - points[idx[0]]) ** 2).sum(1)
    for _ in range(k - 1):
        i = int(np.argmax(dmin))
        idx.append(i)
        dmin = np.minimum(dmin, ((points - points[i]) ** 2).sum(1))
    return np.ascontiguousarray(points[np.sort(idx)])


# ---------------------------------------------------------------------------------------------------------------------
# Kernels: max over a point set for a flat list of (pair, symmetry) combinations
# ---------------------------------------------------------------------------------------------------------------------


def _affine_rows(A: np.ndarray, b: np.ndarray, P: np.ndarray) -> list[np.ndarray]:
    """Rows i of A [m, r, 3] @ P[n, 3]^T + b [m, r] as r arrays [m, n] (elementwise broadcasting, no BLAS)."""
    X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
    out = []
    for i in range(A.shape[1]):
        v = A[:, i, 0:1] * X
        v += A[:, i, 1:2] * Y
        v += A[:, i, 2:3] * Z
        v += b[:, i:i + 1]
        out.append(v)
    return out


class _Pairs:
    """Poses of b (estimate, GT) pairs and the distance kernels for (pair, symmetry) combinations."""

    def __init__(self, kind: str, Re, te, Rg, tg, K, model: PreparedModel):
        self.kind, self.model = kind, model
        self.Re, self.te, self.Rg, self.tg, self.K = Re, te, Rg, tg, K
        # MSSD peaks at a convex-hull vertex (|A p + b| is convex in p), so its exact value needs the hull only.
        self.sets = {"subset": model.subset, "full": model.hull if kind == "mssd" else model.points}
        self._est_uv: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if kind == "mspd":
            self.Pe = np.einsum("bij,bjk->bik", K, np.concatenate([Re, te[:, :, None]], 2))  # [b, 3, 4]

    def est_uv(self, which: str) -> tuple[np.ndarray, np.ndarray]:
        """Projections of the point set in the estimated pose, once per pair: 2 x [b, n]."""
        if which not in self._est_uv:
            x = _affine_rows(self.Pe[:, :, :3], self.Pe[:, :, 3], self.sets[which])
            inv = 1.0 / x[2]
            self._est_uv[which] = (x[0] * inv, x[1] * inv)
        return self._est_uv[which]

    def values(self, p: np.ndarray, s: np.ndarray, which: str) -> np.ndarray:
        """[m] max over the point set `which` of the MSSD (mm) / MSPD (px) distance for the combinations
        (pair p[i], symmetry s[i])."""
        pts = self.sets[which]
        out = np.empty(len(p))
        step = max(1, _CHUNK // len(pts))
        uv = self.est_uv(which) if self.kind == "mspd" else None
        for a in range(0, len(p), step):
            pp, ss = p[a:a + step], s[a:a + step]
            Rgs = np.einsum("mij,mjk->mik", self.Rg[pp], self.model.sym_R[ss])
            tgs = np.einsum("mij,mj->mi", self.Rg[pp], self.model.sym_t[ss]) + self.tg[pp]
            if self.kind == "mssd":
                d = _affine_rows(self.Re[pp] - Rgs, self.te[pp] - tgs, pts)
                d2 = d[0] * d[0]
                d2 += d[1] * d[1]
                d2 += d[2] * d[2]
            else:
                Kp = self.K[pp]
                xg = _affine_rows(np.einsum("mij,mjk->mik", Kp, Rgs), np.einsum("mij,mj->mi", Kp, tgs), pts)
                inv = np.divide(1.0, xg[2], out=xg[2])
                du = uv[0][pp] - xg[0] * inv
                dv = uv[1][pp] - np.multiply(xg[1], inv, out=xg[1])
                d2 = np.multiply(du, du, out=du)
                d2 += dv * dv
            out[a:a + step] = np.sqrt(d2.max(axis=1))
        return out


def _lipschitz_fill(kind: str, pairs: _Pairs, coarse_vals: np.ndarray, model: PreparedModel) -> np.ndarray:
    """Lower bounds [b, S] for every symmetry from values at the coarse angles [b, D, A, G] (see module doc)."""
    b = coarse_vals.shape[0]
    D, A, C = model.n_disc, model.n_axes, model.steps
    G = coarse_vals.shape[-1]
    i = np.arange(C)
    left = i // _COARSE  # coarse index at or below i
    right = (left + 1) % G  # next coarse index (cyclic; the last gap is shorter than _COARSE)
    d_left = i - left * _COARSE
    d_right = (right * _COARSE - i) % C
    half = np.pi / C  # half the angular step (2 pi / C) per step
    chord_l = 2 * np.sin(np.minimum(d_left * half, np.pi / 2))  # x rho
    chord_r = 2 * np.sin(np.minimum(d_right * half, np.pi / 2))
    rho = model.rho[:, :, None]  # [D, A, 1]
    cl, cr = rho * chord_l, rho * chord_r  # [D, A, C] mm
    if kind == "mspd":
        # |proj(X + d) - proj(X)| <= f (1 + q) |d| / (z - |d|) with z >= z_min and |xy| / z <= q for every vertex.
        tg = pairs.tg
        z_min = tg[:, 2] - model.r_all  # [b]
        q = (np.linalg.norm(tg[:, :2], axis=1) + model.r_all) / np.maximum(z_min, 1e-9)
        f = np.linalg.norm(pairs.K[:, :2, :2], ord=2, axis=(1, 2)) * (1 + q)  # spectral norm: skew-safe

        def px(c):  # [D, A, C] mm -> [b, D, A, C] px (inf where no bound holds)
            den = z_min[:, None, None, None] - c[None]
            return np.where(den > 0, f[:, None, None, None] * c[None] / np.where(den > 0, den, 1.0), np.inf)

        cl, cr = px(cl), px(cr)
    else:
        cl, cr = cl[None], cr[None]
    lb = np.maximum(coarse_vals[..., left] - cl, coarse_vals[..., right] - cr)  # [b, D, A, C]
    lb[..., ::_COARSE] = coarse_vals  # exact subset values at the coarse angles
    return lb.reshape(b, -1)


def _min_over_syms(kind: str, Re, te, Rg, tg, K, model: PreparedModel, cap: np.ndarray, chunk: int = 256) -> np.ndarray:
    out = np.empty(len(Re))
    for a in range(0, len(Re), chunk):
        sl = slice(a, a + chunk)
        pairs = _Pairs(kind, Re[sl], te[sl], Rg[sl], tg[sl], None if K is None else K[sl], model)
        out[sl] = _min_over_syms_chunk(pairs, cap[sl])
    return out


def _min_over_syms_chunk(pairs: _Pairs, cap: np.ndarray) -> np.ndarray:
    kind, model = pairs.kind, pairs.model
    B, S = len(pairs.Re), len(model.sym_R)
    first_k = 1 if kind == "mssd" else 2
    if S <= 4:  # few symmetries: every one exactly
        p, s = np.repeat(np.arange(B), S), np.tile(np.arange(S), B)
        return pairs.values(p, s, "full").reshape(B, S).min(axis=1)

    # Bounds for every (pair, symmetry): subset values (coarse angles or all symmetries) ...
    if model.n_axes:
        G = -(-model.steps // _COARSE)
        sym = np.arange(S).reshape(model.n_disc, model.n_axes, model.steps)[..., ::_COARSE].reshape(-1)
        p, s = np.repeat(np.arange(B), len(sym)), np.tile(sym, B)
        coarse = pairs.values(p, s, "subset").reshape(B, model.n_disc, model.n_axes, G)
        lb = _lipschitz_fill(kind, pairs, coarse, model)
        is_subset = np.zeros(S, bool)
        is_subset[sym] = True
    else:
        p, s = np.repeat(np.arange(B), S), np.tile(np.arange(S), B)
        lb = pairs.values(p, s, "subset").reshape(B, S)
        is_subset = np.ones(S, bool)
    lb = np.where(np.isnan(lb), -np.inf, lb)  # NaN (a vertex at z = 0) gives no bound

    # ... an exact value at the best-bounded symmetry of each pair ...
    s0 = np.argmin(lb, axis=1)
    best = pairs.values(np.arange(B), s0, "full")
    lb[np.arange(B), s0] = np.inf  # done

    # ... subset values where the Lipschitz bound cannot rule a symmetry out (nor put it above the cap) ...
    p, s = np.nonzero((lb < np.minimum(best, cap)[:, None]) & ~is_subset[None])
    if len(p):
        v = pairs.values(p, s, "subset")
        lb[p, s] = np.where(np.isnan(v), -np.inf, v)

    # ... then exact values in increasing-bound order until no bound is below the best value (or the cap).
    it = 0
    while True:
        bar = np.minimum(best, cap)[:, None]
        rows = np.flatnonzero((lb < bar).any(axis=1))
        if len(rows) == 0:
            break
        k = first_k if it == 0 and len(rows) == B else 4 << min(it, 6)  # widen when bounds are loose
        cand = np.argsort(lb[rows], axis=1, kind="stable")[:, :k]
        keep = lb[rows[:, None], cand] < bar[rows]
        p, s = np.broadcast_to(rows[:, None], cand.shape)[keep], cand[keep]
        np.minimum.at(best, p, pairs.values(p, s, "full"))
        lb[p, s] = np.inf
        it += 1
    return best


def _cap(cap: float | np.ndarray | None, n: int) -> np.ndarray:
    return np.full(n, np.inf) if cap is None else np.broadcast_to(np.asarray(cap, np.float64), (n,)).copy()


def mssd_batch(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, model: PreparedModel,
               cap: float | np.ndarray | None = None) -> np.ndarray:
    """MSSD [B] in mm for B (estimate, GT) pairs of one object. inf where ||t_e - t_g|| >= diameter, as
    eval_calc_errors.py (bounding spheres do not overlap).

    cap (mm, scalar or [B]): values below it are exact; a pair whose MSSD is >= cap gets some value >= its MSSD
    (the search stops early). Pass the largest correctness threshold: scores are unchanged."""
    R_e, t_e, R_g, t_g = (np.asarray(a, np.float64) for a in (R_e, t_e, R_g, t_g))
    R_e, R_g = R_e.reshape(-1, 3, 3), R_g.reshape(-1, 3, 3)
    t_e, t_g = t_e.reshape(-1, 3), t_g.reshape(-1, 3)
    cap = _cap(cap, len(R_e))
    out = np.full(len(R_e), np.inf)
    ok = np.linalg.norm(t_e - t_g, axis=1) < model.diameter
    if ok.any():
        out[ok] = _min_over_syms("mssd", R_e[ok], t_e[ok], R_g[ok], t_g[ok], None, model, cap[ok])
    return out


def mspd_batch(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, K: np.ndarray,
               model: PreparedModel, cap: float | np.ndarray | None = None) -> np.ndarray:
    """MSPD [B] in pixels (the toolkit multiplies by 640 / image width before thresholding). cap (px): as in
    mssd_batch."""
    R_e, t_e, R_g, t_g = (np.asarray(a, np.float64) for a in (R_e, t_e, R_g, t_g))
    R_e, R_g = R_e.reshape(-1, 3, 3), R_g.reshape(-1, 3, 3)
    t_e, t_g = t_e.reshape(-1, 3), t_g.reshape(-1, 3)
    if len(R_e) == 0:
        return np.zeros(0)
    K = np.ascontiguousarray(np.broadcast_to(np.asarray(K, np.float64).reshape(-1, 3, 3), (len(R_e), 3, 3)))
    return _min_over_syms("mspd", R_e, t_e, R_g, t_g, K, model, _cap(cap, len(R_e)))


def mssd(R_e, t_e, R_g, t_g, model: PreparedModel) -> float:
    return float(mssd_batch(R_e, t_e, R_g, t_g, model)[0])


def mspd(R_e, t_e, R_g, t_g, K, model: PreparedModel) -> float:
    return float(mspd_batch(R_e, t_e, R_g, t_g, K, model)[0])


def mssd_reference(R_e, t_e, R_g, t_g, pts, sym_R, sym_t) -> float:
    """Loop version, line for line as pose_error.mssd (for tests)."""
    pts_est = (R_e @ pts.T + np.reshape(t_e, (3, 1))).T
    es = []
    for SR, St in zip(sym_R, sym_t):
        R = R_g @ SR
        t = R_g @ St.reshape(3, 1) + np.reshape(t_g, (3, 1))
        es.append(np.linalg.norm(pts_est - (R @ pts.T + t).T, axis=1).max())
    return float(min(es))


def mspd_reference(R_e, t_e, R_g, t_g, K, pts, sym_R, sym_t) -> float:
    """Loop version, line for line as pose_error.mspd (for tests)."""

    def proj(R, t):
        P = K @ np.hstack((R, np.reshape(t, (3, 1))))
        x = P @ np.hstack((pts, np.ones((len(pts), 1)))).T
        x /= x[2, :]
        return x[:2, :].T

    pe = proj(R_e, t_e)
    return float(min(np.linalg.norm(pe - proj(R_g @ SR, R_g @ St + np.reshape(t_g, 3)), axis=1).max()
                     for SR, St in zip(sym_R, sym_t)))


# ---------------------------------------------------------------------------------------------------------------------
# VSD
# ---------------------------------------------------------------------------------------------------------------------


def overlapping_sphere_projections(radius: float, p1: np.ndarray, p2: np.ndarray) -> bool:
    """misc.overlapping_sphere_projections: VSD is 1 for every tau when this is False."""
    p1, p2 = np.asarray(p1, np.float64).reshape(3), np.asarray(p2, np.float64).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    proj_dist = np.linalg.norm((p1 / p1[2])[:2] - (p2 / p2[2])[:2])
    return bool(proj_dist < radius * (1.0 / p1[2] + 1.0 / p2[2]))


def depth_to_dist(depth: np.ndarray, K: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """float64 distance from the camera centre, as misc.depth_im_to_dist_im_fast; (x0, y0) = offset of a crop."""
    h, w = depth.shape
    xs = (np.arange(x0, x0 + w) - K[0, 2]) / np.float64(K[0, 0])
    ys = (np.arange(y0, y0 + h) - K[1, 2]) / np.float64(K[1, 1])
    return np.sqrt(np.multiply(xs[None, :], depth) ** 2 + np.multiply(ys[:, None], depth) ** 2
                   + depth.astype(np.float64) ** 2)


def estimate_visib_mask(d_test: np.ndarray, d_model: np.ndarray, delta: float) -> np.ndarray:
    """visibility._estimate_visib_mask, mode 'bop19' (missing test depth counts as visible)."""
    d_diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    return np.logical_and(np.logical_or(d_diff <= delta, d_test == 0), d_model > 0)


def estimate_visib_mask_gt(d_test: np.ndarray, d_gt: np.ndarray, delta: float) -> np.ndarray:
    return estimate_visib_mask(d_test, d_gt, delta)


def estimate_visib_mask_est(d_test: np.ndarray, d_est: np.ndarray, visib_gt: np.ndarray, delta: float) -> np.ndarray:
    return np.logical_or(estimate_visib_mask(d_test, d_est, delta), np.logical_and(visib_gt, d_est > 0))


def nonzero_box(depth: np.ndarray) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1) of depth > 0, or None."""
    import cv2

    m = depth > 0
    x, y, w, h = cv2.boundingRect(m.view(np.uint8))  # one C pass; numpy any() twice is ~5x slower
    if w == 0 or h == 0:
        return None
    return int(y), int(y + h), int(x), int(x + w)


def vsd_from_depths(depth_test: np.ndarray, depth_est: np.ndarray, depth_gt: np.ndarray, K: np.ndarray, delta: float,
                    taus: Sequence[float], diameter: float, normalized_by_diameter: bool = True,
                    cost_type: str = "step", box_est: tuple | None = None, box_gt: tuple | None = None) -> np.ndarray:
    """VSD [len(taus)] from rendered depths (pose_error.vsd after rendering).

    Only pixels where a rendered depth is > 0 can be in either visibility mask, so everything is computed on the
    bounding box of the two renders (pass precomputed boxes to skip the scan)."""
    taus = np.asarray(taus, np.float64)
    if not (depth_test.shape == depth_est.shape == depth_gt.shape):
        raise ValueError(f"VSD: depth shapes differ: test {depth_test.shape}, est {depth_est.shape}, "
                         f"gt {depth_gt.shape}")
    if cost_type not in ("step", "tlinear"):
        raise ValueError(f"Unknown pixel matching cost {cost_type!r}")
    be = nonzero_box(depth_est) if box_est is None else box_est
    bg = nonzero_box(depth_gt) if box_gt is None else box_gt
    boxes = [b for b in (be, bg) if b]
    if not boxes:
        return np.ones(len(taus))
    y0, y1 = min(b[0] for b in boxes), max(b[1] for b in boxes)
    x0, x1 = min(b[2] for b in boxes), max(b[3] for b in boxes)
    dt = depth_test[y0:y1, x0:x1]
    de = depth_est[y0:y1, x0:x1]
    dg = depth_gt[y0:y1, x0:x1]
    dist_test, dist_gt = depth_to_dist(dt, K, x0, y0), depth_to_dist(dg, K, x0, y0)
    dist_est = depth_to_dist(de, K, x0, y0)
    visib_gt = estimate_visib_mask_gt(dist_test, dist_gt, delta)
    visib_est = estimate_visib_mask_est(dist_test, dist_est, visib_gt, delta)
    inter = np.logical_and(visib_gt, visib_est)
    union_count = int(np.logical_or(visib_gt, visib_est).sum())
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(inter.sum())
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        dists /= diameter
    if cost_type == "step":
        dists.sort()
        n_costly = dists.size - np.searchsorted(dists, taus, side="left")  # #(dists >= tau)
        return (n_costly + comp_count) / float(union_count)
    costs = np.minimum(dists[None, :] / taus[:, None], 1.0)
    return (costs.sum(axis=1) + comp_count) / float(union_count)


def vsd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, depth_test: np.ndarray, K: np.ndarray,
        delta: float, taus: Sequence[float], diameter: float, renderer: DepthRenderer, obj_id: int,
        normalized_by_diameter: bool = True, cost_type: str = "step") -> np.ndarray:
    """pose_error.vsd with a depth-renderer callable. Does not apply the sphere-overlap shortcut of
    eval_calc_errors.py (the evaluation does)."""
    h, w = depth_test.shape
    K = np.asarray(K, np.float64)
    d_est = np.asarray(renderer(int(obj_id), K, np.asarray(R_e, np.float64), np.asarray(t_e, np.float64).reshape(3),
                                w, h), np.float32)
    d_gt = np.asarray(renderer(int(obj_id), K, np.asarray(R_g, np.float64), np.asarray(t_g, np.float64).reshape(3),
                               w, h), np.float32)
    return vsd_from_depths(depth_test, d_est, d_gt, K, delta, taus, diameter, normalized_by_diameter, cost_type)
