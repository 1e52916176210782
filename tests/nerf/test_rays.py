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


def _pool_per_view(images, masks, band_rel, band_min_px, backgrounds=None, edge_px=0.0):
    """The pool picked view by view with numpy (np.nonzero per view, concatenated): what PixelPool.build gives on
    the stacked views."""
    import cv2

    parts: dict[str, list] = {k: [] for k in ("view", "v", "u", "rgb", "bg", "edge")}
    fg_bg = [[], []]
    for i, (img, m) in enumerate(zip(images, masks)):
        out = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 5)
        inside = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 5)
        band = max(band_min_px, band_rel * float(np.sqrt(m.sum())))
        for side, (sel, d) in enumerate(((m, inside), ((out > 0) & (out <= band), out))):
            vs, us = np.nonzero(sel)
            e = None
            if backgrounds is not None:
                b = backgrounds[i]
                seen = b[..., 3] >= 128 if b.shape[-1] == 4 else np.ones(m.shape, bool)
                e = (b[vs, us, :3], (d[vs, us] <= edge_px) & seen[vs, us])
            fg_bg[side].append((np.full(len(us), i), vs, us, img[vs, us], e))
    for side in fg_bg:
        for view, vs, us, rgb, e in side:
            parts["view"].append(view), parts["v"].append(vs), parts["u"].append(us), parts["rgb"].append(rgb)
            if e is not None:
                parts["bg"].append(e[0]), parts["edge"].append(e[1])
    return {k: np.concatenate(v) for k, v in parts.items() if v}, sum(len(p[1]) for p in fg_bg[0])


def test_pool_of_views_of_different_sizes_equals_the_per_view_pick():
    rng = np.random.default_rng(3)
    sizes = [(40, 50), (33, 61), (47, 38)]
    masks = [_disc(h, w, r) for (h, w), r in zip(sizes, (10.0, 7.0, 12.0))]
    images = [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for h, w in sizes]
    backs = [rng.integers(0, 255, (h, w, c), dtype=np.uint8) for (h, w), c in zip(sizes, (3, 4, 3))]
    for bgs, edge_px in ((None, 0.0), (backs, 1.5)):
        pool = PixelPool.build(images, masks, "cpu", band_rel=0.3, band_min_px=3.0, backgrounds=bgs, edge_px=edge_px)
        ref, n_fg = _pool_per_view(images, masks, 0.3, 3.0, bgs, edge_px)
        assert pool.n_fg == n_fg and pool.n_bg == len(ref["u"]) - n_fg
        assert pool.view.dtype == torch.int64 and pool.u.dtype == torch.float32 and pool.rgb.dtype == torch.uint8
        assert np.array_equal(pool.view.numpy(), ref["view"]) and np.array_equal(pool.rgb.numpy(), ref["rgb"])
        assert np.array_equal(pool.u.numpy(), ref["u"].astype(np.float32))
        assert np.array_equal(pool.v.numpy(), ref["v"].astype(np.float32))
        if bgs is not None:
            assert np.array_equal(pool.bg_rgb.numpy(), ref["bg"]) and np.array_equal(pool.edge.numpy(), ref["edge"])
