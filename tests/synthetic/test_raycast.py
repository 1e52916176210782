"""The ray-cast BOP generator: its own renderer agrees with the project's once the half-pixel convention is accounted
for, and what it writes is a BOP split that the project's readers take, with exact poses and detections."""

from __future__ import annotations

import numpy as np
import pytest
from opformer_mf.templates.mesh import Mesh, load_mesh
from opformer_mf.templates.renderer import Light

from opformer_mf.bop.dataset import BopDataset
from opformer_mf.bop.results import default_detections_file, read_detections_json
from opformer_mf.geometry import random_rotation
from opformer_mf.synthetic.bop_synth import _outside_silhouette, _projected_bbox, synth_camera
from opformer_mf.synthetic.outside_objects import outside_objects
from opformer_mf.synthetic.raycast import Lighting, Material, RayCaster, composite, corner_K, opencv_K
from opformer_mf.synthetic.raycast_bop import make_raycast_bop, raycast_camera
from opformer_mf.synthetic.raycast_look import sensor

W, H = 96, 72
DEPTH_RANGE = (230.0, 380.0)


@pytest.fixture(scope="module")
def objects():
    kw = {"size_mm": (100.0, 150.0), "faces": (600, 1500), "texture_size": 64}
    textured = outside_objects(1, seed=4, textureless_fraction=0.0, **kw)[0]
    flat = outside_objects(1, seed=5, textureless_fraction=1.0, **kw)[0]
    return [textured, flat]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, objects):
    root = tmp_path_factory.mktemp("raycast") / "ds"
    summary = make_raycast_bop(objects, root, n_scenes=1, images_per_scene=2, objects_per_image=(2, 2), width=W,
                               height=H, seed=3, depth_range_mm=DEPTH_RANGE, false_positive_rate=0.5,
                               progress=False)  # fmt: skip
    return summary


def _pose(rng, z):
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = [rng.uniform(-10, 10), rng.uniform(-10, 10), z]
    return T


def test_objects_are_multi_part_sized_and_textured_or_flat(objects):
    textured, flat = objects
    assert textured.is_textured and textured.vertex_colors is None
    assert not flat.is_textured and np.ptp(flat.vertex_colors, 0).max() == 0  # one flat colour
    for m in objects:
        assert 100.0 - 1e-3 <= 2 * m.bounding_radius() <= 150.0 + 1e-3
        np.testing.assert_allclose(m.bbox_center(), 0.0, atol=1e-3)
        assert 300 <= m.num_faces <= 1500
    full = outside_objects(3, seed=0)
    assert all(40.0 <= 2 * m.bounding_radius() <= 250.0 + 1e-3 and m.num_faces <= 10000 for m in full)
    assert [m.num_faces for m in full] == [m.num_faces for m in outside_objects(3, seed=0)]  # seeded


def test_depth_matches_the_project_renderer_with_the_half_pixel_restated(renderer, objects):
    """Same pose, same camera: the ray caster given corner_K(K) reproduces the GL renderer's depth with OpenCV K."""
    rng = np.random.default_rng(0)
    K = synth_camera(W, H)
    caster = RayCaster(W, H)
    for m in objects:
        T = _pose(rng, 300.0)
        ref = renderer.render_depth(m, K, T)[0]
        ours = caster.render_depth(m, corner_K(K), T)[0]
        naive = caster.render_depth(m, K, T)[0]  # the convention ignored: half a pixel off
        both = (ref > 0) & (ours > 0)
        assert both.sum() > 300
        assert np.median(np.abs(ref[both] - ours[both])) < 1.0
        xor, xor_naive = ((ref > 0) ^ (ours > 0)).sum(), ((ref > 0) ^ (naive > 0)).sum()
        assert xor <= 0.01 * both.sum() and xor < xor_naive


