"""Multiresolution hash encoding (Instant-NGP), indexed exactly as tiny-cuda-nn's ``GridEncoding`` does.

Per level l (tcnn ``grid.h``, float32 arithmetic):
    scale_l = 2^(l * log2(b)) * N_min - 1,   res_l = ceil(scale_l) + 1
    pos     = x * scale_l + 0.5,  corner = floor(pos),  frac = pos - corner       (x in [0, 1]^3)
    size_l  = min(next_multiple(res_l^3, 8), T)                                  (table entries of the level)
    index   = (x + y * res + z * res^2) % size_l            if res_l^3 <= size_l  ("dense" coarse levels)
              (x * 1 ^ y * 2654435761 ^ z * 805459861) mod 2^32 % size_l  otherwise (spatial hash)
The levels' tables are concatenated into one flat parameter ``params`` of ``sum_l size_l * F`` values laid out as
tcnn lays out its parameter vector (entry-major, feature-minor), so a ``tcnn`` backend can use the same parameter and
checkpoints are interchangeable between backends. Output: [N, L * F], level-major (level l -> columns l*F .. l*F+F-1).

Backends (never silent: the choice is logged; forcing an unavailable one raises ``BackendUnavailableError``):
    "torch"  - pure torch reference (CPU and CUDA); gradients w.r.t. the table and the positions.
    "triton" - Triton kernels on CUDA for forward and backward (atomic adds into an fp32 gradient buffer);
               gradients w.r.t. the table and, when asked (camera refinement), the positions. Table fp32 or fp16.
    "tcnn"   - tinycudann's fused CUDA grid when ``import tinycudann`` works; gradients w.r.t. table and positions.
    "auto"   - tcnn > triton (CUDA tensors) > torch, resolved per device type on first use.
"""

from __future__ import annotations

import importlib.util
import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

__all__ = [
    "HashGridEncoding",
    "LevelSpec",
    "BackendUnavailableError",
    "level_specs",
    "grid_indices_weights",
    "triton_available",
    "tcnn_available",
    "PRIMES",
]

log = logging.getLogger("opformer_mf.nerf")

PRIMES = (1, 2654435761, 805459861)
_PRIMES_I32 = tuple(p - (1 << 32) if p >= 1 << 31 else p for p in PRIMES)  # same bits as int32
_BACKENDS = ("auto", "torch", "triton", "tcnn")


class BackendUnavailableError(RuntimeError):
    """A forced accelerated backend cannot run here (missing package, no CUDA, CPU tensors)."""


@dataclass(frozen=True)
class LevelSpec:
    scale: float  # float32 value of 2^(l log2 b) N_min - 1
    resolution: int  # ceil(scale) + 1 grid vertices per axis
    size: int  # table entries of this level
    offset: int  # first entry of this level in the concatenated table
    dense: bool  # res^3 <= size: one entry per vertex (tcnn's stride test), else spatial hash


def _next_multiple(v: int, m: int) -> int:
    return (v + m - 1) // m * m


def level_specs(n_levels: int, log2_hashmap_size: int, base_resolution: int, per_level_scale: float) -> list[LevelSpec]:
    """Per-level resolutions and table sizes, in tcnn's float32 arithmetic (so resolutions match it exactly)."""
    f32 = np.float32
    log2_s = f32(np.log2(f32(per_level_scale)))
    T = 1 << log2_hashmap_size
    max_params = np.iinfo(np.uint32).max // 2
    specs, offset = [], 0
    for lvl in range(n_levels):
        scale = f32(f32(np.exp2(f32(f32(lvl) * log2_s))) * f32(base_resolution)) - f32(1.0)
        res = int(np.ceil(scale)) + 1
        params = min(res**3, max_params)
        params = min(_next_multiple(params, 8), T)
        specs.append(LevelSpec(scale=float(scale), resolution=res, size=params, offset=offset, dense=res**3 <= params))
        offset += params
    return specs


