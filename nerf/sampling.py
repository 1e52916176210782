"""Ray marching with empty-space skipping and early termination.

Two samplers produce the same packed format (``RaySamples``: samples sorted by ray, then by t):

* ``march_rays`` (ours, pure torch, CPU and CUDA). Phase A marches every ray through the box at once with a fixed
  step (per ray dt = clip(t_near * cone_angle, step, max_step): constant along a ray, "cone-ish"), looks each sample
  up in the occupancy grid and packs the occupied ones (one ``nonzero``). Only the stretch of each ray's lattice that
  crosses the occupied region (box of the occupied cells, cut with their bounding sphere; the grid caches it per
  update) is materialised: the same samples as the whole box's lattice, about half the points to look up.
  Phase B, when a ``sigma_fn`` is given, terminates rays early without grad: it evaluates density in rounds over each
  ray's k-th occupied sample, k in [0, f), [f, 3f), [3f, 7f), ... (doubling; f = ``first_round``, 32 by default),
  only for rays whose transmittance is still above ``early_stop_eps``, and keeps the samples seen with T > eps. A ray
  whose occupied samples are exhausted drops out, so the number of rounds is logarithmic in the samples per ray. The
  kept samples do not depend on f (up to float rounding of T at the threshold); f trades density evaluated behind
  a ray's surface (large f) against rounds, each one sync (small f).
* ``NerfaccSampler``: nerfacc's ``OccGridEstimator.sampling`` (CUDA only) over the same binary grid.

No Python loop runs over rays; syncs are one ``nonzero`` per phase/round. On CUDA the same samples come from Triton
kernels (``_triton_march.py``) that walk each ray's lattice in registers: no [rays, steps] tensors, and each round
writes only the samples it evaluates.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import os
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from .occupancy import OccupancyGrid

__all__ = ["RaySamples", "ray_aabb", "march_rays", "segment_exclusive_cumsum", "nerfacc_status", "NerfaccSampler"]

log = logging.getLogger("opformer_mf.nerf")

SigmaFn = Callable[[Tensor, Tensor, Tensor], Tensor]  # (t_starts [S], t_ends [S], ray_indices [S]) -> sigma [S]


@dataclass
class RaySamples:
    ray_indices: Tensor  # [S] int64, non-decreasing
    t_starts: Tensor  # [S] float32
    t_ends: Tensor  # [S] float32
    n_rays: int

    @property
    def n_samples(self) -> int:
        return int(self.t_starts.shape[0])

    @property
    def t_mid(self) -> Tensor:
        return 0.5 * (self.t_starts + self.t_ends)


def ray_aabb(origins: Tensor, dirs: Tensor, lo: float = -1.0, hi: float = 1.0) -> tuple[Tensor, Tensor]:
    """Slab test. origins, dirs: [N, 3] -> (t_near [N], t_far [N]); a ray misses when t_far <= t_near."""
    inv = 1.0 / torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    t0 = (lo - origins) * inv
    t1 = (hi - origins) * inv
    t_near = torch.minimum(t0, t1).amax(dim=-1)
    t_far = torch.maximum(t0, t1).amin(dim=-1)
    return t_near, t_far


def segment_exclusive_cumsum(values: Tensor, ray_indices: Tensor, n_rays: int) -> Tensor:
    """Exclusive cumulative sum within each ray's (contiguous, sorted) run of ``values`` [S] -> [S].

    A float64 global cumsum minus its value at each run's start: exact enough for 2^20 samples, differentiable,
    and free of syncs (run starts come from per-ray counts by ``index_add``)."""
    if values.numel() == 0:
        return values
    v = values.double()
    csum = torch.cumsum(v, dim=0)
    excl = csum - v
    counts = torch.zeros(n_rays, dtype=torch.int64, device=values.device)
    counts.index_add_(0, ray_indices, torch.ones_like(ray_indices))
    starts = torch.cumsum(counts, dim=0) - counts  # [n_rays]
    return (excl - excl.index_select(0, starts.index_select(0, ray_indices))).to(values.dtype)  # see render_samples


def _segment_sum(values: Tensor, ray_indices: Tensor, n_rays: int) -> Tensor:
    out = torch.zeros(n_rays, dtype=values.dtype, device=values.device)
    return out.index_add_(0, ray_indices, values)


@torch.no_grad()
def march_rays(
    origins: Tensor,
    dirs: Tensor,
    grid: OccupancyGrid | None,
    step_size: float,
    *,
    near: float = 0.0,
    cone_angle: float = 0.0,
    max_step: float = 1e10,
    sigma_fn: SigmaFn | None = None,
    early_stop_eps: float = 1e-4,
    alpha_thre: float = 0.0,
    stratified: bool = False,
    generator: torch.Generator | None = None,
    max_points_per_chunk: int = 2**24,
    first_round: int = 32,
    kernel: str = "auto",
) -> RaySamples:
    """March ``origins``/``dirs`` [N, 3] (unit dirs, normalised frame) through [-1, 1]^3.

    grid=None means every cell is occupied (the dense-uniform reference). ``stratified`` shifts each ray's sample
    lattice by U[0, 1) * dt (training). See the module docstring for the early termination. ``kernel``: "torch"
    (the reference), "triton" (CUDA; raises without triton) or "auto" (Triton for CUDA tensors when triton is
    installed, torch otherwise); both give the same samples."""
    n = origins.shape[0]
    dev = origins.device
    t_near, t_far = ray_aabb(origins, dirs)
    t_near = t_near.clamp(min=near)
    dt = torch.full_like(t_near, step_size)
    if cone_angle > 0.0:
        dt = (t_near * cone_angle).clamp(min=step_size, max=max(max_step, step_size))
    if stratified:
        t_near = t_near + torch.rand(n, device=dev, generator=generator) * dt
    # The box diagonal bounds every ray's steps: a host-side constant, no sync.
    max_steps = int(math.ceil(2.0 * math.sqrt(3.0) / step_size)) + 1
    # Only the occupied region can hold samples: each ray's lattice (k = 0 .. max_steps - 1 from t_near, unchanged)
    # is looked at from the step k0 before that region (box of the occupied cells and their bounding sphere) for
    # `n_cols` steps, the longest chord of the region. The packed samples are exactly those of the whole lattice.
    region = grid.occupied_region() if grid is not None else None
    k0, n_cols = None, max_steps
    if region is not None:
        w = min(max_steps, int(math.ceil(region.chord / step_size)) + 4)  # + the early step and rounding margins
        if w < max_steps:
            t_in, _ = ray_aabb(origins, dirs, region.lo, region.hi)
            oc = origins - region.center
            bq = (oc * dirs).sum(-1)
            disc = bq * bq - ((oc * oc).sum(-1) - region.radius**2)
            t_in = torch.maximum(t_in, torch.where(disc > 0, -bq - disc.clamp(min=0).sqrt(), torch.inf))
            # first lattice step whose midpoint can lie in the region, one step early for rounding
            k0 = (torch.floor((t_in - t_near) / dt - 0.5) - 1.0).clamp(min=0.0, max=float(max_steps))
            n_cols = w

    if _use_triton(kernel, dev):
        try:
            return _march_triton(origins, dirs, grid, t_near, t_far, dt, k0, n_cols, sigma_fn, early_stop_eps,
                                 alpha_thre, first_round)  # fmt: skip
        except Exception as e:  # noqa: BLE001  (compile or launch failure: the torch twin gives the same samples)
            if kernel == "triton":
                raise
            _TRITON_MARCH["failed"] = f"{type(e).__name__}: {e}"
            log.error("Triton marching kernels failed on first use (%s); using the torch sampler",
                      _TRITON_MARCH["failed"])

    ray_chunks, step_chunks = [], []
    rays_per_chunk = max(1, max_points_per_chunk // n_cols)
    k_half = torch.arange(n_cols, device=dev, dtype=torch.float32) + 0.5
    for r0 in range(0, n, rays_per_chunk):
        sl = slice(r0, min(n, r0 + rays_per_chunk))
        # global lattice step + 1/2 (exact in float); a step >= max_steps lies past t_far, as on the whole lattice
        kk = k_half[None, :] if k0 is None else k0[sl, None] + k_half[None, :]
        t_mid = t_near[sl, None] + kk * dt[sl, None]  # [R, S]
        valid = t_mid < t_far[sl, None]
        if grid is not None:
            x = origins[sl, None, :] + t_mid[..., None] * dirs[sl, None, :]
            valid &= grid.query(x)
        ray, step = torch.nonzero(valid, as_tuple=True)
        if k0 is not None:
            step = step + k0[sl][ray].long()
        ray_chunks.append(ray + r0)
        step_chunks.append(step)
    ray = torch.cat(ray_chunks)
    step = torch.cat(step_chunks)
    t_starts = t_near[ray] + step.float() * dt[ray]
    t_ends = t_starts + dt[ray]

    if sigma_fn is None or ray.numel() == 0 or (early_stop_eps <= 0.0 and alpha_thre <= 0.0):
        return RaySamples(ray, t_starts, t_ends, n)

    # Phase B: early termination, in rounds over the k-th occupied sample of each ray.
    counts = torch.zeros(n, dtype=torch.int64, device=dev).index_add_(0, ray, torch.ones_like(ray))
    starts = torch.cumsum(counts, dim=0) - counts
    rank = torch.arange(ray.numel(), device=dev) - starts[ray]  # [P]
    trans = torch.ones(n, dtype=torch.float64, device=dev)  # transmittance before the current round
    keep = torch.zeros(ray.numel(), dtype=torch.bool, device=dev)
    lo, width = 0, first_round
    while True:
        sel = torch.nonzero((rank >= lo) & (rank < lo + width) & (trans[ray] > early_stop_eps))[:, 0]
        if sel.numel() == 0:  # every live ray has run out of occupied samples
            break
        r = ray[sel]
        ts, te = t_starts[sel], t_ends[sel]
        vis, trans = _round(sigma_fn, ts, te, r, n, trans, early_stop_eps, alpha_thre)
        keep[sel] = vis
        lo += width
        width *= 2
    sel = torch.nonzero(keep)[:, 0]
    return RaySamples(ray[sel], t_starts[sel], t_ends[sel], n)


def _round(sigma_fn: SigmaFn, ts: Tensor, te: Tensor, r: Tensor, n: int, trans: Tensor, early_stop_eps: float,
           alpha_thre: float) -> tuple[Tensor, Tensor]:  # fmt: skip
    """One early-termination round over samples [s] of rays r (sorted by ray, then t): (kept [s] bool, the rays'
    transmittance after them [n] float64)."""
    sigma = sigma_fn(ts, te, r).float()
    tau = (sigma * (te - ts)).double()
    T = trans[r] * torch.exp(-segment_exclusive_cumsum(tau, r, n))
    vis = T > early_stop_eps
    if alpha_thre > 0.0:
        vis &= -torch.expm1(-tau) >= alpha_thre
    return vis, trans * torch.exp(-_segment_sum(tau, r, n))


# --------------------------------------------------------------------------------------------------------------------
# Triton kernels (CUDA): the same samples without the [rays, steps] lattice (see _triton_march.py)
# --------------------------------------------------------------------------------------------------------------------
_TRITON_MARCH: dict[str, str] = {}


def _use_triton(kernel: str, dev: torch.device) -> bool:
    if kernel not in ("auto", "torch", "triton"):
        raise ValueError(f"march_rays: kernel must be 'auto', 'torch' or 'triton', got {kernel!r}")
    if kernel == "torch":
        return False
    interpret = os.environ.get("TRITON_INTERPRET") == "1"  # Triton's CPU interpreter (tests)
    usable = (dev.type == "cuda" or interpret) and importlib.util.find_spec("triton") is not None
    if kernel == "triton":
        if not usable:
            raise RuntimeError("march_rays: kernel 'triton' needs CUDA tensors and the triton package")
        return True
    return usable and dev.type == "cuda" and "failed" not in _TRITON_MARCH


def _march_triton(origins: Tensor, dirs: Tensor, grid: OccupancyGrid | None, t_near: Tensor, t_far: Tensor,
                  dt: Tensor, k0: Tensor | None, n_cols: int, sigma_fn: SigmaFn | None, early_stop_eps: float,
                  alpha_thre: float, first_round: int) -> RaySamples:  # fmt: skip
    """``march_rays`` through the Triton kernels. Rounds as in the torch path, but each one writes only the
    samples it evaluates (ranks [lo, lo + width) of the rays still alive), so the packed list of every occupied
    sample is never built. One sync per round (its sample count) and one at the end."""
    from ._triton_march import count_occupied, write_occupied  # noqa: PLC0415  (lazy: triton is CUDA-only)

    n, dev = origins.shape[0], origins.device
    bits = None if grid is None else grid.binary  # None: the dense reference, every cell occupied
    geo = (origins, dirs, t_near, t_far, dt, k0, n_cols, bits)
    total = count_occupied(*geo)  # [n] int32
    rays = torch.arange(n, device=dev)

    def take(want: Tensor, lo: int) -> tuple[Tensor, Tensor, Tensor]:
        want = want.int()
        csum = torch.cumsum(want, 0, dtype=torch.int64)
        size = int(csum[-1]) if n else 0  # the round's sync
        step = write_occupied(*geo, want, (csum - want).int(), lo, size)
        r = torch.repeat_interleave(rays, want.long(), output_size=size)
        ts = t_near[r] + step.float() * dt[r]
        return r, ts, ts + dt[r]

    if sigma_fn is None or (early_stop_eps <= 0.0 and alpha_thre <= 0.0):
        r, ts, te = take(total, 0)
        return RaySamples(r, ts, te, n)

    trans = torch.ones(n, dtype=torch.float64, device=dev)
    parts: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []
    lo, width = 0, first_round
    alive = total > 0
    while True:
        want = torch.where(alive, (total - lo).clamp(0, width), 0)
        r, ts, te = take(want, lo)
        if r.numel() == 0:
            break
        vis, trans = _round(sigma_fn, ts, te, r, n, trans, early_stop_eps, alpha_thre)
        parts.append((r, ts, te, vis))
        lo += width
        width *= 2
        alive = (trans > early_stop_eps) & (total > lo)
    if not parts:
        empty = torch.zeros(0, device=dev)
        return RaySamples(rays[:0], empty, empty, n)
    r, ts, te, vis = (torch.cat(c) for c in zip(*parts))
    sel = torch.nonzero(vis)[:, 0]
    r, ts, te = r[sel], ts[sel], te[sel]
    if len(parts) > 1:  # a ray's later rounds come after every ray's first: back to ray order (t order within)
        order = torch.sort(r, stable=True).indices
        r, ts, te = r[order], ts[order], te[order]
    return RaySamples(r, ts, te, n)


# --------------------------------------------------------------------------------------------------------------------
# nerfacc (CUDA only; never called with CPU tensors)
# --------------------------------------------------------------------------------------------------------------------
_NERFACC: dict[str, object] = {}


def nerfacc_status(device: torch.device | str) -> tuple[bool, str]:
    """(usable, reason). Usable only for CUDA tensors, when nerfacc imports and its CUDA extension loads (the first
    load JIT-compiles it, about a minute; TORCH_EXTENSIONS_DIR caches the build)."""
    if torch.device(device).type != "cuda":
        return False, "nerfacc runs on CUDA tensors only"
    if "ok" not in _NERFACC:
        try:
            import nerfacc  # noqa: PLC0415

            log.info("loading nerfacc %s CUDA extension (first use JIT-compiles it, ~1 min)", nerfacc.__version__)
            from nerfacc.cuda._backend import _C  # noqa: PLC0415

            if _C is None:
                raise RuntimeError("nerfacc CUDA extension unavailable (no CUDA toolkit?)")
            _NERFACC.update(ok=True, reason=f"nerfacc {nerfacc.__version__}", module=nerfacc)
        except Exception as e:  # ImportError, build errors (RuntimeError, OSError, subprocess errors)
            _NERFACC.update(ok=False, reason=f"nerfacc unusable: {type(e).__name__}: {e}")
    return bool(_NERFACC["ok"]), str(_NERFACC["reason"])


class NerfaccSampler:
    """nerfacc ``OccGridEstimator`` marching over an ``OccupancyGrid``'s binary grid (shared, not copied)."""

    def __init__(self, grid: OccupancyGrid) -> None:
        ok, why = nerfacc_status(grid.values.device)
        if not ok:
            raise RuntimeError(why)
        nerfacc = _NERFACC["module"]
        R = grid.resolution
        self.grid = grid
        self.estimator = nerfacc.OccGridEstimator(roi_aabb=[-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], resolution=R, levels=1)
        self.estimator = self.estimator.to(grid.values.device)

    @torch.no_grad()
    def __call__(
        self,
        origins: Tensor,
        dirs: Tensor,
        step_size: float,
        *,
        near: float = 0.0,
        cone_angle: float = 0.0,
        sigma_fn: SigmaFn | None = None,
        early_stop_eps: float = 1e-4,
        alpha_thre: float = 0.0,
        stratified: bool = False,
        **_: object,
    ) -> RaySamples:
        R = self.grid.resolution
        self.estimator.binaries = self.grid.binary.view(1, R, R, R)
        self.estimator.occs = self.grid.values
        ray_indices, t_starts, t_ends = self.estimator.sampling(
            origins.float().contiguous(), dirs.float().contiguous(), sigma_fn=sigma_fn, near_plane=near,
            render_step_size=step_size, early_stop_eps=early_stop_eps, alpha_thre=alpha_thre,
            stratified=stratified, cone_angle=cone_angle,
        )  # fmt: skip
        return RaySamples(ray_indices.long(), t_starts, t_ends, origins.shape[0])
