"""Camera refinement (nerf/camera_opt.py): the corrected rays and cameras agree, gradients reach the corrections
(also through a padded CUDA-graph batch), the readers' pixel-centre option, and two small real trainings.

The trainings are the issue's check at CPU size: a synthetic capture (the project's generator, 64 px, 20 views, 30 deg
field of view so that the pose noise is about a pixel) whose K is read with the other pixel-centre convention (+0.5
px), and the same capture with 0.3 deg / 2 mm of noise on every pose. With refinement (tiny preset, 200 steps of 2048
samples) the held-out PSNR is within 1 dB of the clean capture's, the principal-point shift found is -0.5 +- 0.1 px,
and the noisy poses' reprojection error drops by more than half. GPU figures at 512 px are in BENCHMARKS.md. Last,
the coarse-to-fine weights of the hash-grid levels that the trainings use while refining cameras.
"""

from __future__ import annotations

import copy
import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

from nerf_synthetic import make_views
from opformer_mf.geometry import perturb_poses
from opformer_mf.nerf import NerfConfig, train_nerf
from opformer_mf.nerf.camera_opt import CameraCorrection, exp_so3
from opformer_mf.nerf.rays import Cameras
from opformer_mf.nerf.step_graph import StepBatch, pad_batch
from opformer_mf.nocs import ObjectFrame
from opformer_mf.posed_views import PosedViews


def _cams(n: int = 6):
    v = make_views(n, 32)
    frame = ObjectFrame(center=np.array([6.0, -4.0, 9.0]), radius=60.0)
    return v, frame, Cameras.create(v.K, v.T_cam_from_obj, frame, "cpu")


def _random_correction(corr: CameraCorrection, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        corr.pose.copy_(torch.randn(corr.pose.shape, generator=g) * 2.0)  # ~2 px of image motion
        corr.intrinsics.copy_(torch.tensor([0.7, -0.4, 1.5]))


def test_exp_so3_matches_rodrigues():
    w = torch.tensor([[0.0, 0.0, 0.0], [1e-5, -2e-5, 3e-5], [0.3, -0.2, 0.5], [0.0, 2.0, 0.0]], dtype=torch.float64)
    for wi, R in zip(w, exp_so3(w)):
        np.testing.assert_allclose(R.numpy(), cv2.Rodrigues(wi.numpy())[0], atol=1e-12)
    w0 = torch.zeros(1, 3, requires_grad=True)
    exp_so3(w0)[0, 0, 1].backward()  # smooth at zero: a finite gradient (d R01 / d wz = -1)
    assert torch.isfinite(w0.grad).all() and w0.grad[0, 2].item() == pytest.approx(-1.0)


def test_zero_correction_gives_the_plain_rays_and_refined_cameras_agree_with_its_rays():
    v, frame, cams = _cams()
    corr = CameraCorrection(cams, v.K)
    view = torch.arange(6).repeat_interleave(50)
    u, w = torch.rand(300) * 31, torch.rand(300) * 31
    for a, b in zip(corr.rays(cams, view, u, w), cams.rays(view, u, w)):
        torch.testing.assert_close(a, b)
    _random_correction(corr)
    ref = corr.refined(v.K, v.T_cam_from_obj, frame)
    again = Cameras.create(ref.K, ref.T_cam_from_obj, frame, "cpu")
    for a, b in zip(corr.rays(cams, view, u, w), again.rays(view, u, w)):
        torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-5)
    r = ref.report
    assert r["principal_point_shift_px"] == pytest.approx([0.7, -0.4], abs=1e-6)
    assert r["rotation_deg"]["max"] > 0.1 and r["translation_mm"]["max"] > 0.1 and r["views"] == 6
    assert any("principal point moved" in w for w in r["warnings"])
    np.testing.assert_allclose(ref.correct_K(v.K[0])[:2, 2], v.K[0][:2, 2] + [0.7, -0.4])
    # the per-view corrections are centred: a common one is the intrinsics' to explain
    with torch.no_grad():
        corr.pose.copy_(torch.ones_like(corr.pose))
    w_rot, tau, _, _ = corr.deltas()
    assert w_rot.abs().max() < 1e-7 and tau.abs().max() < 1e-7


