"""Batched RANSAC PnP in torch: every (instance, kept template) problem x every hypothesis in one set of tensor ops.

Why: OpenCV's ``solvePnPRansac`` runs one problem at a time on the CPU (20-50 ms per instance for 7 templates x 800
iterations); here all problems of an image chunk are padded into one batch and solved on the estimator's device.

Algorithm (same contract as :func:`.pnp.solve_pnp_ransac`, one :class:`.pnp.PnPResult` per problem):

1. Screening (CPU, numpy, batched): shape mismatch raises ValueError; fewer than ``max(4, min_correspondences)``
   correspondences, non-finite values, a singular K or 3D points that are (nearly) collinear / coincident fail with
   a reason. The rest is packed into one padded float64 array and sent to the device in one copy.
2. Minimal samples: up to ``iterations`` samples of distinct correspondences per problem, drawn on the device
   (sequential "shift past the earlier draws" sampling, so no rejection loop and no [B, H, N] random keys), in
   rounds (``round_size``); after each round the problems that meet OpenCV's adaptive stop (``confidence``: drawn >=
   log(1 - confidence) / log(1 - w^s), w = best inlier ratio so far, s = sample size) drop out, as solvePnPRansac
   stops early.
3. Hypotheses, ``minimal="p3p"`` (default): 4 points, P3P (Lambda Twist, :mod:`.pnp_minimal`) on three of them and the
   fourth picks one of the up to four solutions: planar point sets are fine, all-inlier samples come with
   probability w^4 (OpenCV's EPnP-5 kernel: w^5). ``minimal="dlt6"``: the earlier kernel, 6-point DLT in normalised
   coordinates without LAPACK (``dlt6_poses_fast``) + ``sample_gn`` LM steps on the sample; degenerate for planar
   sets (kept for comparison).
4. Scoring: inlier count and MSAC cost (sum of min(e^2, thr^2)) at ``reprojection_error`` px for every hypothesis in
   one batched projection, float32, chunked over hypotheses to bound memory. Hypotheses are ranked by MSAC cost
   (the inlier count alone let the mirror pose of a face-on plane win by one stray outlier); the adaptive stop uses
   the best inlier count, as OpenCV.
5. Refinement (``refine``): the ``local_opt`` (8) best hypotheses of each problem are each refined by
   Levenberg-Marquardt on se(3) (Cayley-map rotation increments), float64, batched over all problems x candidates,
   on their inliers (``lo_iterations`` = 4 then 2 iterations, inliers recomputed between: two rounds, as the OpenCV
   path's SQPnP + LM refit), and the candidate with the lowest MSAC cost after refinement wins (LO-RANSAC). The
   reported inliers are those of the returned pose, as in the OpenCV path.
6. Final checks per problem: >= ``max(5, min_inliers)`` inliers (4 for a 4-point problem: OpenCV accepts a model
   only with at least as many inliers as its kernel's sample, 5 points, or 4 when n = 4), finite pose, t_z > 0 and
   the inliers in front of the camera, inlier 3D points not collinear.

Host syncs (CUDA): one per adaptive-stop round after the first (which problems are still active) and one
device -> host copy of all results; none per problem or hypothesis. K is inverted by its adjugate and the 6x6 LM
systems by ``solve_ex`` (neither checks errors on the host); inputs go up in one pinned, non-blocking copy. On a GPU
the cost is the ~1300 small kernel launches of a call (one round), not the arithmetic, so "auto" runs all
hypotheses in one round there (``_round_sizes``), and that round replays as a CUDA graph captured once per padded
shape (problems padded to a multiple of 8, points to a multiple of 64; ``cuda_graph``). The graph still replays
~2,100 small kernels, so on CUDA the two big parts (steps 2-4 and step 5) run by default as one Triton kernel each
(:mod:`._triton_pnp`, ``kernels``), the torch ops here being their twin (tests compare them). Timings:
BENCHMARKS.md, PnP.

Validation (tests/estimator/test_pnp_batched.py, CPU): on non-planar and planar synthetic problems with 40-70 %
outliers the P3P solver recovers the pose as well as OpenCV SQPnP (rotation within 0.5 deg of each other at 1 px
noise, inlier sets within 2 %), and at low inlier ratios more often.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import logging
import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from opformer_mf.cuda_graphs import end_failed_capture, first_capture_error, one_line

from .pnp import PnPConfig, PnPResult, _fail, solve_pnp_ransac
from .pnp_minimal import _adj3, _det3, p3p4_poses

_log = logging.getLogger(__name__)

__all__ = ["SAMPLE_SIZE", "P3P_SAMPLE_SIZE", "resolve_backend", "solve_pnp_ransac_batched", "draw_distinct_samples",
           "dlt6_poses", "dlt6_poses_fast", "score_hypotheses", "refine_lm", "reprojection_errors",
           "refine_on_inliers_batched"]  # fmt: skip

SAMPLE_SIZE = 6  # DLT minimal set
P3P_SAMPLE_SIZE = 4  # P3P on three points + one to choose among its solutions
_COLLINEAR_TOL = 1e-6  # second / first singular value of the centred 3D points below this = a line (or a point)
_SCORE_CHUNK = 1 << 23  # hypotheses x points per scoring chunk (x 3 floats ~ 100 MB)


def resolve_backend(backend: str, device: torch.device | str | None) -> str:
    """"opencv" | "torch" from a PnPConfig.backend ("auto": torch on CUDA, OpenCV on the CPU)."""
    if backend not in ("auto", "opencv", "torch"):
        raise ValueError(f"PnPConfig.backend must be 'auto', 'opencv' or 'torch', got {backend!r}")
    if backend != "auto":
        return backend
    dev = torch.device(device) if device is not None else torch.device("cpu")
    return "torch" if dev.type == "cuda" else "opencv"


# --------------------------------------------------------------------------------------------------------------------
# pieces (public for tests)
# --------------------------------------------------------------------------------------------------------------------
def draw_distinct_samples(n: Tensor, hypotheses: int, size: int, generator: torch.Generator | None = None,
                          uniforms: Tensor | None = None) -> Tensor:
    """[B, H, size] int64 indices, each row ``size`` distinct values in [0, n_b) (needs n_b >= size).

    uniforms: [size, H] float64 in [0, 1) to use instead of drawing from ``generator`` (the same numbers, in the same
    order, as ``torch.rand(1, H, generator=generator)`` drawn ``size`` times: see :func:`sample_uniforms`).

    The k-th draw is uniform in [0, n - k) and then shifted past every earlier draw it reaches (in ascending order),
    which maps it uniformly onto the not-yet-drawn indices. The uniforms are shared by all problems (scaled by each
    n_b), so a problem's samples depend only on the seed and its n: the same problem gives the same answer whatever
    else is in the batch (as OpenCV, reseeded per problem, does).
    """
    B = n.shape[0]
    dev = n.device
    nn = n.to(torch.float64)[:, None]  # [B, 1]
    out: list[Tensor] = []
    if uniforms is None:
        uniforms = sample_uniforms(hypotheses, size, dev, generator)
    for k in range(size):
        u = uniforms[k : k + 1].expand(B, hypotheses)
        r = torch.minimum((u * (nn - k)).long(), (n[:, None] - k - 1).clamp(min=0))
        if out:
            prev = torch.sort(torch.stack(out, -1), dim=-1).values
            for j in range(k):
                r = r + (r >= prev[..., j]).long()
        out.append(r)
    return torch.stack(out, -1)


def sample_uniforms(hypotheses: int, size: int, device: torch.device | str,
                    generator: torch.Generator | None = None) -> Tensor:  # [size, hypotheses] float64
    """The uniforms of one round of minimal samples, one row per sample slot."""
    return torch.cat([torch.rand(1, hypotheses, generator=generator, device=device, dtype=torch.float64)
                      for _ in range(size)])  # fmt: skip


def dlt6_poses(X: Tensor, m: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Poses from 6-point samples by DLT + orthonormalisation.

    X [..., 6, 3] object points, m [..., 6, 2] normalised camera coordinates (K^-1 [u, v, 1], first two), float64.
    Returns (R [..., 3, 3], t [..., 3], ok [...] bool); not-ok hypotheses hold finite garbage.
    """
    dt = X.dtype
    Xc = X.mean(-2, keepdim=True)
    sx = ((X - Xc).norm(dim=-1).mean(-1, keepdim=True) / math.sqrt(3)).clamp_min(1e-12)  # [..., 1]
    Xn = (X - Xc) / sx[..., None]
    mc = m.mean(-2, keepdim=True)
    sm = ((m - mc).norm(dim=-1).mean(-1, keepdim=True) / math.sqrt(2)).clamp_min(1e-12)
    mn = (m - mc) / sm[..., None]
    Xh = torch.cat([Xn, torch.ones_like(Xn[..., :1])], -1)  # [..., 6, 4]
    zero = torch.zeros_like(Xh)
    A = torch.cat([torch.cat([Xh, zero, -mn[..., 0:1] * Xh], -1),
                   torch.cat([zero, Xh, -mn[..., 1:2] * Xh], -1)], -2)  # [..., 12, 12]  # fmt: skip
    AtA = A.transpose(-1, -2) @ A
    finite = torch.isfinite(AtA).flatten(-2).all(-1)
    eye12 = torch.eye(12, dtype=dt, device=X.device)
    AtA = torch.where(finite[..., None, None], AtA, eye12)
    _, vec = torch.linalg.eigh(AtA)
    Pn = vec[..., 0].reshape(*vec.shape[:-2], 3, 4)
    # Undo the normalisations: m_h ~ T2^-1 Pn T3 X_h.
    T2i = torch.zeros(*sm.shape[:-1], 3, 3, dtype=dt, device=X.device)
    T2i[..., 0, 0] = sm[..., 0]
    T2i[..., 1, 1] = sm[..., 0]
    T2i[..., :2, 2] = mc[..., 0, :]
    T2i[..., 2, 2] = 1.0
    T3 = torch.zeros(*sx.shape[:-1], 4, 4, dtype=dt, device=X.device)
    T3[..., :3, :3] = torch.eye(3, dtype=dt, device=X.device) / sx[..., None]
    T3[..., :3, 3] = -Xc[..., 0, :] / sx
    T3[..., 3, 3] = 1.0
    P = T2i @ Pn @ T3
    M = P[..., :3]
    det = torch.linalg.det(M)
    M = M * torch.where(det < 0, -1.0, 1.0).to(dt)[..., None, None]
    U, S, Vh = torch.linalg.svd(M)
    d = torch.linalg.det(U @ Vh)
    D = torch.ones_like(S)
    D[..., 2] = d
    R = U @ (D[..., None] * Vh)
    # t for this R: each ray r = [m, 1] must be parallel to R X + t: sum (|r|^2 I - r r^T) (R X + t) = 0.
    r = torch.cat([m, torch.ones_like(m[..., :1])], -1)  # [..., 6, 3]
    Q = (r * r).sum(-1)[..., None, None] * torch.eye(3, dtype=dt, device=X.device) - r[..., :, None] * r[..., None, :]
    RX = X @ R.transpose(-1, -2)
    At = Q.sum(-3)
    bt = -(Q @ RX[..., None]).squeeze(-1).sum(-2)
    t, info = torch.linalg.solve_ex(At, bt)
    ok = (finite & (info == 0) & (S[..., 2] > 1e-9 * S[..., 0]) & torch.isfinite(t).all(-1)
          & torch.isfinite(R).flatten(-2).all(-1))  # fmt: skip
    R = torch.where(ok[..., None, None], R, torch.eye(3, dtype=dt, device=X.device))
    t = torch.where(ok[..., None], t, torch.zeros_like(t))
    return R, t, ok


