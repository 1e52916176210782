import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import opformer_mf.files as files
from opformer_mf.bop.dataset import (
    BopDataset,
    CameraInfo,
    ContinuousSymmetry,
    GTInfo,
    GTPose,
    ModelInfo,
    TargetBop19,
    TargetBop24,
    load_model,
)
from opformer_mf.readers import read_bop_onboarding
from opformer_mf.files import BopFormatError, DataError, ImageError, JsonError, join_inside, safe_relpath
from opformer_mf.bop.writers import (
    compute_model_info,
    points_diameter,
    targets_from_gt,
    write_depth_png,
    write_mask_png,
    write_model_ply,
    write_models_info,
    write_rgb_png,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
    write_targets_bop19,
    write_targets_bop24,
)

K = np.array([[600.0, 0.0, 31.5], [0.0, 610.0, 23.5], [0.0, 0.0, 1.0]])


def _tiny_dataset(root, rng):
    """models_eval (2 objects, one with symmetries), test/000003 with 2 images, rgb/depth/masks, targets, onboarding."""
    verts = rng.uniform(-20, 20, (30, 3))
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    infos = {1: compute_model_info(1, verts, [flip],
                                   [ContinuousSymmetry(np.array([0, 0, 1.0]), np.array([0, 1.0, 0]))]),
             7: compute_model_info(7, verts * 2)}
    for o, s in ((1, 1.0), (7, 2.0)):
        write_model_ply(root / "models_eval" / f"obj_{o:06d}.ply", verts * s, np.array([[0, 1, 2], [2, 3, 4]]))
    write_models_info(root / "models_eval" / "models_info.json", infos)
    sdir = root / "test" / "000003"
    R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    gts = {0: [GTPose(1, R, np.array([1.0, 2.0, 500.0])), GTPose(7, np.eye(3), np.array([0.0, 0.0, 800.0]))],
           5: [GTPose(7, R.T, np.array([-3.0, 4.0, 650.5]))]}
    infos_gt = {0: [GTInfo((1, 2, 3, 4), (1, 2, 3, 3), 12, 11, 9, 0.75), GTInfo(visib_fract=0.05)],
                5: [GTInfo((0, 0, 5, 5), (0, 0, 5, 5), 25, 25, 25, 1.0)]}
    cams = {0: CameraInfo(K, 0.1, np.eye(3), np.array([0, 0, 10.0])), 5: CameraInfo(K, 0.1)}
    write_scene_camera(sdir / "scene_camera.json", cams)
    write_scene_gt(sdir / "scene_gt.json", gts)
    write_scene_gt_info(sdir / "scene_gt_info.json", infos_gt)
    depth = rng.uniform(300, 1500, (48, 64)).astype(np.float32)
    write_depth_png(sdir / "depth" / "000000.png", depth, 0.1)
    write_rgb_png(sdir / "rgb" / "000000.png", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    mask = rng.random((48, 64)) < 0.3
    write_mask_png(sdir / "mask_visib" / "000000_000001.png", mask)
    t19, t24 = targets_from_gt(3, gts, infos_gt)
    write_targets_bop19(root / "test_targets_bop19.json", t19)
    write_targets_bop24(root / "test_targets_bop24.json", t24)
    # onboarding: static (poses on every frame) and dynamic (first frame only)
    K1 = K.copy()
    K1[:2] *= 1.01
    for folder, posed in (("onboarding_static/obj_000001_up", [0, 1]), ("onboarding_dynamic/obj_000001", [0])):
        d = root / folder
        write_scene_camera(d / "scene_camera.json", {0: CameraInfo(K), 1: CameraInfo(K1)})
        write_scene_gt(d / "scene_gt.json", {i: [GTPose(1, R, np.array([0, 0, 400.0 + i]))] for i in posed})
        for i in (0, 1):
            write_rgb_png(d / "rgb" / f"{i:06d}.png", np.zeros((48, 64, 3), np.uint8))
            write_mask_png(d / "mask_visib" / f"{i:06d}_000000.png",
                           np.pad(np.ones((10, 8), bool), ((10, 28), (20, 36))))
    return infos, gts, infos_gt, depth, mask


def test_writers_round_trip_through_the_reader(tmp_path, rng):
    infos, gts, infos_gt, depth, mask = _tiny_dataset(tmp_path, rng)
    ds = BopDataset(tmp_path)
    mi = ds.models_info(eval=True)
    assert sorted(mi) == [1, 7] and ds.obj_ids == [1, 7]
    assert mi[1].diameter == pytest.approx(infos[1].diameter)
    assert np.array_equal(mi[1].symmetries_discrete, infos[1].symmetries_discrete)
    assert np.array_equal(mi[1].symmetries_continuous[0].offset, [0, 1.0, 0])
    assert len(mi[7].symmetries_continuous) == 0 and len(mi[7].symmetries_discrete) == 0
    model = ds.model(7)
    assert model.vertices.shape == (30, 3) and model.faces.shape == (2, 3)
    assert ds.scene_ids("test") == [3]
    sc = ds.scene("test", 3)
    assert sc.im_ids == [0, 5]
    img = sc.image(0)
    assert np.array_equal(img.camera.K, K) and img.camera.depth_scale == 0.1
    assert np.array_equal(img.camera.t_w2c, [0, 0, 10.0])
    assert [g.obj_id for g in img.gts] == [1, 7]
    assert np.array_equal(img.gts[0].R, gts[0][0].R) and np.array_equal(img.gts[0].t, gts[0][0].t)
    assert np.array_equal(img.gts[0].T_cam_from_obj[:3, 3], gts[0][0].t)
    assert img.gt_infos[0].visib_fract == 0.75 and img.gt_infos[0].bbox_obj == (1, 2, 3, 4)
    assert img.size() == (64, 48)
    d = img.load_depth()
    assert d.dtype == np.float32 and np.abs(d - depth).max() <= 0.05 + 1e-3
    assert img.load_rgb().shape == (48, 64, 3)
    assert np.array_equal(img.load_mask(1, visib=True), mask)
    with pytest.raises(FileNotFoundError):
        sc.image(5).load_depth()
    t19, t24 = ds.targets_bop19(), ds.targets_bop24()
    assert t19 == [TargetBop19(3, 0, 1, 1), TargetBop19(3, 5, 7, 1)]  # object 7 in image 0 has visib 0.05
    assert t24 == [TargetBop24(3, 0), TargetBop24(3, 5)]


def test_onboarding_folders_read_through_the_one_reader(tmp_path, rng):
    """The dataset lists onboarding objects; their views are read by readers.read_bop_onboarding, the one reader."""
    _tiny_dataset(tmp_path, rng)
    ds = BopDataset(tmp_path)
    assert ds.onboarding_obj_ids("static") == [1] and ds.onboarding_obj_ids("dynamic") == [1]
    views = read_bop_onboarding(tmp_path, 1, "static")
    assert len(views.images) == 2 and views.images.shape[1:] == (48, 64, 3)
    assert np.allclose(views.K[1][:2], K[:2] * 1.01) and views.T_cam_from_obj[1][2, 3] == 401.0
    assert views.masks[1].sum() == 80
    with pytest.raises(NotImplementedError, match="first frame only"):
        read_bop_onboarding(tmp_path, 1, "dynamic")
    with pytest.raises(ValueError):
        read_bop_onboarding(tmp_path, 1, "sideways")


def test_model_loader_keeps_unreferenced_vertices(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [50, 50, 50.0]])  # last vertex is in no face
    write_model_ply(tmp_path / "m.ply", v, np.array([[0, 1, 2]]))
    m = load_model(tmp_path / "m.ply")
    assert m.vertices.shape == (4, 3) and np.allclose(m.vertices[3], 50)


