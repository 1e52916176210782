"""Finding the object without masks: convergence of the optical axes, the table plane, the object box; Sim(3)
alignment; masks from a NeRF's opacity. Synthetic point clouds test each step exactly; the shared SfM orbit tests
the chain on real (CPU SIFT) reconstructions."""

from __future__ import annotations

import numpy as np
import pytest

from opformer_mf.capture.align import Sim3, umeyama
from opformer_mf.capture.object_roi import ObjectRoiError, axes_convergence_point, find_object
from opformer_mf.capture.pipeline import add_masks, clean_mask, mask_box, masks_from_opacity, metric_scale
from opformer_mf.geometry import look_at, make_K, rotation_angle_deg
from opformer_mf.posed_views import PosedViews


def _rot(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def _orbit(n=40, radius=400.0, target=(0.0, 0.0, 40.0), elev=(20, 50), seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / n
    az, el = 4 * np.pi * t, np.radians(elev[0] + (elev[1] - elev[0]) * t)
    eye = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1) * radius + target
    return np.stack([look_at(e, np.asarray(target) + rng.normal(0, 3, 3)) for e in eye])


def _box_surface(rng, size, n) -> np.ndarray:
    """n points on the 5 visible faces (not the bottom) of an axis-aligned box standing on z = 0."""
    sx, sy, sz = size
    faces = rng.integers(0, 5, n)
    u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n)
    p = np.zeros((n, 3))
    top = faces == 0
    p[top] = np.stack([u[top] * sx, v[top] * sy, np.full(top.sum(), sz)], 1)
    for k, (axis, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1)], start=1):
        m = faces == k
        q = np.stack([u[m] * sx, u[m] * sy, (v[m] + 0.5) * sz], 1)
        q[:, axis] = sign * size[axis] / 2
        p[m] = q
    return p


def _scene(rng, size=(120.0, 80.0, 60.0), yaw=0.4, noise=0.5):
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    obj = _box_surface(rng, size, 300) @ Rz.T + [5.0, -8.0, 0.0]
    table = np.c_[rng.uniform(-300, 300, (1500, 2)), np.zeros(1500)]
    clutter = _box_surface(rng, (40.0, 40.0, 50.0), 60) + [200.0, 120.0, 0.0]  # another thing on the table
    wall = np.c_[rng.uniform(-1000, 1000, 600), np.full(600, 1200.0), rng.uniform(-700, 1500, 600)]
    pts = np.concatenate([obj, table, clutter, wall]) + rng.normal(0, noise, (2460, 3))
    return pts, Rz, np.array([5.0, -8.0, size[2] / 2])


def test_convergence_point_is_exact_and_robust():
    T = _orbit(target=(0.0, 0.0, 40.0))
    rng = np.random.default_rng(0)
    # exact aim (no jitter) -> exact point
    eye = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])
    exact = np.stack([look_at(e, [10.0, -5.0, 30.0]) for e in eye])
    x, D, resid = axes_convergence_point(exact)
    np.testing.assert_allclose(x, [10.0, -5.0, 30.0], atol=1e-6)
    assert resid < 1e-9 and D == pytest.approx(np.median(np.linalg.norm(eye - x, axis=1)))
    # a few frames aimed far off do not drag it
    bad = exact.copy()
    for i in rng.choice(len(bad), 4, replace=False):
        bad[i] = look_at(eye[i], eye[i] + rng.normal(0, 1, 3) * 100 + [0, 0, 300])
    x2, _, _ = axes_convergence_point(bad)
    assert np.linalg.norm(x2 - [10.0, -5.0, 30.0]) < 3.0


def test_parallel_axes_are_an_error():
    # a camera sliding along a wall, always looking the same way
    T = np.stack([look_at([x, 0.0, 100.0], [x, 500.0, 100.0]) for x in np.linspace(-300, 300, 20)])
    with pytest.raises(ObjectRoiError, match="parallel"):
        axes_convergence_point(T)


def test_outward_looking_cameras_are_an_error():
    # turning on the spot, looking outwards: the axes "meet" behind every camera
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    T = np.stack([look_at([10 * np.cos(t), 10 * np.sin(t), 0.0], [500 * np.cos(t), 500 * np.sin(t), 0.0]) for t in a])
    with pytest.raises(ObjectRoiError, match="behind|outwards"):
        axes_convergence_point(T)


