"""Device crops (estimator/crops.py) against OpenCV's warp_to_crop, and instance batching of the network + matching.

The torch crop path runs here on CPU tensors: the same grid_sample code runs on CUDA, where "auto" selects it.
"""

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from opformer_mf.estimator.crops import image_to_tensor, resolve_crop_backend, warp_to_crops
from opformer_mf.estimator.matching import match_descriptors_batched
from opformer_mf.estimator.pipeline import Detection, EstimatorConfig, PoseEstimator
from opformer_mf.geometry import crop_camera, make_K, warp_to_crop

H_IMG, W_IMG = 240, 320
K_IMG = make_K(300.0, 310.0, 159.5, 119.5)
# Inside, straddling each corner / side, tiny (a 30x zoom), the whole image, and wider than the image.
BOXES = [[100, 60, 50, 70], [-40, -30, 90, 70], [280, 200, 80, 60], [-60, 100, 90, 30], [150, 120, 4, 5],
         [0, 0, 320, 240], [-100, -50, 520, 340]]  # fmt: skip


def _images() -> dict[str, np.ndarray]:
    v, u = np.mgrid[0:H_IMG, 0:W_IMG].astype(np.float64)
    smooth = np.stack([127.5 + 127.5 * np.sin(0.05 * u + 0.03 * v), 127.5 + 127.5 * np.cos(0.02 * u - 0.07 * v),
                       127.5 + 100.0 * np.sin(0.011 * (u + v))], -1)  # fmt: skip
    noise = np.random.default_rng(0).integers(0, 256, (H_IMG, W_IMG, 3))
    return {"smooth": smooth.astype(np.uint8), "noise": noise.astype(np.uint8)}


@pytest.mark.parametrize("size", [112, 420])
@pytest.mark.parametrize("kind", ["smooth", "noise"])
def test_torch_crops_match_opencv(kind, size):
    img = _images()[kind]
    crops = [crop_camera(K_IMG, b, size=size, pad=1.2) for b in BOXES]
    ref = np.stack([warp_to_crop(img, c) for c in crops]).astype(np.float64)  # [B, S, S, 3] grey levels
    out = warp_to_crops(image_to_tensor(img, "cpu"), crops)  # [B, 3, S, S] in [0, 1]
    assert out.shape == (len(BOXES), 3, size, size) and out.dtype == torch.float32 and out.is_contiguous()
    got = out.permute(0, 2, 3, 1).double().numpy() * 255.0
    # Crop pixels whose bilinear footprint is entirely inside / entirely outside the image (the rest: border blend).
    inside = np.stack([warp_to_crop(np.ones((H_IMG, W_IMG), np.float32), c) for c in crops]) > 1.0 - 1e-6
    outside = np.stack([warp_to_crop(np.ones((H_IMG, W_IMG), np.float32), c) for c in crops]) == 0.0
    assert outside[1].mean() > 0.1 and outside[-1].mean() > 0.1 and inside[1].mean() > 0.1  # the borders are tested
    diff = np.abs(got - ref)
    for b in range(len(BOXES)):  # per crop, so one bad box cannot hide in the average
        assert diff[b].mean() < 1.0, (b, diff[b].mean())
        assert diff[b][inside[b]].max() < 2.0, (b, diff[b][inside[b]].max())
        assert diff[b].max() < 4.0, (b, diff[b].max())
    np.testing.assert_array_equal(got[outside], 0.0)  # black outside the image, as BORDER_CONSTANT
    assert np.array_equal(ref[outside], np.zeros_like(ref[outside]))


def test_torch_crops_follow_the_crop_camera():
    """A crop pixel is the float64 bilinear interpolation at the point its inverse homography gives."""
    img = _images()["noise"]
    crop = crop_camera(K_IMG, [100, 60, 50, 70], size=112)
    out = warp_to_crops(image_to_tensor(img, "cpu"), [crop])[0].permute(1, 2, 0).numpy() * 255.0  # [S, S, 3]
    uv = np.array([[10.0, 20.0], [56.0, 56.0], [100.0, 3.0]])
    src = crop.crop_to_orig(uv)
    for (u, v), (x, y) in zip(uv.astype(int), src):
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        ax, ay = x - x0, y - y0
        p = img.astype(np.float64)
        want = ((1 - ay) * ((1 - ax) * p[y0, x0] + ax * p[y0, x0 + 1]) + ay * ((1 - ax) * p[y0 + 1, x0]
                + ax * p[y0 + 1, x0 + 1]))  # fmt: skip
        np.testing.assert_allclose(out[v, u], want, atol=0.05)  # float32 coordinates


def test_crop_backend_selection_and_errors():
    assert resolve_crop_backend("auto", "cpu") == "opencv"
    assert resolve_crop_backend("auto", torch.device("cuda", 0)) == "torch"
    assert resolve_crop_backend("opencv", "cuda") == "opencv" and resolve_crop_backend("torch", "cpu") == "torch"
    with pytest.raises(ValueError, match="crop backend"):
        resolve_crop_backend("pillow", "cpu")
    img = image_to_tensor(_images()["smooth"], "cpu")
    with pytest.raises(ValueError, match="different sizes"):
        warp_to_crops(img, [crop_camera(K_IMG, BOXES[0], size=56), crop_camera(K_IMG, BOXES[0], size=112)])
    with pytest.raises(ValueError, match=r"\[1, C, H, W\]"):
        warp_to_crops(img[0], [crop_camera(K_IMG, BOXES[0], size=56)])
    assert warp_to_crops(img, []).shape[0] == 0


