"""Triton kernels for ``march_rays`` (CUDA only). Imported lazily by ``sampling.py``: importing this module imports
triton, which is not installed on CPU machines.

The torch sampler materialises every ray's lattice over the occupied region ([rays, steps] positions, occupancy
lookups, one ``nonzero``) and then, per early-termination round, masks the whole packed list of occupied samples.
Here one program walks BLOCK rays along their lattices in registers: ``_count`` counts each ray's occupied samples,
``_write`` stores the lattice steps of the samples whose per-ray rank lies in one round's window. Nothing of size
rays x steps is ever stored, and a round only touches the samples it evaluates.

Same samples as the torch sampler, bit for bit: the same float32 operations in the same order (t = t_near +
(k0 + j + 1/2) dt, x = o + t d, cell = int((x + 1) * R/2) clamped), with fused multiply-adds off.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch import Tensor

__all__ = ["count_occupied", "write_occupied"]

_BLOCK = 128


@triton.jit
def _occupied(o_ptr, d_ptr, tn, tf, dt, k0, r, j, m, bits_ptr, R, DENSE: tl.constexpr):
    # Lattice sample j of rays r (from step k0 on): before t_far and, with a grid, inside the box in an occupied
    # cell (DENSE: no grid, every sample before t_far).
    t = tn + (k0 + (j + 0.5)) * dt
    x = tl.load(o_ptr + r * 3 + 0, mask=m, other=0.0) + t * tl.load(d_ptr + r * 3 + 0, mask=m, other=0.0)
    y = tl.load(o_ptr + r * 3 + 1, mask=m, other=0.0) + t * tl.load(d_ptr + r * 3 + 1, mask=m, other=0.0)
    z = tl.load(o_ptr + r * 3 + 2, mask=m, other=0.0) + t * tl.load(d_ptr + r * 3 + 2, mask=m, other=0.0)
    if DENSE:
        return (t < tf) & m
    inside = (tl.abs(x) < 1.0) & (tl.abs(y) < 1.0) & (tl.abs(z) < 1.0) & (t < tf) & m
    half = 0.5 * R
    ix = tl.minimum(tl.maximum((x + 1.0) * half, 0.0), R - 1.0).to(tl.int32)
    iy = tl.minimum(tl.maximum((y + 1.0) * half, 0.0), R - 1.0).to(tl.int32)
    iz = tl.minimum(tl.maximum((z + 1.0) * half, 0.0), R - 1.0).to(tl.int32)
    occ = tl.load(bits_ptr + (ix * R + iy) * R + iz, mask=inside, other=0)
    return inside & (occ != 0)


# Sizes and ranks change every call: one compiled kernel for all of them (Triton would otherwise specialise on
# divisibility by 16 and compile again in the middle of a timed training run).
@triton.jit(do_not_specialize=["n_rays", "n_cols"])
def _count(o_ptr, d_ptr, tn_ptr, tf_ptr, dt_ptr, k0_ptr, count_ptr, n_rays, n_cols, bits_ptr, R,
           DENSE: tl.constexpr, BLOCK: tl.constexpr):  # fmt: skip
    r = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    m = r < n_rays
    tn = tl.load(tn_ptr + r, mask=m, other=0.0)
    tf = tl.load(tf_ptr + r, mask=m, other=0.0)
    dt = tl.load(dt_ptr + r, mask=m, other=0.0)
    k0 = tl.load(k0_ptr + r, mask=m, other=0.0)
    cnt = tl.zeros([BLOCK], dtype=tl.int32)
    for j in range(0, n_cols):
        cnt += _occupied(o_ptr, d_ptr, tn, tf, dt, k0, r, j, m, bits_ptr, R, DENSE).to(tl.int32)
    tl.store(count_ptr + r, cnt, mask=m)


@triton.jit(do_not_specialize=["n_rays", "n_cols", "rank_lo"])
def _write(o_ptr, d_ptr, tn_ptr, tf_ptr, dt_ptr, k0_ptr, want_ptr, offset_ptr, step_ptr, n_rays, n_cols, rank_lo,
           bits_ptr, R, DENSE: tl.constexpr, BLOCK: tl.constexpr):  # fmt: skip
    r = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    want = tl.load(want_ptr + r, mask=r < n_rays, other=0)  # samples to write: ranks rank_lo .. rank_lo + want - 1
    m = (r < n_rays) & (want > 0)
    tn = tl.load(tn_ptr + r, mask=m, other=0.0)
    tf = tl.load(tf_ptr + r, mask=m, other=0.0)
    dt = tl.load(dt_ptr + r, mask=m, other=0.0)
    k0 = tl.load(k0_ptr + r, mask=m, other=0.0)
    base = tl.load(offset_ptr + r, mask=m, other=0)
    k0i = k0.to(tl.int32)
    rank = tl.zeros([BLOCK], dtype=tl.int32)
    for j in range(0, n_cols):
        hit = _occupied(o_ptr, d_ptr, tn, tf, dt, k0, r, j, m, bits_ptr, R, DENSE)
        slot = rank - rank_lo
        tl.store(step_ptr + base + slot, k0i + j, mask=hit & (slot >= 0) & (slot < want))
        rank += hit.to(tl.int32)


def _args(origins: Tensor, dirs: Tensor, t_near: Tensor, t_far: Tensor, dt: Tensor, k0: Tensor | None):
    n = origins.shape[0]
    if k0 is None:
        k0 = torch.zeros(n, device=origins.device, dtype=torch.float32)
    return [x.float().contiguous() for x in (origins, dirs, t_near, t_far, dt, k0)]


def _bits(bits: Tensor | None, device: torch.device) -> tuple[Tensor, int]:
    if bits is None:
        return torch.ones(1, dtype=torch.uint8, device=device), 1
    return bits.reshape(-1).view(torch.uint8), bits.shape[0]


def count_occupied(origins: Tensor, dirs: Tensor, t_near: Tensor, t_far: Tensor, dt: Tensor, k0: Tensor | None,
                   n_cols: int, bits: Tensor | None) -> Tensor:  # fmt: skip
    """Occupied lattice samples per ray [N] int32. origins, dirs [N, 3]; t_near, t_far, dt, k0 [N] float32 (k0:
    first lattice step looked at, None = 0); bits: the grid's binary [R, R, R] bool (None: every cell occupied,
    no box test, as ``march_rays(grid=None)``)."""
    n = origins.shape[0]
    count = torch.empty(n, device=origins.device, dtype=torch.int32)
    if n:
        flat, R = _bits(bits, origins.device)
        _count[(triton.cdiv(n, _BLOCK),)](*_args(origins, dirs, t_near, t_far, dt, k0), count, n, n_cols, flat, R,
                                          DENSE=bits is None, BLOCK=_BLOCK, num_warps=4,
                                          enable_fp_fusion=False)  # fmt: skip
    return count


def write_occupied(origins: Tensor, dirs: Tensor, t_near: Tensor, t_far: Tensor, dt: Tensor, k0: Tensor | None,
                   n_cols: int, bits: Tensor | None, want: Tensor, offsets: Tensor, rank_lo: int,
                   total: int) -> Tensor:  # fmt: skip
    """Lattice steps [total] int32 of each ray's occupied samples of rank rank_lo .. rank_lo + want[r] - 1, ray r's
    at offsets[r] .. offsets[r] + want[r] - 1 in increasing order (want, offsets [N] int32; want must not exceed the
    samples the ray has past rank_lo)."""
    n = origins.shape[0]
    step = torch.empty(total, device=origins.device, dtype=torch.int32)
    if n and total:
        flat, R = _bits(bits, origins.device)
        _write[(triton.cdiv(n, _BLOCK),)](*_args(origins, dirs, t_near, t_far, dt, k0), want.int().contiguous(),
                                          offsets.int().contiguous(), step, n, n_cols, rank_lo, flat, R,
                                          DENSE=bits is None, BLOCK=_BLOCK, num_warps=4,
                                          enable_fp_fusion=False)  # fmt: skip
    return step
