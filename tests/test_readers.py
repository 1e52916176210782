"""PosedViews readers: round trips through every writer, the OpenGL -> OpenCV conversion, and bad input."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from opformer_mf.files import DataError, write_png
from opformer_mf.geometry import look_at, make_K, project, transform_points
from opformer_mf.posed_views import PosedViews, PosedViewsError
from opformer_mf.readers import (
    MaskNotFoundError,
    read_bop_onboarding,
    read_bop_scene,
    read_colmap,
    read_transforms_json,
    rescale_K,
    write_bop_onboarding,
    write_colmap,
    write_transforms_json,
)

H, W = 48, 64
OBJ = 7


def _views(n: int = 8, seed: int = 0, lower: bool = False) -> PosedViews:
    """Random images, a disc mask around the projected object origin, cameras orbiting at 300-400 mm."""
    rng = np.random.default_rng(seed)
    K = make_K(58.0, 59.0, 31.3, 24.6)
    poses, masks = [], []
    yy, xx = np.mgrid[0:H, 0:W]
    for i in range(n):
        az = 2 * np.pi * i / n + rng.uniform(-0.2, 0.2)
        el = rng.uniform(0.2, 1.1) * (-1 if lower else 1)
        eye = rng.uniform(300, 400) * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        T = look_at(eye, rng.normal(0, 5, 3), (0.0, 0.0, -1.0 if lower else 1.0))
        poses.append(T)
        u, v = project(transform_points(T, np.zeros((1, 3))), K)[0]
        masks.append((xx - u) ** 2 + (yy - v) ** 2 < 12.0**2)
    return PosedViews(images=rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8), masks=np.stack(masks),
                      K=np.repeat(K[None], n, 0), T_cam_from_obj=np.stack(poses), obj_id=OBJ,
                      source="test")  # fmt: skip


def _same(a: PosedViews, b: PosedViews, pose_tol: float = 1e-6, k_tol: float = 1e-9) -> None:
    assert len(a) == len(b)
    np.testing.assert_allclose(a.T_cam_from_obj, b.T_cam_from_obj, atol=pose_tol, rtol=0)
    np.testing.assert_allclose(a.K, b.K, atol=k_tol, rtol=0)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.masks, b.masks)


@pytest.fixture()
def onboarding(tmp_path: Path) -> tuple[Path, PosedViews, PosedViews]:
    up, down = _views(8, seed=1), _views(8, seed=2, lower=True)
    ob = tmp_path / "ds" / "onboarding_static"
    write_bop_onboarding(up, ob, OBJ, "obj_{id:06d}_up")
    # The down capture's table frame is the object flipped: cam_R_w2c differs from cam_R_m2c, and must be ignored.
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    write_bop_onboarding(down, ob, OBJ, "obj_{id:06d}_down", T_cam_from_world=down.T_cam_from_obj @ flip)
    return tmp_path / "ds", up, down


def _edit_json(path: Path, fn) -> None:
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


# ----------------------------------------------------------------------------------------------------------------------
# BOP onboarding
# ----------------------------------------------------------------------------------------------------------------------
def test_bop_onboarding_merges_up_and_down_in_object_frame(onboarding):
    root, up, down = onboarding
    both = PosedViews(np.concatenate([up.images, down.images]), np.concatenate([up.masks, down.masks]),
                      np.concatenate([up.K, down.K]),
                      np.concatenate([up.T_cam_from_obj, down.T_cam_from_obj]))  # fmt: skip
    for where in (root, root / "onboarding_static"):
        v = read_bop_onboarding(where, OBJ)
        _same(v, both, pose_tol=0.0)
        assert v.obj_id == OBJ and "obj_000007_up" in v.source and "obj_000007_down" in v.source
        assert v.names[0].endswith("obj_000007_up/rgb/000000.png")
        assert v.names[8].endswith("obj_000007_down/rgb/000000.png")
    # One scene folder on its own, and read_bop_scene.
    _same(read_bop_onboarding(root / "onboarding_static" / "obj_000007_down", OBJ), down, pose_tol=0.0)
    _same(read_bop_scene(root / "onboarding_static" / "obj_000007_up", OBJ), up, pose_tol=0.0)
    # Cameras of the down capture are below the object in the object frame.
    assert (read_bop_onboarding(root, OBJ).camera_centers[8:, 2] < 0).all()


def test_bop_onboarding_max_views_spreads_over_both(onboarding):
    root, up, down = onboarding
    v = read_bop_onboarding(root, OBJ, max_views=4)
    assert len(v) == 4
    assert any("_up/" in n for n in v.names) and any("_down/" in n for n in v.names)


def test_image_scale_keeps_projection_pixel_centre_correct(onboarding):
    root, up, _ = onboarding
    v = read_bop_onboarding(root / "onboarding_static" / "obj_000007_up", OBJ, image_scale=0.5)
    assert v.images.shape == (8, H // 2, W // 2, 3) and v.masks.shape == (8, H // 2, W // 2)
    p = np.array([[10.0, -20.0, 5.0]])
    uv = project(transform_points(up.T_cam_from_obj[0], p), up.K[0])[0]
    uv2 = project(transform_points(v.T_cam_from_obj[0], p), v.K[0])[0]
    np.testing.assert_allclose(uv2, 0.5 * (uv + 0.5) - 0.5, atol=1e-9)
    np.testing.assert_allclose(rescale_K(up.K[0], 0.5)[0, 2], 0.5 * (31.3 + 0.5) - 0.5)
    # The mask shrinks with the image (area / 4 within a pixel ring).
    assert abs(v.masks[0].sum() - up.masks[0].sum() / 4) < 0.25 * up.masks[0].sum() / 4


def test_bop_missing_mask_names_file_and_derive_masks(onboarding):
    root, up, _ = onboarding
    scene = root / "onboarding_static" / "obj_000007_up"
    mask = scene / "mask_visib" / "000003_000000.png"
    mask.unlink()
    with pytest.raises(MaskNotFoundError, match="mask_visib/000003_000000.png"):
        read_bop_onboarding(root, OBJ)
    # derive_masks without any mask: a clear error saying how to get masks.
    with pytest.raises(MaskNotFoundError, match="segmentation model"):
        read_bop_onboarding(root, OBJ, derive_masks=True)
    # derive_masks falls back to the amodal mask/ folder.
    write_png(scene / "mask" / "000003_000000.png", up.masks[3])
    v = read_bop_onboarding(scene, OBJ, derive_masks=True)
    np.testing.assert_array_equal(v.masks, up.masks)


def test_bop_count_mismatch_names_files(onboarding):
    root, up, _ = onboarding
    scene = root / "onboarding_static" / "obj_000007_up"
    (scene / "rgb" / "000005.png").unlink()
    with pytest.raises(FileNotFoundError, match="rgb/000005.png"):
        read_bop_onboarding(scene, OBJ)
    write_png(scene / "rgb" / "000005.png", up.images[5])
    write_png(scene / "rgb" / "000008.png", up.images[5])  # an image with no pose
    with pytest.raises(DataError, match="000008.png: image has no pose"):
        read_bop_onboarding(scene, OBJ)
    (scene / "rgb" / "000008.png").unlink()
    _edit_json(scene / "scene_camera.json", lambda d: d.pop("2"))
    with pytest.raises(DataError, match="scene_camera.json.*frame 2"):
        read_bop_onboarding(scene, OBJ)


def test_bop_unreadable_image_and_wrong_object(onboarding):
    root, _, _ = onboarding
    scene = root / "onboarding_static" / "obj_000007_up"
    with pytest.raises(DataError, match="no annotation of obj_id 3"):
        read_bop_onboarding(scene, 3)
    (scene / "rgb" / "000002.png").write_bytes(b"this is not a png")
    with pytest.raises(DataError, match="rgb/000002.png: unreadable image header"):
        read_bop_onboarding(scene, OBJ)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda e: e.update(cam_t_m2c=[float("nan"), 0.0, 300.0]), r"scene_gt.json frame 4.*NaN"),
        (lambda e: e.update(cam_R_m2c=[2 * x for x in e["cam_R_m2c"]]), r"scene_gt.json frame 4.*not orthonormal"),
        (lambda e: e.update(cam_R_m2c=[1.0, 0.0, 0.0]), r"scene_gt.json frame 4.*9 numbers"),
    ],
)
def test_bop_bad_pose_names_frame(onboarding, edit, match):
    root, _, _ = onboarding
    scene = root / "onboarding_static" / "obj_000007_up"
    _edit_json(scene / "scene_gt.json", lambda d: edit(d["4"][0]))
    with pytest.raises(DataError, match=match):
        read_bop_onboarding(scene, OBJ)


def test_bop_poses_in_metres_are_refused(onboarding):
    root, _, _ = onboarding
    scene = root / "onboarding_static" / "obj_000007_up"

    def to_m(d):
        for entries in d.values():
            entries[0]["cam_t_m2c"] = [x / 1000.0 for x in entries[0]["cam_t_m2c"]]

    _edit_json(scene / "scene_gt.json", to_m)
    with pytest.raises(PosedViewsError, match="metres"):
        read_bop_onboarding(scene, OBJ)


def test_dynamic_onboarding(tmp_path):
    v = _views(4, seed=3)
    dyn = tmp_path / "onboarding_dynamic"
    scene = write_bop_onboarding(v, dyn, OBJ, "obj_{id:06d}")
    # Every frame posed: read it.
    _same(read_bop_onboarding(tmp_path, OBJ, which="dynamic"), v, pose_tol=0.0)
    # BOP's real layout: only the first frame is posed -> clear NotImplementedError.
    _edit_json(scene / "scene_gt.json", lambda d: [d.pop(k) for k in ("1", "2", "3")])
    _edit_json(scene / "scene_camera.json", lambda d: [d.pop(k) for k in ("1", "2", "3")])
    with pytest.raises(NotImplementedError, match="1 of 4 frames"):
        read_bop_onboarding(tmp_path, OBJ, which="dynamic")
    with pytest.raises(FileNotFoundError, match="obj_000007_up"):
        read_bop_onboarding(tmp_path, OBJ, which="static")


# ----------------------------------------------------------------------------------------------------------------------
# transforms.json
# ----------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("masks", ["alpha", "dir"])
def test_transforms_json_round_trip(tmp_path, masks):
    v = _views(8, seed=4)
    path = write_transforms_json(v, tmp_path / "capture" / "transforms.json", scale_mm_per_unit=1000.0, masks=masks)
    meta = json.loads(path.read_text())
    assert abs(meta["cx"] - (31.3 + 0.5)) < 1e-12  # transforms.json pixel centres are at +0.5
    assert np.linalg.norm(np.array(meta["frames"][0]["transform_matrix"])[:3, 3]) < 1.0  # metres on disk
    r = read_transforms_json(path, 1000.0, masks_dir=tmp_path / "capture" / "masks" if masks == "dir" else None)
    _same(r, v)


def test_transforms_json_opengl_camera_lands_in_opencv(tmp_path):
    """A camera at world +z (2 m) with identity OpenGL rotation looks down world -z; its OpenCV z axis must be -z
    world, its image-down axis -y world, and the object origin 2000 mm in front of it."""
    W_, H_ = 40, 30
    rgba = np.zeros((H_, W_, 4), np.uint8)
    rgba[..., :3] = 90
    rgba[10:20, 12:28, 3] = 255
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    c2w = np.eye(4)
    c2w[2, 3] = 2.0
    angle = 2 * math.atan(0.5 * W_ / 50.0)  # fl_x = 50
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": angle, "frames": [{"file_path": "./a", "transform_matrix": c2w.tolist()}]}))  # fmt: skip
    v = read_transforms_json(tmp_path / "transforms.json", scale_mm_per_unit=1000.0)
    T = v.T_cam_from_obj[0]
    R_w_from_c = T[:3, :3].T
    np.testing.assert_allclose(R_w_from_c[:, 2], [0, 0, -1], atol=1e-12)  # optical axis
    np.testing.assert_allclose(R_w_from_c[:, 1], [0, -1, 0], atol=1e-12)  # image down
    np.testing.assert_allclose(R_w_from_c[:, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(v.camera_centers[0], [0, 0, 2000.0], atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 2000.0], atol=1e-9)
    # camera_angle_x -> fl_x = fl_y = 50; default principal point w/2 (pixel-corner) = (w - 1)/2 in OpenCV.
    np.testing.assert_allclose(v.K[0], make_K(50.0, 50.0, (W_ - 1) / 2, (H_ - 1) / 2), atol=1e-9)
    np.testing.assert_array_equal(v.masks[0], rgba[..., 3] > 0)
    # A world point straight below the camera, 1 m ahead, on the image's right: +x world -> +u.
    uv = project(transform_points(T, np.array([[100.0, 0.0, 1000.0]])), v.K[0])[0]
    assert uv[0] > v.K[0][0, 2] and abs(uv[1] - v.K[0][1, 2]) < 1e-9
    # Per-frame intrinsics override the top level.
    d = json.loads((tmp_path / "transforms.json").read_text())
    d["frames"][0].update(fl_x=40.0, fl_y=41.0, cx=21.0, cy=14.0)
    (tmp_path / "transforms.json").write_text(json.dumps(d))
    v = read_transforms_json(tmp_path / "transforms.json", scale_mm_per_unit=1000.0)
    np.testing.assert_allclose(v.K[0], make_K(40.0, 41.0, 20.5, 13.5))


def test_transforms_json_bad_input(tmp_path):
    v = _views(8, seed=5)
    path = write_transforms_json(v, tmp_path / "c" / "transforms.json", scale_mm_per_unit=1000.0, masks="dir")
    masks = tmp_path / "c" / "masks"
    original = path.read_text()
    # scale: required, positive; forgetting metres -> mm is caught, as is applying it twice.
    with pytest.raises(ValueError, match="scale_mm_per_unit"):
        read_transforms_json(path, 0.0, masks_dir=masks)
    with pytest.raises(PosedViewsError, match="metres"):
        read_transforms_json(path, 1.0, masks_dir=masks)
    with pytest.raises(PosedViewsError, match="scale looks wrong"):
        read_transforms_json(path, 1e6, masks_dir=masks)
    frame3 = lambda d: d["frames"][3]  # noqa: E731
    for edit, match in [
        (lambda d: frame3(d)["transform_matrix"][0].__setitem__(0, float("nan")), "frame 3.*NaN"),
        (lambda d: frame3(d).update(transform_matrix=(2 * np.eye(4)).tolist()), "frame 3.*orthonormal"),
        (lambda d: d.update(k1=0.1), "distortion"),
        (lambda d: frame3(d).update(file_path="../outside.png"), "leaves the dataset folder"),
        (lambda d: [d.pop("fl_x"), d.pop("fl_y")], "no intrinsics"),
        (lambda d: d.update(w=W + 1), "camera says"),
    ]:
        d = json.loads(original)
        edit(d)
        path.write_text(json.dumps(d))
        with pytest.raises(DataError, match=match):
            read_transforms_json(path, 1000.0, masks_dir=masks)
    path.write_text(original)
    # Missing mask / image, named.
    (masks / "000006.png").unlink()
    with pytest.raises(MaskNotFoundError, match="000006.png"):
        read_transforms_json(path, 1000.0, masks_dir=masks)
    with pytest.raises(MaskNotFoundError, match="000000.png: no mask.*alpha channel"):
        read_transforms_json(path, 1000.0)  # no masks_dir, RGB images
    (tmp_path / "c" / "images" / "000002.png").unlink()
    with pytest.raises(FileNotFoundError, match="images/000002.png"):
        read_transforms_json(path, 1000.0, masks_dir=masks)


# ----------------------------------------------------------------------------------------------------------------------
# COLMAP
# ----------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text", [False, True])
def test_colmap_round_trip(tmp_path, text):
    pytest.importorskip("pycolmap")
    v = _views(8, seed=6)
    out = write_colmap(v, tmp_path / "colmap", scale_mm_per_unit=1000.0, text=text)
    ext = "txt" if text else "bin"
    assert (out / "sparse" / "0" / f"cameras.{ext}").is_file()
    r = read_colmap(out / "sparse", out / "images", out / "masks", scale_mm_per_unit=1000.0)
    _same(r, v)
    if text:  # COLMAP's principal point is pixel-corner based: +0.5 on disk.
        line = [ln for ln in (out / "sparse/0/cameras.txt").read_text().splitlines() if not ln.startswith("#")][0]
        assert [float(x) for x in line.split()[4:]] == pytest.approx([58.0, 59.0, 31.8, 25.1])


def test_colmap_bad_input(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    v = _views(8, seed=7)
    out = write_colmap(v, tmp_path / "colmap", scale_mm_per_unit=1000.0, text=True)
    model = out / "sparse" / "0"
    with pytest.raises(PosedViewsError, match="metres"):
        read_colmap(model, out / "images", out / "masks", scale_mm_per_unit=1.0)
    (out / "masks" / "000004.png.png").unlink()
    with pytest.raises(MaskNotFoundError, match="000004"):
        read_colmap(model, out / "images", out / "masks", 1000.0)
    shutil.copy(out / "masks" / "000003.png.png", out / "masks" / "000004.png")  # {stem}.png is accepted too
    read_colmap(model, out / "images", out / "masks", 1000.0)
    (out / "images" / "000001.png").unlink()
    with pytest.raises(FileNotFoundError, match="images/000001.png"):
        read_colmap(model, out / "images", out / "masks", 1000.0)
    # A distorted camera: refused with the undistortion command.
    rec = pycolmap.Reconstruction(str(model))
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 58.0, W, H)
    cam.params = [58.0, 31.8, 25.1, 0.05]
    rec2 = pycolmap.Reconstruction()
    rec2.add_camera_with_trivial_rig(cam)
    im = rec.images[rec.reg_image_ids()[0]]
    rec2.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=1, image_id=1), im.cam_from_world())
    bad = tmp_path / "distorted"
    bad.mkdir()
    rec2.write(str(bad))
    with pytest.raises(DataError, match="image_undistorter"):
        read_colmap(bad, out / "images", out / "masks", 1000.0)
    with pytest.raises(FileNotFoundError, match="no COLMAP model"):
        read_colmap(tmp_path / "colmap" / "images", out / "images", out / "masks", 1000.0)


def test_writers_refuse_to_overwrite(tmp_path):
    v = _views(8, seed=8)
    write_bop_onboarding(v, tmp_path, OBJ)
    with pytest.raises(FileExistsError):
        write_bop_onboarding(v, tmp_path, OBJ)
    write_bop_onboarding(v, tmp_path, OBJ, overwrite=True)
    p = write_transforms_json(v, tmp_path / "t" / "transforms.json", 1000.0)
    with pytest.raises(FileExistsError):
        write_transforms_json(v, p, 1000.0)
