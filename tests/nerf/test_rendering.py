"""Ray marching and volume rendering against dense references on analytic density fields."""

from __future__ import annotations

import importlib.util
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from opformer_mf.nerf.occupancy import OccupancyGrid
from opformer_mf.nerf.rendering import composite
from opformer_mf.nerf.sampling import march_rays, nerfacc_status, ray_aabb, segment_exclusive_cumsum

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")

BLOB_C = torch.tensor([0.2, -0.1, 0.05])


def blob_sigma(x: torch.Tensor) -> torch.Tensor:
    """Smooth blob of peak density 40 (normalised units) plus a fainter second lobe."""
    c = BLOB_C.to(x)
    return 40.0 * torch.exp(-((x - c) ** 2).sum(-1) / 0.08) + 8.0 * torch.exp(-((x + c) ** 2).sum(-1) / 0.02)


def compact_sigma(x: torch.Tensor) -> torch.Tensor:
    """Compactly supported blob: exactly zero outside a ball, so skipped cells are truly empty (up to its rim)."""
    c = BLOB_C.to(x)
    return 60.0 * (1.0 - ((x - c) ** 2).sum(-1) / 0.3).clamp(min=0) ** 2


def blob_rgb(x: torch.Tensor) -> torch.Tensor:
    return torch.sigmoid(torch.stack([3 * x[:, 0], 2 * x[:, 1] + 1, -3 * x[:, 2]], -1))


def camera_rays(n: int, seed: int = 0, dist: float = 3.0):
    g = torch.Generator().manual_seed(seed)
    o = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) * dist
    target = (torch.rand(n, 3, generator=g) - 0.5) * 1.2
    d = torch.nn.functional.normalize(target - o, dim=-1)
    return o, d


def dense_reference(o, d, step, sigma_fn, rgb_fn):
    """Every step from the box entry to its exit, transmittance by cumprod per ray (no skipping, no early stop)."""
    t_near, t_far = ray_aabb(o, d)
    n_steps = int(math.ceil(2 * math.sqrt(3) / step)) + 1
    t = t_near[:, None].clamp(min=0) + (torch.arange(n_steps) + 0.5) * step  # [R, S]
    valid = t < t_far[:, None]
    x = o[:, None] + t[..., None] * d[:, None]
    sig = sigma_fn(x.reshape(-1, 3)).view(t.shape) * valid
    alpha = 1 - torch.exp(-sig * step)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1)
    w = trans * alpha
    rgb = (w[..., None] * rgb_fn(x.reshape(-1, 3)).view(*t.shape, 3)).sum(1)
    return rgb, w.sum(1)


def render_ours(o, d, step, grid, sigma_fn, rgb_fn, eps=1e-4):
    def sfn(ts, te, ri):
        return sigma_fn(o[ri] + (0.5 * (ts + te))[:, None] * d[ri])

    s = march_rays(o, d, grid, step, sigma_fn=sfn, early_stop_eps=eps)
    x = o[s.ray_indices] + s.t_mid[:, None] * d[s.ray_indices]
    return composite(s, sigma_fn(x), rgb_fn(x)), s


def test_segment_exclusive_cumsum():
    g = torch.Generator().manual_seed(0)
    ray = torch.sort(torch.randint(0, 7, (60,), generator=g)).values
    v = torch.rand(60, generator=g)
    out = segment_exclusive_cumsum(v, ray, 9)
    ref = torch.zeros(60)
    for i in range(1, 60):
        ref[i] = ref[i - 1] + v[i - 1] if ray[i] == ray[i - 1] else 0.0
    torch.testing.assert_close(out, ref)