def test_gradients_reach_the_corrections_and_padding_changes_none():
    """The trainer's loss through the corrected cameras, on a batch and on its padded copy (the CUDA graph's
    buffers): the same loss and the same gradients for the corrections."""
    from opformer_mf.nerf.model import NerfModel
    from opformer_mf.nerf.trainer import _batch_loss

    v, frame, cams = _cams()
    cfg = NerfConfig.preset("tiny", device="cpu", n_levels=4, log2_hashmap_size=10, max_resolution=32.0,
                            occ_resolution=16, render_steps=64)  # fmt: skip
    torch.manual_seed(0)
    model = NerfModel(cfg, frame)
    corr = CameraCorrection(cams, v.K)
    _random_correction(corr, 1)
    n = 40
    g = torch.Generator().manual_seed(3)
    view = torch.randint(6, (n,), generator=g)
    u, w = torch.rand(n, generator=g) * 31, torch.rand(n, generator=g) * 31
    with torch.no_grad():
        o, d, _ = corr.rays(cams, view, u, w)
    samples = model.renderer().sample(o, d, stratified=True, generator=g)
    b = StepBatch(o, d, samples, torch.rand(n, 3, generator=g), torch.rand(n, 3, generator=g),
                  (torch.rand(n, generator=g) > 0.5).float(), torch.ones(n), torch.full((), 1.0 / n), view=view, u=u,
                  v=w)  # fmt: skip

    def grads(batch):
        corr.zero_grad(set_to_none=True)
        loss, _, _ = _batch_loss(model.renderer(), cfg, batch, (corr, cams))
        loss.backward()
        return loss.detach(), corr.pose.grad.clone(), corr.intrinsics.grad.clone()

    loss, gp, gi = grads(b)
    assert gp.abs().max() > 0 and gi.abs().max() > 0
    loss2, gp2, gi2 = grads(pad_batch(b, n + 13, samples.n_samples + 29))
    torch.testing.assert_close(loss2, loss)
    torch.testing.assert_close(gp2, gp, atol=1e-7, rtol=1e-4)
    torch.testing.assert_close(gi2, gi, atol=1e-7, rtol=1e-4)


def test_readers_pixel_center_option(tmp_path):
    from opformer_mf.readers import (read_bop_onboarding, read_transforms_json, write_bop_onboarding,
                                     write_transforms_json)  # fmt: skip

    v = make_views(3, 32)
    pv = PosedViews(images=v.images, masks=v.masks, K=v.K, T_cam_from_obj=v.T_cam_from_obj, names=list(v.names))
    write_bop_onboarding(pv, tmp_path / "onboarding_static", 1, split_name="obj_{id:06d}_up")
    opencv = read_bop_onboarding(tmp_path, 1)
    corner = read_bop_onboarding(tmp_path, 1, pixel_center="corner")
    np.testing.assert_allclose(opencv.K, v.K)
    np.testing.assert_allclose(corner.K[:, :2, 2], v.K[:, :2, 2] - 0.5)
    np.testing.assert_allclose(corner.K[:, :2, :2], v.K[:, :2, :2])
    assert not opencv.poses_estimated  # BOP poses are given: no camera refinement by default
    with pytest.raises(ValueError, match="pixel_center"):
        read_bop_onboarding(tmp_path, 1, pixel_center="centre")
    write_transforms_json(pv, tmp_path / "tj" / "transforms.json", scale_mm_per_unit=1000.0)
    tj = read_transforms_json(tmp_path / "tj" / "transforms.json", 1000.0)  # the format's own: corner
    np.testing.assert_allclose(tj.K, v.K, atol=1e-9)
    assert tj.poses_estimated and tj.subset([0, 1]).poses_estimated
    tj_cv = read_transforms_json(tmp_path / "tj" / "transforms.json", 1000.0, pixel_center="opencv")
    np.testing.assert_allclose(tj_cv.K[:, :2, 2], v.K[:, :2, 2] + 0.5, atol=1e-9)


# --------------------------------------------------------------------------------------------------------------------
# Real trainings on a synthetic capture
# --------------------------------------------------------------------------------------------------------------------
def _config(**kw) -> NerfConfig:
    return NerfConfig.preset("tiny", device="cpu", steps=200, target_samples=2048, init_rays=512, max_rays=2048, **kw)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from opformer_mf.workflows.onboard import HeldOut
    from opformer_mf.synthetic.procedural import make_textured_object
    from opformer_mf.synthetic.capture import make_synthetic_capture

    root = tmp_path_factory.mktemp("camopt") / "capture"
    try:
        make_synthetic_capture(make_textured_object(seed=3, kind="blob"), root, n_up=10, n_down=10, width=64,
                               height=64, n_heldout=3, seed=0, hfov_deg=30.0)  # fmt: skip
    except Exception as e:  # no GL context on this machine
        pytest.skip(f"synthetic capture needs the GL renderer: {type(e).__name__}: {e}")
    return root, HeldOut.from_synthetic_capture(root)