def _adj4(M: Tensor) -> tuple[Tensor, Tensor]:
    """(adjugate [..., 4, 4], det [...]) of [..., 4, 4] by cofactors."""
    idx = [[k for k in range(4) if k != i] for i in range(4)]
    cof = torch.stack([torch.stack([(-1) ** (i + j) * _det3(M[..., idx[i], :][..., idx[j]]) for j in range(4)], -1)
                       for i in range(4)], -2)  # [..., 4, 4] cofactor matrix  # fmt: skip
    det = (M[..., 0, :] * cof[..., 0, :]).sum(-1)
    return cof.transpose(-1, -2), det


def _polar_rotation(M: Tensor, iterations: int = 8) -> Tensor:
    """Nearest rotation to [..., 3, 3] M with det(M) > 0: scaled Newton iteration R <- (g R + R^-T / g) / 2."""
    R = M / M.flatten(-2).norm(dim=-1).clamp_min(1e-300)[..., None, None]
    for _ in range(iterations):
        d = _det3(R)
        d = torch.where(d.abs() > 1e-300, d, torch.full_like(d, 1e-300))
        Rit = _adj3(R).transpose(-1, -2) / d[..., None, None]  # R^-T
        g = (Rit.flatten(-2).norm(dim=-1) / R.flatten(-2).norm(dim=-1).clamp_min(1e-300)).sqrt()[..., None, None]
        R = 0.5 * (g * R + Rit / g)
    return R


