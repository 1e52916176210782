"""Instant-NGP radiance field in the normalised object frame (unit sphere inside the box [-1, 1]^3).

density MLP: hash grid (L * F) -> 64 -> 16 outputs; sigma = trunc_exp(out[0]).
colour MLP:  [SH4(dir) (16), the 16 density outputs] -> 64 -> 64 -> 3, sigmoid.
Plain ``nn.Linear`` layers (fp16 under CUDA autocast); the hash grid is the only custom kernel. Positions outside the
box get zero density; ``set_bounds`` narrows that box (box-mode training: everything outside a given box is empty,
exactly, not just up to the occupancy grid's cells).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .encodings import SHEncoding, trunc_exp
from .hashgrid import HashGridEncoding

__all__ = ["NerfField", "padded_size"]


def padded_size(n: int, device: torch.device) -> int:
    """Rows the field evaluates for ``n`` points: on CUDA, ``n`` rounded up to one of 8 sizes per power of two
    (at most 12.5% more, multiples of 1024); elsewhere ``n``. cuBLAS chooses a GEMM algorithm for every new shape
    (~0.1-0.2 ms of host time per matmul), and marching hands the MLPs a new sample count on every call, so without
    buckets the host, not the GPU, sets the pace of a training step."""
    if device.type != "cuda" or n == 0:
        return n
    q = max(1024, 1 << max(0, n.bit_length() - 4))
    return -(-n // q) * q


def _pad_rows(x: Tensor, rows: int) -> Tensor:
    return x if x.shape[0] == rows else torch.cat([x, x.new_zeros(rows - x.shape[0], *x.shape[1:])])


class NerfField(nn.Module):
    def __init__(
        self,
        n_levels: int = 16,
        n_features_per_level: int = 2,
        log2_hashmap_size: int = 19,
        base_resolution: int = 16,
        max_resolution: float = 2048.0,
        hidden_dim: int = 64,
        geo_feat_dim: int = 16,
        sh_degree: int = 4,
        color_hidden_layers: int = 2,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        self.encoding = HashGridEncoding(
            n_levels=n_levels, n_features_per_level=n_features_per_level, log2_hashmap_size=log2_hashmap_size,
            base_resolution=base_resolution, max_resolution=max_resolution, backend=backend,
        )  # fmt: skip
        self.density_net = nn.Sequential(
            nn.Linear(self.encoding.n_output_dims, hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, geo_feat_dim),
        )  # fmt: skip
        self.dir_encoding = SHEncoding(sh_degree)
        layers: list[nn.Module] = []
        d_in = self.dir_encoding.n_output_dims + geo_feat_dim
        for _ in range(color_hidden_layers):
            layers += [nn.Linear(d_in, hidden_dim), nn.ReLU(inplace=True)]
            d_in = hidden_dim
        layers.append(nn.Linear(d_in, 3))
        self.color_net = nn.Sequential(*layers)
        # Where density may be non-zero (normalised frame); not in the state dict: NerfModel keeps the box.
        self.register_buffer("bound_lo", torch.full((3,), -1.0), persistent=False)
        self.register_buffer("bound_hi", torch.full((3,), 1.0), persistent=False)
        # Coarse-to-fine weights of the hash-grid levels (camera refinement: ``set_level_weights``); None: all 1.
        self.level_weights: Tensor | None = None

    @torch.no_grad()
    def set_level_weights(self, weights: Tensor | None) -> None:
        """Per-level weights [n_levels] in [0, 1] on the encoding's features (BARF's coarse-to-fine), updated in
        place so that captured CUDA graphs see them; None returns to the plain field."""
        if weights is None:
            self.level_weights = None
            return
        f = self.encoding.n_output_dims // weights.numel()
        w = weights.to(self.bound_lo.device, torch.float32)[:, None].expand(-1, f).reshape(-1)  # no host sync
        if self.level_weights is None:
            self.level_weights = w.clone()
        else:
            self.level_weights.copy_(w)

    @torch.no_grad()
    def set_bounds(self, lo, hi) -> None:
        """Zero density outside the axis-aligned box [lo, hi] (normalised frame, clipped to [-1, 1]^3)."""
        self.bound_lo.copy_(torch.as_tensor(lo, dtype=torch.float32).clamp(-1.0, 1.0))
        self.bound_hi.copy_(torch.as_tensor(hi, dtype=torch.float32).clamp(-1.0, 1.0))

    def mlp_parameters(self) -> list[nn.Parameter]:
        return list(self.density_net.parameters()) + list(self.color_net.parameters())

    def _geo(self, x: Tensor) -> tuple[Tensor, Tensor]:
        # x: [N, 3] normalised frame. Returns (sigma [N] float32, geo features [N, G]).
        inside = ((x >= self.bound_lo) & (x <= self.bound_hi)).all(dim=-1)
        enc = self.encoding((x + 1.0) * 0.5)
        if self.level_weights is not None:
            enc = enc * self.level_weights.to(enc.dtype)
        h = self.density_net(enc)
        sigma = trunc_exp(h[:, 0].float()) * inside
        return sigma, h

    def density(self, x: Tensor) -> Tensor:
        """x: [N, 3] in the normalised frame -> sigma [N] (per unit length of that frame)."""
        n = x.shape[0]
        return self._geo(_pad_rows(x, padded_size(n, x.device)))[0][:n]

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        """x: [N, 3] positions, d: [N, 3] unit directions -> (sigma [N] float32, rgb [N, 3] float32 in [0, 1]).
        Padding rows (see ``padded_size``) are sliced off, so they get no gradient."""
        n = x.shape[0]
        rows = padded_size(n, x.device)
        x, d = _pad_rows(x, rows), _pad_rows(d, rows)
        sigma, h = self._geo(x)
        sh = self.dir_encoding(d).to(h.dtype)
        rgb = torch.sigmoid(self.color_net(torch.cat([sh, h], dim=-1)).float())
        return sigma[:n], rgb[:n]