def test_sampler_matches_dense_uniform_reference():
    o, d = camera_rays(400)
    step = 2 * math.sqrt(3) / 256
    ref_rgb, ref_op = dense_reference(o, d, step, blob_sigma, blob_rgb)
    out, s = render_ours(o, d, step, None, blob_sigma, blob_rgb)  # grid=None: every cell occupied
    assert ref_op.max() > 0.99 and ref_op.min() < 0.05  # the scene has opaque and empty rays
    torch.testing.assert_close(out["opacity"], ref_op, atol=1e-3, rtol=0)
    torch.testing.assert_close(out["rgb"], ref_rgb, atol=1e-3, rtol=0)
    # early termination: rays that become opaque stop early, the others keep every sample
    t_near, t_far = ray_aabb(o, d)
    t0 = t_near.clamp(min=0)
    dense = ((t_far - t0) / step - 0.5).clamp(min=0).ceil().long()  # samples with t_mid < t_far
    counts = torch.zeros(len(o), dtype=torch.long).index_add_(0, s.ray_indices, torch.ones_like(s.ray_indices))
    opaque = ref_op > 1 - 1e-5
    clear = ref_op < 0.5
    assert opaque.sum() > 20 and clear.sum() > 20
    assert torch.all(counts[opaque] < dense[opaque])
    assert torch.all((counts[clear] - dense[clear]).abs() <= 1)


def test_sampler_with_occupancy_grid_skips_empty_space():
    o, d = camera_rays(300, seed=1)
    step = 2 * math.sqrt(3) / 256
    grid = OccupancyGrid(64)
    for i in range(3):
        grid.update(1000 + i, compact_sigma, step, threshold=1e-4, decay=0.95, warmup_steps=10_000)  # all cells
    frac = float(grid.occupied_fraction())
    assert 0.01 < frac < 0.5
    ref_rgb, ref_op = dense_reference(o, d, step, compact_sigma, blob_rgb)
    out, s = render_ours(o, d, step, grid, compact_sigma, blob_rgb)
    _, s_all = render_ours(o, d, step, None, compact_sigma, blob_rgb)
    assert s.n_samples < 0.7 * s_all.n_samples
    # skipped cells hold alpha < 1e-4 per step at their sampled points (grazing rays cross many rim cells, so the
    # usual 1e-2 threshold would cost up to ~0.1 opacity there): a small error
    torch.testing.assert_close(out["opacity"], ref_op, atol=0.01, rtol=0)
    torch.testing.assert_close(out["rgb"], ref_rgb, atol=0.01, rtol=0)


@pytest.mark.parametrize("stratified,cone_angle", [(False, 0.0), (True, 0.01)])
def test_marching_only_the_occupied_region_keeps_every_sample(stratified, cone_angle):
    """Phase A looks only at the stretch of each ray crossing the occupied cells' box and sphere: exactly the samples
    (and early-termination decisions) of the whole box's lattice, whatever the first round's size."""
    o, d = camera_rays(600, seed=5, dist=2.5)
    step = 2 * math.sqrt(3) / 512
    grid = OccupancyGrid(64)
    for i in range(3):
        grid.update(1000 + i, compact_sigma, step, threshold=1e-2, warmup_steps=10_000)
    lo, hi, c, r = grid.occupied_bounds()
    cells = grid.cell_centers(torch.nonzero(grid.binary.reshape(-1))[:, 0])
    half = 1.0 / 64
    assert torch.all(cells - half >= torch.tensor(lo)) and torch.all(cells + half <= torch.tensor(hi))
    corners = torch.tensor([[(i >> a & 1) * 2.0 - 1.0 for a in range(3)] for i in range(8)]) * half  # [8, 3]
    assert torch.all((cells[:, None] + corners - torch.tensor(c)).norm(dim=-1) <= r)  # every cell whole
    assert min(math.dist(lo, hi), 2 * r) < 0.5 * 2 * math.sqrt(3)  # the stretch is well under the box diagonal

    def sfn(ts, te, ri):
        return compact_sigma(o[ri] + (0.5 * (ts + te))[:, None] * d[ri])

    def march(first_round=32, whole_box=False):
        g = torch.Generator().manual_seed(7)
        if whole_box:
            grid.occupied_region = lambda: None  # instance override: the full lattice over [-1, 1]^3
        try:
            return march_rays(o, d, grid, step, sigma_fn=sfn, stratified=stratified, generator=g,
                              cone_angle=cone_angle, first_round=first_round)  # fmt: skip
        finally:
            grid.__dict__.pop("occupied_region", None)

    ref = march(whole_box=True)
    assert ref.n_samples > 1000
    for s in (march(), march(first_round=8), march(first_round=8, whole_box=True)):
        assert torch.equal(s.ray_indices, ref.ray_indices)
        assert torch.equal(s.t_starts, ref.t_starts) and torch.equal(s.t_ends, ref.t_ends)