def test_box_from_synthetic_points():
    rng = np.random.default_rng(1)
    pts, Rz, centre = _scene(rng)
    T = _orbit(target=(0.0, 0.0, 30.0))
    roi = find_object(T, pts)
    assert np.degrees(np.arccos(roi.plane_normal @ [0, 0, 1])) < 0.5
    np.testing.assert_allclose(roi.center, centre, atol=4.0)
    np.testing.assert_allclose(roi.box_size, [120.0, 80.0, 60.0], rtol=0.06)
    # x along the longer side, which is the object's own x (up to sign)
    assert abs(roi.T_world_from_obj[:3, 0] @ Rz[:, 0]) > np.cos(np.radians(3))
    np.testing.assert_allclose(roi.T_world_from_obj[:3, 2], [0, 0, 1], atol=1e-2)
    # the clutter and the wall are not part of the object
    obj_pts = pts[roi.object_points]
    assert (np.linalg.norm(obj_pts[:, :2] - [200.0, 120.0], axis=1) < 40).sum() == 0
    assert (obj_pts[:, 1] > 1000).sum() == 0


def test_big_top_face_does_not_win_the_plane():
    # A wide flat object with a densely textured top: its top face has more points than the visible table, but the
    # cameras' aim point lies below it, so it is not the support.
    rng = np.random.default_rng(2)
    obj = _box_surface(rng, (260.0, 220.0, 40.0), 2000)
    table = np.c_[rng.uniform(-350, 350, (700, 2)), np.zeros(700)]
    table = table[np.abs(table[:, 0]) > 140]
    pts = np.concatenate([obj, table]) + rng.normal(0, 0.5, (len(obj) + len(table), 3))
    roi = find_object(_orbit(target=(0.0, 0.0, 20.0)), pts)
    # z = 0, not the top face (z = 40) nor a plane slanted across both (the side faces' feet pull it a little)
    assert abs(roi.plane_offset) < 6.0 and np.degrees(np.arccos(roi.plane_normal[2])) < 1.5
    np.testing.assert_allclose(roi.box_size[2], 40.0, rtol=0.15)


def test_no_supporting_plane_is_an_error():
    rng = np.random.default_rng(3)
    ball = rng.normal(0, 60, (800, 3)) + [0, 0, 40]
    with pytest.raises(ObjectRoiError, match="supporting plane|stand on the table"):
        find_object(_orbit(target=(0.0, 0.0, 40.0)), ball)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(50, 3))
    R, s, t = _rot(rng), 3.7, rng.normal(size=3)
    dst = s * src @ R.T + t
    sim = umeyama(src, dst)
    assert sim.s == pytest.approx(s) and rotation_angle_deg(sim.R, R) < 1e-6
    np.testing.assert_allclose(sim.t, t, atol=1e-9)
    # cameras move with it: centres map like points, viewing directions rotate
    T = _orbit(n=5)
    T2 = Sim3(s, R, t).apply_to_cam_from_world(T)
    C = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])
    C2 = -np.einsum("nji,nj->ni", T2[:, :3, :3], T2[:, :3, 3])
    np.testing.assert_allclose(C2, s * C @ R.T + t, atol=1e-9)
    with pytest.raises(ValueError, match="collinear"):
        umeyama(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]))


def test_metric_scale_rules():
    size = np.array([2.0, 1.0, 0.5])
    assert metric_scale(size, object_size_mm=100.0)[:2] == (50.0, "mm")
    assert metric_scale(size, scale_mm=7.0)[:2] == (7.0, "mm")
    s, units, warning = metric_scale(size)
    assert (s, units) == (1.0, "sfm") and "SfM units" in warning
    with pytest.raises(ValueError):
        metric_scale(size, scale_mm=float("nan"))


class _SphereNerf:
    """A stand-in NeRF: opacity 1 inside the silhouette of a sphere at the object origin (returned as torch)."""

    def __init__(self, radius: float) -> None:
        self.radius = radius
        self.calls = 0

    def render(self, K, T, w, h):
        import torch

        self.calls += 1
        v, u = np.mgrid[0:h, 0:w]
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera frame
        c = T[:3, 3]  # sphere centre in the camera frame
        d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        dist = np.linalg.norm(np.cross(d, c), axis=-1)
        return {"opacity": torch.from_numpy((dist < self.radius).astype(np.float32))}


def _views(n=4):
    K = make_K(100.0, 100.0, 31.5, 23.5)
    T = np.stack([look_at(np.array([np.cos(a), np.sin(a), 0.5]) * 300, np.zeros(3)) for a in np.linspace(0, 3, n)])
    return PosedViews(images=np.zeros((n, 48, 64, 3), np.uint8), masks=np.ones((n, 48, 64), bool),
                      K=np.repeat(K[None], n, 0), T_cam_from_obj=T)  # fmt: skip


