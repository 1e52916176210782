"""Synthetic captures: what the generator wrote is what every reader returns, and its ground truth is consistent."""

from __future__ import annotations

import json

import numpy as np
import pytest

from opformer_mf.geometry import backproject_depth, invert_pose, project, transform_points
from opformer_mf.readers import (read_bop_onboarding, read_colmap, read_transforms_json, write_colmap,
                                 write_transforms_json)
from opformer_mf.templates.mesh import load_mesh
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.synthetic.capture import heldout_views, make_synthetic_capture

W, H = 96, 72
OBJ = 5


@pytest.fixture(scope="module")
def mesh():
    return make_textured_object(seed=3, faces_target=1500, texture_size=128)


@pytest.fixture(scope="module")
def capture(tmp_path_factory, renderer, mesh):
    out = tmp_path_factory.mktemp("synthetic") / "capture"
    return make_synthetic_capture(mesh, out, obj_id=OBJ, n_up=8, n_down=8, width=W, height=H, n_heldout=3, seed=1,
                                  renderer=renderer)  # fmt: skip


def test_layout_and_bop_reader_returns_generator_poses(capture):
    root = capture.root
    for rel in ("onboarding_static/obj_000005_up/scene_gt.json", "onboarding_static/obj_000005_down/rgb/000007.png",
                "onboarding_static/obj_000005_down/mask_visib/000007_000000.png", "heldout/depth/000002.png",
                "heldout/nocs/000002.png", "heldout/gt.json", "models_eval/obj_000005.ply",
                "models_eval/models_info.json", "synthetic_capture.json"):  # fmt: skip
        assert (root / rel).is_file(), rel
    assert not list(root.parent.glob(".capture.tmp-*"))  # atomic: no temp dir left
    v = read_bop_onboarding(root, OBJ)
    assert len(v) == 16
    np.testing.assert_allclose(v.T_cam_from_obj, np.concatenate([capture.T_up, capture.T_down]), atol=1e-6, rtol=0)
    np.testing.assert_allclose(v.K, np.repeat(capture.K[None], 16, 0), atol=1e-9)
    # Up: cameras above the object's xy plane; down (object flipped on the table): below.
    z = v.camera_centers[:, 2] - capture.frame.center[2]
    assert (z[:8] > 0).all() and (z[8:] < 0).all()
    # The down capture's table frame is flipped: cam_R_w2c != cam_R_m2c there, and the reader used m2c.
    cam = json.loads((capture.down_dir / "scene_camera.json").read_text())["0"]
    assert not np.allclose(np.reshape(cam["cam_R_w2c"], (3, 3)), capture.T_down[0][:3, :3])
    # Phone-like: ~60 deg horizontal field of view.
    assert 55 < np.degrees(2 * np.arctan(W / 2 / capture.K[0, 0])) < 65


def test_views_frame_the_object_on_clutter(capture):
    v = read_bop_onboarding(capture.root, OBJ)
    for m in v.masks:
        ys, xs = np.nonzero(m)
        span = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1) / min(W, H)
        assert 0.35 < span < 0.95
        assert not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())
    bg = [img[~m] for img, m in zip(v.images, v.masks)]
    assert all(b.astype(np.float32).std() > 15 for b in bg)  # textured, not flat
    assert np.abs(v.images[0].astype(int) - v.images[1].astype(int))[~(v.masks[0] | v.masks[1])].mean() > 10
    # Roll jitter: image-up is not always exactly the projected object axis.
    rolls = [np.degrees(np.arctan2(T[0, 2], -T[1, 2])) for T in capture.T_up]  # object +z in image coordinates
    assert np.ptp(rolls) > 1.0


def test_other_formats_round_trip_the_generated_capture(capture, tmp_path):
    v = read_bop_onboarding(capture.root, OBJ)
    truth = np.concatenate([capture.T_up, capture.T_down])
    tj = write_transforms_json(v, tmp_path / "ngp" / "transforms.json", scale_mm_per_unit=1000.0)
    t = read_transforms_json(tj, scale_mm_per_unit=1000.0, obj_id=OBJ)
    np.testing.assert_allclose(t.T_cam_from_obj, truth, atol=1e-6, rtol=0)
    np.testing.assert_allclose(t.K, v.K, atol=1e-9)
    np.testing.assert_array_equal(t.masks, v.masks)
    np.testing.assert_array_equal(t.images, v.images)
    pytest.importorskip("pycolmap")
    c = write_colmap(v, tmp_path / "colmap", scale_mm_per_unit=1000.0)
    r = read_colmap(c / "sparse", c / "images", c / "masks", scale_mm_per_unit=1000.0, obj_id=OBJ)
    np.testing.assert_allclose(r.T_cam_from_obj, truth, atol=1e-6, rtol=0)
    np.testing.assert_allclose(r.K, v.K, atol=1e-9)
    np.testing.assert_array_equal(r.masks, v.masks)