def grid_indices_weights(x: Tensor, meta: dict) -> tuple[Tensor, Tensor]:
    """Flat table entries and trilinear weights of the 8 corners at every level.

    x: [N, 3] in [0, 1] (float32 or float64). Returns (entries [N, L, 8] int32 into the concatenated table,
    weights [N, L, 8] in x's dtype, differentiable w.r.t. x). Corner c has offset (c & 1, c >> 1 & 1, c >> 2 & 1).
    """
    scale = meta["scale"]  # [L] float32 values
    if x.dtype == torch.float32:
        # tcnn computes fmaf(scale, x, 0.5): one rounding. The float64 product of two float32 values is exact, so
        # rounding the float64 result once reproduces it (two float32 roundings would move frac by ~1e-4 at N=2048).
        pos = (x.double()[:, None, :] * scale.double()[None, :, None] + 0.5).float()  # [N, L, 3]
    else:
        pos = x[:, None, :] * scale.to(x.dtype)[None, :, None] + 0.5
    cell = torch.floor(pos)
    frac = pos - cell.detach()  # d frac / d x = scale, as in tcnn
    cell = cell.int()
    # int32 index arithmetic: the products by the primes wrap mod 2^32 exactly like tcnn's uint32 ones, and the hashed
    # levels' mod-T (T = 2^k <= 2^30) is a mask, which reads the same low bits from a two's-complement value.
    # Per axis, the two corner coordinates [N, L, 2] (bit 0 / 1); the 8 corners are combined by broadcasting over
    # (bz, by, bx), so corner c = bx + 2 by + 4 bz and no [N, L, 8, 3] tensor is materialised.
    lo_hi = torch.stack([cell, cell + 1], dim=-1)  # [N, L, 3, 2]
    cx, cy, cz = lo_hi[:, :, 0], lo_hi[:, :, 1], lo_hi[:, :, 2]
    n, L = x.shape[0], scale.shape[0]
    nd = meta["n_dense"]  # python int (no sync); dense levels are the coarse prefix (resolution grows with the level)
    off = meta["offset32"]
    parts = []
    if nd > 0:
        res = meta["resolution32"][None, :nd, None, None, None]  # [1, nd, 1, 1, 1]
        dense_idx = (
            cz[:, :nd, :, None, None] * (res * res) + cy[:, :nd, None, :, None] * res + cx[:, :nd, None, None, :]
        )
        parts.append(dense_idx.reshape(n, nd, 8) % meta["size32"][None, :nd, None] + off[None, :nd, None])
    if nd < L:
        # hashed levels all hold T = 2^k entries, so (h mod 2^32) mod T is a mask
        hash_idx = (
            (cz[:, nd:, :, None, None] * _PRIMES_I32[2])
            ^ (cy[:, nd:, None, :, None] * _PRIMES_I32[1])
            ^ (cx[:, nd:, None, None, :] * _PRIMES_I32[0])
        ) & (meta["table_size"] - 1)
        parts.append(hash_idx.reshape(n, L - nd, 8) + off[None, nd:, None])
    idx = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
    w = torch.stack([1.0 - frac, frac], dim=-1)  # [N, L, 3, 2]
    weights = (w[:, :, 2, :, None, None] * w[:, :, 1, None, :, None] * w[:, :, 0, None, None, :]).reshape(n, L, 8)
    return idx, weights


def triton_available() -> bool:
    """Triton importable and a CUDA device present (checked without importing triton)."""
    return torch.cuda.is_available() and importlib.util.find_spec("triton") is not None


_TCNN: object | None = None
_TCNN_ERR: str | None = None


def _import_tcnn():
    global _TCNN, _TCNN_ERR
    if _TCNN is None and _TCNN_ERR is None:
        if not torch.cuda.is_available():
            _TCNN_ERR = "no CUDA device"
        elif importlib.util.find_spec("tinycudann") is None:
            _TCNN_ERR = "tinycudann is not installed"
        else:
            try:
                import tinycudann  # noqa: PLC0415  (optional, CUDA-only dependency)

                _TCNN = tinycudann
            except Exception as e:  # a broken build raises anything from ImportError to OSError
                _TCNN_ERR = f"import tinycudann failed: {type(e).__name__}: {e}"
    return _TCNN


def tcnn_available() -> bool:
    return _import_tcnn() is not None