def _psnr(model, held) -> float:
    from opformer_mf.workflows.onboard import quality_report

    return quality_report(model, held)["psnr"]


@pytest.fixture(scope="module")
def clean_psnr(capture):
    from opformer_mf.readers import read_bop_onboarding

    root, held = capture
    return _psnr(train_nerf(read_bop_onboarding(root, 1), _config(camera_opt="off"), progress=False), held)


def test_a_capture_read_with_the_other_pixel_centre_convention_is_corrected(capture, clean_psnr, tmp_path):
    """The capture's cam_K restated as if its renderer centred pixels at (u + 0.5, v + 0.5) (what BlenderProc's K
    means), read as OpenCV's: every K is 0.5 px off; refinement finds it and recovers the clean PSNR."""
    import shutil

    from opformer_mf.readers import read_bop_onboarding

    root, held = capture
    corner = tmp_path / "corner"
    shutil.copytree(root, corner)
    for scene in list((corner / "onboarding_static").iterdir()) + [corner / "heldout"]:
        cams = json.loads((scene / "scene_camera.json").read_text())
        for c in cams.values():
            c["cam_K"][2] += 0.5
            c["cam_K"][5] += 0.5
        (scene / "scene_camera.json").write_text(json.dumps(cams))
    np.testing.assert_allclose(read_bop_onboarding(corner, 1, pixel_center="corner").K,
                               read_bop_onboarding(root, 1).K)  # fmt: skip
    views = read_bop_onboarding(corner, 1)  # the wrong convention
    held_off = copy.copy(held)
    held_off.views = copy.copy(held.views)
    held_off.views.K = held.views.K + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    model = train_nerf(views, _config(camera_opt="on"), progress=False)
    shift = model.camera_refinement.principal_point_shift_px
    assert np.all(np.abs(shift + 0.5) < 0.1), shift
    # the focal length is exact: held firmly, it does not drift (a drift would scale every template)
    assert abs(model.train_stats["cameras"]["focal_change_pct"]) < 0.3, model.train_stats["cameras"]
    assert any("pixel-centre convention" in w for w in model.train_stats["cameras"]["warnings"])
    assert _psnr(model, held_off) > clean_psnr - 1.0  # the report corrects the held-out K the same way


def test_noisy_poses_are_refined(capture, clean_psnr):
    from opformer_mf.readers import read_bop_onboarding

    root, held = capture
    views = read_bop_onboarding(root, 1)
    noisy = perturb_poses(views.T_cam_from_obj, 0.3, 2.0, np.random.default_rng(1))  # in the camera frame
    bad = copy.copy(views)
    bad.T_cam_from_obj = noisy
    bad.poses_estimated = True  # as an SfM reader says: refinement on by default ("auto")
    model = train_nerf(bad, _config(), progress=False)
    ref = model.camera_refinement
    assert ref is not None and ref.T_cam_from_obj.shape == noisy.shape
    f = held.frame
    pts = f.center + 0.6 * f.radius * np.concatenate([np.zeros((1, 3)), np.eye(3), -np.eye(3)])

    def reproject(K, T):
        x = np.einsum("nij,nkj->nki", K, np.einsum("nij,kj->nki", T[:, :3, :3], pts) + T[:, None, :3, 3])
        return x[..., :2] / x[..., 2:]

    truth = reproject(views.K, views.T_cam_from_obj)
    before = np.linalg.norm(reproject(views.K, noisy) - truth, axis=-1).mean()
    after = np.linalg.norm(reproject(ref.K, ref.T_cam_from_obj) - truth, axis=-1).mean()
    assert before > 0.4 and after < 0.5 * before, (before, after)
    assert _psnr(model, held) > clean_psnr - 1.0


