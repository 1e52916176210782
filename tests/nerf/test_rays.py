"""PixelPool: which pixels train, and with known backgrounds, where the mask is trusted (nerf/rays.py)."""

from __future__ import annotations

import numpy as np
import torch

from opformer_mf.nerf.rays import PixelPool


def _disc(h: int = 40, w: int = 50, r: float = 10.0) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return (u - 25) ** 2 + (v - 20) ** 2 < r**2


def test_pool_without_backgrounds_has_no_edge_band():
    m = _disc()
    img = np.random.default_rng(0).integers(0, 255, (40, 50, 3), dtype=np.uint8)
    pool = PixelPool.build([img], [m], "cpu", band_min_px=4.0, edge_px=3.0)
    assert pool.n_fg == m.sum() and pool.edge is None and pool.bg_rgb is None
    u, v = pool.u.long().numpy(), pool.v.long().numpy()
    assert m[v[: pool.n_fg], u[: pool.n_fg]].all() and not m[v[pool.n_fg :], u[pool.n_fg :]].any()
    assert np.array_equal(pool.rgb.numpy(), img[v, u])


def test_edge_band_is_both_sides_of_the_boundary_with_the_background_colour():
    m = _disc()
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (40, 50, 3), dtype=np.uint8)
    bg = rng.integers(0, 255, (40, 50, 3), dtype=np.uint8)
    pool = PixelPool.build([img, img], [m, m], "cpu", band_min_px=6.0, backgrounds=[bg, bg], edge_px=2.0)
    u, v = pool.u.long().numpy(), pool.v.long().numpy()
    edge = pool.edge.numpy()
    assert np.array_equal(pool.bg_rgb.numpy(), bg[v, u])
    # distance of each pool pixel to the mask boundary (centre to the nearest pixel of the other side)
    fg_px, bg_px = np.argwhere(m), np.argwhere(~m)
    pts = np.stack([v, u], 1)
    other = [bg_px if m[p[0], p[1]] else fg_px for p in pts]
    dist = np.array([np.sqrt(((o - p) ** 2).sum(1)).min() for o, p in zip(other, pts)])
    assert edge[dist <= 1.0].all() and not edge[dist > 2.5].any()  # ~2 px either side (cv2's 5x5 mask metric)
    inside = np.arange(len(edge)) < pool.n_fg
    assert (edge & inside).any() and (edge & ~inside).any()
    assert torch.is_tensor(pool.edge) and pool.edge.dtype == torch.bool


def test_alpha_zero_background_keeps_the_mask_trusted():
    """RGBA backgrounds (a capture's, capture/backgrounds.py): where alpha is 0 nothing is known behind the object,
    so those pixels get no edge band; the colour channels are what the band composites over elsewhere."""
    m = _disc()
    rng = np.random.default_rng(2)
    img = rng.integers(0, 255, (40, 50, 3), dtype=np.uint8)
    bg = rng.integers(0, 255, (40, 50, 3), dtype=np.uint8)
    alpha = np.full((40, 50, 1), 255, np.uint8)
    alpha[20:] = 0  # the lower half: hidden
    rgb = PixelPool.build([img], [m], "cpu", band_min_px=6.0, backgrounds=[bg], edge_px=2.0)
    rgba = PixelPool.build([img], [m], "cpu", band_min_px=6.0, backgrounds=[np.concatenate([bg, alpha], -1)],
                           edge_px=2.0)  # fmt: skip
    v = rgba.v.long().numpy()
    assert np.array_equal(rgba.bg_rgb.numpy(), rgb.bg_rgb.numpy())
    e_rgb, e_rgba = rgb.edge.numpy(), rgba.edge.numpy()
    assert e_rgb[v >= 20].any() and not e_rgba[v >= 20].any()
    assert np.array_equal(e_rgba[v < 20], e_rgb[v < 20])
