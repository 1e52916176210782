"""PoseEstimator end to end on rendered scenes: oracle descriptors -> matching -> PnP -> pose, failures, caches.

Geometry notes for the accuracy bounds. With oracle descriptors a test patch matches the template patch whose
centre is nearest in object space, so every 2D-3D pair is off by up to half a template patch on the surface
(quantisation: about 5 px mean reprojection error with 14 px patches, whatever the crop size). That is the floor of
the paper's patch-level chain; at 224 px crops of a 100 mm object at 450-700 mm it gives ~0.5-2 deg and a few mm
(mostly depth). So the chain is tested twice: EXACTLY (1e-6) where quantisation vanishes because the crop camera is a
template camera, and within the quantisation floor for random poses and jittered boxes.
"""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from opformer_mf.estimator.embedding_cache import EmbeddingCache, cache_file, default_cache_dir
from opformer_mf.estimator.overlay import draw_pose_overlay
from opformer_mf.estimator.oracle import OracleConfig, OracleProvider, viewpoint_of
from opformer_mf.estimator.pipeline import Detection, EstimatorConfig, PoseEstimator
from opformer_mf.estimator.pnp import PnPConfig, PoseEstimate
from opformer_mf.geometry import crop_camera, icosphere, make_K, pose_from_crop, pose_to_crop, rotation_angle_deg
from opformer_mf.templates.cad import templates_from_mesh
from opformer_mf.synthetic.procedural import make_textured_object

SIZE = 224  # crop and template size (16 x 16 patches): a multiple of 14, fast on CPU
K_IMG = make_K(600.0, 600.0, 319.5, 239.5)
SEEDS = (1, 2)


@pytest.fixture(scope="module")
def objects():
    out = {}
    for obj_id, seed in enumerate(SEEDS, start=1):
        mesh = make_textured_object(seed)
        out[obj_id] = (mesh, templates_from_mesh(mesh, obj_id=obj_id, level=1, size=SIZE, progress=False))
    return out


@pytest.fixture(scope="module")
def oracle(objects):
    est = PoseEstimator(provider=OracleProvider(), crop_size=SIZE)
    for _, ts in objects.values():
        est.add_templates(ts)
    return est


def _random_pose(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:3, 3] = [rng.uniform(-80, 80), rng.uniform(-60, 60), rng.uniform(450, 700)]
    return T


def _render_detection(renderer, mesh, ts, T, rng=None, jitter=0.03, with_pose=True):
    out = renderer.render(mesh, K_IMG, T[None])
    mask = out.mask[0]
    v, u = np.nonzero(mask)
    box = np.array([u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1], dtype=np.float64)
    if rng is not None:
        box += rng.uniform(-jitter, jitter, 4) * box[[2, 3, 2, 3]]
    nocs = out.nocs(ts.frame.center, ts.frame.radius)[0]
    nocs[~mask] = np.nan
    det = Detection(ts.obj_id, box, 0.9, None, nocs, T if with_pose else None)
    return out.rgb[0], mask, det


# ------------------------------------------------------------------------------------------------ exactness
def test_oracle_chain_is_exact_when_the_crop_camera_is_a_template_camera(renderer, objects):
    """Box chosen so the crop camera equals template camera v (same K; R_crop != I for off-centre boxes), object
    placed so that T_crop_from_obj = template pose v: every test patch centre then coincides with a template patch
    centre, the correspondences are exact, and the chain crop -> match -> lift -> PnP -> pose_from_crop must return
    the pose to 1e-9 in R and 1e-6 mm in t. (refit_all is off: neighbour templates' quantised matches would pull the
    exact fit.)"""
    mesh, ts = objects[1]
    cfg = EstimatorConfig(crop_size=SIZE, pnp=PnPConfig(refit_all=False))
    est = PoseEstimator(provider=OracleProvider(), config=cfg)
    est.add_templates(ts)
    f_t = ts.K[0, 0, 0]
    for view, (cu, cv) in ((0, (319.5, 239.5)), (17, (200.3, 150.7)), (30, (450.2, 300.1)), (41, (380.0, 120.0))):
        lo, hi = 1.0, 2000.0  # bisection on the side of a square box centred at (cu, cv): crop focal = template's
        for _ in range(200):
            w = 0.5 * (lo + hi)
            box = np.array([cu - w / 2 + 0.5, cv - w / 2 + 0.5, w, w])
            lo, hi = (w, hi) if crop_camera(K_IMG, box, size=SIZE).K[0, 0] > f_t else (lo, w)
        crop = crop_camera(K_IMG, box, size=SIZE)
        np.testing.assert_allclose(crop.K, ts.K[view], atol=1e-9)
        T = pose_from_crop(ts.poses[view], crop)
        img, mask, det = _render_detection(renderer, mesh, ts, T)
        det.bbox = box
        (res,) = est.estimate(img, K_IMG, [det])
        assert res.success, res.reason
        assert res.template_index == view and res.top_template == view
        assert np.abs(res.R - T[:3, :3]).max() < 1e-9  # (arccos-based angles are noisy at 1e-6 deg)
        assert np.linalg.norm(res.t - T[:3, 3]) < 1e-6
        assert res.mean_error_px < 1e-6 and res.inliers >= 40