def test_masks_from_opacity():
    views = _views()
    model = _SphereNerf(30.0)
    masks = masks_from_opacity(model, views, threshold=0.5)
    assert masks.shape == (4, 48, 64) and model.calls == 4
    # sphere of radius 30 at ~335 mm: silhouette radius ~ 100 * 30 / 335 ~ 9 px -> area ~ 250 px
    area = masks.sum((1, 2))
    assert np.all((area > 180) & (area < 330))
    assert masks[:, 23, 31].all() and not masks[:, 0, 0].any()
    with pytest.raises(NotImplementedError):
        masks_from_opacity(None, views)


def test_clean_mask_drops_specks_and_pinholes_only():
    m = np.zeros((60, 80), bool)
    m[10:50, 10:40] = True  # the object, 1200 px
    m[20, 20] = m[30:32, 25:27] = False  # pinholes
    m[20:36, 52:68] = True  # a second part (256 px, > 10% of the largest): kept
    m[24:32, 56:64] = False  # ... with a real hole (64 px > 2% of the mask): kept
    m[55, 75] = m[2:4, 70:72] = True  # specks
    c = clean_mask(m)
    assert c[20, 20] and c[30:32, 25:27].all() and not c[55, 75] and not c[2:4, 70:72].any()
    assert c[20:24, 52:68].all() and not c[24:32, 56:64].any()
    assert not clean_mask(np.zeros((4, 4), bool)).any()


def test_mask_box_is_cut_above_the_table():
    box, table_z = mask_box(np.array([100.0, 60.0, 40.0]), pad=0.1, table_cut=0.05)
    assert table_z == -20.0
    np.testing.assert_allclose(box, [[-60.0, -36.0, -18.0], [60.0, 36.0, 24.0]])
    box, _ = mask_box(np.array([100.0, 60.0, 40.0]), table_cut=0.05, plane_noise=6.0)  # a noisy plane: cut deeper
    assert box[0, 2] == pytest.approx(-14.0)
    with pytest.raises(ValueError, match="cut"):
        mask_box(np.array([100.0, 60.0, 40.0]), table_cut=2.0)


def test_nerf_masks_on_the_orbit(orbit_capture):
    """The NeRF path of add_masks: unmasked views, the box cut above the table, opacity becomes the mask."""
    import copy

    res = copy.copy(orbit_capture.result)
    seen = {}

    def fake_trainer(views, box, table_z, out_dir):
        seen.update(n=len(views), all_true=bool(views.masks.all()), box=box, table_z=table_z, out_dir=out_dir)
        return _SphereNerf(float(np.linalg.norm(res.box_size)) / 4)

    add_masks(res, train_nerf=fake_trainer)
    assert res.mask_source == "nerf" and seen["n"] == len(res.images) and seen["all_true"]
    size = res.box_size
    # grown by 20% on the sides and the top; the bottom just above the table plane z = -size_z / 2, never below
    np.testing.assert_allclose(seen["box"][1], 0.7 * size)
    np.testing.assert_allclose(seen["box"][0, :2], -0.7 * size[:2])
    assert seen["table_z"] == pytest.approx(-size[2] / 2)
    assert seen["table_z"] < seen["box"][0, 2] < seen["table_z"] + 0.1 * size[2]
    np.testing.assert_allclose(res.nerf_box, seen["box"])
    assert res.masks.shape == res.images.shape[:3] and res.masks.any(axis=(1, 2)).all()
    res.posed_views().validate()
    with pytest.raises(NotImplementedError, match="masks"):
        add_masks(copy.copy(orbit_capture.result))

    class HidesView2(_SphereNerf):  # the object is "hidden" in view 2: that view is dropped, with a warning
        def render(self, K, T, w, h):
            out = super().render(K, T, w, h)
            if self.calls == 3:
                out["opacity"] = out["opacity"] * 0
            return out

    res2 = copy.copy(orbit_capture.result)
    res2.warnings = []
    add_masks(res2, train_nerf=lambda v, b, z, d: HidesView2(float(np.linalg.norm(res2.box_size)) / 4))
    n = len(orbit_capture.result.images)
    assert len(res2.images) == len(res2.masks) == len(res2.names) == n - 1
    assert res2.names[2] == orbit_capture.result.names[3] and "dropped" in res2.warnings[-1]
    res2.posed_views().validate()