def test_texture_orientation_matches_the_project_renderer(renderer, objects):
    """A smooth ramp texture under ambient-only light: the same albedo at the same pixels (UV and row conventions)."""
    m = objects[0]
    ys, xs = np.mgrid[0:64, 0:64]
    ramp = np.stack([xs * 4, ys * 4, np.full_like(xs, 128)], -1).astype(np.uint8)
    m = Mesh(m.vertices, m.faces, uvs=m.uvs, texture=ramp, name="ramp")
    K = synth_camera(W, H)
    T = _pose(np.random.default_rng(1), 260.0)
    ref = renderer.render(m, K, T, light=Light(ambient=1.0, diffuse=0.0))
    caster = RayCaster(W, H)
    hits = [caster.cast(m, corner_K(K), T)]
    depth, inst = composite(hits)
    img = caster.shade([m], [T], corner_K(K), hits, inst, depth, Lighting([], np.ones(3)), [Material(0.0)],
                       np.zeros((H, W, 3), np.uint8))  # fmt: skip
    import cv2

    inner = cv2.erode((ref.mask[0] & (inst == 0)).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    diff = np.abs(np.round(img * 255).astype(int) - ref.rgb[0].astype(int))[inner][:, :2]
    assert inner.sum() > 200 and np.median(diff) <= 4


def test_truncated_silhouette_counts_the_3x_canvas(objects):
    """bop_synth's tiles, cast with the ray caster's K, count what one cast on a 3x canvas sees."""
    m = objects[1]
    Kc = corner_K(synth_camera(W, H))
    T = np.eye(4)
    T[:3, 3] = [-130.0, 30.0, 260.0]
    inside = RayCaster(W, H).cast(m, Kc, T).depth > 0
    out = _outside_silhouette(RayCaster(W, H), m, T, Kc, _projected_bbox(T, *m.bbox(), Kc))
    Kb = Kc.copy()
    Kb[0, 2] += W
    Kb[1, 2] += H
    large = RayCaster(3 * W, 3 * H).cast(m, Kb, T).depth > 0
    assert inside.any() and out.count > 0
    assert int(inside.sum()) + out.count == int(large.sum())


def test_written_split_reads_back_with_exact_poses(dataset, renderer):
    root = dataset.root
    ds = BopDataset(root)
    assert ds.obj_ids == [1, 2] and (dataset.n_images, dataset.n_instances) == (2, 4)
    K_file = opencv_K(raycast_camera(W, H))
    cam = ds.camera()
    np.testing.assert_allclose([cam["fx"], cam["cx"], cam["cy"]], [K_file[0, 0], K_file[0, 2], K_file[1, 2]])
    models = {o: load_mesh(root / "models" / f"obj_{o:06d}.ply") for o in ds.obj_ids}
    assert models[1].is_textured and models[2].vertex_colors is not None
    for im in ds.scene("test", 0, require_gt=True):
        np.testing.assert_allclose(im.camera.K, K_file)
        depth = im.load_depth()
        poses = [g.T_cam_from_obj for g in im.gts]
        ref = renderer.render_scene([models[g.obj_id] for g in im.gts], poses, im.camera.K)
        both = (depth > 0) & ref.mask
        # Read with the written K, the GL render lands on the same pixels (half a pixel off: ~10 % of the area).
        assert ((depth > 0) ^ ref.mask).sum() <= 0.02 * ref.mask.sum()
        assert np.median(np.abs(depth[both] - ref.depth[both])) < 0.5
        assert im.load_rgb().std() > 10
        for k, (g, info) in enumerate(zip(im.gts, im.gt_infos)):
            mask, visib = im.load_mask(k, visib=False), im.load_mask(k, visib=True)
            assert not (visib & ~mask).any() and info.px_count_visib == visib.sum()
            assert (visib ^ (ref.instance == k)).sum() <= 0.02 * mask.sum() + 3  # the GL instance map agrees
            # The model's vertices, posed by scene_gt and projected with the written K, land in the mask.
            p = models[g.obj_id].vertices.astype(np.float64) @ g.R.T + g.t
            uv = np.round((p @ im.camera.K.T)[:, :2] / p[:, 2:3]).astype(int)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
            import cv2

            grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            assert ok.sum() > 50 and grown[uv[ok, 1], uv[ok, 0]].mean() > 0.99


def test_default_detections_validate(dataset):
    ds = BopDataset(dataset.root)
    path = default_detections_file(dataset.root, "outside", "test")
    assert path == dataset.detections_path
    dets = read_detections_json(path)
    assert len(dets) == dataset.n_detections >= 4
    ims = {im.im_id: im for im in ds.scene("test", 0, require_gt=True)}
    for d in dets:
        m = d.with_mask().mask
        assert m.shape == (H, W) and m.any()
        if d.extra["synth_kind"] == "tp":
            gt = ims[d.im_id].load_mask(d.extra["synth_gt_id"], visib=True)
            assert d.obj_id == ims[d.im_id].gts[d.extra["synth_gt_id"]].obj_id and (m & gt).sum() / (m | gt).sum() > 0.5


def test_sensor_adds_noise_and_keeps_the_level():
    rng = np.random.default_rng(0)
    flat = np.full((40, 50, 3), 0.5, np.float32)
    out = sensor(rng, flat)
    assert out.dtype == np.uint8 and out.shape == (40, 50, 3)
    assert abs(out.mean() - 127.5) < 3 and out.std() > 0.5


def test_bad_arguments(tmp_path, objects):
    with pytest.raises(ValueError, match="image size"):
        make_raycast_bop(objects, tmp_path / "a", width=0, height=H, progress=False)
    with pytest.raises(ValueError, match="no meshes"):
        make_raycast_bop([], tmp_path / "b", width=W, height=H, progress=False)
    with pytest.raises(ValueError, match="n must be"):
        outside_objects(0)
    with pytest.raises(ValueError, match="image size"):
        RayCaster(0, 10)
    empty = Mesh(np.zeros((3, 3)), np.zeros((0, 3)), name="empty")
    with pytest.raises(ValueError, match="no faces"):
        RayCaster(W, H).cast(empty, synth_camera(W, H), np.eye(4))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