# ------------------------------------------------------------------------------------------------ in the estimator
S = 112  # 8 x 8 patches of 14 px: cheap on 2 CPU cores


@pytest.fixture(scope="module")
def tiny_setup():
    from opformer_mf.estimator.backbone import vit_tiny_reg4
    from opformer_mf.estimator.model import OPFormer, OPFormerConfig

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from bench_estimator import sphere_scene, sphere_templates

    torch.manual_seed(0)
    cfg = OPFormerConfig(backbone=dataclasses.replace(vit_tiny_reg4(), depth=2), dim=48, heads=2, ffn_hidden=96,
                         encoder_layers=1, image_size=S)  # fmt: skip
    model = OPFormer(cfg).eval()
    ts = sphere_templates(1, S, level=0)  # 12 ray-cast textured sphere templates
    img, K, dets = sphere_scene(4, 1, H=240, W=320)
    # plus a box half outside the image, without a mask
    dets = dets + [Detection(1, np.array([-30.0, -25.0, 90.0, 80.0]))]
    return model, ts, img, K, dets


class _Recorder:
    """Wraps a provider's describe to keep the crops it was given (what the network sees)."""

    def __init__(self, est: PoseEstimator) -> None:
        self.crops: list[torch.Tensor] = []
        self.descriptors: list = []
        inner = est.provider.describe

        def describe(crops, views, emb, timings):
            self.crops.append(crops.clone())
            d = inner(crops, views, emb, timings)
            self.descriptors.append(d)
            return d

        est.provider.describe = describe


def _estimator(model, ts, **cfg) -> PoseEstimator:
    est = PoseEstimator(model, config=EstimatorConfig(crop_size=S, **cfg))
    est.add_templates(ts)
    est.debug = True
    return est


def test_estimator_torch_crops_equal_opencv_crops(tiny_setup):
    model, ts, img, K, dets = tiny_setup
    runs = {}
    for backend in ("opencv", "torch"):
        est = _estimator(model, ts, crop_backend=backend)
        assert est.crop_backend == backend
        rec = _Recorder(est)
        res = est.estimate(img, K, dets)
        assert len(res) == len(dets) and len(rec.crops) == 1  # one object: one chunk, one forward
        runs[backend] = (rec.crops[0], est.last_debug, res)
    (a, dbg_a, res_a), (b, dbg_b, res_b) = runs["opencv"], runs["torch"]
    assert a.shape == b.shape == (len(dets), 3, S, S)
    d = (a - b).abs() * 255.0
    assert d.mean() < 0.5 and d.max() < 2.0, (d.mean(), d.max())
    assert (b[-1] == 0).all(0).float().mean() > 0.1  # the half-outside box has its black border on this path too
    for i in range(len(dets)):  # the same virtual camera on both paths
        ca, cb = dbg_a[i]["crop"], dbg_b[i]["crop"]
        assert np.array_equal(ca.K, cb.K) and np.array_equal(ca.R_crop_from_cam, cb.R_crop_from_cam)
        assert np.array_equal(dbg_a[i]["test_fg"], dbg_b[i]["test_fg"])
    assert all(r.R.shape == (3, 3) for r in res_a + res_b)


def test_instances_are_batched_and_batching_changes_nothing(tiny_setup):
    """The crops of one object go through ONE backbone / adapter / decoder call and ONE matching: the same
    descriptors (float32, 1e-5), matches and poses as one instance at a time (max_batch = 1)."""
    model, ts, img, K, dets = tiny_setup
    out = {}
    for mb in (16, 1):
        est = _estimator(model, ts, max_batch=mb, crop_backend="opencv")
        rec = _Recorder(est)
        res = est.estimate(img, K, dets)
        out[mb] = (rec, res, est)
    (rec_b, res_b, est_b), (rec_1, res_1, _) = out[16], out[1]
    assert len(rec_b.descriptors) == 1 and len(rec_1.descriptors) == len(dets)
    db = rec_b.descriptors[0]
    assert db.image.shape[0] == len(dets) and db.templates.shape[0] == len(dets)
    for k, d1 in enumerate(rec_1.descriptors):
        torch.testing.assert_close(db.image[k : k + 1], d1.image, atol=1e-5, rtol=0)
        torch.testing.assert_close(db.templates[k : k + 1], d1.templates, atol=1e-5, rtol=0)
    # batched matching == per-instance matching on the same descriptors
    entry = est_b.objects[1]
    fg = torch.from_numpy(np.stack([est_b.last_debug[i]["test_fg"] for i in range(len(dets))]))
    mb_all = match_descriptors_batched(db.image, db.templates, entry.template_fg, entry.n_templates,
                                       entry.neighbours, fg).to_numpy()  # fmt: skip
    for k in range(len(dets)):
        m1 = match_descriptors_batched(db.image[k : k + 1], db.templates[k : k + 1], entry.template_fg,
                                       entry.n_templates, entry.neighbours, fg[k : k + 1]).to_numpy()[0]  # fmt: skip
        for key in ("test_patch", "template", "template_patch", "votes"):
            np.testing.assert_array_equal(mb_all[k][key], m1[key])
        assert (mb_all[k]["top"], mb_all[k]["kept"]) == (m1["top"], m1["kept"])
    for a, b in zip(res_b, res_1):
        assert (a.success, a.reason, a.num_correspondences, a.inliers) == (b.success, b.reason,
                                                                          b.num_correspondences, b.inliers)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