def test_mask_box_grows_where_the_object_runs_into_it(orbit_capture):
    """A trainer whose model reports cut faces (the layered field's ``cut_faces``): add_masks moves those faces out by
    mask_box_grow of the box's extent and fits again, at most mask_box_rounds times, and says so in the warnings."""
    import copy

    from opformer_mf.capture.pipeline import CaptureConfig

    res = copy.copy(orbit_capture.result)
    res.warnings = []
    boxes = []

    class CutOnce(_SphereNerf):
        def cut_faces(self):
            return [(1, 0), (2, 1)] if len(boxes) == 1 else []

    def trainer(views, box, table_z, out_dir):
        boxes.append(np.array(box, copy=True))
        return CutOnce(float(np.linalg.norm(res.box_size)) / 4)

    add_masks(res, train_nerf=trainer)
    assert len(boxes) == 2
    ext = boxes[0][1] - boxes[0][0]
    grown = boxes[0].copy()
    grown[0, 1] -= 0.3 * ext[1]  # y-
    grown[1, 2] += 0.3 * ext[2]  # top
    np.testing.assert_allclose(boxes[1], grown)
    np.testing.assert_allclose(res.nerf_box, grown)
    assert any("y-, z+" in w and "fitted again" in w for w in res.warnings)

    class AlwaysCut(_SphereNerf):  # a field that always touches: the rounds are bounded
        def cut_faces(self):
            return [(0, 1)]

    calls = []
    res3 = copy.copy(orbit_capture.result)
    res3.warnings = []
    add_masks(res3,
              train_nerf=lambda v, b, z, d: calls.append(1) or AlwaysCut(float(np.linalg.norm(res3.box_size)) / 4),
              config=CaptureConfig(mask_box_rounds=1))  # fmt: skip
    assert len(calls) == 2


def test_object_box_on_the_orbit(orbit_capture):
    """CPU SIFT + SfM + find_object on the rendered orbit, compared with the truth after the Sim(3) alignment."""
    res, orbit, sim = orbit_capture.result, orbit_capture.orbit, orbit_capture.sim
    roi = res.roi
    # plane normal: the table's +z
    n = sim.R @ roi.plane_normal
    assert np.degrees(np.arccos(np.clip(n[2], -1, 1))) < 3.0
    # the true object centre lies in the found box
    R_w = sim.R @ roi.T_world_from_obj[:3, :3]
    c_w = sim.apply(roi.center[None])[0]
    c_obj = R_w.T @ (orbit.object_center_world - c_w) / sim.s
    assert np.all(np.abs(c_obj) <= roi.box_size / 2), (c_obj, roi.box_size)
    assert np.linalg.norm(orbit.object_center_world - c_w) < 0.1 * orbit.object_size.max()
    # size within 20%: horizontal sides (sorted; the box's x is its longer side) and height
    est = roi.box_size * sim.s
    true = orbit.object_size
    np.testing.assert_allclose(np.sort(est[:2]), np.sort(true[:2]), rtol=0.2)
    assert est[2] == pytest.approx(true[2], rel=0.2)
    # box axes along the object's (a box: its sides are the object's x/y axes)
    Rz = orbit.T_world_from_obj[:3, :3]
    assert np.abs(Rz[:, :2].T @ R_w[:, 0]).max() > np.cos(np.radians(10))
    # the metric result: its box has the given largest side, and the object frame is the box's
    assert res.units == "mm" and res.box_size.max() == pytest.approx(true.max())


def test_cameras_overview_shows_the_orbit():
    """A ring of cameras at one height: in the top view their dots lie on a circle around the box, in the side view
    on one row above the table line."""
    from opformer_mf.capture.pipeline import BOX_COLOUR, CAMERA_COLOUR, cameras_overview

    n, r, h = 12, 400.0, 150.0
    T = np.stack([look_at(np.array([r * np.cos(a), r * np.sin(a), h]), np.zeros(3))
                  for a in np.linspace(0, 2 * np.pi, n, endpoint=False)])  # fmt: skip
    box = np.array([120.0, 80.0, 60.0])
    S = 300
    img = cameras_overview(T, box, points=np.random.default_rng(0).normal(0, 30, (50, 3)), size=S)
    assert img.shape == (S, 2 * S, 3) and img.dtype == np.uint8
    top, side = img[:, :S], img[:, S:]
    ys, xs = np.nonzero(np.all(top == CAMERA_COLOUR, -1))
    by, bx = np.nonzero(np.all(top == BOX_COLOUR, -1))
    centre = np.array([bx.mean(), by.mean()])
    assert np.abs(np.array([xs.mean(), ys.mean()]) - centre).max() < 3  # the ring is centred on the box
    d = np.hypot(xs - centre[0], ys - centre[1])
    assert d.min() > 0.6 * d.max() and d.max() < S / 2  # on a circle, inside the frame
    sy, _ = np.nonzero(np.all(side == CAMERA_COLOUR, -1))
    gy, _ = np.nonzero(np.all(side == BOX_COLOUR, -1))
    assert sy.max() - sy.min() <= 8 and sy.max() < gy.min()  # one row, above the box (image y grows down)