def test_points_diameter_is_exact(rng):
    p = rng.normal(size=(500, 3))
    brute = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1)).max()
    assert points_diameter(p) == pytest.approx(brute, abs=1e-12)


def test_paths_cannot_leave_the_dataset(tmp_path):
    for bad in ("../x", "a/../../b", "/etc/passwd", "C:\\x", "\\\\server\\share"):
        with pytest.raises(DataError):
            safe_relpath(bad)
    assert join_inside(tmp_path, "a/b.json") == tmp_path / "a" / "b.json"
    (tmp_path / "models_eval").mkdir()
    ds = BopDataset(tmp_path)
    with pytest.raises(DataError):
        ds.split_dir("../test")
    with pytest.raises(DataError):
        ds.targets_bop19("../../etc/targets.json")


def test_clear_errors_for_bad_files(tmp_path, rng):
    _tiny_dataset(tmp_path, rng)
    p = tmp_path / "test" / "000003" / "scene_gt.json"
    content = json.loads(p.read_text())
    content["0"][0]["cam_R_m2c"] = [1, 0, 0]
    p.write_text(json.dumps(content))
    with pytest.raises(BopFormatError, match=r"scene_gt.json: image 0 gt 0 cam_R_m2c has 3 values"):
        BopDataset(tmp_path).scene("test", 3)
    p.write_text("{not json")
    with pytest.raises(JsonError, match="scene_gt.json: cannot parse"):
        BopDataset(tmp_path).scene("test", 3)
    content["0"][0]["cam_R_m2c"] = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    content["x1"] = []
    p.write_text(json.dumps(content))
    with pytest.raises(BopFormatError, match="image id 'x1'"):
        BopDataset(tmp_path).scene("test", 3)
    with pytest.raises(FileNotFoundError, match="scene folder not found"):
        BopDataset(tmp_path).scene("test", 4)
    mi = tmp_path / "models_eval" / "models_info.json"
    mi.write_text(json.dumps({"1": {"min_x": 0}}))
    with pytest.raises(BopFormatError, match="object 1: missing 'diameter'"):
        BopDataset(tmp_path).models_info()
    (tmp_path / "test_targets_bop19.json").unlink()
    with pytest.raises(FileNotFoundError, match="test_targets_bop19.json"):
        BopDataset(tmp_path).targets_bop19()