class HashGridEncoding(nn.Module):
    """Instant-NGP hash grid. ``forward(x [N, 3] in [0, 1]) -> [N, n_levels * n_features_per_level]``.

    ``max_resolution`` sets the per-level growth b = exp((ln N_max - ln N_min) / (L - 1)) unless ``per_level_scale``
    is given. Inputs outside [0, 1] are clamped. See the module docstring for the backends.
    """

    def __init__(
        self,
        n_levels: int = 16,
        n_features_per_level: int = 2,
        log2_hashmap_size: int = 19,
        base_resolution: int = 16,
        max_resolution: float = 2048.0,
        per_level_scale: float | None = None,
        backend: str = "auto",
        table_dtype: torch.dtype = torch.float32,
        init_range: float = 1e-4,
    ) -> None:
        super().__init__()
        if backend not in _BACKENDS:
            raise ValueError(f"HashGridEncoding: backend must be one of {_BACKENDS}, got {backend!r}")
        if n_levels < 1 or n_features_per_level < 1 or not 4 <= log2_hashmap_size <= 30 or base_resolution < 1:
            raise ValueError(
                f"HashGridEncoding: bad sizes (levels {n_levels}, features {n_features_per_level}, "
                f"log2 T {log2_hashmap_size}, N_min {base_resolution})"
            )
        if per_level_scale is None:
            if n_levels == 1:
                per_level_scale = 1.0
            else:
                if max_resolution < base_resolution:
                    raise ValueError(f"HashGridEncoding: max_resolution {max_resolution} < base {base_resolution}")
                per_level_scale = math.exp((math.log(max_resolution) - math.log(base_resolution)) / (n_levels - 1))
        self.n_levels = n_levels
        self.n_features_per_level = n_features_per_level
        self.log2_hashmap_size = log2_hashmap_size
        self.base_resolution = base_resolution
        self.per_level_scale = float(per_level_scale)
        self.n_output_dims = n_levels * n_features_per_level
        self.levels = level_specs(n_levels, log2_hashmap_size, base_resolution, self.per_level_scale)
        self.n_entries = self.levels[-1].offset + self.levels[-1].size
        if self.n_entries * n_features_per_level >= 2**31:
            raise ValueError("HashGridEncoding: table too large for 32-bit indexing")
        # Flat, tcnn-compatible parameter vector; ``table`` views it as [n_entries, F].
        self.params = nn.Parameter(
            torch.empty(self.n_entries * n_features_per_level, dtype=table_dtype).uniform_(-init_range, init_range)
        )
        L = n_levels
        self.register_buffer("_scale", torch.tensor([s.scale for s in self.levels], dtype=torch.float32),
                             persistent=False)  # fmt: skip
        self.register_buffer("_res", torch.tensor([s.resolution for s in self.levels], dtype=torch.int64),
                             persistent=False)  # fmt: skip
        self.register_buffer("_size", torch.tensor([s.size for s in self.levels], dtype=torch.int64), persistent=False)
        self.register_buffer("_offset", torch.tensor([s.offset for s in self.levels], dtype=torch.int64),
                             persistent=False)  # fmt: skip
        for name in ("res", "size", "offset"):
            self.register_buffer(f"_{name}32", getattr(self, f"_{name}").int(), persistent=False)
        self.register_buffer("_dense", torch.tensor([s.dense for s in self.levels], dtype=torch.bool), persistent=False)
        self.register_buffer("_dense32", self._dense.int(), persistent=False)
        self.n_dense = sum(s.dense for s in self.levels)
        if any(s.dense or s.size != 1 << log2_hashmap_size for s in self.levels[self.n_dense :]):
            raise AssertionError("HashGridEncoding: dense levels must be a prefix, hashed levels hold T entries")
        assert self._scale.numel() == L
        self.backend = backend
        self._resolved: dict[str, str] = {}
        self._checked: set[str] = set()
        self._tcnn_module = None  # kept out of the module tree: it shares ``params`` and must not enter state_dict
        if backend == "triton" and not triton_available():
            raise BackendUnavailableError(
                "HashGridEncoding: backend 'triton' needs CUDA and the triton package "
                f"(cuda available: {torch.cuda.is_available()}, triton installed: "
                f"{importlib.util.find_spec('triton') is not None})"
            )
        if backend == "tcnn" and not tcnn_available():
            raise BackendUnavailableError(f"HashGridEncoding: backend 'tcnn' is unavailable: {_TCNN_ERR}")

    # ----------------------------------------------------------------------------------------------------------------
    @property
    def table(self) -> Tensor:
        """[n_entries, F] view of the parameter vector."""
        return self.params.view(self.n_entries, self.n_features_per_level)

    @property
    def meta(self) -> dict:
        return {
            "scale": self._scale, "resolution": self._res, "size": self._size, "offset": self._offset,
            "dense": self._dense, "n_dense": self.n_dense,
            "resolution32": self._res32, "size32": self._size32, "offset32": self._offset32,
            "table_size": 1 << self.log2_hashmap_size,
        }  # fmt: skip

    @property
    def triton_meta(self) -> tuple[Tensor, ...]:
        """Per-level (scale, resolution, size, offset, dense) as the Triton kernels take them."""
        return (self._scale, self._res32, self._size32, self._offset32, self._dense32)

    def resolved_backend(self, device: torch.device | str) -> str:
        """The backend that runs for tensors on ``device`` (resolving "auto" and logging it once per device type)."""
        dev = torch.device(device).type
        if dev in self._resolved:
            return self._resolved[dev]
        b = self.backend
        if b == "auto":
            if dev == "cuda" and tcnn_available():
                b = "tcnn"
            elif dev == "cuda" and triton_available():
                b = "triton"
            else:
                b = "torch"
            why = (
                "" if b != "torch" or dev != "cuda" else f" (tcnn: {_TCNN_ERR}; triton installed: {triton_available()})"
            )
            log.info("hash grid backend for %s tensors: %s%s", dev, b, why)
        elif b != "torch" and dev != "cuda":
            raise BackendUnavailableError(f"HashGridEncoding: backend {b!r} runs on CUDA tensors only, got {dev}")
        else:
            log.info("hash grid backend for %s tensors: %s (forced)", dev, b)
        self._resolved[dev] = b
        return b

    def forward(self, x: Tensor) -> Tensor:
        """x: [N, 3] in [0, 1] -> [N, L * F]."""
        if x.ndim != 2 or x.shape[1] != 3:
            raise ValueError(f"HashGridEncoding: expected positions [N, 3], got {tuple(x.shape)}")
        x = x.clamp(0.0, 1.0)
        dev = x.device.type
        backend = self.resolved_backend(x.device)
        if backend != "torch" and self.backend == "auto" and dev not in self._checked:
            backend = self._self_check(x.device, backend)
        return self._run(backend, x)

    def _run(self, backend: str, x: Tensor) -> Tensor:
        if backend == "torch":
            return self._forward_torch(x)
        if backend == "triton":
            from ._triton_hashgrid import hash_grid_triton  # noqa: PLC0415  (lazy: triton is CUDA-only)

            out_dtype = torch.float16 if torch.is_autocast_enabled("cuda") else torch.float32
            return hash_grid_triton(x.float().contiguous(), self.table, self.triton_meta, out_dtype)
        return self._forward_tcnn(x)

    def _self_check(self, device: torch.device, backend: str) -> str:
        """First use of an auto-picked accelerated backend: compile it and compare it with the torch reference on a
        few points; on any failure log it and fall back to torch for this device type (never silently). It runs
        under the caller's autocast, so it compiles the output type the caller goes on to use (fp16 under AMP)
        rather than one more."""
        dev = device.type
        self._checked.add(dev)
        try:
            with torch.no_grad():
                g = torch.Generator(device=device).manual_seed(0)
                x = torch.rand(4096, 3, device=device, generator=g)
                ref = self._forward_torch(x)
                err = ((self._run(backend, x).float() - ref).abs().max() / ref.abs().max().clamp(min=1e-30)).item()
            if not err < 1e-2:  # relative to the output's scale (tcnn computes in fp16)
                raise RuntimeError(f"differs from the torch reference by {err:.3g} (relative)")
        except Exception as e:  # compile errors, missing symbols, wrong results
            log.error("hash grid backend %s failed its first-use check (%s: %s); using torch", backend,
                      type(e).__name__, e)  # fmt: skip
            self._resolved[dev] = "torch"
            return "torch"
        return backend

    def _forward_torch(self, x: Tensor) -> Tensor:
        dtype = torch.float64 if self.params.dtype == torch.float64 else torch.float32
        idx, w = grid_indices_weights(x.to(dtype), self.meta)  # [N, L, 8]
        feats = self.table.index_select(0, idx.reshape(-1)).view(*idx.shape, self.n_features_per_level).to(dtype)
        out = (w[..., None] * feats).sum(dim=2)  # [N, L, F]
        return out.reshape(x.shape[0], self.n_output_dims)

    def _forward_tcnn(self, x: Tensor) -> Tensor:
        if self._tcnn_module is None:
            tcnn = _import_tcnn()
            cfg = {
                "otype": "HashGrid", "n_levels": self.n_levels, "n_features_per_level": self.n_features_per_level,
                "log2_hashmap_size": self.log2_hashmap_size, "base_resolution": self.base_resolution,
                "per_level_scale": self.per_level_scale,
            }  # fmt: skip
            mod = tcnn.Encoding(3, cfg, dtype=torch.float16)
            if mod.params.numel() != self.params.numel():
                raise BackendUnavailableError(
                    f"HashGridEncoding: tcnn's grid has {mod.params.numel()} parameters, ours {self.params.numel()}; "
                    "layouts differ (tinycudann version?), use backend='triton' or 'torch'"
                )
            self._tcnn_module = mod
        # Point tcnn's module at our parameter every call (cheap) so .to(), load_state_dict and the optimizer all
        # see one tensor.
        self._tcnn_module.params = self.params
        return self._tcnn_module(x.float().contiguous())

    def extra_repr(self) -> str:
        dense = sum(s.dense for s in self.levels)
        return (
            f"levels={self.n_levels}, F={self.n_features_per_level}, log2_T={self.log2_hashmap_size}, "
            f"N_min={self.base_resolution}, b={self.per_level_scale:.4f}, N_max~{self.levels[-1].resolution - 1}, "
            f"dense_levels={dense}, entries={self.n_entries}, backend={self.backend}"
        )