# --------------------------------------------------------------------------------------------------------------------
# Coarse-to-fine (BARF) while refining cameras
# --------------------------------------------------------------------------------------------------------------------
def test_coarse_to_fine_weights_open_the_levels_in_order():
    from opformer_mf.nerf.trainer import coarse_to_fine_weights

    np.testing.assert_array_equal(coarse_to_fine_weights(6, 2, 0.0).numpy(), [1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(coarse_to_fine_weights(6, 2, 1.0).numpy(), np.ones(6))
    np.testing.assert_array_equal(coarse_to_fine_weights(6, 2, 7.0).numpy(), np.ones(6))
    ws = torch.stack([coarse_to_fine_weights(16, 4, t) for t in np.linspace(0.0, 1.0, 41)])
    assert (ws.diff(dim=0) >= 0).all() and (ws.diff(dim=1) <= 0).all()  # in time and from coarse to fine
    assert ((ws > 0) & (ws < 1)).any()  # a smooth ramp, not a switch


def test_level_weights_silence_the_fine_levels():
    from opformer_mf.nerf.field import NerfField

    torch.manual_seed(0)
    field = NerfField(n_levels=4, log2_hashmap_size=10, max_resolution=64.0, backend="torch")
    x = torch.rand(256, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(256, 3), dim=-1)
    sigma0, rgb0 = field(x, d)
    field.set_level_weights(torch.ones(4))
    sigma1, rgb1 = field(x, d)
    torch.testing.assert_close(sigma1, sigma0)
    torch.testing.assert_close(rgb1, rgb0)
    field.set_level_weights(torch.tensor([1.0, 1.0, 0.0, 0.0]))
    sigma, rgb = field(x, d)
    (sigma.sum() + rgb.sum()).backward()
    g = field.encoding.params.grad.view(field.encoding.n_entries, -1)
    start = field.encoding.levels[2].offset  # the tables of levels 2 and 3 get no gradient, the others do
    assert g[:start].abs().sum() > 0 and g[start:].abs().sum() == 0
    field.set_level_weights(None)
    torch.testing.assert_close(field(x, d)[0], sigma0)


def test_training_with_coarse_to_fine_ends_with_the_plain_field(capture):
    from opformer_mf.readers import read_bop_onboarding

    root, _ = capture
    views = read_bop_onboarding(root, 1)
    cfg = dataclasses.replace(_config(camera_opt="on", camera_opt_c2f_end=0.5), steps=40, min_steps=0)
    model = train_nerf(views, cfg, progress=False)
    assert model.field.level_weights is None and model.camera_refinement is not None


def test_the_loose_first_hull_is_carved_again_from_the_refined_cameras(capture, caplog):
    """While refining, the first hull is dilated for cameras a few px off; at ``camera_opt_recarve`` of the run it
    is carved again from the refined cameras with the plain dilation: a subset of the first, and smaller."""
    import logging

    from opformer_mf.readers import read_bop_onboarding

    root, _ = capture
    views = read_bop_onboarding(root, 1)
    cfg = dataclasses.replace(_config(camera_opt="on", camera_opt_hull_dilate=0.08), steps=40, min_steps=0)
    loose = train_nerf(views, dataclasses.replace(cfg, camera_opt_recarve=0.0), progress=False).grid.hull
    with caplog.at_level(logging.INFO, logger="opformer_mf.nerf"):
        tight = train_nerf(views, cfg, progress=False).grid.hull
    assert any("hull carved again" in r.getMessage() for r in caplog.records)
    assert bool((tight <= loose).all()) and int(tight.sum()) < 0.9 * int(loose.sum()), (tight.sum(), loose.sum())


def test_a_second_hull_that_would_cut_too_much_is_not_used(capture, caplog, monkeypatch):
    import logging

    import opformer_mf.nerf.trainer as trainer
    from opformer_mf.readers import read_bop_onboarding

    root, _ = capture
    views = read_bop_onboarding(root, 1)
    cfg = dataclasses.replace(_config(camera_opt="on", camera_opt_hull_dilate=0.08), steps=40, min_steps=0)
    loose = train_nerf(views, dataclasses.replace(cfg, camera_opt_recarve=0.0), progress=False).grid.hull
    monkeypatch.setattr(trainer, "RECARVE_MIN_KEPT", 1.01)  # any cut is too much
    with caplog.at_level(logging.WARNING, logger="opformer_mf.nerf"):
        kept = train_nerf(views, cfg, progress=False).grid.hull
    assert any("the first hull is kept" in r.getMessage() for r in caplog.records)
    assert torch.equal(kept, loose)