def test_gt_info_count_must_match_gt(tmp_path, rng):
    _tiny_dataset(tmp_path, rng)
    p = tmp_path / "test" / "000003" / "scene_gt_info.json"
    content = json.loads(p.read_text())
    content["0"] = content["0"][:1]
    p.write_text(json.dumps(content))
    with pytest.raises(BopFormatError, match="image 0 has 1 entries but scene_gt.json has 2"):
        BopDataset(tmp_path).scene("test", 3)


def test_image_size_is_checked_before_decoding(tmp_path, rng, monkeypatch):
    p = tmp_path / "rgb.png"
    write_rgb_png(p, rng.integers(0, 255, (20, 30, 3), dtype=np.uint8))
    assert files.read_image(p).shape == (20, 30, 3)
    with pytest.raises(ImageError, match="expected 31x20"):
        files.read_image(p, expect_wh=(31, 20))
    monkeypatch.setattr(files, "MAX_IMAGE_PIXELS", 100)
    decoded = []
    monkeypatch.setattr(files, "_decode_bytes", lambda *a: decoded.append(1))
    with pytest.raises(ImageError, match="exceeds the 100 pixel limit"):
        files.read_image(p)
    assert decoded == []  # refused from the header alone
    (tmp_path / "bad.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(ImageError, match="unreadable image header"):
        files.read_mask(tmp_path / "bad.png")


def test_model_info_json_round_trip(tmp_path):
    info = ModelInfo(3, 120.5, np.array([-1.0, -2, -3]), np.array([2.0, 4, 6]), np.zeros((0, 4, 4)),
                     [ContinuousSymmetry(np.array([0.0, 1, 0]), np.array([0.0, 0, 5]))], {"note": "x"})
    write_models_info(tmp_path / "models_info.json", {3: info})
    raw = json.loads((tmp_path / "models_info.json").read_text())
    assert raw["3"]["symmetries_continuous"] == [{"axis": [0.0, 1.0, 0.0], "offset": [0.0, 0.0, 5.0]}]
    assert "symmetries_discrete" not in raw["3"] and raw["3"]["note"] == "x"
    from opformer_mf.bop.dataset import load_models_info

    back = load_models_info(tmp_path / "models_info.json")[3]
    assert back.diameter == 120.5 and np.array_equal(back.min_xyz, info.min_xyz) and back.extra == {"note": "x"}