def test_occupied_bounds_follow_the_grid():
    grid = OccupancyGrid(16)
    assert grid.occupied_bounds()[0] == pytest.approx((-1.001,) * 3)  # everything occupied: the whole box
    grid.binary.zero_()
    assert grid.occupied_bounds() is None  # an in-place edit invalidates the cache
    grid.binary[3, 4, 5] = True
    lo, hi, c, r = grid.occupied_bounds()
    cell = 2.0 / 16
    assert lo == pytest.approx((-1 + 3 * cell - 1e-3, -1 + 4 * cell - 1e-3, -1 + 5 * cell - 1e-3))
    assert hi == pytest.approx((-1 + 4 * cell + 1e-3, -1 + 5 * cell + 1e-3, -1 + 6 * cell + 1e-3))
    assert r == pytest.approx(cell * math.sqrt(3) / 2 + 1e-3, rel=1e-5)
    o = torch.tensor([[-3.0, -1 + 4.5 * cell, -1 + 5.5 * cell]])
    d = torch.tensor([[1.0, 0.0, 0.0]])
    s = march_rays(o, d, grid, 0.01)  # a ray through the one cell finds its samples
    assert s.n_samples == pytest.approx(cell / 0.01, abs=1)


def test_solid_sphere_depth_is_intersection():
    r = 0.5
    o, d = camera_rays(500, seed=2, dist=2.5)

    def sigma_fn(x):
        return torch.where(x.norm(dim=-1) < r, torch.full_like(x[:, 0], 1e4), torch.zeros_like(x[:, 0]))

    def rgb_fn(x):
        return torch.ones_like(x) * 0.5

    step = 2 * math.sqrt(3) / 512
    out, s = render_ours(o, d, step, None, sigma_fn, rgb_fn)
    # analytic entry point of the ray into the sphere
    b = (o * d).sum(-1)
    c = (o * o).sum(-1) - r * r
    disc = b * b - c
    hit = disc > 0
    t_hit = -b - torch.sqrt(disc.clamp(min=0))
    sure = disc > (0.02) ** 2 * 4  # not grazing: the chord is longer than a few steps
    assert sure.sum() > 100 and (~hit).sum() > 50
    assert torch.all(out["opacity"][sure] > 0.999)
    assert torch.all(out["opacity"][~hit] < 1e-6)
    assert torch.all((out["depth"][sure] - t_hit[sure]).abs() <= step)
    # median: the crossing sample starts within half a step of the surface; T halves ln(2) / sigma after its start
    assert torch.all((out["depth_median"][sure] - t_hit[sure]).abs() <= step / 2 + math.log(2) / 1e4 + 1e-5)
    assert torch.all(out["depth"][~hit] == 0) and torch.all(out["depth_median"][~hit] == 0)
    # early termination: no sample of a hitting ray lies more than a step behind the surface
    last = torch.zeros(len(o)).scatter_reduce(0, s.ray_indices, s.t_starts, "amax", include_self=False)
    assert torch.all(last[sure] <= t_hit[sure] + step)


