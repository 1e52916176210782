"""Hash grid: tcnn-compatible indexing against a literal per-point re-implementation of tcnn's grid.h, gradcheck,
backend selection, and (CUDA only) Triton / tinycudann against the torch reference."""

from __future__ import annotations

import importlib.util
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from torch.func import functional_call

from opformer_mf.nerf.hashgrid import (
    BackendUnavailableError,
    HashGridEncoding,
    grid_indices_weights,
    tcnn_available,
    triton_available,
)

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def tcnn_reference(x: np.ndarray, n_levels: int, log2_T: int, base: int, per_level_scale: float, F: int = 2):
    """Per point and level, the arithmetic of tcnn's kernel_grid / grid_index / pos_fract in plain Python ints
    (uint32 wrap-around) and float32: returns entries [N, L, 8] into the concatenated table and weights [N, L, 8]."""
    f32 = np.float32
    primes = (1, 2654435761, 805459861)
    T = 1 << log2_T
    log2_s = f32(np.log2(f32(per_level_scale)))
    sizes, offsets, off = [], [], 0
    for lvl in range(n_levels):
        scale = f32(np.exp2(f32(lvl) * log2_s)) * f32(base) - f32(1.0)
        res = int(math.ceil(scale)) + 1
        size = min((res**3 + 7) // 8 * 8, T)
        sizes.append((scale, res, size))
        offsets.append(off)
        off += size
    N = len(x)
    idx = np.zeros((N, n_levels, 8), dtype=np.int64)
    wts = np.zeros((N, n_levels, 8), dtype=np.float64)
    for i in range(N):
        for lvl, (scale, res, size) in enumerate(sizes):
            pos, grid = [], []
            for d in range(3):
                p = f32(np.float64(scale) * np.float64(f32(x[i, d])) + 0.5)  # fmaf(scale, x, 0.5)
                g = math.floor(p)
                grid.append(g)
                pos.append(float(p) - g)
            for c in range(8):
                w = 1.0
                local = []
                for d in range(3):
                    if c & (1 << d):
                        w *= pos[d]
                        local.append(grid[d] + 1)
                    else:
                        w *= 1 - pos[d]
                        local.append(grid[d])
                stride, index = 1, 0
                for d in range(3):
                    if stride > size:
                        break
                    index = (index + local[d] * stride) & 0xFFFFFFFF
                    stride = stride * res
                if size < stride:
                    index = 0
                    for d in range(3):
                        index ^= (local[d] * primes[d]) & 0xFFFFFFFF
                idx[i, lvl, c] = index % size + offsets[lvl]
                wts[i, lvl, c] = w
    return idx, wts, off


@pytest.mark.parametrize("cfg", [
    dict(n_levels=16, log2_hashmap_size=19, base_resolution=16, max_resolution=2048.0),  # Instant-NGP default
    dict(n_levels=6, log2_hashmap_size=10, base_resolution=4, max_resolution=300.0),  # tiny table: mostly hashed
])  # fmt: skip
def test_indices_and_weights_match_tcnn_arithmetic(cfg):
    enc = HashGridEncoding(backend="torch", **cfg)
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(0, 1, (300, 3)), [[0, 0, 0], [1, 1, 1], [0.5, 0.25, 1.0]]]).astype(np.float32)
    ref_idx, ref_w, n_entries = tcnn_reference(x, cfg["n_levels"], cfg["log2_hashmap_size"], cfg["base_resolution"],
                                               enc.per_level_scale)  # fmt: skip
    assert enc.n_entries == n_entries
    idx, w = grid_indices_weights(torch.from_numpy(x), enc.meta)
    np.testing.assert_array_equal(idx.numpy(), ref_idx)
    np.testing.assert_allclose(w.numpy(), ref_w, atol=2e-6)
    # the encoding is the weighted sum of the gathered entries
    table = enc.table.detach().numpy()
    ref_out = (ref_w[..., None] * table[ref_idx]).sum(2).reshape(len(x), -1)
    np.testing.assert_allclose(enc(torch.from_numpy(x)).detach().numpy(), ref_out, atol=1e-9, rtol=1e-5)


