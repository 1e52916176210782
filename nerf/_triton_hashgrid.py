"""Triton kernels for the hash grid (CUDA only). Imported lazily by ``hashgrid.py``: importing this module imports
triton, which is not installed on CPU machines.

One program handles BLOCK points of one level (grid = [cdiv(N, BLOCK), L]) as tcnn does, so only one level's table
is hot in L2 at a time. Index arithmetic is uint32 exactly as tcnn's (wrapping multiply by the primes); hash levels
always have a power-of-two size (T), so their modulo is a mask. Backward scatters w * dL/dy with atomic adds into an
fp32 buffer (also for an fp16 table: half-precision atomics lose too much), cast to the table dtype at the end; when
the positions need a gradient (camera refinement), it also writes dL/dx per level (sum_c <dL/dy, v_c> dw_c/dx, as the
torch reference differentiates it) into an [L, N, 3] buffer that is summed over the levels (no atomics).
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch import Tensor

__all__ = ["hash_grid_triton"]

_BLOCK_FWD = 256
_BLOCK_BWD = 256


@triton.jit
def _corner_entry(cx, cy, cz, res, size, dense):
    # cx, cy, cz: int32 [BLOCK] corner vertex coordinates (>= 0); res, size, dense: int32 scalars of this level.
    ux = cx.to(tl.uint32)
    uy = cy.to(tl.uint32)
    uz = cz.to(tl.uint32)
    ures = res.to(tl.uint32)
    usize = size.to(tl.uint32)
    d = (ux + uy * ures + uz * (ures * ures)) % usize
    h = (ux ^ (uy * 2654435761) ^ (uz * 805459861)) & (usize - 1)
    return tl.where(dense != 0, d, h).to(tl.int32)


@triton.jit
def _hash_grid_fwd(
    x_ptr, table_ptr, out_ptr, scale_ptr, res_ptr, size_ptr, off_ptr, dense_ptr, N,
    L: tl.constexpr, F: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    pid = tl.program_id(0)
    lvl = tl.program_id(1)
    rows = pid * BLOCK + tl.arange(0, BLOCK)
    m = rows < N
    x = tl.load(x_ptr + rows * 3 + 0, mask=m, other=0.0)
    y = tl.load(x_ptr + rows * 3 + 1, mask=m, other=0.0)
    z = tl.load(x_ptr + rows * 3 + 2, mask=m, other=0.0)
    scale = tl.load(scale_ptr + lvl)
    res = tl.load(res_ptr + lvl)
    size = tl.load(size_ptr + lvl)
    off = tl.load(off_ptr + lvl)
    dense = tl.load(dense_ptr + lvl)
    px = tl.fma(x, scale, 0.5)  # tcnn: fmaf(scale, x, 0.5), one rounding
    py = tl.fma(y, scale, 0.5)
    pz = tl.fma(z, scale, 0.5)
    fx = tl.floor(px)
    fy = tl.floor(py)
    fz = tl.floor(pz)
    gx = fx.to(tl.int32)
    gy = fy.to(tl.int32)
    gz = fz.to(tl.int32)
    wx = px - fx
    wy = py - fy
    wz = pz - fz
    feat = tl.arange(0, F)
    acc = tl.zeros([BLOCK, F], dtype=tl.float32)
    for c in tl.static_range(8):
        bx = c & 1
        by = (c >> 1) & 1
        bz = (c >> 2) & 1
        w = (wx * bx + (1.0 - wx) * (1 - bx)) * (wy * by + (1.0 - wy) * (1 - by)) * (wz * bz + (1.0 - wz) * (1 - bz))
        e = _corner_entry(gx + bx, gy + by, gz + bz, res, size, dense)
        v = tl.load(table_ptr + ((off + e) * F)[:, None] + feat[None, :], mask=m[:, None], other=0.0)
        acc += w[:, None] * v.to(tl.float32)
    out_ptrs = out_ptr + rows[:, None] * (L * F) + lvl * F + feat[None, :]
    tl.store(out_ptrs, acc.to(out_ptr.dtype.element_ty), mask=m[:, None])


@triton.jit
def _hash_grid_bwd(
    x_ptr, gout_ptr, gtable_ptr, table_ptr, gx_ptr, scale_ptr, res_ptr, size_ptr, off_ptr, dense_ptr, N,
    L: tl.constexpr, F: tl.constexpr, BLOCK: tl.constexpr, NEED_TABLE: tl.constexpr, NEED_X: tl.constexpr,
):  # fmt: skip
    pid = tl.program_id(0)
    lvl = tl.program_id(1)
    rows = pid * BLOCK + tl.arange(0, BLOCK)
    m = rows < N
    x = tl.load(x_ptr + rows * 3 + 0, mask=m, other=0.0)
    y = tl.load(x_ptr + rows * 3 + 1, mask=m, other=0.0)
    z = tl.load(x_ptr + rows * 3 + 2, mask=m, other=0.0)
    scale = tl.load(scale_ptr + lvl)
    res = tl.load(res_ptr + lvl)
    size = tl.load(size_ptr + lvl)
    off = tl.load(off_ptr + lvl)
    dense = tl.load(dense_ptr + lvl)
    px = tl.fma(x, scale, 0.5)  # tcnn: fmaf(scale, x, 0.5), one rounding
    py = tl.fma(y, scale, 0.5)
    pz = tl.fma(z, scale, 0.5)
    fx = tl.floor(px)
    fy = tl.floor(py)
    fz = tl.floor(pz)
    gx = fx.to(tl.int32)
    gy = fy.to(tl.int32)
    gz = fz.to(tl.int32)
    wx = px - fx
    wy = py - fy
    wz = pz - fz
    feat = tl.arange(0, F)
    g = tl.load(gout_ptr + rows[:, None] * (L * F) + lvl * F + feat[None, :], mask=m[:, None], other=0.0)
    g = g.to(tl.float32)
    dx = tl.zeros([BLOCK], dtype=tl.float32)
    dy = tl.zeros([BLOCK], dtype=tl.float32)
    dz = tl.zeros([BLOCK], dtype=tl.float32)
    for c in tl.static_range(8):
        bx = c & 1
        by = (c >> 1) & 1
        bz = (c >> 2) & 1
        ux = wx * bx + (1.0 - wx) * (1 - bx)
        uy = wy * by + (1.0 - wy) * (1 - by)
        uz = wz * bz + (1.0 - wz) * (1 - bz)
        e = _corner_entry(gx + bx, gy + by, gz + bz, res, size, dense)
        ptrs = ((off + e) * F)[:, None] + feat[None, :]
        if NEED_TABLE:
            tl.atomic_add(gtable_ptr + ptrs, (ux * uy * uz)[:, None] * g, mask=m[:, None])
        if NEED_X:
            gv = tl.sum(g * tl.load(table_ptr + ptrs, mask=m[:, None], other=0.0).to(tl.float32), axis=1)  # [BLOCK]
            dx += gv * (2 * bx - 1) * uy * uz
            dy += gv * (2 * by - 1) * ux * uz
            dz += gv * (2 * bz - 1) * ux * uy
    if NEED_X:  # d frac / d x = scale
        base = gx_ptr + lvl * N * 3 + rows * 3
        tl.store(base + 0, dx * scale, mask=m)
        tl.store(base + 1, dy * scale, mask=m)
        tl.store(base + 2, dz * scale, mask=m)


class _HashGridTriton(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, table: Tensor, meta: tuple[Tensor, ...], out_dtype: torch.dtype) -> Tensor:
        N = x.shape[0]
        L = meta[0].numel()
        F = table.shape[1]
        out = torch.empty(N, L * F, device=x.device, dtype=out_dtype)
        if N > 0:
            grid = (triton.cdiv(N, _BLOCK_FWD), L)
            _hash_grid_fwd[grid](x, table, out, *meta, N, L=L, F=F, BLOCK=_BLOCK_FWD, num_warps=4)
        ctx.save_for_backward(x, table)
        ctx.meta = meta
        ctx.table_shape = table.shape
        ctx.table_dtype = table.dtype
        return out

    @staticmethod
    def backward(ctx, gout: Tensor):
        x, table = ctx.saved_tensors
        meta = ctx.meta
        N = x.shape[0]
        L = meta[0].numel()
        F = ctx.table_shape[1]
        need_x, need_table = bool(ctx.needs_input_grad[0]), bool(ctx.needs_input_grad[1])
        gtable = torch.zeros(ctx.table_shape, device=x.device, dtype=torch.float32) if need_table else None
        gx = torch.zeros(L, N, 3, device=x.device, dtype=torch.float32) if need_x else None
        if N > 0 and (need_x or need_table):
            grid = (triton.cdiv(N, _BLOCK_BWD), L)
            dummy = x  # an unused pointer argument (the constexpr flag compiles its use out)
            _hash_grid_bwd[grid](x, gout.contiguous(), gtable if need_table else dummy, table,
                                 gx if need_x else dummy, *meta, N, L=L, F=F, BLOCK=_BLOCK_BWD,
                                 NEED_TABLE=need_table, NEED_X=need_x, num_warps=4)  # fmt: skip
        return (None if gx is None else gx.sum(0), None if gtable is None else gtable.to(ctx.table_dtype), None,
                None)  # fmt: skip


def hash_grid_triton(x: Tensor, table: Tensor, meta: tuple[Tensor, ...], out_dtype: torch.dtype) -> Tensor:
    """x: [N, 3] float32 contiguous in [0, 1]; table: [n_entries, F] (a view of the parameter); meta: per-level
    (scale f32, resolution i32, size i32, offset i32, dense i32) tensors on x's device. CUDA tensors (CPU tensors
    only under TRITON_INTERPRET=1, for tests)."""
    F = table.shape[1]
    if F & (F - 1):
        raise ValueError(f"hash_grid_triton: features per level must be a power of two, got {F}")
    L = meta[0].numel()
    if x.shape[0] * L * F >= 2**31:
        raise ValueError(f"hash_grid_triton: {x.shape[0]} points x {L * F} outputs overflows 32-bit offsets; chunk")
    return _HashGridTriton.apply(x, table, meta, out_dtype)
