"""Synthetic BOP test sets: what the generator wrote reads back through opformer_mf.bop and matches an independent
re-render, with ground truth as bop_toolkit defines it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from opformer_mf.bop.dataset import BopDataset
from opformer_mf.bop.results import mask_bbox, read_detections_json
from opformer_mf.synthetic.bop_synth import (_outside_silhouette, _projected_bbox, expand_mesh_paths,
                                             make_bop_synth, synth_camera)  # fmt: skip
from opformer_mf.templates.mesh import Mesh, MeshError, load_mesh
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.templates.renderer import Renderer, RendererError

W, H = 160, 120
OBJ_IDS = [3, 7, 12]
DEPTH_RANGE = (260.0, 460.0)  # close, so that objects cover a few hundred pixels at 160 x 120
DELTA = 15.0


@pytest.fixture(scope="module")
def meshes():
    box = make_textured_object(1, kind="box", size_mm=110, faces_target=600, texture_size=64)
    cyl = make_textured_object(2, kind="cylinder", size_mm=90, faces_target=800, texture_size=64)
    blob = make_textured_object(3, kind="blob", size_mm=120, faces_target=800, texture_size=64)
    # Vertex-coloured (untextured) and off-centre: exercises the colour PLY path and the re-centring.
    rng = np.random.default_rng(0)
    blob = Mesh(blob.vertices + np.array([30.0, -12.0, 5.0], np.float32), blob.faces,
                vertex_colors=rng.uniform(0, 1, (blob.num_vertices, 3)), name="coloured_blob")  # fmt: skip
    return [box, cyl, blob]


@pytest.fixture(scope="module")
def synth(tmp_path_factory, renderer, meshes):
    root = tmp_path_factory.mktemp("synth") / "ds"
    summary = make_bop_synth(meshes, root, obj_ids=OBJ_IDS, n_scenes=1, images_per_scene=3, objects_per_image=(3, 3),
                             width=W, height=H, seed=5, false_positive_rate=0.6, depth_range_mm=DEPTH_RANGE,
                             renderer=renderer, progress=False)  # fmt: skip
    return summary


def _records(root):
    ds = BopDataset(root)
    scene = ds.scene("test", 0, require_gt=True)
    return ds, scene, list(scene)


def _centred_meshes(root):
    return {o: load_mesh(root / "models" / f"obj_{o:06d}.ply") for o in OBJ_IDS}


def _toolkit_visib(depth_png_mm, depth_gt, K, delta):
    """bop_toolkit visibility.estimate_visib_mask_gt (bop19) on full distance images, written out independently."""
    ys, xs = np.mgrid[0 : depth_png_mm.shape[0], 0 : depth_png_mm.shape[1]]
    ray = np.sqrt(((xs - K[0, 2]) / K[0, 0]) ** 2 + ((ys - K[1, 2]) / K[1, 1]) ** 2 + 1.0)
    d_test, d_gt = (depth_png_mm * ray).astype(np.float32), (depth_gt * ray).astype(np.float32)
    return ((d_gt - d_test <= delta) | (d_test == 0)) & (d_gt > 0)


def test_layout_summary_and_reader(synth):
    root = synth.root
    for rel in ("camera.json", "models/models_info.json", "models_eval/models_info.json", "models/obj_000003.ply",
                "models/obj_000003.png", "models_eval/obj_000012.ply", "test/000000/rgb/000002.png",
                "test/000000/depth/000002.png", "test/000000/mask/000002_000002.png",
                "test/000000/mask_visib/000002_000002.png", "test_targets_bop19.json", "test_targets_bop24.json",
                "default_detections/gtjitter_synth-test.json", "bop_synth.json"):  # fmt: skip
        assert (root / rel).is_file(), rel
    assert not (root / "models" / "obj_000012.png").exists()  # vertex-coloured model: no texture
    assert not list(root.parent.glob(".ds.tmp-*"))  # written atomically
    assert (synth.n_scenes, synth.n_images, synth.n_instances, synth.obj_ids) == (1, 3, 9, OBJ_IDS)
    assert synth.detections_path == root / "default_detections" / "gtjitter_synth-test.json"
    assert "3 images" in str(synth) and "\n" not in str(synth)
    ds, scene, ims = _records(root)
    assert ds.obj_ids == OBJ_IDS and ds.scene_ids("test") == [0] and scene.im_ids == [0, 1, 2]
    K = synth_camera(W, H)
    cam = ds.camera()
    assert (cam["width"], cam["height"]) == (W, H)
    np.testing.assert_allclose([cam["fx"], cam["fy"], cam["cx"], cam["cy"]], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    for im in ims:
        np.testing.assert_allclose(im.camera.K, K)
        assert im.camera.depth_scale == cam["depth_scale"] == 0.1
        assert len(im.gts) == 3 and im.size() == (W, H)
        assert im.load_rgb().std() > 20  # objects on clutter, not a blank image
    assert len({im.load_rgb().tobytes() for im in ims}) == 3


def test_poses_round_trip_and_depth_matches_a_rerender(synth, renderer):
    """Poses read back + models read back, rendered again, give the depth PNG and the amodal masks."""
    _, _, ims = _records(synth.root)
    models = _centred_meshes(synth.root)
    for im in ims:
        poses = [g.T_cam_from_obj for g in im.gts]
        for T in poses:
            R = T[:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            assert np.linalg.det(R) > 0 and DEPTH_RANGE[0] - 1e-6 <= T[2, 3] <= DEPTH_RANGE[1] + 1e-6
        scene = renderer.render_scene([models[g.obj_id] for g in im.gts], poses, im.camera.K)
        depth = im.load_depth()
        assert ((depth > 0) == (scene.depth > 0)).mean() > 0.999
        both = (depth > 0) & (scene.depth > 0)
        assert np.abs(depth[both] - scene.depth[both]).max() <= 0.05 + 1e-3  # depth_scale / 2
        for k, g in enumerate(im.gts):
            alone = renderer.render_depth(models[g.obj_id], im.camera.K, g.T_cam_from_obj)[0]
            assert ((alone > 0) == im.load_mask(k, visib=False)).mean() > 0.999


def test_masks_and_gt_info_follow_the_toolkit(synth, renderer):
    _, _, ims = _records(synth.root)
    models = _centred_meshes(synth.root)
    fractions = []
    for im in ims:
        depth = im.load_depth()
        for k, (g, info) in enumerate(zip(im.gts, im.gt_infos)):
            mask, visib = im.load_mask(k, visib=False), im.load_mask(k, visib=True)
            assert not (visib & ~mask).any()  # mask_visib within the amodal mask
            assert 0.0 <= info.visib_fract <= 1.0
            assert info.px_count_visib == visib.sum() and info.px_count_valid == mask.sum()  # no depth holes here
            assert info.px_count_all >= mask.sum() > 0
            assert info.visib_fract == pytest.approx(visib.sum() / info.px_count_all)
            if info.px_count_all == mask.sum():  # not truncated: the fraction is the pixel ratio of the two PNGs
                assert info.visib_fract == pytest.approx(visib.sum() / mask.sum())
            # Visibility = the toolkit's delta test between the depth PNG and the object rendered alone.
            alone = renderer.render_depth(models[g.obj_id], im.camera.K, g.T_cam_from_obj)[0]
            expect = _toolkit_visib(depth, alone, im.camera.K, DELTA)
            assert (expect != visib).sum() <= 2
            if visib.any():
                ys, xs = np.nonzero(visib)
                assert info.bbox_visib == (xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min())
                if info.px_count_all == mask.sum():
                    ys, xs = np.nonzero(mask)
                    assert info.bbox_obj == (xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min())
            else:
                assert info.bbox_obj == info.bbox_visib == (-1, -1, -1, -1)
            fractions.append(info.visib_fract)
    assert min(fractions) < 0.95  # the layout produced occlusions


def test_truncated_silhouette_counts_like_the_toolkits_3x_canvas(renderer, meshes):
    """px_count_all / bbox_obj of a truncated object: the image plus the tiles around it = one render on a canvas
    three times the image size with the principal point shifted by one image (calc_gt_info.py)."""
    K = synth_camera(W, H)
    mesh = meshes[0]
    T = np.eye(4)
    T[:3, 3] = [-150.0, 40.0, 320.0]  # well past the left border
    inside = renderer.render_depth(mesh, K, T)[0] > 0
    out = _outside_silhouette(renderer, mesh, T, K, _projected_bbox(T, *mesh.bbox(), K))
    assert inside.any() and out.count > 0
    big = Renderer(3 * W, 3 * H)
    try:
        Kb = K.copy()
        Kb[0, 2] += W
        Kb[1, 2] += H
        large = big.render_depth(mesh, Kb, T)[0] > 0
    finally:
        big.close()
    assert abs(int(inside.sum()) + out.count - int(large.sum())) <= 3
    ys, xs = np.nonzero(large)
    assert abs(out.xmin - (xs.min() - W)) <= 1 and abs(max(out.ymax, np.nonzero(inside)[0].max()) - (ys.max() - H)) <= 1


def test_targets_match_gt_info(synth):
    ds, _, ims = _records(synth.root)
    expect = {}
    for im in ims:
        for g, info in zip(im.gts, im.gt_infos):
            if info.visib_fract >= 0.1:
                expect[(im.im_id, g.obj_id)] = expect.get((im.im_id, g.obj_id), 0) + 1
    t19 = ds.targets_bop19()
    assert {(t.im_id, t.obj_id): t.inst_count for t in t19} == expect and all(t.scene_id == 0 for t in t19)
    assert synth.n_targets_bop19 == len(t19)
    assert sorted((t.scene_id, t.im_id) for t in ds.targets_bop24()) == [(0, 0), (0, 1), (0, 2)]


def test_default_detections(synth):
    _, _, ims = _records(synth.root)
    dets = read_detections_json(synth.detections_path)
    assert len(dets) == synth.n_detections and synth.n_false_positives > 0
    by_im = {im.im_id: im for im in ims}
    n_tp = 0
    for d in dets:
        im = by_im[d.im_id]
        m = d.with_mask().mask
        assert d.scene_id == 0 and m.shape == (H, W) and m.any()
        assert tuple(d.bbox) == mask_bbox(m)  # COCO box of the segmentation
        k, kind = d.extra["synth_gt_id"], d.extra["synth_kind"]
        if kind == "tp":
            n_tp += 1
            gt = im.load_mask(k, visib=True)
            iou = (m & gt).sum() / (m | gt).sum()
            assert d.obj_id == im.gts[k].obj_id and iou > 0.5 and 0.3 <= d.score <= 1.0
        else:
            assert k == -1 and kind in ("fp_label", "fp_background") and 0.05 <= d.score < 0.5
            # A false positive never carries the label of the object under it.
            for j, g in enumerate(im.gts):
                gt = im.load_mask(j, visib=True)
                if g.obj_id == d.obj_id and gt.any():
                    assert (m & gt).sum() / (m | gt).sum() < 0.5
    assert n_tp == sum(1 for im in ims for i in im.gt_infos if i.px_count_visib > 0)
    assert n_tp + synth.n_false_positives == len(dets)
    for im_id in by_im:  # sorted by score within an image, one running time per image
        s = [d.score for d in dets if d.im_id == im_id]
        assert s == sorted(s, reverse=True) and {d.time for d in dets if d.im_id == im_id} == {0.0}


def test_models_and_models_info(synth, meshes):
    ds = BopDataset(synth.root)
    for o, mesh in zip(OBJ_IDS, meshes):
        info = ds.models_info(eval=True)[o]
        assert info.diameter == pytest.approx(mesh.diameter(), abs=1e-4)
        assert ds.models_info(eval=False)[o].diameter == info.diameter
        assert len(info.symmetries_discrete) == 0 and not info.symmetries_continuous
        model = ds.model(o)
        lo, hi = model.vertices.min(0), model.vertices.max(0)
        np.testing.assert_allclose(0.5 * (lo + hi), 0.0, atol=1e-3)  # origin at the bbox centre
        np.testing.assert_allclose(info.min_xyz, lo, atol=1e-9)
        np.testing.assert_allclose(info.size_xyz, hi - lo, atol=1e-9)
        assert (synth.root / "models" / f"obj_{o:06d}.ply").read_bytes() == \
            (synth.root / "models_eval" / f"obj_{o:06d}.ply").read_bytes()
        m = load_mesh(synth.root / "models" / f"obj_{o:06d}.ply")
        assert m.num_faces == mesh.num_faces and m.is_textured == mesh.is_textured
        assert m.is_textured or m.vertex_colors is not None
    files, ids = expand_mesh_paths([synth.root / "models"])
    assert ids == OBJ_IDS and [f.name for f in files] == [f"obj_{o:06d}.ply" for o in OBJ_IDS]


def test_seeded_and_instance_map_visibility(tmp_path, renderer, meshes):
    kw = dict(obj_ids=OBJ_IDS, n_scenes=1, images_per_scene=1, objects_per_image=4, width=W, height=H, seed=9,
              depth_range_mm=DEPTH_RANGE, renderer=renderer, progress=False)  # fmt: skip
    a = make_bop_synth(meshes, tmp_path / "a", **kw)
    b = make_bop_synth(meshes, tmp_path / "b", visib_delta=None, **kw)
    ga, gb = (json.loads((s.root / "test/000000/scene_gt.json").read_text()) for s in (a, b))
    assert ga == gb and len(ga["0"]) == 4
    assert (a.root / "test/000000/rgb/000000.png").read_bytes() == (b.root / "test/000000/rgb/000000.png").read_bytes()
    _, _, (im,) = _records(b.root)
    models = _centred_meshes(b.root)
    scene = renderer.render_scene([models[g.obj_id] for g in im.gts], [g.T_cam_from_obj for g in im.gts], im.camera.K)
    for k in range(4):
        assert (im.load_mask(k, visib=True) != scene.mask_visib(k)).sum() <= 2


def test_bad_input_leaves_no_output(tmp_path, renderer, meshes, synth):
    out = tmp_path / "out"
    kw = dict(n_scenes=1, images_per_scene=2, objects_per_image=2, width=W, height=H, renderer=renderer, progress=False)
    with pytest.raises(ValueError, match="no meshes"):
        make_bop_synth([], out, **kw)
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(MeshError, match="bad.ply"):
        make_bop_synth([meshes[0], bad], out, **kw)
    with pytest.raises(FileNotFoundError, match="missing.obj"):
        make_bop_synth([tmp_path / "missing.obj"], out, **kw)
    with pytest.raises(ValueError, match="obj_ids"):
        make_bop_synth(meshes[:2], out, obj_ids=[1, 1], **kw)
    with pytest.raises(ValueError, match="split"):
        make_bop_synth(meshes[:1], out, split="test_x", **kw)
    before = sorted(p.name for p in synth.root.rglob("*"))
    with pytest.raises(FileExistsError, match="exists"):
        make_bop_synth(meshes[:1], synth.root, **kw)
    assert sorted(p.name for p in synth.root.rglob("*")) == before

    class Failing:  # a renderer that breaks on the second image
        def __init__(self, r):
            self.r, self.width, self.height, self.calls = r, r.width, r.height, 0

        def render_scene(self, *a, **k):
            self.calls += 1
            if self.calls == 2:
                raise RuntimeError("GPU fell over")
            return self.r.render_scene(*a, **k)

        def __getattr__(self, name):
            return getattr(self.r, name)

    with pytest.raises(RuntimeError, match="fell over"):
        make_bop_synth(meshes, out, **{**kw, "renderer": Failing(renderer)})
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.ply"]


def test_cli_parser(tmp_path, capsys):
    from opformer_mf.cli import build_parser

    parser = build_parser()
    with pytest.raises(SystemExit):  # a mesh source is required
        parser.parse_args(["bop", "synth", "--out", str(tmp_path / "x")])
    args = parser.parse_args(["bop", "synth", "--procedural", "2", "--out", str(tmp_path / "cli"), "--scenes", "1",
                              "--images-per-scene", "1", "--objects-per-image", "1", "2", "--width", "64",
                              "--height", "48", "--fp-rate", "0"])  # fmt: skip
    try:
        assert args.func(args) == 0
    except RendererError as e:
        pytest.skip(f"no headless GL: {e}")
    assert "wrote BOP split 'test'" in capsys.readouterr().out
    assert BopDataset(tmp_path / "cli").obj_ids == [1, 2]
