"""SfM on a synthetic phone orbit (pycolmap, CPU SIFT) against exact ground truth, undistortion conventions, the
written capture folder, and bad input through ``run_capture`` (clear error, no output folder)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from opformer_mf.capture import CaptureInputError, SfmError, camera_errors, run_capture  # noqa: E402
from opformer_mf.capture.sfm import _pinhole_and_maps, _remap  # noqa: E402
from opformer_mf.files import read_json, read_mask, write_png  # noqa: E402
from opformer_mf.posed_views import PosedViews  # noqa: E402


def test_registration_and_camera_accuracy(orbit_capture):
    sfm = orbit_capture.result.sfm
    assert sfm.n_input >= 34  # frame selection kept (nearly) every orbit frame: they are all distinct
    assert sfm.n_registered >= 0.9 * sfm.n_input
    assert sfm.mean_reprojection_error < 1.0
    assert f"registered {sfm.n_registered} / {sfm.n_input}" in sfm.summary()
    T_est = orbit_capture.sim.apply_to_cam_from_world(sfm.T_cam_from_world)
    rot, centre = camera_errors(T_est, orbit_capture.T_gt)
    assert rot.max() < 1.0, rot
    assert centre.max() < 0.01 * orbit_capture.orbit.radius_mm, centre
    # one shared pinhole camera, focal length close to the truth
    assert sfm.K[0, 0] == pytest.approx(orbit_capture.orbit.K[0, 0], rel=0.03)
    assert sfm.K[0, 0] == sfm.K[1, 1] and sfm.images.shape[1:3] == (240, 320)


def test_capture_folder_and_posed_views(orbit_capture):
    res, out = orbit_capture.result, orbit_capture.out
    rep = read_json(out / "capture.json")
    n = len(res.images)
    assert rep["units"] == "mm" and rep["mask_source"] == "user" and len(rep["views"]) == n
    assert rep["sfm"]["registered"] == res.sfm.n_registered
    assert len(list((out / "images").glob("*.png"))) == n == len(list((out / "masks").glob("*.png")))
    for png in ("cameras_overview.png", "masks_overview.png"):  # the at-a-glance checks
        assert (out / png).stat().st_size > 1000, png
    T0 = np.array(rep["views"][0]["T_cam_from_obj"])
    np.testing.assert_allclose(T0, res.T_cam_from_obj[0])
    views = res.posed_views()
    assert isinstance(views, PosedViews)
    views.validate()
    # the user's masks follow their frames: compare with the true masks of the same source frames
    orbit = orbit_capture.orbit
    for j in (0, n // 2, n - 1):
        frame = int(res.frames.source_index[res.sfm.image_index[res.view_index[j]]])
        true = orbit.masks[frame]
        iou = (true & res.masks[j]).sum() / (true | res.masks[j]).sum()
        assert iou > 0.95
        assert read_mask(out / "masks" / f"{j:06d}.png").sum() == res.masks[j].sum()
    # the metric poses put the cameras at the orbit's distance from the object (scale from the true size)
    d = np.linalg.norm(res.T_cam_from_obj[:, :3, 3], axis=1)
    assert np.median(d) == pytest.approx(orbit.radius_mm, rel=0.1)
    onboarding = out / "onboarding" / "obj_000001_up"
    assert (onboarding / "scene_gt.json").is_file()
    assert len(json.loads((onboarding / "scene_camera.json").read_text())) == n


@pytest.mark.parametrize("model,params", [("SIMPLE_RADIAL", [300.0, 80.0, 60.0, -0.08]),
                                          ("OPENCV", [310.0, 300.0, 81.0, 59.0, 0.05, -0.02, 0.001, -0.002])])
def test_undistortion_uses_opencv_pixel_centres(model, params):
    cam = pycolmap.Camera.create_from_model_name(1, model, 300.0, 160, 120)
    cam.params = params
    K, maps = _pinhole_and_maps(cam, True)
    assert maps is not None and maps.shape == (120, 160, 2)
    # A 3D point: COLMAP projects it to (x, y) with pixel centres at +0.5; our K must give x - 0.5 after undistortion.
    X = np.array([[0.05, -0.03, 1.0], [-0.12, 0.1, 1.0]])
    uv_colmap = cam.img_from_cam(X)
    uv_ours = (X @ K.T)[:, :2]  # z = 1
    # an image whose only bright pixels sit where COLMAP sees the points, warped, must light up at uv_ours
    img = np.zeros((120, 160), np.uint8)
    for u, v in uv_colmap - 0.5:
        img[int(round(v)), int(round(u))] = 255
    und = _remap(img, maps)
    for u, v in uv_ours:
        assert und[int(round(v)) - 1 : int(round(v)) + 2, int(round(u)) - 1 : int(round(u)) + 2].max() > 60


def _frames(tmp_path, frames):
    d = tmp_path / "frames"
    for i, f in enumerate(frames):
        write_png(d / f"{i:04d}.png", f)
    return d


def _texture_frames(n, seed=0, move=True):
    import cv2

    rng = np.random.default_rng(seed)
    big = cv2.resize(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (800, 600), interpolation=cv2.INTER_CUBIC)
    return [np.ascontiguousarray(big[100 : 220, 100 + (9 * i if move else 0) : 260 + (9 * i if move else 0)])
            for i in range(n)]  # fmt: skip


def test_static_camera_fails_cleanly(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(CaptureInputError, match="hardly moves"):
        run_capture(_frames(tmp_path, _texture_frames(20, move=False)), out, poses_only=True)
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_black_frames_fail_cleanly(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(CaptureInputError, match="black"):
        run_capture(_frames(tmp_path, [np.zeros((120, 160, 3), np.uint8)] * 20), out, poses_only=True)
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_too_few_frames_fail_cleanly(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(CaptureInputError, match="at least"):
        run_capture(_frames(tmp_path, _texture_frames(6)), out, poses_only=True)
    assert not out.exists()


def test_unmatchable_frames_fail_in_sfm(tmp_path):
    # Every frame an unrelated noise image: frame selection accepts them (they differ), SfM finds no model.
    rng = np.random.default_rng(3)
    import cv2

    frames = [cv2.resize(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), (160, 120), interpolation=cv2.INTER_CUBIC)
              for _ in range(12)]  # fmt: skip
    out = tmp_path / "out"
    with pytest.raises(SfmError, match="no model|registered only"):
        run_capture(_frames(tmp_path, frames), out, poses_only=True)
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_argument_errors_come_before_any_work(tmp_path):
    d = _frames(tmp_path, _texture_frames(3))
    with pytest.raises(NotImplementedError, match="masks"):
        run_capture(d, tmp_path / "out")  # no masks, no NeRF trainer
    (tmp_path / "exists").mkdir()
    with pytest.raises(FileExistsError):
        run_capture(d, tmp_path / "exists", poses_only=True)
    with pytest.raises(ValueError, match="not both"):
        run_capture(d, tmp_path / "out", scale_mm=2.0, object_size_mm=100.0, poses_only=True)
    with pytest.raises(ValueError, match="positive"):
        run_capture(d, tmp_path / "out", object_size_mm=-1.0, poses_only=True)
    with pytest.raises(FileNotFoundError):
        run_capture(tmp_path / "missing", tmp_path / "out", poses_only=True)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("OPFORMER_SLOW_TESTS") != "1",
                    reason="slow (about 2 min on 2 cores): set OPFORMER_SLOW_TESTS=1")
def test_video_orbit_sequential_matching(tmp_path):
    """The phone path proper: a compressed video, 60 frames, sequential matching (more frames than exhaustive_max)."""
    pytest.importorskip("moderngl")
    from opformer_mf.capture import CaptureConfig, SfmConfig, align_cameras
    from opformer_mf.synthetic.orbit import make_phone_orbit

    orbit = make_phone_orbit(tmp_path / "orbit", n_frames=60, width=480, height=360, seed=0, radius_mm=300.0)
    if orbit.video_path is None:
        pytest.skip("no video writer")
    cfg = CaptureConfig(sfm=SfmConfig(max_num_features=3000, sift_peak_threshold=0.004, exhaustive_max_images=40))
    res = run_capture(orbit.video_path, tmp_path / "out", object_size_mm=float(orbit.object_size.max()),
                      masks_dir=orbit.out_dir / "gt" / "masks", config=cfg)  # fmt: skip
    assert res.sfm.n_input > cfg.sfm.exhaustive_max_images and res.sfm.n_registered >= 0.9 * res.sfm.n_input
    T_gt = orbit.T_cam_from_world[res.frames.source_index[res.sfm.image_index]]
    sim, T_est = align_cameras(res.sfm.T_cam_from_world, T_gt)
    rot, centre = camera_errors(T_est, T_gt)
    assert rot.max() < 1.0 and centre.max() < 0.01 * orbit.radius_mm
    res.posed_views().validate()