def test_heldout_ground_truth_is_consistent(capture, mesh):
    views, depth, nocs, frame = heldout_views(capture.root)
    assert len(views) == 3 and depth.shape == (3, H, W) and nocs.shape == (3, H, W, 3)
    np.testing.assert_allclose(views.T_cam_from_obj, capture.T_heldout, atol=1e-6)
    np.testing.assert_allclose(frame.center, mesh.bbox_center(), atol=1e-6)
    assert abs(frame.radius - mesh.bounding_radius()) < 1e-4
    gt = json.loads((capture.heldout_dir / "gt.json").read_text())
    assert abs(gt["diameter_mm"] - mesh.diameter()) < 1e-6
    for i in range(3):
        np.testing.assert_array_equal(views.masks[i], depth[i] > 0)
        assert (nocs[i][~views.masks[i]] == 0).all()
        # Depth back-projected into the object frame gives the stored NOCS (16-bit and 0.1 mm depth quantisation).
        pts, vu = backproject_depth(depth[i], views.K[i])
        obj = transform_points(invert_pose(views.T_cam_from_obj[i]), pts)
        np.testing.assert_allclose(frame.to_nocs(obj), nocs[i][vu[:, 0], vu[:, 1]], atol=2e-3)
        # NOCS -> object point -> projection lands on its own pixel.
        obj_points = frame.from_nocs(nocs[i][vu[:, 0], vu[:, 1]])
        uv = project(transform_points(views.T_cam_from_obj[i], obj_points), views.K[i])
        assert np.abs(uv - vu[:, ::-1]).max() < 0.2
    # Held-out viewpoints are not training viewpoints.
    train = read_bop_onboarding(capture.root, OBJ).camera_centers
    d = np.linalg.norm(views.camera_centers[:, None] - train[None], axis=2).min(1)
    assert (d > 1.0).all()


def test_eval_model_matches_mesh(capture, mesh):
    m = load_mesh(capture.models_dir / "obj_000005.ply")
    np.testing.assert_allclose(np.sort(m.vertices, 0), np.sort(mesh.vertices, 0), atol=1e-4)
    assert m.num_faces == mesh.num_faces and m.is_textured
    info = json.loads((capture.models_dir / "models_info.json").read_text())["5"]
    assert abs(info["diameter"] - mesh.diameter()) < 1e-6
    np.testing.assert_allclose([info["size_x"], info["size_y"], info["size_z"]], np.ptp(mesh.vertices, 0), atol=1e-4)


def test_failures_leave_no_output(tmp_path, renderer, mesh, capture):
    with pytest.raises(FileExistsError):
        make_synthetic_capture(mesh, capture.root, obj_id=OBJ, n_up=2, n_down=0, width=W, height=H, n_heldout=0,
                               renderer=renderer)  # fmt: skip
    out = tmp_path / "bad"
    with pytest.raises(ValueError, match="background"):  # fails inside the output's temp dir
        make_synthetic_capture(mesh, out, n_up=2, n_down=0, width=W, height=H, n_heldout=0, background="plaid",
                               renderer=renderer)  # fmt: skip
    assert not out.exists() and not list(tmp_path.iterdir())


def test_a_smaller_span_puts_a_smaller_object_in_the_frame(tmp_path, renderer, mesh, capture):
    small = make_synthetic_capture(mesh, tmp_path / "small", obj_id=OBJ, n_up=4, n_down=0, width=W, height=H,
                                   n_heldout=0, seed=1, renderer=renderer, span=(0.25, 0.3))  # fmt: skip
    area = read_bop_onboarding(small.root, OBJ).masks.mean()
    assert 0 < area < 0.5 * read_bop_onboarding(capture.root, OBJ).masks.mean()
    with pytest.raises(ValueError, match="span must satisfy"):
        make_synthetic_capture(mesh, tmp_path / "bad", n_up=2, width=W, height=H, renderer=renderer, span=(0.8, 0.5))
    assert not (tmp_path / "bad").exists()