def test_occupancy_grid_hull_and_threshold():
    R = 16
    hull = torch.ones(R, R, R, dtype=torch.bool)
    hull[:, :, : R // 2] = False  # z < 0 half is outside the hull
    grid = OccupancyGrid(R, hull)

    def sigma(x):
        return torch.full_like(x[:, 0], 100.0) * (x[:, 0] > 0)  # dense for x > 0

    grid.update(0, sigma, 0.01, threshold=0.01, warmup_steps=10)
    b = grid.binary
    assert b[R // 2 :, :, R // 2 :].all()  # x > 0, inside hull: occupied
    assert not b[: R // 2].any()  # x < 0: empty
    assert not b[:, :, : R // 2].any()  # outside the hull: never occupied
    x = torch.tensor([[0.5, 0.0, 0.5], [0.5, 0.0, -0.5], [-0.5, 0.0, 0.5], [1.5, 0.0, 0.5]])
    assert grid.query(x).tolist() == [True, False, False, False]
    # state round trip keeps the hull cell list
    g2 = OccupancyGrid(R)
    g2.load_state_dict(grid.state_dict())
    assert torch.equal(g2.hull_cells, grid.hull_cells)


@cuda
def test_nerfacc_sampler_matches_ours():
    ok, why = nerfacc_status("cuda")
    if not ok:
        pytest.skip(why)
    from opformer_mf.nerf.sampling import NerfaccSampler

    o, d = (t.cuda() for t in camera_rays(2000, seed=3))
    step = 2 * math.sqrt(3) / 512
    grid = OccupancyGrid(64).cuda()
    sig = lambda x: blob_sigma(x)  # noqa: E731
    for i in range(3):
        grid.update(1000 + i, sig, step, warmup_steps=10_000)
    ours, _ = render_ours(o, d, step, grid, sig, blob_rgb)

    def sfn(ts, te, ri):
        return sig(o[ri] + (0.5 * (ts + te))[:, None] * d[ri])

    s = NerfaccSampler(grid)(o, d, step, sigma_fn=sfn)
    x = o[s.ray_indices] + s.t_mid[:, None] * d[s.ray_indices]
    theirs = composite(s, sig(x), blob_rgb(x), backend="nerfacc")
    torch.testing.assert_close(theirs["opacity"], ours["opacity"], atol=0.02, rtol=0)
    torch.testing.assert_close(theirs["rgb"], ours["rgb"], atol=0.02, rtol=0)


def _march_both_kernels(dev: str, n: int = 600):
    """Our sampler with the torch and the Triton kernels on the same rays, grid and jitter, in every mode: no grid,
    grid without early termination, early termination with small and default first rounds, cone steps."""
    o, d = (t.to(dev) for t in camera_rays(n, seed=11, dist=2.5))
    step = 2 * math.sqrt(3) / 256
    grid = OccupancyGrid(32).to(dev)
    for i in range(3):
        grid.update(1000 + i, compact_sigma, step, threshold=1e-2, warmup_steps=10_000)

    def sfn(ts, te, ri):
        return compact_sigma(o[ri] + (0.5 * (ts + te))[:, None] * d[ri])

    cases = [dict(grid=None), dict(grid=grid), dict(grid=grid, sigma_fn=sfn, first_round=2),
             dict(grid=grid, sigma_fn=sfn),
             dict(grid=grid, sigma_fn=sfn, cone_angle=0.01, alpha_thre=1e-3)]  # fmt: skip
    out = []
    for case in cases:
        runs = []
        kw = {k: v for k, v in case.items() if k != "grid"}
        for kernel in ("torch", "triton"):
            g = torch.Generator(device=dev).manual_seed(3)
            runs.append(march_rays(o, d, case["grid"], step, stratified=True, generator=g, kernel=kernel, **kw))
        out.append(runs)
    return out


def _assert_same_samples(runs) -> None:
    for ref, tri in runs:
        assert ref.n_samples > 100
        assert torch.equal(tri.ray_indices, ref.ray_indices)
        assert torch.equal(tri.t_starts, ref.t_starts) and torch.equal(tri.t_ends, ref.t_ends)


@cuda
def test_triton_marching_kernels_give_the_torch_samples():
    pytest.importorskip("triton")
    _assert_same_samples(_march_both_kernels("cuda", n=4000))


_INTERPRET_MARCH = """
import sys
sys.path += {paths!r}  # after the installed package: the checkout root may hold only part of it
import tests.nerf.test_rendering as t
t._assert_same_samples(t._march_both_kernels("cpu", n=200))
print("TRITON-MARCH-OK")
"""


@pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="needs the triton package (CPU interpreter)")
def test_triton_marching_kernels_in_interpreter_give_the_torch_samples():
    """The kernels' lattice arithmetic, masks and stores, run by Triton's CPU interpreter on CPU tensors."""
    import numpy as np

    if tuple(int(v) for v in np.__version__.split(".")[:2]) >= (2, 4):
        pytest.skip("Triton's interpreter takes int() of 1-element arrays for loop bounds, an error from numpy 2.4")
    root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "TRITON_INTERPRET": "1"}
    r = subprocess.run([sys.executable, "-c", _INTERPRET_MARCH.format(paths=[root])], env=env, capture_output=True,
                       text=True, timeout=900, cwd=root)  # fmt: skip
    assert "TRITON-MARCH-OK" in r.stdout, r.stdout[-2000:] + r.stderr[-4000:]