def test_default_levels_layout():
    enc = HashGridEncoding(backend="torch")
    levels = enc.levels
    assert len(levels) == 16 and levels[0].resolution == 16
    assert abs(enc.per_level_scale - math.exp(math.log(2048 / 16) / 15)) < 1e-12
    # coarse levels whose res^3 fits in T are dense (one entry per vertex), the rest are hashed into T entries
    for s in levels:
        assert s.dense == (s.resolution**3 <= 2**19)
        assert s.size == (min((s.resolution**3 + 7) // 8 * 8, 2**19))
    assert sum(s.dense for s in levels) == 5
    assert all(b.offset == a.offset + a.size for a, b in zip(levels, levels[1:]))
    assert enc.params.numel() == enc.n_entries * 2 and enc.n_output_dims == 32
    assert 2000 <= levels[-1].resolution <= 2050


def test_gradcheck_float64():
    enc = HashGridEncoding(n_levels=3, n_features_per_level=2, log2_hashmap_size=6, base_resolution=2,
                           max_resolution=12, backend="torch", table_dtype=torch.float64)  # fmt: skip
    assert [s.dense for s in enc.levels] == [True, False, False]  # both index paths are exercised
    g = torch.Generator().manual_seed(0)
    params = torch.randn(enc.params.shape, dtype=torch.float64, generator=g, requires_grad=True)
    x = torch.rand(12, 3, dtype=torch.float64, generator=g).mul(0.9).add(0.05).requires_grad_(True)

    def f(p, pts):
        return functional_call(enc, {"params": p}, (pts,))

    assert torch.autograd.gradcheck(f, (params, x), eps=1e-6, atol=1e-6)


def test_backend_selection_on_cpu():
    assert HashGridEncoding(n_levels=2, log2_hashmap_size=8, backend="auto").resolved_backend("cpu") == "torch"
    with pytest.raises(ValueError, match="backend must be one of"):
        HashGridEncoding(backend="cuda")
    if not torch.cuda.is_available():
        with pytest.raises(BackendUnavailableError, match="triton"):
            HashGridEncoding(backend="triton")
        with pytest.raises(BackendUnavailableError, match="tcnn"):
            HashGridEncoding(backend="tcnn")
    assert "triton" not in __import__("sys").modules or torch.cuda.is_available()  # CPU import stays triton-free


def _compare_backend(backend: str, table_dtype=torch.float32, atol=5e-5):
    # atol: a 1-ulp difference of x * scale at the finest levels (N ~ 2048) moves a weight by ~1e-4
    torch.manual_seed(0)
    ref = HashGridEncoding(backend="torch").cuda()
    acc = HashGridEncoding(backend=backend, table_dtype=table_dtype).cuda()
    with torch.no_grad():
        ref.params.copy_(torch.randn_like(ref.params) * 0.1)
        acc.params.copy_(ref.params.to(table_dtype))
        ref.params.copy_(acc.params.float())
    x = torch.rand(100_000, 3, device="cuda")
    y_ref = ref(x)
    y = acc(x)
    torch.testing.assert_close(y.float(), y_ref, atol=atol, rtol=1e-3)
    g = torch.randn_like(y_ref)
    (y_ref * g).sum().backward()
    (y.float() * g).sum().backward()
    torch.testing.assert_close(acc.params.grad.float(), ref.params.grad, atol=atol * 10, rtol=1e-3)
    if backend == "triton":  # the positions' gradient (camera refinement), away from cell faces
        xg = (torch.rand(20_000, 3, device="cuda") * 0.9 + 0.05).requires_grad_(True)
        xr = xg.detach().clone().requires_grad_(True)
        g = torch.randn(20_000, ref.n_output_dims, device="cuda")
        (acc(xg).float() * g).sum().backward()
        (ref(xr) * g).sum().backward()
        err = (xg.grad - xr.grad).norm() / xr.grad.norm()
        assert err < (2e-2 if table_dtype == torch.float16 else 1e-3), err


@cuda
@pytest.mark.skipif(not triton_available(), reason="needs triton")
def test_triton_matches_torch():
    _compare_backend("triton")


@cuda
@pytest.mark.skipif(not triton_available(), reason="needs triton")
def test_triton_fp16_table_matches_torch():
    _compare_backend("triton", table_dtype=torch.float16, atol=1e-3)


@cuda
@pytest.mark.skipif(not tcnn_available(), reason="needs tinycudann")
def test_tcnn_matches_torch():
    _compare_backend("tcnn", atol=2e-3)  # tcnn outputs fp16


_INTERPRET_SCRIPT = r"""
import torch
from opformer_mf.nerf.hashgrid import HashGridEncoding
from opformer_mf.nerf import _triton_hashgrid as th
torch.manual_seed(0)
for cfg in (dict(), dict(n_levels=6, log2_hashmap_size=10, base_resolution=4, max_resolution=300.0)):
    ref = HashGridEncoding(backend="torch", **cfg)
    with torch.no_grad():
        ref.params.copy_(torch.randn_like(ref.params) * 0.1)
    x = torch.rand(400, 3)
    x[:2] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    table = ref.table.detach().clone().requires_grad_(True)
    y = th.hash_grid_triton(x, table, ref.triton_meta, torch.float32)
    y_ref = ref(x)
    g = torch.randn_like(y_ref)
    (y * g).sum().backward()
    (y_ref * g).sum().backward()
    assert (y - y_ref).abs().max() < 5e-5, (y - y_ref).abs().max()
    assert (table.grad - ref.params.grad.view_as(table)).abs().max() < 1e-4
    # the positions' gradient (camera refinement), away from cell faces where the trilinear weights kink
    xg = (torch.rand(300, 3) * 0.9 + 0.05).requires_grad_(True)
    xr = xg.detach().clone().requires_grad_(True)
    g = torch.randn(300, ref.n_output_dims)
    (th.hash_grid_triton(xg, table.detach(), ref.triton_meta, torch.float32) * g).sum().backward()
    (ref(xr) * g).sum().backward()
    err = (xg.grad - xr.grad).abs().max() / xr.grad.abs().max()
    assert err < 1e-4 and xr.grad.abs().max() > 0, err
print("TRITON-INTERPRETER-OK")
"""


@pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="needs the triton package (CPU interpreter)")
def test_triton_kernels_in_interpreter_match_torch():
    """The Triton kernels' indexing, masking and atomics, run by Triton's CPU interpreter on CPU tensors."""
    env = {**os.environ, "TRITON_INTERPRET": "1"}
    r = subprocess.run([sys.executable, "-c", _INTERPRET_SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert "TRITON-INTERPRETER-OK" in r.stdout, r.stdout[-2000:] + r.stderr[-4000:]


def test_auto_backend_falls_back_to_torch_when_first_use_check_fails(monkeypatch, caplog):
    enc = HashGridEncoding(n_levels=3, log2_hashmap_size=8, backend="auto")
    enc._resolved["cpu"] = "triton"  # pretend auto picked an accelerated backend for this device type
    real_run = enc._run

    def broken(backend, x):
        if backend == "triton":
            raise RuntimeError("kernel failed to compile")
        return real_run(backend, x)

    monkeypatch.setattr(enc, "_run", broken)
    x = torch.rand(10, 3)
    with caplog.at_level("ERROR", logger="opformer_mf.nerf"):
        y = enc(x)
    assert "failed its first-use check" in caplog.text and enc.resolved_backend("cpu") == "torch"
    torch.testing.assert_close(y, enc._forward_torch(x))
