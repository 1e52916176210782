"""The table no view sees, marked in a capture's backgrounds (opformer_mf/capture/backgrounds.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from opformer_mf.capture.backgrounds import mark_unseen_table, table_seen_counts

H, W, F = 120, 160, 200.0
BOX = np.array([[-20.0, -15.0, 0.0], [20.0, 15.0, 30.0]])  # mm, standing on the table z = 0
REGION = np.array([[-40.0, -40.0], [40.0, 40.0]])


def _look_at(centre: np.ndarray) -> np.ndarray:
    """T_cam_from_obj of an OpenCV camera at ``centre`` looking at (0, 0, 10) with the table's z up in its image."""
    fwd = np.array([0.0, 0.0, 10.0]) - centre
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ centre
    return T


def _orbit(n: int = 16, elevation_deg: float = 35.0, dist: float = 250.0):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    e = np.radians(elevation_deg)
    T = np.stack([_look_at(dist * np.array([np.cos(t) * np.cos(e), np.sin(t) * np.cos(e), np.sin(e)])) for t in a])
    K = np.tile(np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]]), (n, 1, 1))
    corners = np.array([[x, y, z] for x in BOX[:, 0] for y in BOX[:, 1] for z in BOX[:, 2]])
    masks = np.zeros((n, H, W), bool)
    for i in range(n):  # a box's silhouette is the convex hull of its projected corners
        p = (corners @ T[i, :3, :3].T + T[i, :3, 3]) @ K[i].T
        uv = (p[:, :2] / p[:, 2:]).astype(np.float32)
        m = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(m, np.round(cv2.convexHull(uv)[:, 0]).astype(np.int32), 1)
        masks[i] = m > 0
    return masks, K, T


def _cell(x: float, y: float, cells: int = 64) -> tuple[int, int]:
    step = (REGION[1] - REGION[0]) / cells
    return int((y - REGION[0, 1]) // step[1]), int((x - REGION[0, 0]) // step[0])


def test_the_table_under_the_object_is_seen_by_no_view_and_the_open_table_by_many():
    masks, K, T = _orbit()
    seen = table_seen_counts(masks, K, T, 0.0, REGION, cells=64)
    assert seen.shape == (64, 64) and seen.dtype == np.int32
    assert seen[_cell(0, 0)] == 0 and seen[_cell(15, 10)] == 0  # under the box
    assert seen[_cell(35, 35)] >= 10 and seen[_cell(-35, 0)] >= 10  # open table around it
    inside = seen[_cell(-18, -13)[0] : _cell(18, 13)[0] + 1, _cell(-18, -13)[1] : _cell(18, 13)[1] + 1]
    assert (inside == 0).all()


def test_alpha_is_zero_where_the_ray_meets_the_hidden_table():
    masks, K, T = _orbit()
    bgs = np.random.default_rng(0).integers(0, 255, (len(masks), H, W, 3), dtype=np.uint8)
    out = mark_unseen_table(bgs, masks, K, T, 0.0, REGION, cells=128)
    assert out.shape == (len(masks), H, W, 4) and out.dtype == np.uint8
    assert np.array_equal(out[..., :3], bgs)
    hidden = out[..., 3] == 0
    assert set(np.unique(out[..., 3])) == {0, 255}
    # only object pixels look at the table under the object, the lower part of its side faces ...
    assert hidden[~masks].mean() < 0.005
    frac = hidden[masks].mean()
    assert 0.2 < frac < 0.8
    # ... while its top face looks past it, at the open table behind (the mask's upper rows)
    rows = [np.nonzero(m.any(1))[0] for m in masks]
    top = np.stack([np.isin(np.arange(H), r[: max(1, len(r) // 6)])[:, None] & m for r, m in zip(rows, masks)])
    assert hidden[top].mean() < 0.1
    # rays that go up into the room never meet the table
    assert not hidden[:, : H // 4].any()


def test_more_views_needed_hides_more_and_bad_input_is_named():
    masks, K, T = _orbit()
    bgs = np.zeros((len(masks), H, W, 3), np.uint8)
    a1 = mark_unseen_table(bgs, masks, K, T, 0.0, REGION, min_views=1)[..., 3] == 0
    a5 = mark_unseen_table(bgs, masks, K, T, 0.0, REGION, min_views=5)[..., 3] == 0
    assert (a5 | ~a1).all() and a5.sum() > a1.sum()
    with pytest.raises(ValueError, match="mark_unseen_table: backgrounds must be uint8"):
        mark_unseen_table(bgs[..., :2], masks, K, T, 0.0, REGION)
    with pytest.raises(ValueError, match="do not describe the same views"):
        mark_unseen_table(bgs, masks, K[:3], T, 0.0, REGION)
    with pytest.raises(ValueError, match="region must be"):
        table_seen_counts(masks, K, T, 0.0, REGION[::-1])
