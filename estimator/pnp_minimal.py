"""Minimal PnP solvers for the batched RANSAC (:mod:`.pnp_batched`): P3P (Lambda Twist) and P3P + a 4th point.

Why P3P: the RANSAC's earlier kernel, DLT-6, needs 6 correspondences in general position (never all on one plane),
so it cannot pose a box seen face-on and draws an all-inlier sample with probability w^6 only. P3P needs 3 points
that are not collinear, planar sets included, and its 4-point variant (P3P on three, the fourth picks one of up to
four solutions) draws an all-inlier sample with probability w^4 (OpenCV's EPnP-5 kernel: w^5).

Algorithm: Lambda Twist (M. Persson, K. Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective Three Point
(P3P) Solver", ECCV 2018), written for tensors: every branch of the scalar algorithm is evaluated for the whole batch
and the invalid ones are masked, so a batch of any size costs a fixed sequence of elementwise ops (no host syncs, no
data-dependent shapes, no LAPACK). With bearings y_i (unit) and depths l_i of the three points,
``|l_i y_i - l_j y_j|^2 = a_ij = |X_i - X_j|^2`` are three quadratic forms ``L^T M_ij L = a_ij``. Their
combinations ``D1 = a23 M12 - a12 M23`` and ``D2 = a23 M13 - a13 M23`` vanish on the solution; a real root gamma of
the cubic ``det(D1 + gamma D2) = 0`` makes ``D0 = D1 + gamma D2`` a rank-2 indefinite form
``s1 (e1.L)^2 + s2 (e2.L)^2``, which factors into two planes ``(e1 -+ sqrt(-s2/s1) e2) . L = 0``. Each plane makes
one depth a linear combination of the other two; substituted into one homogeneous combination of the constraints it
leaves a quadratic in a depth ratio, and a23 (or a13) fixes the scale: 2 planes x 2 roots = 4 candidate solutions.
The depths are polished by Newton steps on the three constraints, and ``R = [v1, v2, v1 x v2] [d12, d13, d12 x d13]^-1``
with ``v1 = l1 y1 - l2 y2 = R d12``, ``v2 = l1 y1 - l3 y3 = R d13``; ``t = l1 y1 - R X1``.

Choices of this implementation (not in the paper): the eigenvectors of D0 are cross products of its rows (the
best-conditioned pair), not the paper's closed form that divides by the third component; the plane is solved for
whichever of l1 / l2 has the larger coefficient (solving for l1 alone fails when its coefficient vanishes); Newton
runs a fixed number of steps (no early exit, so the batch stays one op sequence).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["p3p_lambda_twist", "p3p4_poses", "bearings"]


def bearings(m: Tensor) -> Tensor:
    """Unit rays [..., 3] of normalised camera coordinates m [..., 2] (K^-1 [u, v, 1], first two)."""
    r = torch.cat([m, torch.ones_like(m[..., :1])], -1)
    return r / r.norm(dim=-1, keepdim=True)


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def _cbrt(x: Tensor) -> Tensor:
    return torch.sign(x) * x.abs().pow(1.0 / 3.0)


def _real_cubic_root(c2: Tensor, c1: Tensor, c0: Tensor) -> Tensor:
    """A real root of g^3 + c2 g^2 + c1 g + c0 (Cardano; the largest of three real roots), one Newton step."""
    a = c1 - c2 * c2 / 3.0
    b = (2.0 * c2 * c2 * c2 - 9.0 * c2 * c1) / 27.0 + c0
    disc = b * b / 4.0 + a * a * a / 27.0
    one = disc > 0
    sq = torch.where(one, disc, torch.zeros_like(disc)).sqrt()
    g_one = _cbrt(-0.5 * b + sq) + _cbrt(-0.5 * b - sq)
    # three real roots: a < 0 there (a = 0 too only for a triple root, where any branch gives 0)
    an = torch.where(one | (a > -1e-300), torch.full_like(a, -1.0), a)
    cos_arg = (1.5 * b / an * (-3.0 / an).sqrt()).clamp(-1.0, 1.0)
    g_three = 2.0 * (-an / 3.0).sqrt() * torch.cos(torch.acos(cos_arg) / 3.0)
    g_three = torch.where(a > -1e-300, torch.zeros_like(a), g_three)
    g = torch.where(one, g_one, g_three) - c2 / 3.0
    f = ((g + c2) * g + c1) * g + c0
    df = (3.0 * g + 2.0 * c2) * g + c1
    return g - torch.where(df.abs() > 1e-300, f / torch.where(df.abs() > 1e-300, df, torch.ones_like(df)),
                           torch.zeros_like(f))  # fmt: skip


def _null_vector(A: Tensor) -> Tensor:
    """Unit null vector [..., 3] of rank-2 [..., 3, 3] A: the longest cross product of two of its rows."""
    r0, r1, r2 = A[..., 0, :], A[..., 1, :], A[..., 2, :]
    cands = torch.stack([torch.cross(r0, r1, dim=-1), torch.cross(r0, r2, dim=-1), torch.cross(r1, r2, dim=-1)], -2)
    n = cands.norm(dim=-1)  # [..., 3]
    best = n.argmax(-1, keepdim=True)
    v = torch.gather(cands, -2, best[..., None].expand(*best.shape, 3))[..., 0, :]
    return v / torch.gather(n, -1, best).clamp_min(1e-300)


def p3p_lambda_twist(X: Tensor, y: Tensor, newton: int = 2) -> tuple[Tensor, Tensor, Tensor]:
    """All P3P solutions of 3-point samples: ``l_i y_i = R X_i + t`` with l_i > 0.

    X [..., 3, 3] object points (rows), y [..., 3, 3] unit bearing vectors (rows), float64.
    Returns (R [..., 4, 3, 3], t [..., 4, 3], ok [..., 4] bool); the 4 slots hold the up to 4 solutions, not-ok
    slots hold the identity / zero (finite). Collinear points, and rays or points that coincide, give no solution.
    """
    dt, dev = X.dtype, X.device
    X1, X2, X3 = X[..., 0, :], X[..., 1, :], X[..., 2, :]
    y1, y2, y3 = y[..., 0, :], y[..., 1, :], y[..., 2, :]
    d12, d13, d23 = X1 - X2, X1 - X3, X2 - X3
    a12, a13, a23 = _dot(d12, d12), _dot(d13, d13), _dot(d23, d23)
    b12, b13, b23 = _dot(y1, y2), _dot(y1, y3), _dot(y2, y3)
    z = torch.zeros_like(a12)
    D1 = torch.stack([torch.stack([a23, -a23 * b12, z], -1),
                      torch.stack([-a23 * b12, a23 - a12, a12 * b23], -1),
                      torch.stack([z, a12 * b23, -a12], -1)], -2)  # fmt: skip
    D2 = torch.stack([torch.stack([a23, z, -a23 * b13], -1),
                      torch.stack([z, -a13, a13 * b23], -1),
                      torch.stack([-a23 * b13, a13 * b23, a23 - a13], -1)], -2)  # fmt: skip
    # det(D1 + g D2) = c3 g^3 + c2 g^2 + c1 g + c0; the mixed terms are traces with the adjugates
    adj1, adj2 = _adj3(D1), _adj3(D2)
    c3 = _dot(D2[..., 0, :], adj2[..., :, 0])
    c0 = _dot(D1[..., 0, :], adj1[..., :, 0])
    c2 = (adj2.transpose(-1, -2) * D1).flatten(-2).sum(-1)
    c1 = (adj1.transpose(-1, -2) * D2).flatten(-2).sum(-1)
    scale = a12.abs() + a13.abs() + a23.abs()
    cubic_ok = c3.abs() > 1e-12 * scale.pow(3)
    c3s = torch.where(cubic_ok, c3, torch.ones_like(c3))
    g = _real_cubic_root(c2 / c3s, c1 / c3s, c0 / c3s)
    D0 = D1 + g[..., None, None] * D2
    # the nonzero eigenvalues of D0 (one eigenvalue is 0): s^2 - tr s + (sum of principal 2x2 minors) = 0
    tr = D0[..., 0, 0] + D0[..., 1, 1] + D0[..., 2, 2]
    p0 = (D0[..., 0, 0] * D0[..., 1, 1] - D0[..., 0, 1] ** 2 + D0[..., 0, 0] * D0[..., 2, 2] - D0[..., 0, 2] ** 2
          + D0[..., 1, 1] * D0[..., 2, 2] - D0[..., 1, 2] ** 2)  # fmt: skip
    root = (tr * tr / 4.0 - p0).clamp_min(0.0).sqrt()
    sa, sb = tr / 2.0 + root, tr / 2.0 - root
    swap = sa.abs() < sb.abs()
    s1, s2 = torch.where(swap, sb, sa), torch.where(swap, sa, sb)  # |s1| >= |s2|
    eye = torch.eye(3, dtype=dt, device=dev)
    e12 = _null_vector(D0[..., None, :, :] - torch.stack([s1, s2], -1)[..., None, None] * eye)  # [..., 2, 3]
    e1, e2 = e12[..., 0, :], e12[..., 1, :]
    indefinite = (p0 < 0) & (s1.abs() > 0)
    s = torch.where(indefinite, -s2 / torch.where(s1.abs() > 0, s1, torch.ones_like(s1)), z).clamp_min(0.0).sqrt()

    # Both planes (u = e1 -+ s e2) and both roots of each plane's quadratic as one trailing axis of 4 candidates.
    sign = 1.0 - 2.0 * torch.arange(2, dtype=dt, device=dev)  # (1, -1), made on the device (no host copy)
    u = e1[..., None, :] - (sign * s[..., None])[..., None] * e2[..., None, :]  # [..., 2, 3]: u . (l1, l2, l3) = 0
    u1, u2, u3 = u[..., 0], u[..., 1], u[..., 2]
    a12, a13, a23, b12, b13, b23 = (v[..., None] for v in (a12, a13, a23, b12, b13, b23))  # [..., 1]
    for_l1 = u1.abs() >= u2.abs()  # solve the plane for l1 (else for l2, when u1 ~ 0)
    den = torch.where(for_l1, u1, u2)
    den = torch.where(den.abs() > 1e-300, den, torch.ones_like(den))
    w0 = torch.where(for_l1, -u2, -u1) / den
    w1 = -u3 / den
    # for_l1: l1 = w0 l2 + w1 l3, tau = l3 / l2, from a13 E12 - a12 E13 = 0, scale from E23 (a23, b23);
    # else:   l2 = w0 l1 + w1 l3, tau = l3 / l1, from a23 E13 - a13 E23 = 0, scale from E13 (a13, b13)
    qa = torch.where(for_l1, (a13 - a12) * w1 * w1 + 2.0 * a12 * b13 * w1 - a12,
                     a23 - a13 - a13 * w1 * w1 + 2.0 * a13 * b23 * w1)  # fmt: skip
    qb = torch.where(for_l1, 2.0 * (a13 - a12) * w0 * w1 - 2.0 * a13 * b12 * w1 + 2.0 * a12 * b13 * w0,
                     -2.0 * a23 * b13 - 2.0 * a13 * w0 * w1 + 2.0 * a13 * b23 * w0)  # fmt: skip
    qc = torch.where(for_l1, (a13 - a12) * w0 * w0 - 2.0 * a13 * b12 * w0 + a13, a23 - a13 * w0 * w0)
    disc = qb * qb - 4.0 * qa * qc
    real = disc >= -1e-12 * (qb * qb + (4.0 * qa * qc).abs())  # a double root may come out slightly negative
    sq = disc.clamp_min(0.0).sqrt()
    q = -0.5 * (qb + torch.where(qb >= 0, sq, -sq))
    tau = torch.stack([qc / torch.where(q.abs() > 1e-300, q, torch.ones_like(q)),
                       q / torch.where(qa.abs() > 1e-300, qa, torch.ones_like(qa))], -1)  # [..., 2, 2]
    flat = lambda v: v[..., None].expand(*v.shape, 2).flatten(-2)  # noqa: E731  [..., 2] -> [..., 4]
    tau = tau.flatten(-2)
    for_l1, w0, w1, real = flat(for_l1), flat(w0), flat(w1), flat(real)
    bb = torch.where(for_l1, b23, b13)
    aa = torch.where(for_l1, a23, a13)
    lam_a = (aa / (tau * (tau - 2.0 * bb) + 1.0).clamp_min(1e-300)).sqrt()  # l2 (for_l1) or l1
    l3 = tau * lam_a
    lam_b = w0 * lam_a + w1 * l3  # l1 (for_l1) or l2
    l1 = torch.where(for_l1, lam_b, lam_a)
    l2 = torch.where(for_l1, lam_a, lam_b)
    ok = real & (tau > 0) & (l1 > 0) & (l2 > 0) & (indefinite & cubic_ok)[..., None]
    l1, l2, l3 = _refine_depths(l1, l2, l3, a12, a13, a23, b12, b13, b23, newton)
    c = lambda v: v[..., None, :]  # noqa: E731  [..., 3] -> [..., 1, 3] (broadcast over the candidates)
    R, t = _pose_from_depths(l1, l2, l3, c(y1), c(y2), c(y3), c(X1), c(d12), c(d13))  # [..., 4, 3, 3], [..., 4, 3]
    orth = (R.transpose(-1, -2) @ R - eye).flatten(-2).abs().amax(-1) < 1e-6
    ok = ok & orth & (l1 > 0) & (l2 > 0) & (l3 > 0) & torch.isfinite(t).all(-1)
    R = torch.where(ok[..., None, None], R, eye)
    t = torch.where(ok[..., None], t, torch.zeros_like(t))
    return R, t, ok


def _refine_depths(l1: Tensor, l2: Tensor, l3: Tensor, a12: Tensor, a13: Tensor, a23: Tensor, b12: Tensor,
                   b13: Tensor, b23: Tensor, steps: int) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """Newton steps on r_ij = l_i^2 - 2 b_ij l_i l_j + l_j^2 - a_ij = 0, the three pairs (12, 13, 23) stacked.

    J / 2 = [[x11, x12, 0], [x21, 0, x23], [0, x32, x33]] with x_ii = l_i - b_ij l_j, x_ij = l_j - b_ij l_i; its
    inverse in closed form (the zeros make the adjugate six products).
    """
    if steps <= 0:
        return l1, l2, l3
    shape = torch.broadcast_shapes(l1.shape, a12.shape)
    a = torch.stack([v.expand(shape) for v in (a12, a13, a23)], -1)
    b = torch.stack([v.expand(shape) for v in (b12, b13, b23)], -1)
    lam = torch.stack([l1, l2, l3], -1)
    for _ in range(steps):
        # (l1, l1, l2) and (l2, l3, l3) by slicing: an index list would be a host -> device copy (a sync, and
        # not allowed in CUDA graph capture)
        li = torch.cat([lam[..., :1], lam[..., :2]], -1)
        lj = torch.cat([lam[..., 1:], lam[..., 2:]], -1)
        r = li * (li - 2.0 * b * lj) + lj * lj - a  # [..., 3]
        xi, xj = li - b * lj, lj - b * li  # (x11, x21, x32), (x12, x23, x33)
        x11, x21, x32 = xi.unbind(-1)
        x12, x23, x33 = xj.unbind(-1)
        r1, r2, r3 = r.unbind(-1)
        den = x11 * x23 * x32 + x12 * x21 * x33  # = -det(J / 2)
        k = 0.5 / torch.where(den.abs() > 1e-300, den, torch.inf)  # 0 where singular: no step
        step = torch.stack([-x23 * x32 * r1 - x12 * x33 * r2 + x12 * x23 * r3,
                            -x21 * x33 * r1 + x11 * x33 * r2 - x11 * x23 * r3,
                            x21 * x32 * r1 - x11 * x32 * r2 - x12 * x21 * r3], -1)  # fmt: skip
        lam = lam + step * k[..., None]
    return lam.unbind(-1)


def _pose_from_depths(l1: Tensor, l2: Tensor, l3: Tensor, y1: Tensor, y2: Tensor, y3: Tensor, X1: Tensor,
                      d12: Tensor, d13: Tensor) -> tuple[Tensor, Tensor]:  # fmt: skip
    """R [..., 3, 3] with R d12 = l1 y1 - l2 y2, R d13 = l1 y1 - l3 y3 (and their cross products); t [..., 3]."""
    p1 = l1[..., None] * y1
    v1 = p1 - l2[..., None] * y2
    v2 = p1 - l3[..., None] * y3
    Y = torch.stack([v1, v2, torch.cross(v1, v2, dim=-1)], -1)  # columns
    Xm = torch.stack([d12, d13, torch.cross(d12, d13, dim=-1)], -1)
    det = _det3(Xm)
    det = torch.where(det.abs() > 1e-300, det, torch.ones_like(det))
    R = Y @ (_adj3(Xm) / det[..., None, None])
    t = p1 - (R @ X1[..., None])[..., 0]
    return R, t


def p3p4_poses(X: Tensor, m: Tensor, newton: int = 2) -> tuple[Tensor, Tensor, Tensor]:
    """One pose per 4-point sample: P3P on the first three points, the solution that best reprojects the fourth.

    X [..., 4, 3] object points, m [..., 4, 2] normalised camera coordinates (K^-1 [u, v, 1], first two), float64.
    Returns (R [..., 3, 3], t [..., 3], ok [...] bool) like :func:`.pnp_batched.dlt6_poses`.
    """
    y = bearings(m[..., :3, :])
    Rc, tc, okc = p3p_lambda_twist(X[..., :3, :], y, newton)  # [..., 4, ...]
    p = (Rc @ X[..., None, 3, :, None])[..., 0] + tc  # the 4th point under each candidate, [..., 4, 3]
    z = p[..., 2]
    front = z > 1e-12
    e = ((p[..., :2] / torch.where(front, z, torch.ones_like(z))[..., None] - m[..., None, 3, :]) ** 2).sum(-1)
    e = torch.where(okc & front & torch.isfinite(e), e, torch.full_like(e, torch.inf))
    best = e.argmin(-1)  # [...]
    R = torch.gather(Rc, -3, best[..., None, None, None].expand(*best.shape, 1, 3, 3))[..., 0, :, :]
    t = torch.gather(tc, -2, best[..., None, None].expand(*best.shape, 1, 3))[..., 0, :]
    ok = torch.isfinite(torch.gather(e, -1, best[..., None])[..., 0])
    return R, t, ok


# 3x3 helpers (elementwise, batched; shared with .pnp_batched)
def _det3(M: Tensor) -> Tensor:
    """[..., 3, 3] -> [...] by the rule of Sarrus (no LAPACK: one fused elementwise pass over the batch)."""
    return (M[..., 0, 0] * (M[..., 1, 1] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 1])
            - M[..., 0, 1] * (M[..., 1, 0] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 0])
            + M[..., 0, 2] * (M[..., 1, 0] * M[..., 2, 1] - M[..., 1, 1] * M[..., 2, 0]))  # fmt: skip


def _adj3(M: Tensor) -> Tensor:
    """Adjugate of [..., 3, 3] (adj(M) M = det(M) I)."""
    c0, c1, c2 = M[..., :, 0], M[..., :, 1], M[..., :, 2]
    return torch.stack([torch.cross(c1, c2, dim=-1), torch.cross(c2, c0, dim=-1), torch.cross(c0, c1, dim=-1)], -2)
