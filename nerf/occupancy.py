"""Occupancy grid over the normalised box [-1, 1]^3 for empty-space skipping (Instant-NGP / nerfacc style).

Cells are indexed like nerfacc's ``OccGridEstimator`` (one level): cell (i, j, k) along (x, y, z), flat index
i * R^2 + j * R + k, centre at -1 + (i + 0.5) * 2 / R. Each cell keeps an EMA of its occupancy value
``sigma * step_size`` (about the alpha of one render step); ``binary = value > min(mean value, threshold)``.
A visual-hull mask (bool [R, R, R], from the trainer) marks cells that can never be occupied: their value is -1, they
are never evaluated and never occupied.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import torch
from torch import Tensor, nn

__all__ = ["OccupancyGrid", "OccupiedRegion"]


class OccupiedRegion(NamedTuple):
    """Where a grid's occupied cells lie (normalised frame): a box and a sphere about its centre, both holding every
    occupied cell whole."""

    lo: Tensor  # [3] on the grid's device
    hi: Tensor  # [3]
    center: Tensor  # [3]
    radius: float
    chord: float  # longest segment of a line inside box and sphere: min(box diagonal, 2 radius)


class OccupancyGrid(nn.Module):
    def __init__(self, resolution: int = 128, hull: Tensor | None = None) -> None:
        super().__init__()
        if resolution < 2:
            raise ValueError(f"OccupancyGrid: resolution must be >= 2, got {resolution}")
        R = resolution
        self.resolution = R
        self.register_buffer("values", torch.zeros(R**3))  # [R^3] EMA of sigma * step, -1 outside the hull
        self.register_buffer("binary", torch.ones(R, R, R, dtype=torch.bool))  # [R, R, R]
        self.register_buffer("hull", torch.ones(R, R, R, dtype=torch.bool))  # [R, R, R]
        self.register_buffer("hull_cells", torch.arange(R**3), persistent=False)  # flat indices inside the hull
        if hull is not None:
            self.set_hull(hull)

    @torch.no_grad()
    def set_hull(self, hull: Tensor) -> None:
        """Limit the grid to ``hull`` (bool [R, R, R]); cells outside are empty forever."""
        R = self.resolution
        if hull.shape != (R, R, R) or hull.dtype != torch.bool:
            raise ValueError(f"OccupancyGrid.set_hull: need bool [{R}, {R}, {R}], got {hull.dtype} {tuple(hull.shape)}")
        hull = hull.to(self.values.device)
        self.hull.copy_(hull)
        flat = hull.reshape(-1)
        self.values.copy_(torch.where(flat, self.values.clamp(min=0.0), torch.full_like(self.values, -1.0)))
        self.binary.copy_(self.binary & hull)
        self.hull_cells = torch.nonzero(flat)[:, 0]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # keep hull_cells consistent with hull
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self.hull_cells = torch.nonzero(self.hull.reshape(-1))[:, 0]

    def cell_index(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x: [..., 3] normalised positions -> (flat cell index [...] int32 (clamped), inside box [...] bool)."""
        R = self.resolution
        inside = (x.abs() < 1.0).all(dim=-1)
        ijk = ((x + 1.0) * (0.5 * R)).clamp_(0, R - 1).to(torch.int32)  # clamp first: no int overflow far out
        return (ijk[..., 0] * R + ijk[..., 1]) * R + ijk[..., 2], inside

    def query(self, x: Tensor) -> Tensor:
        """x: [..., 3] normalised positions -> occupied [...] bool (False outside the box)."""
        idx, inside = self.cell_index(x)
        return self.binary.reshape(-1)[idx] & inside

    def cell_centers(self, idx: Tensor) -> Tensor:
        """Flat cell indices [M] -> centres [M, 3] in the normalised frame."""
        R = self.resolution
        ijk = torch.stack([idx // (R * R), (idx // R) % R, idx % R], dim=-1)
        return (ijk.float() + 0.5) * (2.0 / R) - 1.0

    def occupied_fraction(self) -> Tensor:
        return self.binary.float().mean()

    def occupied_bounds(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], float] | None:
        """(lo [3], hi [3], centre [3], radius) in the normalised frame as host floats: the box of the occupied cells
        and a sphere about the box centre holding every occupied cell whole (both padded by 1e-3), or None when no
        cell is occupied. See ``occupied_region``."""
        self.occupied_region()
        return self._bounds_cache[2]

    @torch.no_grad()
    def occupied_region(self) -> OccupiedRegion | None:
        """``occupied_bounds`` as tensors on the grid's device (what the sampler uses: no host-to-device copy, which
        would sync), plus the longest chord of the region. One sync to compute, then cached until ``binary``
        changes: the cache keeps the tensor itself and its version counter, so an in-place edit from anywhere
        (update, load_state_dict, ``binary[...] = ``) or a move to another device invalidates it."""
        b = self.binary
        cached = getattr(self, "_bounds_cache", None)
        if cached is not None and cached[0] is b and cached[1] == b._version:
            return cached[3]
        R = self.resolution
        ar = torch.arange(R, device=b.device)
        axes = [b.any(dim=(1, 2)), b.any(dim=(0, 2)), b.any(dim=(0, 1))]  # [R] each: x, y, z occupied somewhere
        first = torch.stack([torch.where(a, ar, R).amin() for a in axes])  # [3] cell index (R: none)
        last = torch.stack([torch.where(a, ar, -1).amax() for a in axes])
        cell = 2.0 / R
        lo = first.float() * cell - 1.0
        hi = (last.float() + 1.0) * cell - 1.0
        c = 0.5 * (lo + hi)
        # Farthest corner of each cell from c, per axis the farther face (separable), over the occupied cells.
        faces = ar.float() * cell - 1.0
        far = [torch.maximum((faces - c[a]).abs(), (faces + cell - c[a]).abs()) ** 2 for a in range(3)]  # [R] each
        d2 = far[0][:, None, None] + far[1][None, :, None] + far[2][None, None, :]
        r = torch.where(b, d2, torch.zeros_like(d2)).amax().sqrt()
        pad = 1e-3  # far below a cell: float error at the box faces cannot drop an occupied sample
        lo, hi, r = lo - pad, hi + pad, r + pad
        vals = torch.cat([lo, hi, c, r.reshape(1)]).tolist()  # the one sync
        host = region = None
        if vals[0] <= vals[3]:  # some cell is occupied
            host = (tuple(vals[0:3]), tuple(vals[3:6]), tuple(vals[6:9]), vals[9])
            chord = min(math.dist(host[0], host[1]), 2.0 * vals[9])
            region = OccupiedRegion(lo=lo, hi=hi, center=c, radius=vals[9], chord=chord)
        self._bounds_cache = (b, b._version, host, region)
        return region

    @torch.no_grad()
    def update(
        self,
        step: int,
        density_fn: Callable[[Tensor], Tensor],
        step_size: float,
        threshold: float = 0.01,
        decay: float = 0.95,
        warmup_steps: int = 256,
        chunk: int = 2**18,
        generator: torch.Generator | None = None,
    ) -> None:
        """One EMA update (call every n steps). Warm-up: every hull cell; later 1/4 of the hull cells uniformly plus
        up to as many occupied cells, each evaluated at a random point in the cell.
        ``density_fn``: positions [M, 3] -> sigma [M]."""
        dev = self.values.device
        R = self.resolution
        cells = self.hull_cells
        if cells.numel() == 0:
            return
        if step >= warmup_steps:
            n = max(cells.numel() // 4, 1)
            uniform = cells[torch.randint(cells.numel(), (n,), device=dev, generator=generator)]
            occupied = torch.nonzero(self.binary.reshape(-1))[:, 0]  # one sync per update (every n steps)
            if occupied.numel() > n:
                occupied = occupied[torch.randint(occupied.numel(), (n,), device=dev, generator=generator)]
            cells = torch.cat([uniform, occupied])
        ijk = torch.stack([cells // (R * R), (cells // R) % R, cells % R], dim=-1).float()
        jitter = torch.rand(ijk.shape, device=dev, generator=generator)
        x = (ijk + jitter) * (2.0 / R) - 1.0
        occ = torch.cat([density_fn(x[i : i + chunk]).float() for i in range(0, x.shape[0], chunk)]) * step_size
        self.values[cells] = torch.maximum(self.values[cells] * decay, occ)
        valid = self.values >= 0
        mean = (self.values * valid).sum() / valid.sum().clamp(min=1)
        thre = mean.clamp(max=threshold)
        self.binary.copy_(((self.values > thre) & valid).view(R, R, R))