def test_test_side_patch_centres_see_their_surface_point(renderer, objects):
    """The test-side 2D point of a patch is (14 j + 6.5, 14 i + 6.5) in the crop that the network sees
    (``warp_to_crop``): the surface point seen there, taken from the warped GT coordinates, must project exactly onto
    it through the crop camera and the GT pose. 14 j + 7 would be off by 0.5 px."""
    from opformer_mf.estimator.pnp import patch_centres
    from opformer_mf.geometry import warp_to_crop

    mesh, ts = objects[1]
    rng = np.random.default_rng(21)
    T = _random_pose(rng)
    out = renderer.render(mesh, K_IMG, T[None])
    v, u = np.nonzero(out.mask[0])
    box = np.array([u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1], dtype=np.float64) * 1.02
    crop = crop_camera(K_IMG, box, size=SIZE)
    xyz = warp_to_crop(out.xyz[0], crop)
    valid = warp_to_crop(out.mask[0].astype(np.float32), crop) > 1 - 1e-6
    Tc = pose_to_crop(T, crop)
    idx = np.arange(SIZE // 14) * 14
    pix = [(idx[:, None] + dv, idx[None, :] + du) for dv in (6, 7) for du in (6, 7)]  # around each patch centre
    ok = np.all([valid[a, b] for a, b in pix], axis=0).reshape(-1)
    X = np.mean([xyz[a, b] for a, b in pix], axis=0).reshape(-1, 3)[ok].astype(np.float64)
    cam = X @ Tc[:3, :3].T + Tc[:3, 3]
    uv = (cam @ crop.K.T)[:, :2] / cam[:, 2:3]
    centres = patch_centres((SIZE // 14, SIZE // 14), 14)[ok]
    resid = np.linalg.norm(uv - centres, axis=1)
    assert ok.sum() > 50 and np.median(resid) < 0.02 and np.percentile(resid, 90) < 0.1, np.median(resid)
    assert np.median(np.linalg.norm(uv - (centres + 0.5), axis=1)) > 0.5  # the 14 j + 7 convention would show


@pytest.fixture(scope="module")
def random_runs(renderer, objects, oracle):
    rng = np.random.default_rng(0)
    runs = []
    oracle.debug = True
    for obj_id in objects:
        mesh, ts = objects[obj_id]
        for _ in range(3):
            T = _random_pose(rng)
            img, mask, det = _render_detection(renderer, mesh, ts, T, rng)
            (res,) = oracle.estimate(img, K_IMG, [det])
            runs.append((obj_id, T, det, res, oracle.last_debug[0]))
    oracle.debug = False
    return runs


def test_oracle_chain_random_poses_within_quantisation(random_runs):
    rot, rel_t = [], []
    for obj_id, T, det, res, dbg in random_runs:
        assert res.success, res.reason
        assert res.obj_id == obj_id and 0 < res.score <= 1 and res.inliers >= 30
        rot.append(rotation_angle_deg(res.R, T[:3, :3]))
        rel_t.append(np.linalg.norm(res.t - T[:3, 3]) / T[2, 3])
        assert res.mean_error_px < 7.0  # half a patch: pure quantisation, no systematic offset
        # Every correspondence, checked against the GT pose in the crop: within about one patch.
        Tc = pose_to_crop(T, dbg["crop"])
        cam = dbg["points3d"] @ Tc[:3, :3].T + Tc[:3, 3]
        uv = (cam @ dbg["crop"].K.T)[:, :2] / cam[:, 2:3]
        resid = np.linalg.norm(uv - dbg["points2d"], axis=1)
        assert np.percentile(resid, 90) < 14.0 and np.median(resid) < 7.0
    assert max(rot) < 3.0 and np.median(rot) < 1.5, rot
    assert max(rel_t) < 0.02 and np.median(rel_t) < 0.01, rel_t


def test_voting_picks_the_template_nearest_in_viewpoint(random_runs, objects):
    ico = icosphere(1)
    for obj_id, T, det, res, dbg in random_runs:
        ts = objects[obj_id][1]
        d = viewpoint_of(T, ts.frame.center)
        ang = np.degrees(np.arccos(np.clip(ico.vertices[ts.view_vertex] @ d, -1.0, 1.0)))
        # The nearest view, or one as near to within 3 deg (a near tie between two vertices).
        assert ang[res.top_template] <= ang.min() + 3.0, (res.top_template, int(np.argmin(ang)), ang.min())
        assert res.kept_templates == [res.top_template] + ts.neighbours[res.top_template]
        assert res.template_index in res.kept_templates
        assert int(np.argmax(dbg["votes"])) == res.top_template


def test_torch_pnp_backend_gives_the_opencv_poses(random_runs, objects):
    """The batched torch RANSAC (the CUDA default) in the full chain, here on the CPU: same poses as OpenCV's."""
    cfg = dataclasses.replace(EstimatorConfig(crop_size=SIZE), pnp=PnPConfig(backend="torch"))
    est = PoseEstimator(provider=OracleProvider(), config=cfg)
    assert est.pnp_backend == "torch"
    for _, ts in objects.values():
        est.add_templates(ts)
    image = np.zeros((480, 640, 3), np.uint8)  # the oracle reads the detections' NOCS, not the pixels
    for obj_id, T, det, ref, _ in random_runs:
        (res,) = est.estimate(image, K_IMG, [det])
        assert res.success, res.reason
        assert rotation_angle_deg(res.R, T[:3, :3]) < 3.0 and np.linalg.norm(res.t - T[:3, 3]) < 0.02 * T[2, 3]
        assert rotation_angle_deg(res.R, ref.R) < 1.0 and abs(res.inliers - ref.inliers) <= 0.05 * ref.inliers
        assert res.top_template == ref.top_template and res.template_index in res.kept_templates


def test_batched_instances_equal_single_runs(renderer, objects, oracle):
    rng = np.random.default_rng(5)
    (m1, ts1), (m2, ts2) = objects[1], objects[2]
    T1, T2 = _random_pose(rng), _random_pose(rng)
    T1[:3, 3] = [-90, 0, 600]
    T2[:3, 3] = [90, 10, 650]
    scene = renderer.render_scene([m1, m2], [T1, T2], K_IMG)
    dets = []
    for i, (ts, T) in enumerate(((ts1, T1), (ts2, T2))):
        mask = scene.mask_visib(i)
        v, u = np.nonzero(mask)
        box = np.array([u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1], dtype=np.float64)
        nocs = ts.frame.to_nocs(scene.xyz.astype(np.float64)).astype(np.float32)
        nocs[~mask] = np.nan
        dets.append(Detection(ts.obj_id, box, 0.8, mask, nocs, T))
    # object 1 twice (two instances of one object go through one batched forward), the second with a jittered box
    d3 = dataclasses.replace(dets[0], bbox=dets[0].bbox + [3.0, -2.0, 4.0, 1.0])
    batch = oracle.estimate(scene.rgb, K_IMG, [dets[0], dets[1], d3])
    assert [e.obj_id for e in batch] == [1, 2, 1] and [e.det_index for e in batch] == [0, 1, 2]
    for det, b in zip([dets[0], dets[1], d3], batch):
        (single,) = oracle.estimate(scene.rgb, K_IMG, [det])
        assert b.success and single.success
        np.testing.assert_allclose(b.R, single.R, atol=1e-9)
        np.testing.assert_allclose(b.t, single.t, atol=1e-6)
        assert b.inliers == single.inliers
    for e, T in zip(batch, (T1, T2, T1)):
        assert rotation_angle_deg(e.R, T[:3, :3]) < 3.0 and np.linalg.norm(e.t - T[:3, 3]) < 0.02 * T[2, 3]


# ------------------------------------------------------------------------------------------------ failures
def test_failure_paths_give_per_instance_results(renderer, objects, oracle):
    mesh, ts = objects[1]
    rng = np.random.default_rng(11)
    img, mask, good = _render_detection(renderer, mesh, ts, _random_pose(rng), rng)
    empty_ts = dataclasses.replace(ts, obj_id=9, mask=np.zeros_like(ts.mask), depth=np.zeros_like(ts.depth),
                                   nocs=np.zeros_like(ts.nocs))  # fmt: skip
    oracle.add_templates(empty_ts)
    H, W = img.shape[:2]
    dets = [
        good,
        dataclasses.replace(good, bbox=np.array([700.0, 500.0, 50.0, 50.0])),  # outside the image
        dataclasses.replace(good, bbox=np.array([100.0, 100.0, 1.0, 1.0])),  # 1 px
        dataclasses.replace(good, obj_id=42),  # no templates
        dataclasses.replace(good, obj_id=9),  # templates without foreground
        dataclasses.replace(good, bbox=np.array([np.nan, 1.0, 10.0, 10.0])),
        dataclasses.replace(good, mask=np.zeros((H, W), bool)),  # empty detection mask
        dataclasses.replace(good, mask=np.zeros((10, 10), bool)),  # mask of the wrong size
    ]
    res = oracle.estimate(img, K_IMG, dets)
    assert len(res) == len(dets) and [r.det_index for r in res] == list(range(len(dets)))
    assert res[0].success and rotation_angle_deg(res[0].R, good.pose[:3, :3]) < 3.0
    reasons = [r.reason for r in res[1:]]
    for r in res[1:]:
        assert not r.success and r.score == 0.0 and np.array_equal(r.R, np.eye(3))
    for reason, want in zip(reasons, ("outside", "smaller than min_box_px", "no templates for object 42",
                                      "no foreground", "invalid box", "mask covers no patch", "mask has shape")):
        assert want in reason, (want, reason)
    assert oracle.estimate(img, K_IMG, []) == []
    K_nan = K_IMG.copy()
    K_nan[0, 0] = np.nan
    with pytest.raises(ValueError, match="K"):
        oracle.estimate(img, K_nan, [good])
    with pytest.raises(ValueError, match="image"):
        oracle.estimate(img.astype(np.float32), K_IMG, [good])
    # Tuples are detections too: (obj_id, bbox xywh, score, mask)
    assert not oracle.estimate(img, K_IMG, [(1, [0, 0, 1, 1], 0.5, None)])[0].success
    bad = oracle.estimate(img, K_IMG, [("x",), good])  # a malformed record fails alone
    assert not bad[0].success and "malformed" in bad[0].reason and bad[1].success
    # Too few matches: the mask keeps a single patch -> a failure with a reason, not an exception
    import cv2

    one = np.zeros((H, W), np.uint8)
    crop = crop_camera(K_IMG, good.bbox, size=SIZE)
    corners = crop.crop_to_orig(np.array([[97.5, 97.5], [111.5, 97.5], [111.5, 111.5], [97.5, 111.5]]))  # patch (7, 7)
    cv2.fillConvexPoly(one, np.round(corners).astype(np.int32), 1)
    one = one.astype(bool)
    (few,) = oracle.estimate(img, K_IMG, [dataclasses.replace(good, mask=one)])
    assert not few.success and "correspondences" in few.reason


def test_oracle_needs_ground_truth(renderer, objects, oracle):
    mesh, ts = objects[1]
    img, mask, det = _render_detection(renderer, mesh, ts, _random_pose(np.random.default_rng(2)))
    with pytest.raises(ValueError, match="nocs"):
        oracle.estimate(img, K_IMG, [dataclasses.replace(det, nocs=None)])


# ------------------------------------------------------------------------------------------------ caches
def test_embedding_cache_memory_disk_and_invalidation(objects, tmp_path):
    _, ts = objects[1]
    d = tmp_path / "cache"
    cache = EmbeddingCache(d)
    est = PoseEstimator(provider=OracleProvider(), crop_size=SIZE, cache=cache)
    est.add_templates(ts)
    est.add_templates(ts)
    assert cache.stats == {"memory": 1, "disk": 0, "computed": 1}
    f = cache_file(d, ts.fingerprint(), est.provider.fingerprint())
    assert f.is_file() and list(d.iterdir()) == [f]
    # A fresh process (empty memory cache) reads the file instead of computing
    cache2 = EmbeddingCache(d)
    est2 = PoseEstimator(provider=OracleProvider(), crop_size=SIZE, cache=cache2)
    e2 = est2.add_templates(ts)
    assert cache2.stats == {"memory": 0, "disk": 1, "computed": 0}
    torch.testing.assert_close(e2.embedding.coords, est.objects[1].embedding.coords)
    # Templates changed (one pixel) -> new fingerprint -> another file, computed
    ts_changed = dataclasses.replace(ts, rgb=ts.rgb.copy())
    ts_changed.rgb[0, 0, 0, 0] ^= 1
    cache3 = EmbeddingCache(d)
    PoseEstimator(provider=OracleProvider(), crop_size=SIZE, cache=cache3).add_templates(ts_changed)
    assert cache3.stats["computed"] == 1 and cache3.stats["disk"] == 0
    # A file whose header names other fingerprints is stale, not trusted
    f_changed = cache_file(d, ts_changed.fingerprint(), est.provider.fingerprint())
    f.write_bytes(f_changed.read_bytes())
    cache4 = EmbeddingCache(d)
    PoseEstimator(provider=OracleProvider(), crop_size=SIZE, cache=cache4).add_templates(ts)
    assert cache4.stats["computed"] == 1
    # Other weights -> another file; the first one stays usable for its weights
    other = OracleProvider(OracleConfig(seed=1))
    cache5 = EmbeddingCache(d)
    PoseEstimator(provider=other, crop_size=SIZE, cache=cache5).add_templates(ts)
    assert cache5.stats["computed"] == 1 and cache_file(d, ts.fingerprint(), other.fingerprint()) != f
    assert len(list(d.glob("*.safetensors"))) == 3
    # A corrupt file is recomputed, not fatal; a memory-only cache writes nothing
    f.write_bytes(b"garbage")
    cache6 = EmbeddingCache(d)
    PoseEstimator(provider=OracleProvider(), crop_size=SIZE, cache=cache6).add_templates(ts)
    assert cache6.stats["computed"] == 1 and f.stat().st_size > 100
    PoseEstimator(provider=OracleProvider(), crop_size=SIZE, cache=EmbeddingCache()).add_templates(ts)
    assert len(list(d.glob("*.safetensors"))) == 3


def test_default_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("OPFORMER_MF_CACHE", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("OPFORMER_MF_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "opformer-mf" / "embeddings"


# ------------------------------------------------------------------------------------------------ the network
def test_model_provider_end_to_end_with_a_tiny_opformer(renderer, objects, tmp_path):
    from opformer_mf.estimator.backbone import vit_tiny_reg4
    from opformer_mf.estimator.model import OPFormer, OPFormerConfig

    torch.manual_seed(0)
    cfg = OPFormerConfig(backbone=dataclasses.replace(vit_tiny_reg4(), depth=2), dim=48, heads=2, ffn_hidden=96,
                         encoder_layers=1, image_size=SIZE)  # fmt: skip
    model = OPFormer(cfg).eval()
    mesh, _ = objects[1]
    small = 112  # 12 templates of 8 x 8 patches keep the template encoder's attention small on CPU
    ts = templates_from_mesh(mesh, obj_id=1, level=0, size=small, progress=False)
    cache = EmbeddingCache(tmp_path)
    with pytest.raises(ValueError, match="backbone_dtype"):
        PoseEstimator(model, crop_size=small, config=EstimatorConfig(backbone_dtype="float16"))
    est = PoseEstimator(model, crop_size=small, cache=cache)
    assert next(model.backbone.parameters()).dtype == torch.float32  # backbone_dtype is a CUDA setting
    entry = est.add_templates(ts)
    assert entry.embedding.tokens.shape == (1, 12 * 64, 48)
    rng = np.random.default_rng(3)
    img, mask, det = _render_detection(renderer, mesh, ts, _random_pose(rng), rng, with_pose=False)
    det = dataclasses.replace(det, nocs=None)
    res = est.estimate(img, K_IMG, [det, det, (1, [-50, -50, 10, 10], 0.1)])
    assert len(res) == 3 and not res[2].success
    for r in res[:2]:  # random weights: any outcome, but a well-formed one
        assert r.obj_id == 1 and r.R.shape == (3, 3) and r.t.shape == (3,)
        assert (r.success and r.reason is None) or (not r.success and r.reason)
        assert r.num_fg_patches == 64 and len(r.kept_templates) == 6  # level 0: top + 5 neighbours
    np.testing.assert_allclose(res[0].R, res[1].R)  # same crop in one batch -> same answer
    t = est.last_timings
    for k in ("crop", "backbone", "adapter", "decoder", "matching", "pnp", "total"):
        assert k in t and t[k] >= 0
    assert t["total"] >= t["backbone"] + t["decoder"]
    # The disk cache round-trips a TemplateEmbedding exactly
    est2 = PoseEstimator(model, crop_size=small, cache=EmbeddingCache(tmp_path))
    e2 = est2.add_templates(ts)
    assert est2.cache.stats["disk"] == 1
    torch.testing.assert_close(e2.embedding.tokens, entry.embedding.tokens)
    assert torch.equal(e2.embedding.fg, entry.embedding.fg)
    # Changing the weights invalidates (another fingerprint)
    with torch.no_grad():
        model.adapter.norm.bias.add_(0.1)
    est3 = PoseEstimator(model, crop_size=small, cache=EmbeddingCache(tmp_path))
    est3.add_templates(ts)
    assert est3.cache.stats["computed"] == 1


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])  # fmt: skip
def test_describe_own_is_each_row_against_its_own_template_alone(objects, device):
    """Render-and-compare's one-pass call (templates' images are rows of the crop batch, each row against one
    template) gives, for every row, what describe gives for that row alone against a one-template set: no row
    depends on the others."""
    from opformer_mf.estimator.backbone import vit_tiny_reg4
    from opformer_mf.estimator.model import OPFormer, OPFormerConfig

    torch.manual_seed(0)
    cfg = OPFormerConfig(backbone=dataclasses.replace(vit_tiny_reg4(), depth=2), dim=48, heads=2, ffn_hidden=96,
                         encoder_layers=1, image_size=112)  # fmt: skip
    est = PoseEstimator(OPFormer(cfg).eval(), crop_size=112, device=device)
    full, sel = templates_from_mesh(objects[1][0], obj_id=1, level=0, size=112, progress=False), [2, 7, 9]
    ts = dataclasses.replace(full, **{k: getattr(full, k)[sel] for k in ("rgb", "depth", "mask", "nocs", "K", "poses",
                                                                         "view_vertex")})  # fmt: skip
    crops = torch.from_numpy(np.concatenate([ts.rgb[::-1][:2], ts.rgb])).to(device).permute(0, 3, 1, 2) / 255.0
    p = est.provider
    own = torch.tensor([0, 2, 0, 1, 2])
    image, tmpl, fg = p.describe_own(crops.float(), ts, torch.arange(2, 5), own, {})
    assert image.shape[:2] == tmpl.shape[:2] == (5, len(cfg.output_layers)) and fg.shape == (5, 64)
    tol = {"atol": 2e-2, "rtol": 0} if device == "cuda" else {"atol": 1e-4, "rtol": 1e-4}  # bf16 on CUDA
    for r in range(5):
        one = dataclasses.replace(ts, **{k: getattr(ts, k)[int(own[r]) : int(own[r]) + 1]
                                         for k in ("rgb", "depth", "mask", "nocs", "K", "poses", "view_vertex")})
        ref = p.describe(crops[r : r + 1].float(), None, p.encode_templates(one), {})
        assert torch.equal(fg[r].cpu(), ref.template_fg.cpu())
        torch.testing.assert_close(image[r].float(), ref.image[0].float(), **tol)
        torch.testing.assert_close(tmpl[r].float(), ref.full_templates()[0].float(), **tol)
    # with only its own template's image beside it in the batch, a row is described the same
    one = dataclasses.replace(ts, **{k: getattr(ts, k)[2:3] for k in ("rgb", "depth", "mask", "nocs", "K", "poses",
                                                                       "view_vertex")})  # fmt: skip
    alone = p.describe_own(crops[[1, 4]].float(), one, torch.tensor([1]), torch.tensor([0, 0]), {})
    torch.testing.assert_close(alone[0][0], image[1], **tol)
    torch.testing.assert_close(alone[1][0], tmpl[1], **tol)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("part", ["backbone", "decoder"])
def test_cuda_bf16_descriptors_follow_float32(objects, part):
    """EstimatorConfig.backbone_dtype / decoder_dtype on CUDA: descriptors with that part's weights in bf16 against
    float32 weights under autocast (the same model otherwise), on a rendered template set and two of its own views
    as the crops."""
    import copy

    from opformer_mf.estimator.backbone import vit_tiny_reg4
    from opformer_mf.estimator.model import OPFormer, OPFormerConfig

    torch.manual_seed(0)
    cfg = OPFormerConfig(backbone=dataclasses.replace(vit_tiny_reg4(), depth=4), dim=48, heads=2, ffn_hidden=96,
                         encoder_layers=1, image_size=112)  # fmt: skip
    model = OPFormer(cfg).eval()
    ts = templates_from_mesh(objects[1][0], obj_id=1, level=0, size=112, progress=False)
    crop = torch.from_numpy(ts.rgb[3:5]).cuda().permute(0, 3, 1, 2).float() / 255.0
    desc = {}
    for dt in ("float32", "bfloat16"):
        cfg = EstimatorConfig(**{"backbone_dtype": "float32", "decoder_dtype": "float32", f"{part}_dtype": dt})
        est = PoseEstimator(copy.deepcopy(model), crop_size=112, config=cfg, device="cuda")
        assert next(getattr(est.provider.model, part).parameters()).dtype == getattr(torch, dt)
        emb = est.provider.encode_templates(ts)
        desc[dt] = est.provider.describe(crop, None, emb, {})
    for side in ("image", "templates"):
        a, b = getattr(desc["float32"], side), getattr(desc["bfloat16"], side)
        assert a.shape == b.shape
        cos = (a * b).sum(-1)  # unit descriptors
        assert float(cos.mean()) > 0.995 and float(cos.min()) > 0.95, (side, float(cos.mean()), float(cos.min()))


# ------------------------------------------------------------------------------------------------ overlay
def test_overlay_draws_the_silhouette_contour(renderer, objects):
    import cv2

    mesh, ts = objects[2]
    T = _random_pose(np.random.default_rng(4))
    out = renderer.render(mesh, K_IMG, T[None])
    boundary = cv2.morphologyEx(out.mask[0].astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    dist = cv2.distanceTransform((~boundary).astype(np.uint8), cv2.DIST_L2, 3)
    blank = np.zeros_like(out.rgb[0])
    for shape, tol in ((mesh, 2.5), (ts, 5.0)):
        img = draw_pose_overlay(blank, K_IMG, [(2, T)], {2: shape}, colour=(255, 0, 255), thickness=1, axes=False)
        drawn = (img[..., 0] > 128) & (img[..., 2] > 128) & (img[..., 1] < 64)
        assert img.dtype == np.uint8 and img.shape == blank.shape and drawn.sum() > 100
        assert np.percentile(dist[drawn], 95) < tol
        assert drawn[boundary].mean() > 0.3  # and it covers much of the true contour
    # failures are not drawn; axes are
    failed = PoseEstimate.failure(2, "x")
    assert (draw_pose_overlay(blank, K_IMG, [failed], {2: mesh}) == 0).all()
    assert (draw_pose_overlay(blank, K_IMG, [(2, T)], {2: mesh}, axes=True)[..., 0] == 255).any()