def dlt6_poses_fast(X: Tensor, m: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Same contract as :func:`dlt6_poses`, without LAPACK (elementwise batched ops only; what the RANSAC uses).

    The 12 DLT unknowns are reduced to the third row p3: points 1-4 give rows 1-2 as p_r = X4^-1 diag(x_r) X4 p3, and
    points 5-6 give four linear constraints C p3 = 0 (exact for noise-free data). p3 is C's smallest right singular
    vector, by inverse power iteration on adj(C) adj(C)^T (adjugates by cofactors); the rotation is the polar factor
    (scaled Newton) and t is re-solved for it. Samples whose first four points are (nearly) coplanar are not ok.
    """
    dt = X.dtype
    Xc = X.mean(-2, keepdim=True)
    sx = ((X - Xc).norm(dim=-1).mean(-1, keepdim=True) / math.sqrt(3)).clamp_min(1e-12)
    Xn = (X - Xc) / sx[..., None]
    mc = m.mean(-2, keepdim=True)
    sm = ((m - mc).norm(dim=-1).mean(-1, keepdim=True) / math.sqrt(2)).clamp_min(1e-12)
    mn = (m - mc) / sm[..., None]
    Xh = torch.cat([Xn, torch.ones_like(Xn[..., :1])], -1)  # [..., 6, 4]
    X4, X2 = Xh[..., :4, :], Xh[..., 4:, :]
    adjX4, detX4 = _adj4(X4)
    a = X2 @ adjX4  # [..., 2, 4] = det * X2 X4^-1
    rows = []
    for r in range(2):
        c = mn[..., :4, r]  # [..., 4]
        rows.append((a * c[..., None, :]) @ X4 - detX4[..., None, None] * mn[..., 4:, r, None] * X2)  # [..., 2, 4]
    C = torch.cat(rows, -2)  # [..., 4, 4]
    C = C / C.flatten(-2).norm(dim=-1).clamp_min(1e-300)[..., None, None]
    adjC, _ = _adj4(C)
    adjC = adjC / adjC.flatten(-2).norm(dim=-1).clamp_min(1e-300)[..., None, None]
    col = adjC.norm(dim=-2).argmax(-1)  # the best-conditioned column ~ the null vector
    v = torch.gather(adjC, -1, col[..., None, None].expand(*adjC.shape[:-1], 1))[..., 0]
    for _ in range(2):  # v <- (C^T C)^-1 v, up to scale
        v = (adjC @ (adjC.transpose(-1, -2) @ v[..., None]))[..., 0]
        v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    Xv = (X4 @ v[..., None])[..., 0]  # [..., 4]
    p1 = (adjX4 @ (mn[..., :4, 0] * Xv)[..., None])[..., 0]
    p2 = (adjX4 @ (mn[..., :4, 1] * Xv)[..., None])[..., 0]
    Pn = torch.stack([p1, p2, detX4[..., None] * v], -2)  # [..., 3, 4], scaled by det(X4)
    T2i = torch.zeros(*sm.shape[:-1], 3, 3, dtype=dt, device=X.device)
    T2i[..., 0, 0] = sm[..., 0]
    T2i[..., 1, 1] = sm[..., 0]
    T2i[..., :2, 2] = mc[..., 0, :]
    T2i[..., 2, 2] = 1.0
    # P = T2^-1 Pn T3 with T3 = [I / sx, -Xc / sx; 0, 1], written out
    Pm = T2i @ Pn
    M = Pm[..., :3] / sx[..., None]
    M = M * torch.where(_det3(M) < 0, -1.0, 1.0).to(dt)[..., None, None]
    R = _polar_rotation(M)
    r = torch.cat([m, torch.ones_like(m[..., :1])], -1)  # [..., 6, 3]
    Q = (r * r).sum(-1)[..., None, None] * torch.eye(3, dtype=dt, device=X.device) - r[..., :, None] * r[..., None, :]
    RX = X @ R.transpose(-1, -2)
    At = Q.sum(-3)
    bt = -(Q @ RX[..., None]).squeeze(-1).sum(-2)
    dA = _det3(At)
    t = (_adj3(At) @ bt[..., None])[..., 0] / torch.where(dA.abs() > 1e-300, dA, torch.ones_like(dA))[..., None]
    Rok = (R.transpose(-1, -2) @ R - torch.eye(3, dtype=dt, device=X.device)).flatten(-2).abs().amax(-1) < 1e-6
    ok = ((detX4.abs() > 1e-6) & Rok & (dA.abs() > 1e-12) & torch.isfinite(t).all(-1)
          & torch.isfinite(R).flatten(-2).all(-1))  # fmt: skip
    R = torch.where(ok[..., None, None], R, torch.eye(3, dtype=dt, device=X.device))
    t = torch.where(ok[..., None], t, torch.zeros_like(t))
    return R, t, ok


def score_hypotheses(R: Tensor, t: Tensor, X: Tensor, uv: Tensor, valid: Tensor, K: Tensor, threshold: float,
                     dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    """Inlier count and MSAC cost per hypothesis: R [B, H, 3, 3], t [B, H, 3], X [B, N, 3], uv [B, N, 2],
    valid [B, N], K [B, 3, 3].

    Returns (counts [B, H] int64, cost [B, H] float: sum over the valid points of min(e^2, thr^2), e in px).
    Inlier test division-free: |(P X)_uv - uv z|^2 < thr^2 z^2 with z > 0. Why MSAC for ranking: with a 14 px
    threshold a wrong pose can catch one outlier more than the right one (the mirror pose of a planar object seen
    nearly face-on, a few px worse on every inlier); the truncated squared error ranks it below the right pose.
    """
    B, H = R.shape[:2]
    N = X.shape[1]
    P = (K[:, None].to(torch.float64) @ torch.cat([R, t[..., None]], -1)).to(dtype)  # [B, H, 3, 4]
    Xd, uvd = X.to(dtype), uv.to(dtype)
    thr2 = float(threshold) ** 2
    step = max(1, _SCORE_CHUNK // max(1, B * N))
    counts, costs = [], []
    Xt = Xd.transpose(1, 2)  # [B, 3, N]
    for h0 in range(0, H, step):
        Pc = P[:, h0 : h0 + step]  # [B, h, 3, 4]
        h = Pc.shape[1]
        # one bmm per chunk, laid out [B, h, 3, N] so the three rows are contiguous planes (no permute copy)
        p = torch.baddbmm(Pc[..., 3].reshape(B, h * 3, 1), Pc[..., :3].reshape(B, h * 3, 3), Xt).view(B, h, 3, N)
        z = p[:, :, 2]
        du = p[:, :, 0] - uvd[:, None, :, 0] * z
        dv = p[:, :, 1] - uvd[:, None, :, 1] * z
        e2z = du * du + dv * dv  # e^2 z^2
        z2 = z * z
        inl = (e2z < thr2 * z2) & (z > 0) & valid[:, None]
        counts.append(inl.sum(-1))
        costs.append(torch.where(inl, e2z / torch.where(inl, z2, 1.0), thr2).mul_(valid[:, None]).sum(-1))
    return torch.cat(counts, 1), torch.cat(costs, 1)


def _project(R: Tensor, t: Tensor, X: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(p [B, N, 3] camera points, xy [B, N, 2] normalised image points, 1/z [B, N] (0 behind), z > 0 [B, N])."""
    p = torch.baddbmm(t[:, None, :], X, R.transpose(-1, -2))
    z = p[..., 2]
    front = z > 1e-9
    iz = torch.where(front, z, 1.0).reciprocal() * front
    return p, p[..., :2] * iz[..., None], iz, front


def _residuals(R: Tensor, t: Tensor, X: Tensor, uv: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(r [B, N, 2] px, p [B, N, 3] camera points, z>0 [B, N]); float64."""
    p, xy, _, front = _project(R, t, X)
    # pixel = [[fx, s], [0, fy]] xy + (cx, cy): one small bmm
    return torch.baddbmm(K[:, None, :2, 2] - uv, xy, K[:, :2, :2].transpose(-1, -2)), p, front


def reprojection_errors(R: Tensor, t: Tensor, X: Tensor, uv: Tensor, K: Tensor) -> Tensor:
    """[B, N] px (inf behind the camera)."""
    r, _, front = _residuals(R, t, X, uv, K)
    return torch.where(front, r.norm(dim=-1), math.inf)


def _cayley(w: Tensor) -> Tensor:
    """Rotation [B, 3, 3] of the Cayley map of [B, 3] w: ((1 - c.c) I + 2 c c^T + 2 [c]x) / (1 + c.c), c = w / 2.

    A retraction with the same first order as exp([w]x) (what LM needs), without trigonometry or a small-angle branch.
    """
    c = 0.5 * w
    cc = (c * c).sum(-1)[:, None, None]
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    # column j of [c]x is c x e_j
    S = torch.linalg.cross(c[:, None, :].expand(-1, 3, 3), eye.expand(len(c), 3, 3)).transpose(-1, -2)
    return ((1.0 - cc) * eye + 2.0 * (c[:, :, None] * c[:, None, :] + S)) / (1.0 + cc)


def _solve_spd(A: Tensor, b: Tensor, tensor_ops: bool | None = None) -> tuple[Tensor, Tensor]:
    """x [B, n] with A x = b for symmetric positive definite A [B, n, n], b [B, n]; ok [B] False where the solve
    failed (singular for LAPACK's LU, not positive definite for the Cholesky).

    LAPACK's batched solve (``solve_ex``, no error check on the host) eagerly; while a CUDA graph is being captured, a
    Cholesky factorisation written in tensor ops instead (n = 6 here: ~90 tiny kernels that the graph replays at no
    launch cost), since the LAPACK backends are not all capturable. ``tensor_ops`` forces one or the other.
    """
    if tensor_ops is None:
        tensor_ops = A.is_cuda and torch.cuda.is_current_stream_capturing()
    if not tensor_ops:
        x, info = torch.linalg.solve_ex(A, b[..., None])
        return x[..., 0], info == 0
    n = A.shape[-1]
    L = torch.zeros_like(A)
    ok = torch.ones(A.shape[0], dtype=torch.bool, device=A.device)
    for j in range(n):
        s = A[:, j:, j] - (L[:, j:, :j] @ L[:, j, :j, None])[..., 0]  # [B, n - j]
        ok = ok & (s[:, 0] > 0)
        d = torch.sqrt(torch.where(s[:, 0] > 0, s[:, 0], torch.ones_like(s[:, 0])))
        L[:, j, j] = d
        L[:, j + 1 :, j] = s[:, 1:] / d[:, None]
    y = b.new_zeros(b.shape)
    for i in range(n):  # L y = b
        y[:, i] = (b[:, i] - (L[:, i, :i] * y[:, :i]).sum(-1)) / L[:, i, i]
    x = b.new_zeros(b.shape)
    for i in reversed(range(n)):  # L^T x = y
        x[:, i] = (y[:, i] - (L[:, i + 1 :, i] * x[:, i + 1 :]).sum(-1)) / L[:, i, i]
    return x, ok


def refine_lm(R: Tensor, t: Tensor, X: Tensor, uv: Tensor, w: Tensor, K: Tensor, iterations: int = 10
              ) -> tuple[Tensor, Tensor]:
    """Levenberg-Marquardt on se(3) of the squared reprojection error over the points with w [B, N] True, float64.

    R [B, 3, 3], t [B, 3], X [B, N, 3], uv [B, N, 2], K [B, 3, 3]. A step is kept only where it lowers the cost.
    Written for a small, fixed number of tensor ops per iteration (~70, no host sync): on a GPU this loop is
    launch-bound, not arithmetic-bound. Rotation increments go through the Cayley map (left-multiplied), the
    Jacobian of the pixel residual r w.r.t. the rotation increment is q x (dr/dp) with q = R X.
    """
    dt = torch.float64
    R, t, X, uv, K = R.to(dt), t.to(dt), X.to(dt), uv.to(dt), K.to(dt)
    B, N = X.shape[:2]
    wf = w.to(dt)
    not_w = ~w
    A = K[:, :2, :2]  # [[fx, s], [0, fy]]
    At = A.transpose(-1, -2)
    off = K[:, None, :2, 2] - uv  # [B, N, 2]: residual = A xy + c - uv
    eye6 = torch.eye(6, dtype=dt, device=R.device)
    lam = torch.full((B, 1, 1), 1e-3, dtype=dt, device=R.device)

    def evaluate(R_: Tensor, t_: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        p, xy, iz, front = _project(R_, t_, X)
        r = torch.baddbmm(off, xy, At)
        c = (r * r).sum(-1) * wf
        # A point pushed behind the camera costs a lot (keeps LM from jumping through z = 0).
        return p, xy, iz, r, torch.where(front | not_w, c, 1e12).sum(-1)

    p, xy, iz, r, cost = evaluate(R, t)
    for _ in range(iterations):
        # d r / d p = (1/z) [A | -A xy]; d r / d omega = q x (d r / d p) row-wise; d r / d t = d r / d p
        G = torch.cat([A[:, None].expand(B, N, 2, 2), -(xy @ At)[..., None]], -1) * iz[..., None, None]
        q = (p - t[:, None])[:, :, None, :].expand(B, N, 2, 3)
        J = torch.cat([torch.linalg.cross(q, G), G], -1) * (wf * (iz > 0))[..., None, None]  # [B, N, 2, 6]
        J2 = J.reshape(B, 2 * N, 6)
        Jt = J2.transpose(1, 2)
        Hm = Jt @ J2
        g = Jt @ r.reshape(B, 2 * N, 1)
        delta, good = _solve_spd(Hm * (1.0 + lam * eye6) + 1e-12 * eye6, -g[..., 0])
        good &= torch.isfinite(delta).all(-1)
        delta = torch.where(good[:, None], delta, 0.0)
        R_new = _cayley(delta[:, :3]) @ R
        t_new = t + delta[:, 3:]
        p_n, xy_n, iz_n, r_n, cost_n = evaluate(R_new, t_new)
        acc = good & (cost_n < cost)
        a3 = acc[:, None, None]
        R = torch.where(a3, R_new, R)
        t = torch.where(acc[:, None], t_new, t)
        p, r = torch.where(a3, p_n, p), torch.where(a3, r_n, r)
        xy, iz = torch.where(a3, xy_n, xy), torch.where(acc[:, None], iz_n, iz)
        cost = torch.where(acc, cost_n, cost)
        lam = torch.where(a3, (lam * 0.1).clamp_min(1e-9), (lam * 10.0).clamp_max(1e9))
    return R, t


# --------------------------------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------------------------------
# minimal solver -> (sample size, solver(X [..., s, 3], m [..., s, 2]) -> (R, t, ok), default sample_gn)
_MINIMAL = {"p3p": (P3P_SAMPLE_SIZE, p3p4_poses, 0), "dlt6": (SAMPLE_SIZE, dlt6_poses_fast, 3)}


def _collinear_batch(X: np.ndarray, w: np.ndarray) -> np.ndarray:
    """[B] bool: the points X [B, N, 3] with w [B, N] True lie on one line (or one point); one batched eigvalsh."""
    wf = w.astype(np.float64)[..., None]
    n = np.maximum(wf.sum(1), 1.0)  # [B, 1]
    c = (X - (X * wf).sum(1, keepdims=True) / n[:, None]) * wf
    ev = np.linalg.eigvalsh(np.matmul(c.transpose(0, 2, 1), c))  # ascending = squared singular values of c
    s0, s1 = np.sqrt(np.maximum(ev[:, 2], 0.0)), np.sqrt(np.maximum(ev[:, 1], 0.0))
    return (s0 <= 1e-12) | (s1 <= _COLLINEAR_TOL * s0)


def _round_sizes(total: int, round_size: int | str | Sequence[int] | None, device: torch.device) -> list[int]:
    """Hypotheses per adaptive-stop round: ``None`` = one round of ``total``; an int = rounds of that size; a sequence
    = those rounds (the last one repeated until ``total``); "auto": on CUDA one round (a round costs a fixed ~600
    kernel launches plus a host sync whatever its size, and 800 hypotheses x a few hundred points are nothing to a
    data-centre GPU, so stopping early saves less than a second round costs), on the CPU rounds of 100 (cost ~
    hypotheses)."""
    if round_size is None:
        return [total]
    if isinstance(round_size, str):
        if round_size != "auto":
            raise ValueError(f"round_size must be None, 'auto', an int or a sequence of ints, got {round_size!r}")
        if device.type == "cuda":
            return [total]
        round_size = 100
    steps = [max(1, int(r)) for r in ([round_size] if isinstance(round_size, int) else round_size)] or [total]
    out: list[int] = []
    while sum(out) < total:
        out.append(min(steps[min(len(out), len(steps) - 1)], total - sum(out)))
    return out


def _repeat_rows(a: Tensor, k: int) -> Tensor:
    """Each row of a k times in a row ([B, ...] -> [B * k, ...]); expand + reshape (repeat_interleave with an int
    builds a device tensor from a host scalar, a sync under torch.cuda.set_sync_debug_mode)."""
    return a[:, None].expand(a.shape[0], k, *a.shape[1:]).reshape(a.shape[0] * k, *a.shape[1:])


def _upload(arrays: Sequence[np.ndarray], device: torch.device) -> list[Tensor]:
    """float64 numpy arrays -> device tensors through ONE copy (pinned + non_blocking on CUDA: no host sync)."""
    flat = np.concatenate([np.ascontiguousarray(a, dtype=np.float64).reshape(-1) for a in arrays])
    buf = torch.from_numpy(flat)
    if device.type == "cuda":
        buf = buf.pin_memory().to(device, non_blocking=True)
    else:
        buf = buf.to(device)
    out, o = [], 0
    for a in arrays:
        out.append(buf[o : o + a.size].view(a.shape))
        o += a.size
    return out


_TRITON_FAILED: set[str] = set()  # devices where the Triton kernels failed once ("auto" then picks torch there)


def _resolve_kernels(kernels: str, dev: torch.device, minimal: str, gn: int) -> str:
    """"torch" | "triton" from solve_pnp_ransac_batched's ``kernels``."""
    if kernels not in ("auto", "torch", "triton"):
        raise ValueError(f"kernels must be 'auto', 'torch' or 'triton', got {kernels!r}")
    fits = minimal == "p3p" and gn == 0  # what the Triton kernels implement
    if kernels == "triton" and not fits:
        raise ValueError("the Triton PnP kernels implement minimal='p3p' with sample_gn=0 only")
    if kernels != "auto":
        return kernels
    ok = dev.type == "cuda" and fits and str(dev) not in _TRITON_FAILED and _triton_installed()
    return "triton" if ok else "torch"


@functools.lru_cache(maxsize=1)
def _triton_installed() -> bool:
    return importlib.util.find_spec("triton") is not None


def _bucket(n: int, step: int) -> int:
    return max(step, -(-n // step) * step)


@dataclass(frozen=True)
class _DeviceOptions:
    """Everything of a call that shapes the device computation besides its tensors (a CUDA graph's cache key)."""

    size: int  # minimal sample size
    solver: str  # key of _MINIMAL
    gn: int  # LM iterations on each sample
    thr: float  # inlier threshold, px
    min_inl: int
    refine: bool
    k_lo: int  # hypotheses per problem kept for local optimisation
    lo_iterations: tuple[int, ...]
    confidence: float
    kernels: str = "torch"  # "torch" | "triton" (:mod:`._triton_pnp`: P3P + scoring and the LO refits, one kernel each)


def _local_optimisation(Xt: Tensor, xt: Tensor, vt: Tensor, Kt: Tensor, R: Tensor, t: Tensor, cand: Tensor,
                        o: _DeviceOptions) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """LO-RANSAC of C = B * k_lo candidates (problem-major): each refined by LM on its inliers (``lo_iterations``
    rounds, inliers recomputed between) and scored by MSAC. Xt [B, N, 3], xt [B, N, 2], vt [B, N], Kt [B, 3, 3];
    R [C, 3, 3], t [C, 3], cand [C] (the slot holds a hypothesis). Returns (R, t, inliers [C, N], msac [C], inf where
    the candidate is empty or has fewer than ``min_inl`` inliers). The twin of :func:`._triton_pnp.local_optimisation`.
    """
    thr, min_inl = o.thr, o.min_inl
    rep = lambda a: _repeat_rows(a, o.k_lo)  # noqa: E731
    Xc, xc, vc, Kc = rep(Xt), rep(xt), rep(vt), rep(Kt)
    err = reprojection_errors(R, t, Xc, xc, Kc)
    inl = (err < thr) & vc & cand[:, None]
    if o.refine:
        for iters in o.lo_iterations:
            enough = inl.sum(1) >= min_inl
            R2, t2 = refine_lm(R, t, Xc, xc, inl & enough[:, None], Kc, iterations=int(iters))
            keep = enough & torch.isfinite(R2).flatten(1).all(1) & torch.isfinite(t2).all(1) & (t2[:, 2] > 0)
            R = torch.where(keep[:, None, None], R2, R)
            t = torch.where(keep[:, None], t2, t)
            err = reprojection_errors(R, t, Xc, xc, Kc)
            new = (err < thr) & vc
            inl = torch.where((new.sum(1) >= min_inl)[:, None], new, inl)
    # the best candidate has the lowest MSAC cost among those with enough inliers (score_hypotheses says why)
    msac = torch.where(vc, err.clamp(max=thr).square(), 0.0).sum(1)
    return R, t, inl, torch.where(cand & (inl.sum(1) >= min_inl), msac, math.inf)


def _solve_device(pts_t: Tensor, Kt: Tensor, rounds: Sequence[int], o: _DeviceOptions,
                  generator: torch.Generator | None = None, uniforms: Tensor | None = None) -> Tensor:
    """RANSAC + LO on the device: pts_t [B, N, 6] float64 (X, uv, valid; valid points first), Kt [B, 3, 3] ->
    [B, 15 + N] float64 (R (9), t (3), best hypothesis inlier count, mean inlier error, fraction of inliers in front,
    inlier flags (N)). Host syncs: one per round after the first; none with one round (so it can be graph-captured,
    given that round's ``uniforms`` [size, H]).
    """
    dev = pts_t.device
    f64 = torch.float64
    solver = _MINIMAL[o.solver][1]
    if o.kernels == "triton":
        from . import _triton_pnp as _tp
    size, thr, k_lo, min_inl = o.size, o.thr, o.k_lo, o.min_inl
    B = pts_t.shape[0]
    Xt, xt, vt = pts_t[..., :3], pts_t[..., 3:5], pts_t[..., 5] > 0
    n = vt.sum(1)  # [B]

    # normalised camera coordinates K^-1 [u, v, 1] (adjugate inverse: no LAPACK error check, so no sync)
    Kinv = _adj3(Kt) / _det3(Kt)[:, None, None]
    xh = torch.cat([xt, torch.ones_like(xt[..., :1])], -1)
    mt = xh @ Kinv.transpose(-1, -2)
    mt = mt[..., :2] / mt[..., 2:3]

    # running top-k hypotheses per problem by MSAC cost (k = local_opt candidates for the LM stage), and the most
    # inliers of any hypothesis so far (for the adaptive stop, as OpenCV's)
    top_s = torch.full((B, k_lo), math.inf, dtype=torch.float32, device=dev)
    best_c = torch.zeros(B, dtype=torch.long, device=dev)
    top_R = torch.eye(3, dtype=f64, device=dev).expand(B, k_lo, 3, 3).clone()
    top_t = torch.zeros(B, k_lo, 3, dtype=f64, device=dev)
    # OpenCV's adaptive stop: a problem is done once drawn >= log(1 - confidence) / log(1 - w^s) for its best inlier
    # ratio w and sample size s; each round runs on the problems not done yet (one host sync per round).
    log_fail = math.log(1.0 - o.confidence) if o.confidence < 1.0 else -math.inf
    active = torch.arange(B, device=dev)
    drawn = 0
    for h in rounds:
        if drawn:
            w = best_c[active].to(f64) / n[active].to(f64)
            p = w.pow(size).clamp(max=1.0)
            need = torch.where(p >= 1.0, torch.zeros_like(p), log_fail / torch.log1p(-p))  # p = 0 -> inf
            active = active[drawn < need]  # the round's one host sync
            if not active.numel():
                break
        u = uniforms if len(rounds) == 1 and uniforms is not None else sample_uniforms(h, size, dev, generator)
        if o.kernels == "triton":
            Rh, th, ok, counts, cost = _tp.hypotheses(pts_t, mt, Kt, n, active, u, thr)
        else:
            idx = draw_distinct_samples(n[active], h, size, uniforms=u)
            ai = active[:, None, None]
            Xs = Xt[ai, idx]  # [A, h, s, 3]
            Rh, th, ok = solver(Xs, mt[ai, idx])  # [A, h, ...]
            if o.gn:
                A_, h_ = Rh.shape[:2]
                R6, t6 = refine_lm(Rh.reshape(-1, 3, 3), th.reshape(-1, 3), Xs.reshape(-1, size, 3),
                                   xt[ai, idx].reshape(-1, size, 2), torch.ones(A_ * h_, size, dtype=torch.bool,
                                   device=dev), _repeat_rows(Kt[active], h_), iterations=o.gn)  # fmt: skip
                Rh, th = R6.reshape(A_, h_, 3, 3), t6.reshape(A_, h_, 3)
            counts, cost = score_hypotheses(Rh, th, Xt[active], xt[active], vt[active], Kt[active], thr)
        best_c[active] = torch.maximum(best_c[active], torch.where(ok, counts, 0).amax(1))
        # merge with the running top-k (earlier entries first, so ties keep the earlier hypothesis)
        s_all = torch.cat([top_s[active], torch.where(ok, cost, math.inf)], 1)
        sel = torch.sort(s_all, dim=1, stable=True).indices[:, :k_lo]  # [A, k]
        R_all = torch.cat([top_R[active], Rh], 1)
        t_all = torch.cat([top_t[active], th], 1)
        top_s[active] = torch.gather(s_all, 1, sel)
        top_R[active] = torch.gather(R_all, 1, sel[..., None, None].expand(-1, -1, 3, 3))
        top_t[active] = torch.gather(t_all, 1, sel[..., None].expand(-1, -1, 3))
        drawn += h
    # Candidates = problems x top-k, flattened; local optimisation: each is refined and re-scored, best wins.
    R, t = top_R.reshape(B * k_lo, 3, 3), top_t.reshape(B * k_lo, 3)
    cand = torch.isfinite(top_s.reshape(B * k_lo))  # slots that hold a hypothesis
    if o.kernels == "triton":
        R, t, inl, msac = _tp.local_optimisation(pts_t, Kt, R, t, cand, k_lo, thr, min_inl,
                                                 o.lo_iterations if o.refine else None)  # fmt: skip
    else:
        R, t, inl, msac = _local_optimisation(Xt, xt, vt, Kt, R, t, cand, o)
    win = msac.reshape(B, k_lo).argmin(1) + torch.arange(B, device=dev) * k_lo
    R, t, inl = R[win], t[win], inl[win]
    err = reprojection_errors(R, t, Xt, xt, Kt)
    # The reported inliers are those of the returned pose (as the OpenCV path); keep the refit's set if too few.
    now = (err < thr) & vt
    inl = torch.where((now.sum(1) >= min_inl)[:, None], now, inl)
    k = inl.sum(1).to(f64)
    e_mean = torch.where(inl, err, torch.zeros_like(err)).sum(1) / k.clamp_min(1)
    front = (torch.isfinite(err) & inl).sum(1).to(f64) / k.clamp_min(1)  # inliers in front of the camera
    return torch.cat([R.reshape(B, 9), t, best_c[:, None].to(f64), e_mean[:, None], front[:, None], inl.to(f64)], 1)


def refine_on_inliers_batched(problems: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], R: np.ndarray,
                              t: np.ndarray, threshold: float, min_inliers: int = 4,
                              iterations: Sequence[int] = (10, 10), device: torch.device | str | None = None,
                              kernels: str = "auto") -> list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]:
    """The batched twin of :func:`.pnp.refine_on_inliers`: each pose polished by LM on the correspondences it explains
    (reprojection < threshold), the inliers recomputed after each round of ``iterations``.

    problems: (points3d [n, 3] mm, points2d [n, 2] px, K [3, 3]) each; R [B, 3, 3], t [B, 3] the poses. Returns per
    problem (R, t, inlier indices, mean inlier error px); a pose with fewer than ``max(4, min_inliers)`` inliers, or
    whose LM fails, comes back unchanged. One upload and one download for all problems: the LO stage of the RANSAC
    (Triton's kernel where :func:`solve_pnp_ransac_batched` would use it) with one candidate per problem.
    """
    B = len(problems)
    if B == 0:
        return []
    dev = torch.device(device) if device is not None else torch.device("cpu")
    kern = _resolve_kernels(kernels, dev, "p3p", 0)
    thr, min_inl = float(threshold), max(4, int(min_inliers))
    N = max(1, max(len(X) for X, _, _ in problems))
    pts = np.zeros((B, N, 6))
    for b, (X, x, _) in enumerate(problems):
        n = len(X)
        pts[b, :n, :3], pts[b, :n, 3:5], pts[b, :n, 5] = np.asarray(X).reshape(n, 3), np.asarray(x).reshape(n, 2), 1.0
    Ks = np.stack([np.asarray(K, np.float64).reshape(3, 3) for _, _, K in problems])
    pts_t, Kt, Rt, tt = _upload([pts, Ks, np.asarray(R, np.float64).reshape(B, 3, 3),
                                 np.asarray(t, np.float64).reshape(B, 3)], dev)  # fmt: skip
    Xt, xt, vt = pts_t[..., :3], pts_t[..., 3:5], pts_t[..., 5] > 0
    cand = torch.ones(B, dtype=torch.bool, device=dev)
    o = _DeviceOptions(size=P3P_SAMPLE_SIZE, solver="p3p", gn=0, thr=thr, min_inl=min_inl, refine=True, k_lo=1,
                       lo_iterations=tuple(int(i) for i in iterations), confidence=1.0, kernels=kern)  # fmt: skip

    def run(o: _DeviceOptions) -> tuple[Tensor, Tensor]:
        if o.kernels == "triton":
            from . import _triton_pnp as _tp

            R2, t2, _, _ = _tp.local_optimisation(pts_t, Kt, Rt, tt, cand, 1, thr, min_inl, o.lo_iterations)
        else:
            R2, t2, _, _ = _local_optimisation(Xt, xt, vt, Kt, Rt, tt, cand, o)
        return R2, t2

    try:
        R2, t2 = run(o)
    except Exception as e:  # noqa: BLE001 - as in solve_pnp_ransac_batched
        if kernels != "auto" or kern != "triton":
            raise
        _log.warning("PnP refit: the Triton kernels failed on %s (%s: %s); using the torch kernels from now on",
                     dev, type(e).__name__, e)  # fmt: skip
        _TRITON_FAILED.add(str(dev))
        R2, t2 = run(dataclasses.replace(o, kernels="torch"))
    err = reprojection_errors(R2, t2, Xt, xt, Kt)
    inl = (err < thr) & vt
    res = torch.cat([R2.reshape(B, 9), t2, torch.where(inl, err, 0.0), inl.to(torch.float64)], 1).cpu().numpy()
    out = []
    for b, (X, _, _) in enumerate(problems):
        n = len(X)
        e, k = res[b, 12 : 12 + n], res[b, 12 + N : 12 + N + n] > 0.5
        mean = float(e[k].mean()) if k.any() else float("nan")
        out.append((res[b, :9].reshape(3, 3).copy(), res[b, 9:12].copy(), np.nonzero(k)[0].astype(np.int64), mean))
    return out


class _Graph:
    """One captured :func:`_solve_device` call: static inputs, the graph, its output."""

    def __init__(self, pts: Tensor, K: Tensor, uniforms: Tensor, hypotheses: int, o: _DeviceOptions) -> None:
        self.pts, self.K, self.uniforms = pts.clone(), K.clone(), uniforms.clone()
        with torch.cuda.device(pts.device):  # capture on the inputs' GPU, whichever is current
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):  # warm-up off the capture stream (workspaces, lazy kernel loading)
                _solve_device(self.pts, self.K, [hypotheses], o, uniforms=self.uniforms)
            torch.cuda.current_stream().wait_stream(side)
            self.graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self.graph):
                self.out = _solve_device(self.pts, self.K, [hypotheses], o, uniforms=self.uniforms)

    def __call__(self, pts: Tensor, K: Tensor, uniforms: Tensor) -> Tensor:
        self.pts.copy_(pts)
        self.K.copy_(K)
        self.uniforms.copy_(uniforms)
        self.graph.replay()
        return self.out.clone()  # the next replay overwrites out


_GRAPHS: OrderedDict[tuple, _Graph | None] = OrderedDict()  # key -> graph (None: capture failed, run eagerly)
_GRAPHS_MAX = 8  # each holds its own memory pool (~100 MB at 72 problems x 800 hypotheses x 512 points)
_UNIFORMS: dict[tuple, Tensor] = {}  # (seed, H, size, device) -> the seeded uniforms (the same every call)


def _graph_solve(pts_t: Tensor, Kt: Tensor, hypotheses: int, seed: int | None, o: _DeviceOptions) -> Tensor | None:
    """:func:`_solve_device` in one round through a cached CUDA graph; None if it cannot be captured (then the
    caller runs it eagerly; the failure is logged once per shape)."""
    dev = pts_t.device
    if seed is None:
        uniforms = sample_uniforms(hypotheses, o.size, dev)
    else:
        ukey = (int(seed), hypotheses, o.size, str(dev))
        if ukey not in _UNIFORMS:
            gen = torch.Generator(device=dev)
            gen.manual_seed(int(seed))
            _UNIFORMS[ukey] = sample_uniforms(hypotheses, o.size, dev, gen)
        uniforms = _UNIFORMS[ukey]
    key = (str(dev), tuple(pts_t.shape), hypotheses, o)
    if key not in _GRAPHS:
        try:
            _GRAPHS[key] = _Graph(pts_t, Kt, uniforms, hypotheses, o)
        except Exception as e:  # noqa: BLE001 - any capture problem means: run eagerly
            _log.warning("PnP: CUDA graph capture failed for shape %s (%s); running eagerly",
                         tuple(pts_t.shape), one_line(first_capture_error(e)))  # fmt: skip
            _GRAPHS[key] = None
            torch.cuda.synchronize(dev)
            end_failed_capture(dev)  # the eager solve draws its hypotheses from the default generator
        while len(_GRAPHS) > _GRAPHS_MAX:
            _GRAPHS.popitem(last=False)
    _GRAPHS.move_to_end(key)
    g = _GRAPHS[key]
    return None if g is None else g(pts_t, Kt, uniforms)


def _screen_problems(problems: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], cfg: PnPConfig, need_n: int,
                     size: int, out: list) -> tuple[list[int], list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """The problems worth a device solve, as (indices, (X, x, K)); the others get their result in ``out`` now."""
    batch: list[int] = []
    data = []
    for i, (X, x, K) in enumerate(problems):
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        x = np.asarray(x, dtype=np.float64).reshape(-1, 2)
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        if len(x) != len(X):
            raise ValueError(f"solve_pnp_ransac_batched: problem {i} has {len(X)} 3D points but {len(x)} 2D points")
        if len(X) < need_n:
            out[i] = _fail(f"only {len(X)} correspondences (need {need_n})")
        else:
            batch.append(i)
            data.append((X, x, K))
    if data:  # finite values, a regular K and non-collinear points, checked for all problems at once (~70 an image)
        Ks = np.stack([d[2] for d in data])
        finite = np.array([np.isfinite(X).all() and np.isfinite(x).all() for X, x, _ in data])
        k_ok = np.isfinite(Ks).all((1, 2))
        k_ok[k_ok] = np.abs(np.linalg.det(Ks[k_ok])) >= 1e-12
        N = max(len(d[0]) for d in data)
        Xp = np.zeros((len(data), N, 3))
        valid = np.zeros((len(data), N), bool)
        for b, (X, _, _) in enumerate(data):
            if finite[b]:  # a non-finite problem fails anyway; its zeros keep the eigen-solve finite
                Xp[b, : len(X)], valid[b, : len(X)] = X, True
        line = _collinear_batch(Xp, valid)
        keep = []
        for b, i in enumerate(batch):
            if not finite[b]:
                out[i] = _fail("non-finite correspondences")
            elif not k_ok[b]:
                out[i] = _fail("non-finite or singular K")
            elif line[b]:
                out[i] = _fail("degenerate correspondences: the 3D points are collinear")
            elif len(data[b][0]) < size:
                out[i] = solve_pnp_ransac(*data[b], cfg)  # too few for the minimal sample; tiny, so OpenCV is cheap
            else:
                keep.append(b)
        batch = [batch[b] for b in keep]
        data = [data[b] for b in keep]
    return batch, data


def _check_results(res: np.ndarray, pts: np.ndarray, data: list, batch: list[int], min_inl: int, out: list) -> None:
    """OpenCV's acceptance rules on the device results, one PnPResult per solved problem into ``out``."""
    inl_np = res[:, 15:] > 0.5
    line = _collinear_batch(pts[..., :3], inl_np)
    for b, i in enumerate(batch):
        nb = len(data[b][0])
        Rb, tb = res[b, :9].reshape(3, 3), res[b, 9:12].copy()
        best, kb = int(res[b, 12]), inl_np[b, :nb]
        need = max(min_inl, 4 if nb == 4 else 5)  # OpenCV: as many inliers as its kernel samples (5; 4 if n = 4)
        if best < need or kb.sum() < need:
            out[i] = _fail(f"RANSAC found no pose with >= {need} inliers ({max(best, 0)} inliers, {nb} matches)")
        elif not (np.isfinite(Rb).all() and np.isfinite(tb).all()):
            out[i] = _fail("PnP returned a non-finite pose")
        elif tb[2] <= 0 or res[b, 14] <= 0.5:
            out[i] = _fail(f"PnP put the object behind the camera (t_z = {tb[2]:.1f} mm)")
        elif line[b]:
            out[i] = _fail("degenerate inliers: the inlier 3D points are collinear")
        else:
            out[i] = PnPResult(True, Rb.copy(), tb, np.nonzero(kb)[0].astype(np.int64), None, float(res[b, 13]))


def solve_pnp_ransac_batched(problems: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                             config: PnPConfig | None = None, device: torch.device | str | None = None,
                             round_size: int | str | Sequence[int] | None = "auto", local_opt: int = 8,
                             sample_gn: int | None = None,
                             minimal: str = "p3p", lo_iterations: tuple[int, int] = (4, 2),
                             cuda_graph: bool | None = None, kernels: str = "auto") -> list[PnPResult]:
    """RANSAC PnP of many problems at once; one PnPResult per (points3d [n, 3] mm, points2d [n, 2] px, K [3, 3]).

    minimal: "p3p" (default; P3P on 3 points + a 4th to pick the solution, planar sets fine) or "dlt6" (6-point DLT
    + ``sample_gn`` LM steps; fails on planar sets; problems with 4-5 correspondences go to OpenCV).
    round_size: hypotheses per problem and round before the adaptive-stop test ("auto": see ``_round_sizes``;
    None = all ``iterations`` at once). Host syncs: one per round after the first plus one for the results, none per
    problem or hypothesis.
    local_opt: with ``refine``, the top-k hypotheses per problem are each LM-refined on their inliers and re-scored,
    the best after refinement wins (LO-RANSAC). lo_iterations: LM iterations of the two refit rounds.
    sample_gn: LM iterations of every hypothesis on its own sample points before scoring (None = the solver's default:
    3 for DLT-6, whose 11-dof fit is very noise-sensitive, 0 for P3P, which is exact on its three points).
    cuda_graph: replay the device part as a CUDA graph captured once per (padded) shape (None = on CUDA whenever it
    runs in one round). Why: that part is ~1,300 small kernels whose launches, not their work, cost the time.
    kernels: "torch" (tensor ops), "triton" (:mod:`._triton_pnp`: sampling + P3P + scoring in one kernel, the LO
    refits in another; P3P without ``sample_gn`` only; on CPU tensors only under ``TRITON_INTERPRET=1``) or "auto"
    (Triton on CUDA where it is installed; if its kernels fail once, a warning and torch from then on).

    Same contract as :func:`.pnp.solve_pnp_ransac` (never raises on bad geometry; success=False with a reason).
    """
    cfg = config or PnPConfig()
    if minimal not in _MINIMAL:
        raise ValueError(f"minimal solver must be one of {sorted(_MINIMAL)}, got {minimal!r}")
    size, _, gn_default = _MINIMAL[minimal]
    gn = gn_default if sample_gn is None else int(sample_gn)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    kern = _resolve_kernels(kernels, dev, minimal, gn)
    thr = float(cfg.reprojection_error)
    min_inl = max(4, cfg.min_inliers)
    need_n = max(4, cfg.min_correspondences)
    out: list[PnPResult | None] = [None] * len(problems)
    batch, data = _screen_problems(problems, cfg, need_n, size, out)
    if not batch:
        return out  # type: ignore[return-value]

    B = len(batch)
    N = max(len(d[0]) for d in data)
    rounds = _round_sizes(max(1, int(cfg.iterations)), round_size, dev)
    graph = cuda_graph if cuda_graph is not None else dev.type == "cuda"
    graph = graph and dev.type == "cuda" and len(rounds) == 1
    # a CUDA graph is captured per padded shape; padding problems copy problem 0 and padding points are invalid, and
    # neither changes a real problem's result (its samples depend only on its own n and the seed)
    Bp, Np = (_bucket(B, 8), _bucket(N, 64)) if graph else (B, N)
    pts = np.zeros((Bp, Np, 6))  # X (3), uv (2), valid (1)
    for b, (X, x, _) in enumerate(data):
        pts[b, : len(X), :3], pts[b, : len(X), 3:5], pts[b, : len(X), 5] = X, x, 1.0
    Ks = np.stack([d[2] for d in data] + [data[0][2]] * (Bp - B))
    pts[B:] = pts[0]
    pts_t, Kt = _upload([pts, Ks], dev)
    opts = _DeviceOptions(size=size, solver=minimal, gn=gn, thr=thr, min_inl=min_inl, refine=bool(cfg.refine),
                          k_lo=max(1, int(local_opt)) if cfg.refine else 1, lo_iterations=tuple(lo_iterations),
                          confidence=float(cfg.confidence), kernels=kern)

    def run(o: _DeviceOptions) -> Tensor:
        res = _graph_solve(pts_t, Kt, rounds[0], cfg.seed, o) if graph else None
        if res is None:
            gen = None
            if cfg.seed is not None:
                gen = torch.Generator(device=dev)
                gen.manual_seed(int(cfg.seed))
            res = _solve_device(pts_t, Kt, rounds, o, generator=gen)
        return res

    try:
        res_t = run(opts)
    except Exception as e:  # noqa: BLE001 - Triton kernels that fail to build or run: the torch twin instead
        if kernels != "auto" or kern != "triton":
            raise
        _log.warning("PnP: the Triton kernels failed on %s (%s: %s); using the torch kernels from now on",
                     dev, type(e).__name__, e)  # fmt: skip
        _TRITON_FAILED.add(str(dev))
        res_t = run(dataclasses.replace(opts, kernels="torch"))
    res = res_t[:B].cpu().numpy()  # the one device -> host copy
    pts = pts[:B, :N]
    res = np.concatenate([res[:, :15], res[:, 15 : 15 + N]], 1)

    _check_results(res, pts, data, batch, min_inl, out)
    return out  # type: ignore[return-value]
