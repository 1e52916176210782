"""Triton kernels of the batched RANSAC PnP (:mod:`.pnp_batched`). Imported lazily: importing it imports triton.

Why: on a GPU the torch RANSAC is ~2,000 small kernels a call (P3P ~730 ops, the LO refits ~830 plus their tensor-op
Cholesky); even replayed as a CUDA graph their launches cost more than their kernel time (BENCHMARKS.md, PnP).
Here the two big parts are one kernel each:

* :func:`hypotheses`: one program per (problem, block of hypotheses) draws each hypothesis's four distinct
  correspondences from the round's shared uniforms, solves P3P (Lambda Twist) on three, keeps the solution that best
  reprojects the fourth and scores it against every point of its problem (inlier count, MSAC cost). Same numbers as
  ``draw_distinct_samples`` + ``p3p4_poses`` + ``score_hypotheses``.
* :func:`local_optimisation`: one program per LO candidate runs the refit rounds (Levenberg-Marquardt on its inliers:
  the 6x6 normal equations reduced over the points, the damped Cholesky solve in registers, the Cayley update, the
  step kept only where it lowers the cost; then the candidate's new inlier set) and its MSAC cost, as ``refine_lm``
  and the driver's bookkeeping.

Both follow the torch code step by step, in float64 (the scoring in float32, as there); tests run them in Triton's
CPU interpreter (``TRITON_INTERPRET=1``) against the torch twins. Float constants that must be exact in float64 are
built with ``tl.full``: a bare Python float literal is a float32 constant in Triton. Timings: BENCHMARKS.md, PnP.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import triton
import triton.language as tl
from torch import Tensor

__all__ = ["hypotheses", "local_optimisation"]

_BLOCK_H = 64  # hypotheses per program
_BLOCK_J = 32  # points per scoring tile
_BLOCK_N = 128  # points per LO chunk


@triton.jit
def _finite(x):
    return tl.abs(x) <= 1.0e308  # False for inf and NaN


@triton.jit
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@triton.jit
def _sym_adj(m00, m01, m02, m11, m12, m22):
    # adjugate of a symmetric 3x3 matrix (symmetric too): its 6 entries
    return (m11 * m22 - m12 * m12, m02 * m12 - m01 * m22, m01 * m12 - m02 * m11,
            m00 * m22 - m02 * m02, m01 * m02 - m00 * m12, m00 * m11 - m01 * m01)  # fmt: skip


@triton.jit
def _sym_dot(p00, p01, p02, p11, p12, p22, q00, q01, q02, q11, q12, q22):
    # sum_ij P_ij Q_ij of two symmetric 3x3 matrices = tr(P Q)
    return p00 * q00 + p11 * q11 + p22 * q22 + 2.0 * (p01 * q01 + p02 * q02 + p12 * q12)


@triton.jit
def _cbrt(x):
    # real cube root (libdevice's cbrt is not in Triton's CPU interpreter; a Newton step on the cubic follows)
    ax = tl.abs(x)
    r = tl.where(ax > 0.0, tl.exp(tl.log(tl.where(ax > 0.0, ax, 1.0)) / 3.0), 0.0)
    return tl.where(x < 0.0, -r, r)


@triton.jit
def _acos(x):
    # arccos on [-1, 1] from sin / cos only (no libdevice in the interpreter): acos(|x|) = 2 asin(y) with
    # y = sqrt((1 - |x|) / 2) <= 0.71, asin by Newton on sin(p) = y from its series (cos p >= 0.7: well conditioned;
    # 4 steps reach float64 precision)
    ax = tl.minimum(tl.abs(x), 1.0)
    y = tl.sqrt((1.0 - ax) / 2.0)
    p = y + y * y * y / 6.0 + tl.full([], 0.075, tl.float64) * y * y * y * y * y
    for _ in tl.static_range(4):
        p = p - (tl.sin(p) - y) / tl.cos(p)
    return tl.where(x < 0.0, tl.full([], 3.141592653589793, tl.float64) - 2.0 * p, 2.0 * p)


@triton.jit
def _real_cubic_root(c2, c1, c0):
    # a real root of g^3 + c2 g^2 + c1 g + c0 (Cardano; the largest of three real roots) + one Newton step, as
    # pnp_minimal._real_cubic_root
    tiny = tl.full([], 1e-300, tl.float64)
    a = c1 - c2 * c2 / 3.0
    b = (2.0 * c2 * c2 * c2 - 9.0 * c2 * c1) / 27.0 + c0
    disc = b * b / 4.0 + a * a * a / 27.0
    one = disc > 0.0
    sq = tl.sqrt(tl.where(one, disc, 0.0))
    g_one = _cbrt(-0.5 * b + sq) + _cbrt(-0.5 * b - sq)
    an = tl.where(one | (a > -tiny), -1.0, a)
    cos_arg = tl.minimum(tl.maximum(1.5 * b / an * tl.sqrt(-3.0 / an), -1.0), 1.0)
    g_three = 2.0 * tl.sqrt(-an / 3.0) * tl.cos(_acos(cos_arg) / 3.0)
    g_three = tl.where(a > -tiny, 0.0, g_three)
    g = tl.where(one, g_one, g_three) - c2 / 3.0
    f = ((g + c2) * g + c1) * g + c0
    df = (3.0 * g + 2.0 * c2) * g + c1
    big = tl.abs(df) > tiny
    return g - tl.where(big, f / tl.where(big, df, 1.0), 0.0)


@triton.jit
def _null_vector(m00, m01, m02, m11, m12, m22):
    # unit null vector of a rank-2 symmetric 3x3 matrix: the longest cross product of two of its rows (the first
    # longest, as torch's argmax)
    c00, c01, c02 = _cross(m00, m01, m02, m01, m11, m12)
    c10, c11, c12 = _cross(m00, m01, m02, m02, m12, m22)
    c20, c21, c22 = _cross(m01, m11, m12, m02, m12, m22)
    n0 = tl.sqrt(c00 * c00 + c01 * c01 + c02 * c02)
    n1 = tl.sqrt(c10 * c10 + c11 * c11 + c12 * c12)
    n2 = tl.sqrt(c20 * c20 + c21 * c21 + c22 * c22)
    take1 = n1 > n0
    v0, v1, v2, nb = tl.where(take1, c10, c00), tl.where(take1, c11, c01), tl.where(take1, c12, c02), tl.maximum(n0, n1)
    take2 = n2 > nb
    v0, v1, v2, nb = tl.where(take2, c20, v0), tl.where(take2, c21, v1), tl.where(take2, c22, v2), tl.maximum(nb, n2)
    nb = tl.maximum(nb, tl.full([], 1e-300, tl.float64))
    return v0 / nb, v1 / nb, v2 / nb


@triton.jit
def _p3p_candidate(e10, e11, e12, e20, e21, e22, s, a12, a13, a23, b12, b13, b23, base_ok,
                   y10, y11, y12, y20, y21, y22, y30, y31, y32, X10, X11, X12,
                   i00, i01, i02, i10, i11, i12, i20, i21, i22, SIGN: tl.constexpr, ROOT: tl.constexpr):
    # One of the four Lambda Twist candidates (plane SIGN = +1 / -1, quadratic root ROOT = 0 / 1), as
    # pnp_minimal.p3p_lambda_twist: depths, two Newton steps, the pose; (R 9, t 3, ok). i = (d12, d13, d12 x d13)^-1
    # rows (the same for every candidate).
    tiny = tl.full([], 1e-300, tl.float64)
    u1 = e10 - SIGN * s * e20
    u2 = e11 - SIGN * s * e21
    u3 = e12 - SIGN * s * e22
    for_l1 = tl.abs(u1) >= tl.abs(u2)
    den = tl.where(for_l1, u1, u2)
    den = tl.where(tl.abs(den) > tiny, den, 1.0)
    w0 = tl.where(for_l1, -u2, -u1) / den
    w1 = -u3 / den
    qa = tl.where(for_l1, (a13 - a12) * w1 * w1 + 2.0 * a12 * b13 * w1 - a12,
                  a23 - a13 - a13 * w1 * w1 + 2.0 * a13 * b23 * w1)
    qb = tl.where(for_l1, 2.0 * (a13 - a12) * w0 * w1 - 2.0 * a13 * b12 * w1 + 2.0 * a12 * b13 * w0,
                  -2.0 * a23 * b13 - 2.0 * a13 * w0 * w1 + 2.0 * a13 * b23 * w0)
    qc = tl.where(for_l1, (a13 - a12) * w0 * w0 - 2.0 * a13 * b12 * w0 + a13, a23 - a13 * w0 * w0)
    disc = qb * qb - 4.0 * qa * qc
    real = disc >= -tl.full([], 1e-12, tl.float64) * (qb * qb + tl.abs(4.0 * qa * qc))
    sq = tl.sqrt(tl.maximum(disc, 0.0))
    q = -0.5 * (qb + tl.where(qb >= 0.0, sq, -sq))
    if ROOT == 0:
        tau = qc / tl.where(tl.abs(q) > tiny, q, 1.0)
    else:
        tau = q / tl.where(tl.abs(qa) > tiny, qa, 1.0)
    bb = tl.where(for_l1, b23, b13)
    aa = tl.where(for_l1, a23, a13)
    lam_a = tl.sqrt(aa / tl.maximum(tau * (tau - 2.0 * bb) + 1.0, tiny))
    l3 = tau * lam_a
    lam_b = w0 * lam_a + w1 * l3
    l1 = tl.where(for_l1, lam_b, lam_a)
    l2 = tl.where(for_l1, lam_a, lam_b)
    ok = real & (tau > 0.0) & (l1 > 0.0) & (l2 > 0.0) & base_ok
    for _ in tl.static_range(2):  # Newton on the three constraints (pnp_minimal._refine_depths)
        r1 = l1 * (l1 - 2.0 * b12 * l2) + l2 * l2 - a12
        r2 = l1 * (l1 - 2.0 * b13 * l3) + l3 * l3 - a13
        r3 = l2 * (l2 - 2.0 * b23 * l3) + l3 * l3 - a23
        x11, x21, x32 = l1 - b12 * l2, l1 - b13 * l3, l2 - b23 * l3
        x12, x23, x33 = l2 - b12 * l1, l3 - b13 * l1, l3 - b23 * l2
        dd = x11 * x23 * x32 + x12 * x21 * x33
        k = tl.where(tl.abs(dd) > tiny, 0.5 / tl.where(tl.abs(dd) > tiny, dd, 1.0), 0.0)
        n1 = l1 + (-x23 * x32 * r1 - x12 * x33 * r2 + x12 * x23 * r3) * k
        n2 = l2 + (-x21 * x33 * r1 + x11 * x33 * r2 - x11 * x23 * r3) * k
        n3 = l3 + (x21 * x32 * r1 - x11 * x32 * r2 - x12 * x21 * r3) * k
        l1, l2, l3 = n1, n2, n3
    # R [v1, v2, v1 x v2] = ... with v1 = l1 y1 - l2 y2 = R d12, v2 = l1 y1 - l3 y3 = R d13
    p0, p1, p2 = l1 * y10, l1 * y11, l1 * y12
    v10, v11, v12 = p0 - l2 * y20, p1 - l2 * y21, p2 - l2 * y22
    v20, v21, v22 = p0 - l3 * y30, p1 - l3 * y31, p2 - l3 * y32
    v30, v31, v32 = _cross(v10, v11, v12, v20, v21, v22)
    r00 = v10 * i00 + v20 * i10 + v30 * i20
    r01 = v10 * i01 + v20 * i11 + v30 * i21
    r02 = v10 * i02 + v20 * i12 + v30 * i22
    r10 = v11 * i00 + v21 * i10 + v31 * i20
    r11 = v11 * i01 + v21 * i11 + v31 * i21
    r12 = v11 * i02 + v21 * i12 + v31 * i22
    r20 = v12 * i00 + v22 * i10 + v32 * i20
    r21 = v12 * i01 + v22 * i11 + v32 * i21
    r22 = v12 * i02 + v22 * i12 + v32 * i22
    t0 = p0 - (r00 * X10 + r01 * X11 + r02 * X12)
    t1 = p1 - (r10 * X10 + r11 * X11 + r12 * X12)
    t2 = p2 - (r20 * X10 + r21 * X11 + r22 * X12)
    # R^T R = I within 1e-6 (entrywise)
    tol = tl.full([], 1e-6, tl.float64)
    orth = tl.abs(r00 * r00 + r10 * r10 + r20 * r20 - 1.0) < tol
    orth = orth & (tl.abs(r01 * r01 + r11 * r11 + r21 * r21 - 1.0) < tol)
    orth = orth & (tl.abs(r02 * r02 + r12 * r12 + r22 * r22 - 1.0) < tol)
    orth = orth & (tl.abs(r00 * r01 + r10 * r11 + r20 * r21) < tol)
    orth = orth & (tl.abs(r00 * r02 + r10 * r12 + r20 * r22) < tol)
    orth = orth & (tl.abs(r01 * r02 + r11 * r12 + r21 * r22) < tol)
    ok = ok & orth & (l1 > 0.0) & (l2 > 0.0) & (l3 > 0.0) & _finite(t0) & _finite(t1) & _finite(t2)
    r00, r11, r22 = tl.where(ok, r00, 1.0), tl.where(ok, r11, 1.0), tl.where(ok, r22, 1.0)
    r01, r02, r10 = tl.where(ok, r01, 0.0), tl.where(ok, r02, 0.0), tl.where(ok, r10, 0.0)
    r12, r20, r21 = tl.where(ok, r12, 0.0), tl.where(ok, r20, 0.0), tl.where(ok, r21, 0.0)
    t0, t1, t2 = tl.where(ok, t0, 0.0), tl.where(ok, t1, 0.0), tl.where(ok, t2, 0.0)
    return r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, ok


@triton.jit
def _fourth_point_error(r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, ok, X40, X41, X42, m40, m41):
    # squared normalised reprojection error of the 4th point; a huge value where the candidate is unusable
    pz = r20 * X40 + r21 * X41 + r22 * X42 + t2
    front = pz > tl.full([], 1e-12, tl.float64)
    zz = tl.where(front, pz, 1.0)
    ex = (r00 * X40 + r01 * X41 + r02 * X42 + t0) / zz - m40
    ey = (r10 * X40 + r11 * X41 + r12 * X42 + t1) / zz - m41
    e = ex * ex + ey * ey
    usable = ok & front & _finite(e)
    return tl.where(usable, e, 0.0), usable


@triton.jit
def _keep_better(e, use, r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2,
                 be, bu, b00, b01, b02, b10, b11, b12, b20, b21, b22, bt0, bt1, bt2):
    # the candidate replaces the best so far only where it is strictly better (ties keep the earlier: argmin)
    take = use & ((~bu) | (e < be))
    return (tl.where(take, e, be), bu | use,
            tl.where(take, r00, b00), tl.where(take, r01, b01), tl.where(take, r02, b02),
            tl.where(take, r10, b10), tl.where(take, r11, b11), tl.where(take, r12, b12),
            tl.where(take, r20, b20), tl.where(take, r21, b21), tl.where(take, r22, b22),
            tl.where(take, t0, bt0), tl.where(take, t1, bt1), tl.where(take, t2, bt2))  # fmt: skip
@triton.jit
def _cholesky6(a00, a10, a11, a20, a21, a22, a30, a31, a32, a33, a40, a41, a42, a43, a44, a50, a51, a52, a53, a54, a55,
               b0, b1, b2, b3, b4, b5):
    # x with A x = b for the 6x6 SPD A given by its lower triangle, and ok (every pivot > 0); the same recurrences
    # as pnp_batched._solve_spd (written out: Triton has no small dense solver)
    ok = a00 == a00
    s0 = a00
    s1 = a10
    s2 = a20
    s3 = a30
    s4 = a40
    s5 = a50
    ok = ok & (s0 > 0.0)
    l00 = tl.sqrt(tl.where(s0 > 0.0, s0, 1.0))
    l10 = s1 / l00
    l20 = s2 / l00
    l30 = s3 / l00
    l40 = s4 / l00
    l50 = s5 / l00
    s1 = a11 - l10 * l10
    s2 = a21 - l20 * l10
    s3 = a31 - l30 * l10
    s4 = a41 - l40 * l10
    s5 = a51 - l50 * l10
    ok = ok & (s1 > 0.0)
    l11 = tl.sqrt(tl.where(s1 > 0.0, s1, 1.0))
    l21 = s2 / l11
    l31 = s3 / l11
    l41 = s4 / l11
    l51 = s5 / l11
    s2 = a22 - l20 * l20 - l21 * l21
    s3 = a32 - l30 * l20 - l31 * l21
    s4 = a42 - l40 * l20 - l41 * l21
    s5 = a52 - l50 * l20 - l51 * l21
    ok = ok & (s2 > 0.0)
    l22 = tl.sqrt(tl.where(s2 > 0.0, s2, 1.0))
    l32 = s3 / l22
    l42 = s4 / l22
    l52 = s5 / l22
    s3 = a33 - l30 * l30 - l31 * l31 - l32 * l32
    s4 = a43 - l40 * l30 - l41 * l31 - l42 * l32
    s5 = a53 - l50 * l30 - l51 * l31 - l52 * l32
    ok = ok & (s3 > 0.0)
    l33 = tl.sqrt(tl.where(s3 > 0.0, s3, 1.0))
    l43 = s4 / l33
    l53 = s5 / l33
    s4 = a44 - l40 * l40 - l41 * l41 - l42 * l42 - l43 * l43
    s5 = a54 - l50 * l40 - l51 * l41 - l52 * l42 - l53 * l43
    ok = ok & (s4 > 0.0)
    l44 = tl.sqrt(tl.where(s4 > 0.0, s4, 1.0))
    l54 = s5 / l44
    s5 = a55 - l50 * l50 - l51 * l51 - l52 * l52 - l53 * l53 - l54 * l54
    ok = ok & (s5 > 0.0)
    l55 = tl.sqrt(tl.where(s5 > 0.0, s5, 1.0))
    y0 = (b0) / l00
    y1 = (b1 - l10 * y0) / l11
    y2 = (b2 - l20 * y0 - l21 * y1) / l22
    y3 = (b3 - l30 * y0 - l31 * y1 - l32 * y2) / l33
    y4 = (b4 - l40 * y0 - l41 * y1 - l42 * y2 - l43 * y3) / l44
    y5 = (b5 - l50 * y0 - l51 * y1 - l52 * y2 - l53 * y3 - l54 * y4) / l55
    x5 = (y5) / l55
    x4 = (y4 - l54 * x5) / l44
    x3 = (y3 - l43 * x4 - l53 * x5) / l33
    x2 = (y2 - l32 * x3 - l42 * x4 - l52 * x5) / l22
    x1 = (y1 - l21 * x2 - l31 * x3 - l41 * x4 - l51 * x5) / l11
    x0 = (y0 - l10 * x1 - l20 * x2 - l30 * x3 - l40 * x4 - l50 * x5) / l00

    return x0, x1, x2, x3, x4, x5, ok


@triton.jit
def _p3p_try(e10, e11, e12, e20, e21, e22, s, a12, a13, a23, b12, b13, b23, base_ok, y10, y11, y12, y20, y21, y22,
             y30, y31, y32, X10, X11, X12, i00, i01, i02, i10, i11, i12, i20, i21, i22, X40, X41, X42, m40, m41,
             be, bu, z00, z01, z02, z10, z11, z12, z20, z21, z22, zt0, zt1, zt2,
             SIGN: tl.constexpr, ROOT: tl.constexpr):
    # one Lambda Twist candidate, scored on the 4th point, against the best so far
    r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, ok = _p3p_candidate(
        e10, e11, e12, e20, e21, e22, s, a12, a13, a23, b12, b13, b23, base_ok, y10, y11, y12, y20, y21, y22,
        y30, y31, y32, X10, X11, X12, i00, i01, i02, i10, i11, i12, i20, i21, i22, SIGN, ROOT)
    e, use = _fourth_point_error(r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, ok, X40, X41, X42, m40, m41)
    return _keep_better(e, use, r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2,
                        be, bu, z00, z01, z02, z10, z11, z12, z20, z21, z22, zt0, zt1, zt2)


@triton.jit
def _p3p4(X10, X11, X12, X20, X21, X22, X30, X31, X32, X40, X41, X42, m10, m11, m20, m21, m30, m31, m40, m41):
    # pnp_minimal.p3p4_poses for one lane per sample: (R 9, t 3, ok)
    n1 = tl.sqrt(m10 * m10 + m11 * m11 + 1.0)
    n2 = tl.sqrt(m20 * m20 + m21 * m21 + 1.0)
    n3 = tl.sqrt(m30 * m30 + m31 * m31 + 1.0)
    y10, y11, y12 = m10 / n1, m11 / n1, 1.0 / n1
    y20, y21, y22 = m20 / n2, m21 / n2, 1.0 / n2
    y30, y31, y32 = m30 / n3, m31 / n3, 1.0 / n3
    d120, d121, d122 = X10 - X20, X11 - X21, X12 - X22
    d130, d131, d132 = X10 - X30, X11 - X31, X12 - X32
    d230, d231, d232 = X20 - X30, X21 - X31, X22 - X32
    a12 = d120 * d120 + d121 * d121 + d122 * d122
    a13 = d130 * d130 + d131 * d131 + d132 * d132
    a23 = d230 * d230 + d231 * d231 + d232 * d232
    b12 = y10 * y20 + y11 * y21 + y12 * y22
    b13 = y10 * y30 + y11 * y31 + y12 * y32
    b23 = y20 * y30 + y21 * y31 + y22 * y32
    zero = a12 * 0.0
    # D1 = a23 M12 - a12 M23, D2 = a23 M13 - a13 M23 (symmetric: 00, 01, 02, 11, 12, 22)
    p00, p01, p02, p11, p12, p22 = a23, -a23 * b12, zero, a23 - a12, a12 * b23, -a12
    q00, q01, q02, q11, q12, q22 = a23, zero, -a23 * b13, -a13, a13 * b23, a23 - a13
    j00, j01, j02, j11, j12, j22 = _sym_adj(p00, p01, p02, p11, p12, p22)
    k00, k01, k02, k11, k12, k22 = _sym_adj(q00, q01, q02, q11, q12, q22)
    c3 = q00 * k00 + q01 * k01 + q02 * k02
    c0 = p00 * j00 + p01 * j01 + p02 * j02
    c2 = _sym_dot(k00, k01, k02, k11, k12, k22, p00, p01, p02, p11, p12, p22)
    c1 = _sym_dot(j00, j01, j02, j11, j12, j22, q00, q01, q02, q11, q12, q22)
    scale = tl.abs(a12) + tl.abs(a13) + tl.abs(a23)
    cubic_ok = tl.abs(c3) > tl.full([], 1e-12, tl.float64) * (scale * scale * scale)
    c3s = tl.where(cubic_ok, c3, 1.0)
    g = _real_cubic_root(c2 / c3s, c1 / c3s, c0 / c3s)
    o00, o01, o02 = p00 + g * q00, p01 + g * q01, p02 + g * q02
    o11, o12, o22 = p11 + g * q11, p12 + g * q12, p22 + g * q22
    tr = o00 + o11 + o22
    pm = o00 * o11 - o01 * o01 + o00 * o22 - o02 * o02 + o11 * o22 - o12 * o12
    root = tl.sqrt(tl.maximum(tr * tr / 4.0 - pm, 0.0))
    sa, sb = tr / 2.0 + root, tr / 2.0 - root
    swap = tl.abs(sa) < tl.abs(sb)
    s1, s2 = tl.where(swap, sb, sa), tl.where(swap, sa, sb)
    e10, e11, e12 = _null_vector(o00 - s1, o01, o02, o11 - s1, o12, o22 - s1)
    e20, e21, e22 = _null_vector(o00 - s2, o01, o02, o11 - s2, o12, o22 - s2)
    indefinite = (pm < 0.0) & (tl.abs(s1) > 0.0)
    s = tl.sqrt(tl.maximum(tl.where(indefinite, -s2 / tl.where(tl.abs(s1) > 0.0, s1, 1.0), 0.0), 0.0))
    base_ok = indefinite & cubic_ok
    # rows of [d12, d13, d12 x d13]^-1 (columns): adjugate rows / det
    cx0, cx1, cx2 = _cross(d120, d121, d122, d130, d131, d132)
    i00, i01, i02 = _cross(d130, d131, d132, cx0, cx1, cx2)
    i10, i11, i12 = _cross(cx0, cx1, cx2, d120, d121, d122)
    det = d120 * i00 + d121 * i01 + d122 * i02
    det = tl.where(tl.abs(det) > tl.full([], 1e-300, tl.float64), det, 1.0)
    i00, i01, i02, i10, i11, i12 = i00 / det, i01 / det, i02 / det, i10 / det, i11 / det, i12 / det
    i20, i21, i22 = cx0 / det, cx1 / det, cx2 / det

    # The four candidates in p3p_lambda_twist's order (plane +, root 0), (+, 1), (-, 0), (-, 1); the first usable one
    # with the smallest 4th-point error wins (ties: the earlier, as torch's argmin). None usable: identity, not ok.
    one = zero + 1.0
    be, bu = zero, zero != zero
    z00, z01, z02, z10, z11, z12, z20, z21, z22 = one, zero, zero, zero, one, zero, zero, zero, one
    zt0, zt1, zt2 = zero, zero, zero
    for c in tl.static_range(4):
        be, bu, z00, z01, z02, z10, z11, z12, z20, z21, z22, zt0, zt1, zt2 = _p3p_try(
            e10, e11, e12, e20, e21, e22, s, a12, a13, a23, b12, b13, b23, base_ok, y10, y11, y12, y20, y21, y22,
            y30, y31, y32, X10, X11, X12, i00, i01, i02, i10, i11, i12, i20, i21, i22, X40, X41, X42, m40, m41,
            be, bu, z00, z01, z02, z10, z11, z12, z20, z21, z22, zt0, zt1, zt2, 1.0 - 2.0 * (c // 2), c % 2)
    return z00, z01, z02, z10, z11, z12, z20, z21, z22, zt0, zt1, zt2, bu


@triton.jit
def _draw(u_ptr, H, h, hm, k: tl.constexpr, nf, n):
    # draw k of a sample: uniform in [0, n - k) (as draw_distinct_samples: truncation, clamped to n - k - 1 >= 0)
    u = tl.load(u_ptr + k * H + h, mask=hm, other=0.0)
    return tl.minimum((u * (nf - k)).to(tl.int64), tl.maximum(n - k - 1, 0))


@triton.jit
def _gather(pts_ptr, m_ptr, row, hm):
    # object point (3) and normalised image point (2) of point index ``row`` (problem-major flat index)
    return (tl.load(pts_ptr + row * 6 + 0, mask=hm, other=0.0), tl.load(pts_ptr + row * 6 + 1, mask=hm, other=0.0),
            tl.load(pts_ptr + row * 6 + 2, mask=hm, other=0.0), tl.load(m_ptr + row * 2 + 0, mask=hm, other=0.0),
            tl.load(m_ptr + row * 2 + 1, mask=hm, other=0.0))  # fmt: skip


@triton.jit(do_not_specialize=["H", "Np"])
def _hypotheses_kernel(pts_ptr, m_ptr, K_ptr, n_ptr, act_ptr, u_ptr, R_ptr, t_ptr, ok_ptr, cnt_ptr, cost_ptr, H, Np,
                       thr2, BLOCK_H: tl.constexpr, BLOCK_J: tl.constexpr):  # fmt: skip
    a = tl.program_id(0)
    b = tl.load(act_ptr + a)
    h = tl.program_id(1) * BLOCK_H + tl.arange(0, BLOCK_H)
    hm = h < H
    n = tl.load(n_ptr + b)
    nf = n.to(tl.float64)
    # four distinct indices: each draw shifted past the earlier ones it reaches, in ascending order
    i0 = _draw(u_ptr, H, h, hm, 0, nf, n)
    r = _draw(u_ptr, H, h, hm, 1, nf, n)
    i1 = r + (r >= i0).to(tl.int64)
    lo, hi = tl.minimum(i0, i1), tl.maximum(i0, i1)
    r = _draw(u_ptr, H, h, hm, 2, nf, n)
    r = r + (r >= lo).to(tl.int64)
    i2 = r + (r >= hi).to(tl.int64)
    s0 = tl.minimum(tl.minimum(i0, i1), i2)
    s2 = tl.maximum(tl.maximum(i0, i1), i2)
    s1 = i0 + i1 + i2 - s0 - s2
    r = _draw(u_ptr, H, h, hm, 3, nf, n)
    r = r + (r >= s0).to(tl.int64)
    r = r + (r >= s1).to(tl.int64)
    i3 = r + (r >= s2).to(tl.int64)
    row = b * Np
    X10, X11, X12, m10, m11 = _gather(pts_ptr, m_ptr, row + i0, hm)
    X20, X21, X22, m20, m21 = _gather(pts_ptr, m_ptr, row + i1, hm)
    X30, X31, X32, m30, m31 = _gather(pts_ptr, m_ptr, row + i2, hm)
    X40, X41, X42, m40, m41 = _gather(pts_ptr, m_ptr, row + i3, hm)
    r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, ok = _p3p4(
        X10, X11, X12, X20, X21, X22, X30, X31, X32, X40, X41, X42, m10, m11, m20, m21, m30, m31, m40, m41)
    out = (a * H + h) * 9
    tl.store(R_ptr + out + 0, r00, mask=hm)
    tl.store(R_ptr + out + 1, r01, mask=hm)
    tl.store(R_ptr + out + 2, r02, mask=hm)
    tl.store(R_ptr + out + 3, r10, mask=hm)
    tl.store(R_ptr + out + 4, r11, mask=hm)
    tl.store(R_ptr + out + 5, r12, mask=hm)
    tl.store(R_ptr + out + 6, r20, mask=hm)
    tl.store(R_ptr + out + 7, r21, mask=hm)
    tl.store(R_ptr + out + 8, r22, mask=hm)
    tl.store(t_ptr + (a * H + h) * 3 + 0, t0, mask=hm)
    tl.store(t_ptr + (a * H + h) * 3 + 1, t1, mask=hm)
    tl.store(t_ptr + (a * H + h) * 3 + 2, t2, mask=hm)
    tl.store(ok_ptr + a * H + h, ok.to(tl.int8), mask=hm)

    # score_hypotheses: P = K [R | t] in float64, then float32; e^2 z^2 < thr^2 z^2 with z > 0
    kb = K_ptr + b * 9
    k00, k01, k02 = tl.load(kb + 0), tl.load(kb + 1), tl.load(kb + 2)
    k10, k11, k12 = tl.load(kb + 3), tl.load(kb + 4), tl.load(kb + 5)
    k20, k21, k22 = tl.load(kb + 6), tl.load(kb + 7), tl.load(kb + 8)
    P00 = (k00 * r00 + k01 * r10 + k02 * r20).to(tl.float32)[:, None]
    P01 = (k00 * r01 + k01 * r11 + k02 * r21).to(tl.float32)[:, None]
    P02 = (k00 * r02 + k01 * r12 + k02 * r22).to(tl.float32)[:, None]
    P03 = (k00 * t0 + k01 * t1 + k02 * t2).to(tl.float32)[:, None]
    P10 = (k10 * r00 + k11 * r10 + k12 * r20).to(tl.float32)[:, None]
    P11 = (k10 * r01 + k11 * r11 + k12 * r21).to(tl.float32)[:, None]
    P12 = (k10 * r02 + k11 * r12 + k12 * r22).to(tl.float32)[:, None]
    P13 = (k10 * t0 + k11 * t1 + k12 * t2).to(tl.float32)[:, None]
    P20 = (k20 * r00 + k21 * r10 + k22 * r20).to(tl.float32)[:, None]
    P21 = (k20 * r01 + k21 * r11 + k22 * r21).to(tl.float32)[:, None]
    P22 = (k20 * r02 + k21 * r12 + k22 * r22).to(tl.float32)[:, None]
    P23 = (k20 * t0 + k21 * t1 + k22 * t2).to(tl.float32)[:, None]
    cnt = tl.zeros([BLOCK_H], dtype=tl.int32)
    cost = tl.zeros([BLOCK_H], dtype=tl.float32)
    for j0 in range(0, Np, BLOCK_J):
        j = j0 + tl.arange(0, BLOCK_J)
        jm = j < Np
        base = pts_ptr + (row + j) * 6
        x0 = tl.load(base + 0, mask=jm, other=0.0).to(tl.float32)[None, :]
        x1 = tl.load(base + 1, mask=jm, other=0.0).to(tl.float32)[None, :]
        x2 = tl.load(base + 2, mask=jm, other=0.0).to(tl.float32)[None, :]
        uu = tl.load(base + 3, mask=jm, other=0.0).to(tl.float32)[None, :]
        vv = tl.load(base + 4, mask=jm, other=0.0).to(tl.float32)[None, :]
        valid = (tl.load(base + 5, mask=jm, other=0.0) > 0.5)[None, :]
        z = P20 * x0 + P21 * x1 + P22 * x2 + P23
        du = (P00 * x0 + P01 * x1 + P02 * x2 + P03) - uu * z
        dv = (P10 * x0 + P11 * x1 + P12 * x2 + P13) - vv * z
        e2z = du * du + dv * dv
        z2 = z * z
        inl = (e2z < thr2 * z2) & (z > 0.0) & valid
        cnt += tl.sum(inl.to(tl.int32), 1)
        cost += tl.sum(tl.where(valid, tl.where(inl, e2z / tl.where(inl, z2, 1.0), thr2), 0.0), 1)
    tl.store(cnt_ptr + a * H + h, cnt.to(tl.int64), mask=hm)
    tl.store(cost_ptr + a * H + h, cost, mask=hm)


@triton.jit
def _points(base_ptr, j, jm):
    # object point, pixel and validity of points j of one problem ([Np, 6] rows: X, uv, valid)
    p = base_ptr + j * 6
    return (tl.load(p + 0, mask=jm, other=0.0), tl.load(p + 1, mask=jm, other=0.0), tl.load(p + 2, mask=jm, other=0.0),
            tl.load(p + 3, mask=jm, other=0.0), tl.load(p + 4, mask=jm, other=0.0),
            (tl.load(p + 5, mask=jm, other=0.0) > 0.5) & jm)  # fmt: skip


@triton.jit
def _residual(r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, x0, x1, x2, a00, a01, a10, a11, cx, cy, u, v):
    # pnp_batched._project + _residuals: camera point, in front (z > 1e-9), 1/z (0 behind), normalised point, residual
    px = r00 * x0 + r01 * x1 + r02 * x2 + t0
    py = r10 * x0 + r11 * x1 + r12 * x2 + t1
    pz = r20 * x0 + r21 * x1 + r22 * x2 + t2
    front = pz > tl.full([], 1e-9, tl.float64)
    iz = tl.where(front, 1.0 / tl.where(front, pz, 1.0), 0.0)
    xn, yn = px * iz, py * iz
    ru = (xn * a00 + yn * a01) + (cx - u)
    rv = (xn * a10 + yn * a11) + (cy - v)
    return px, py, pz, front, iz, xn, yn, ru, rv


@triton.jit
def _pixel_residual(r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, x0, x1, x2, a00, a01, a10, a11, cx, cy,
                    u, v):
    # (in front, residual u, residual v) of _residual
    px, py, pz, front, iz, xn, yn, ru, rv = _residual(r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2,
                                                      x0, x1, x2, a00, a01, a10, a11, cx, cy, u, v)  # fmt: skip
    return front, ru, rv


@triton.jit
def _lm_cost(base_ptr, inl_ptr, Np, enough, r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2,
             a00, a01, a10, a11, cx, cy, BLOCK_N: tl.constexpr):  # fmt: skip
    # refine_lm's cost: squared residuals of the weighted points; a weighted point behind the camera costs 1e12
    total = tl.zeros([], tl.float64)
    for j0 in range(0, Np, BLOCK_N):
        j = j0 + tl.arange(0, BLOCK_N)
        jm = j < Np
        x0, x1, x2, u, v, valid = _points(base_ptr, j, jm)
        w = (tl.load(inl_ptr + j, mask=jm, other=0) != 0) & enough & jm
        front, ru, rv = _pixel_residual(r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, x0, x1, x2,
                                         a00, a01, a10, a11, cx, cy, u, v)
        c = tl.where(w, ru * ru + rv * rv, 0.0)
        total += tl.sum(tl.where(front | (~w), c, tl.full([], 1e12, tl.float64)), 0)
    return total


@triton.jit
def _count_inliers(base_ptr, inl_ptr, Np, r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2,
                   a00, a01, a10, a11, cx, cy, thr, STORE: tl.constexpr, BLOCK_N: tl.constexpr):  # fmt: skip
    # points within thr px in front of the camera; STORE: write them as the candidate's inlier set
    cnt = tl.zeros([], tl.int32)
    for j0 in range(0, Np, BLOCK_N):
        j = j0 + tl.arange(0, BLOCK_N)
        jm = j < Np
        x0, x1, x2, u, v, valid = _points(base_ptr, j, jm)
        front, ru, rv = _pixel_residual(r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, x0, x1, x2,
                                         a00, a01, a10, a11, cx, cy, u, v)
        new = front & (tl.sqrt(ru * ru + rv * rv) < thr) & valid
        cnt += tl.sum(new.to(tl.int32), 0)
        if STORE:
            tl.store(inl_ptr + j, new.to(tl.int8), mask=jm)
    return cnt


@triton.jit
def _cayley_mul(w0, w1, w2, r00, r01, r02, r10, r11, r12, r20, r21, r22):
    # cayley(w) @ R, cayley(w) = ((1 - c.c) I + 2 c c^T + 2 [c]x) / (1 + c.c), c = w / 2 (pnp_batched._cayley)
    c0, c1, c2 = 0.5 * w0, 0.5 * w1, 0.5 * w2
    cc = c0 * c0 + c1 * c1 + c2 * c2
    d = 1.0 + cc
    m = 1.0 - cc
    q00, q01, q02 = (m + 2.0 * c0 * c0) / d, 2.0 * (c0 * c1 - c2) / d, 2.0 * (c0 * c2 + c1) / d
    q10, q11, q12 = 2.0 * (c1 * c0 + c2) / d, (m + 2.0 * c1 * c1) / d, 2.0 * (c1 * c2 - c0) / d
    q20, q21, q22 = 2.0 * (c2 * c0 - c1) / d, 2.0 * (c2 * c1 + c0) / d, (m + 2.0 * c2 * c2) / d
    return (q00 * r00 + q01 * r10 + q02 * r20, q00 * r01 + q01 * r11 + q02 * r21, q00 * r02 + q01 * r12 + q02 * r22,
            q10 * r00 + q11 * r10 + q12 * r20, q10 * r01 + q11 * r11 + q12 * r21, q10 * r02 + q11 * r12 + q12 * r22,
            q20 * r00 + q21 * r10 + q22 * r20, q20 * r01 + q21 * r11 + q22 * r21, q20 * r02 + q21 * r12 + q22 * r22)


@triton.jit(do_not_specialize=["Np", "k_lo", "min_inl", "iters"])
def _lo_kernel(pts_ptr, K_ptr, R_ptr, t_ptr, inl_ptr, cand_ptr, msac_ptr, mok_ptr, Np, k_lo, thr, min_inl, iters,
               INIT: tl.constexpr, ROUND: tl.constexpr, FINAL: tl.constexpr, BLOCK_N: tl.constexpr):  # fmt: skip
    c = tl.program_id(0)
    b = c // k_lo
    base = pts_ptr + b * Np * 6
    inl = inl_ptr + c * Np
    kb = K_ptr + b * 9
    a00, a01, cx = tl.load(kb + 0), tl.load(kb + 1), tl.load(kb + 2)
    a10, a11, cy = tl.load(kb + 3), tl.load(kb + 4), tl.load(kb + 5)
    r00, r01, r02 = tl.load(R_ptr + c * 9 + 0), tl.load(R_ptr + c * 9 + 1), tl.load(R_ptr + c * 9 + 2)
    r10, r11, r12 = tl.load(R_ptr + c * 9 + 3), tl.load(R_ptr + c * 9 + 4), tl.load(R_ptr + c * 9 + 5)
    r20, r21, r22 = tl.load(R_ptr + c * 9 + 6), tl.load(R_ptr + c * 9 + 7), tl.load(R_ptr + c * 9 + 8)
    t0, t1, t2 = tl.load(t_ptr + c * 3 + 0), tl.load(t_ptr + c * 3 + 1), tl.load(t_ptr + c * 3 + 2)
    thr64 = tl.full([], 1.0, tl.float64) * thr  # a float argument is float32 (a Python float in the interpreter)
    cand = tl.load(cand_ptr + c) != 0
    if INIT:  # the candidate's inliers at its hypothesis (none for an empty slot)
        for j0 in range(0, Np, BLOCK_N):
            j = j0 + tl.arange(0, BLOCK_N)
            jm = j < Np
            x0, x1, x2, u, v, valid = _points(base, j, jm)
            front, ru, rv = _pixel_residual(r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, x0, x1, x2,
                                             a00, a01, a10, a11, cx, cy, u, v)
            new = front & (tl.sqrt(ru * ru + rv * rv) < thr64) & valid & cand
            tl.store(inl + j, new.to(tl.int8), mask=jm)
    if ROUND:  # one refit round of the driver: LM on the inliers (if enough), kept if sane, then new inliers
        cnt = tl.zeros([], tl.int32)
        for j0 in range(0, Np, BLOCK_N):
            j = j0 + tl.arange(0, BLOCK_N)
            cnt += tl.sum((tl.load(inl + j, mask=j < Np, other=0) != 0).to(tl.int32), 0)
        enough = cnt >= min_inl
        s00, s01, s02, s10, s11, s12, s20, s21, s22, st0, st1, st2 = (
            r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2)  # the pose before the round
        lam = tl.full([], 1e-3, tl.float64)
        cost = _lm_cost(base, inl, Np, enough, r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2,
                        a00, a01, a10, a11, cx, cy, BLOCK_N)  # fmt: skip
        for _it in range(iters):
            zero = tl.zeros([], tl.float64)
            h00 = zero
            h10 = zero
            h11 = zero
            h20 = zero
            h21 = zero
            h22 = zero
            h30 = zero
            h31 = zero
            h32 = zero
            h33 = zero
            h40 = zero
            h41 = zero
            h42 = zero
            h43 = zero
            h44 = zero
            h50 = zero
            h51 = zero
            h52 = zero
            h53 = zero
            h54 = zero
            h55 = zero
            g0 = zero
            g1 = zero
            g2 = zero
            g3 = zero
            g4 = zero
            g5 = zero
            for j0 in range(0, Np, BLOCK_N):
                j = j0 + tl.arange(0, BLOCK_N)
                jm = j < Np
                x0, x1, x2, u, v, valid = _points(base, j, jm)
                w = (tl.load(inl + j, mask=jm, other=0) != 0) & enough & jm
                px, py, pz, front, iz, xn, yn, ru, rv = _residual(r00, r01, r02, r10, r11, r12, r20, r21, r22,
                                                                  t0, t1, t2, x0, x1, x2, a00, a01, a10, a11, cx, cy,
                                                                  u, v)  # fmt: skip
                wz = tl.where(w & (iz > 0.0), iz, 0.0)  # d r / d p = (1/z) [A | -A xy], zero off the weighted points
                gu0, gu1, gu2 = a00 * wz, a01 * wz, -(xn * a00 + yn * a01) * wz
                gv0, gv1, gv2 = a10 * wz, a11 * wz, -(xn * a10 + yn * a11) * wz
                q0, q1, q2 = px - t0, py - t1, pz - t2  # R X: d r / d omega = q x (d r / d p)
                ju0, ju1, ju2 = _cross(q0, q1, q2, gu0, gu1, gu2)
                jv0, jv1, jv2 = _cross(q0, q1, q2, gv0, gv1, gv2)
                ju3, ju4, ju5 = gu0, gu1, gu2
                jv3, jv4, jv5 = gv0, gv1, gv2
                h00 += tl.sum(ju0 * ju0 + jv0 * jv0, 0)
                h10 += tl.sum(ju1 * ju0 + jv1 * jv0, 0)
                h11 += tl.sum(ju1 * ju1 + jv1 * jv1, 0)
                h20 += tl.sum(ju2 * ju0 + jv2 * jv0, 0)
                h21 += tl.sum(ju2 * ju1 + jv2 * jv1, 0)
                h22 += tl.sum(ju2 * ju2 + jv2 * jv2, 0)
                h30 += tl.sum(ju3 * ju0 + jv3 * jv0, 0)
                h31 += tl.sum(ju3 * ju1 + jv3 * jv1, 0)
                h32 += tl.sum(ju3 * ju2 + jv3 * jv2, 0)
                h33 += tl.sum(ju3 * ju3 + jv3 * jv3, 0)
                h40 += tl.sum(ju4 * ju0 + jv4 * jv0, 0)
                h41 += tl.sum(ju4 * ju1 + jv4 * jv1, 0)
                h42 += tl.sum(ju4 * ju2 + jv4 * jv2, 0)
                h43 += tl.sum(ju4 * ju3 + jv4 * jv3, 0)
                h44 += tl.sum(ju4 * ju4 + jv4 * jv4, 0)
                h50 += tl.sum(ju5 * ju0 + jv5 * jv0, 0)
                h51 += tl.sum(ju5 * ju1 + jv5 * jv1, 0)
                h52 += tl.sum(ju5 * ju2 + jv5 * jv2, 0)
                h53 += tl.sum(ju5 * ju3 + jv5 * jv3, 0)
                h54 += tl.sum(ju5 * ju4 + jv5 * jv4, 0)
                h55 += tl.sum(ju5 * ju5 + jv5 * jv5, 0)
                g0 += tl.sum(ju0 * ru + jv0 * rv, 0)
                g1 += tl.sum(ju1 * ru + jv1 * rv, 0)
                g2 += tl.sum(ju2 * ru + jv2 * rv, 0)
                g3 += tl.sum(ju3 * ru + jv3 * rv, 0)
                g4 += tl.sum(ju4 * ru + jv4 * rv, 0)
                g5 += tl.sum(ju5 * ru + jv5 * rv, 0)
            eps = tl.full([], 1e-12, tl.float64)
            d0, d1, d2, d3, d4, d5, good = _cholesky6(
                h00 * (1.0 + lam) + eps, h10, h11 * (1.0 + lam) + eps, h20, h21, h22 * (1.0 + lam) + eps,
                h30, h31, h32, h33 * (1.0 + lam) + eps, h40, h41, h42, h43, h44 * (1.0 + lam) + eps,
                h50, h51, h52, h53, h54, h55 * (1.0 + lam) + eps, -g0, -g1, -g2, -g3, -g4, -g5)
            good = good & _finite(d0) & _finite(d1) & _finite(d2) & _finite(d3) & _finite(d4) & _finite(d5)
            d0, d1, d2 = tl.where(good, d0, 0.0), tl.where(good, d1, 0.0), tl.where(good, d2, 0.0)
            d3, d4, d5 = tl.where(good, d3, 0.0), tl.where(good, d4, 0.0), tl.where(good, d5, 0.0)
            n00, n01, n02, n10, n11, n12, n20, n21, n22 = _cayley_mul(d0, d1, d2, r00, r01, r02, r10, r11, r12,
                                                                      r20, r21, r22)  # fmt: skip
            nt0, nt1, nt2 = t0 + d3, t1 + d4, t2 + d5
            cost_n = _lm_cost(base, inl, Np, enough, n00, n01, n02, n10, n11, n12, n20, n21, n22, nt0, nt1, nt2,
                              a00, a01, a10, a11, cx, cy, BLOCK_N)  # fmt: skip
            acc = good & (cost_n < cost)
            r00, r01, r02 = tl.where(acc, n00, r00), tl.where(acc, n01, r01), tl.where(acc, n02, r02)
            r10, r11, r12 = tl.where(acc, n10, r10), tl.where(acc, n11, r11), tl.where(acc, n12, r12)
            r20, r21, r22 = tl.where(acc, n20, r20), tl.where(acc, n21, r21), tl.where(acc, n22, r22)
            t0, t1, t2 = tl.where(acc, nt0, t0), tl.where(acc, nt1, t1), tl.where(acc, nt2, t2)
            cost = tl.where(acc, cost_n, cost)
            lam = tl.where(acc, tl.maximum(lam * tl.full([], 0.1, tl.float64), tl.full([], 1e-9, tl.float64)),
                           tl.minimum(lam * 10.0, tl.full([], 1e9, tl.float64)))  # fmt: skip
        keep = enough & (t2 > 0.0) & _finite(t0) & _finite(t1) & _finite(t2)
        keep = keep & _finite(r00) & _finite(r01) & _finite(r02) & _finite(r10) & _finite(r11) & _finite(r12)
        keep = keep & _finite(r20) & _finite(r21) & _finite(r22)
        r00, r01, r02 = tl.where(keep, r00, s00), tl.where(keep, r01, s01), tl.where(keep, r02, s02)
        r10, r11, r12 = tl.where(keep, r10, s10), tl.where(keep, r11, s11), tl.where(keep, r12, s12)
        r20, r21, r22 = tl.where(keep, r20, s20), tl.where(keep, r21, s21), tl.where(keep, r22, s22)
        t0, t1, t2 = tl.where(keep, t0, st0), tl.where(keep, t1, st1), tl.where(keep, t2, st2)
        # the new inlier set replaces the old one only if it is large enough
        n_new = _count_inliers(base, inl, Np, r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2,
                               a00, a01, a10, a11, cx, cy, thr64, False, BLOCK_N)  # fmt: skip
        if n_new >= min_inl:
            _count_inliers(base, inl, Np, r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2,
                           a00, a01, a10, a11, cx, cy, thr64, True, BLOCK_N)  # fmt: skip
        tl.store(R_ptr + c * 9 + 0, r00)
        tl.store(R_ptr + c * 9 + 1, r01)
        tl.store(R_ptr + c * 9 + 2, r02)
        tl.store(R_ptr + c * 9 + 3, r10)
        tl.store(R_ptr + c * 9 + 4, r11)
        tl.store(R_ptr + c * 9 + 5, r12)
        tl.store(R_ptr + c * 9 + 6, r20)
        tl.store(R_ptr + c * 9 + 7, r21)
        tl.store(R_ptr + c * 9 + 8, r22)
        tl.store(t_ptr + c * 3 + 0, t0)
        tl.store(t_ptr + c * 3 + 1, t1)
        tl.store(t_ptr + c * 3 + 2, t2)
    if FINAL:  # MSAC cost at the final pose (sum over valid points of min(e, thr)^2), usable if enough inliers
        msac = tl.zeros([], tl.float64)
        cnt = tl.zeros([], tl.int32)
        for j0 in range(0, Np, BLOCK_N):
            j = j0 + tl.arange(0, BLOCK_N)
            jm = j < Np
            x0, x1, x2, u, v, valid = _points(base, j, jm)
            front, ru, rv = _pixel_residual(r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2, x0, x1, x2,
                                             a00, a01, a10, a11, cx, cy, u, v)
            e = tl.where(front, tl.minimum(tl.sqrt(ru * ru + rv * rv), thr64), thr64)
            msac += tl.sum(tl.where(valid, e * e, 0.0), 0)
            cnt += tl.sum((tl.load(inl + j, mask=jm, other=0) != 0).to(tl.int32), 0)
        tl.store(msac_ptr + c, msac)
        tl.store(mok_ptr + c, (cand & (cnt >= min_inl)).to(tl.int8))


def hypotheses(pts: Tensor, m: Tensor, K: Tensor, n: Tensor, active: Tensor, uniforms: Tensor, threshold: float
               ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """One RANSAC round of P3P-4 hypotheses, drawn and scored.

    pts [B, Np, 6] float64 (X mm, uv px, valid; valid points first), m [B, Np, 2] float64 normalised image points,
    K [B, 3, 3] float64, n [B] int64 valid points, active [A] int64 problems of this round, uniforms [4, H] float64.
    Returns (R [A, H, 3, 3], t [A, H, 3], ok [A, H] bool, counts [A, H] int64, cost [A, H] float32), as
    ``p3p4_poses`` on ``draw_distinct_samples`` and ``score_hypotheses`` at ``threshold`` px.
    """
    A, H = int(active.shape[0]), int(uniforms.shape[1])
    Np = int(pts.shape[1])
    dev = pts.device
    R = torch.empty(A, H, 3, 3, dtype=torch.float64, device=dev)
    t = torch.empty(A, H, 3, dtype=torch.float64, device=dev)
    ok = torch.empty(A, H, dtype=torch.int8, device=dev)
    counts = torch.empty(A, H, dtype=torch.int64, device=dev)
    cost = torch.empty(A, H, dtype=torch.float32, device=dev)
    if A and H:
        _hypotheses_kernel[(A, triton.cdiv(H, _BLOCK_H))](
            pts.contiguous(), m.contiguous(), K.contiguous(), n.contiguous(), active.contiguous(),
            uniforms.contiguous(), R, t, ok, counts, cost, H, Np, float(threshold) ** 2,
            BLOCK_H=_BLOCK_H, BLOCK_J=_BLOCK_J)  # fmt: skip
    return R, t, ok.bool(), counts, cost


def local_optimisation(pts: Tensor, K: Tensor, R: Tensor, t: Tensor, cand: Tensor, k_lo: int, threshold: float,
                       min_inliers: int, lo_iterations: Sequence[int] | None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The LO stage of the driver for C = B * k_lo candidates (problem-major).

    pts [B, Np, 6], K [B, 3, 3] as in :func:`hypotheses`; R [C, 3, 3], t [C, 3] float64 the candidates, cand [C] bool
    (the slot holds a hypothesis). lo_iterations: LM iterations of each refit round (None: no refit).
    Returns (R [C, 3, 3], t [C, 3], inliers [C, Np] bool, msac [C] float64, inf where the candidate has fewer than
    ``min_inliers`` inliers or is empty).
    """
    C, Np = int(R.shape[0]), int(pts.shape[1])
    dev = pts.device
    R = R.contiguous().clone()
    t = t.contiguous().clone()
    inl = torch.empty(C, Np, dtype=torch.int8, device=dev)
    msac = torch.empty(C, dtype=torch.float64, device=dev)
    mok = torch.empty(C, dtype=torch.int8, device=dev)
    rounds = list(lo_iterations) if lo_iterations else []
    pts, K, cand8 = pts.contiguous(), K.contiguous(), cand.to(torch.int8).contiguous()
    steps = [(r == 0, True, r == len(rounds) - 1, int(it)) for r, it in enumerate(rounds)] or [(True, False, True, 0)]
    for init, do_round, final, iters in steps:
        _lo_kernel[(C,)](pts, K, R, t, inl, cand8, msac, mok, Np, int(k_lo), float(threshold), int(min_inliers),
                         iters, INIT=init, ROUND=do_round, FINAL=final, BLOCK_N=_BLOCK_N)  # fmt: skip
    msac = torch.where(mok.bool(), msac, torch.full_like(msac, float("inf")))
    return R, t, inl.bool(), msac
