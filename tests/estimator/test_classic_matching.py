"""Classic (OpenCV feature) matching: template lifting, poses without a network, matcher "both", clean failures.

Objects are 100 mm procedural meshes at 350-450 mm in a 640 x 480 image with f = 600 px (150-170 px across), with
their detection masks; 224 px crops and templates (icosphere level 1). Pose error is ADD (mean model-vertex
distance, mm); a pose is "correct" at ADD < 10 mm (10 % of the diameter, the classic ADD criterion).
"""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from opformer_mf.bop.results import mask_bbox
from opformer_mf.estimator.classic_matching import (
    ClassicConfig,
    crop_features,
    describe_templates,
    lift_pixels,
    match_views,
    retrieve,
)
from opformer_mf.estimator.oracle import OracleProvider, viewpoint_of
from opformer_mf.estimator.pipeline import Detection, EstimatorConfig, PoseEstimator
from opformer_mf.estimator.pnp import patch_centres, template_patch_points
from opformer_mf.geometry import icosphere, make_K, rotation_angle_deg
from opformer_mf.templates.cad import templates_from_mesh
from opformer_mf.templates.mesh import Mesh
from opformer_mf.synthetic.procedural import make_textured_object

SIZE = 224
K_IMG = make_K(600.0, 600.0, 319.5, 239.5)


@pytest.fixture(scope="module")
def textured():
    mesh = make_textured_object(1)
    return mesh, templates_from_mesh(mesh, obj_id=1, level=1, size=SIZE, progress=False)


@pytest.fixture(scope="module")
def scenes(renderer, textured):
    """Six views of the textured object: (GT pose, image, detection with mask, NOCS and GT pose for the oracle)."""
    mesh, ts = textured
    rng = np.random.default_rng(0)
    out = []
    for _ in range(6):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        T[:3, 3] = [rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(350, 450)]
        r = renderer.render(mesh, K_IMG, T[None])
        mask = r.mask[0]
        box = np.array(mask_bbox(mask), np.float64)
        box += rng.uniform(-0.03, 0.03, 4) * box[[2, 3, 2, 3]]
        nocs = r.nocs(ts.frame.center, ts.frame.radius)[0]
        nocs[~mask] = np.nan
        out.append((T, r.rgb[0], Detection(1, box, 1.0, mask, nocs, T)))
    return out


def _add(mesh, e, T) -> float:
    V = mesh.vertices.astype(np.float64)
    return float(np.linalg.norm(V @ e.R.T + e.t - (V @ T[:3, :3].T + T[:3, 3]), axis=1).mean())


def _estimator(ts, matcher, provider=None, **classic) -> PoseEstimator:
    cfg = EstimatorConfig(crop_size=SIZE, matcher=matcher, classic=ClassicConfig(**classic))
    est = PoseEstimator(provider=provider, config=cfg)
    est.add_templates(ts)
    return est


def test_lift_pixels_is_the_rule_of_the_learned_matches(textured):
    """At patch centres, lift_pixels gives template_patch_points' points exactly, for an even patch (4 pixels around
    the centre) and an odd one (the centre is a pixel: only that pixel is read)."""
    _, ts = textured
    jump = 0.1 * ts.frame.radius
    for patch in (14, 7):
        pts, valid = template_patch_points(ts.depth, ts.K, ts.poses, patch, jump)
        uv = patch_centres((SIZE // patch, SIZE // patch), patch)
        for v in (0, 17, 41):
            X, ok = lift_pixels(ts.depth[v], ts.K[v], ts.poses[v], uv, jump)
            np.testing.assert_array_equal(ok, valid[v])
            np.testing.assert_allclose(X, pts[v], atol=1e-9)
            assert ok.sum() > 20
    # a sub-pixel position reprojects onto itself through the template camera; off the object it is invalid
    X, ok = lift_pixels(ts.depth[0], ts.K[0], ts.poses[0], np.array([[111.3, 108.8], [0.2, 0.7], [-3.0, 5.0]]), jump)
    assert ok.tolist() == [True, False, False]
    cam = X[0] @ ts.poses[0][:3, :3].T + ts.poses[0][:3, 3]
    np.testing.assert_allclose((ts.K[0] @ cam)[:2] / cam[2], [111.3, 108.8], atol=1e-9)


def test_classic_matches_lift_to_the_true_surface_points(scenes, textured):
    """Most matches between a test crop and its templates are the same surface point: through the GT pose their 3D
    point reprojects within 2 px of their test keypoint."""
    from opformer_mf.geometry import crop_camera, pose_to_crop, warp_to_crop

    mesh, ts = textured
    cfg = ClassicConfig()
    tmpl = describe_templates(ts, cfg, 0.1 * ts.frame.radius)
    assert tmpl.n_views == len(ts) and len(tmpl.desc) == len(tmpl.points) > 20 * len(ts)
    T, img, det = scenes[0]
    crop = crop_camera(K_IMG, det.bbox, size=SIZE)
    feats = crop_features(warp_to_crop(img, crop), warp_to_crop(det.mask.astype(np.uint8), crop) > 0, cfg)
    views, scores = retrieve(feats, tmpl, cfg)
    assert scores[views[0]] == scores.max() > 10 and views[1:] == ts.neighbours[views[0]]
    m = match_views(feats, tmpl, views, cfg)
    Tc = pose_to_crop(T, crop)
    cam = m.X @ Tc[:3, :3].T + Tc[:3, 3]
    err = np.linalg.norm((cam @ crop.K.T)[:, :2] / cam[:, 2:3] - m.x, axis=1)
    assert len(m.x) >= 20 and np.mean(err < 2.0) > 0.5, np.round(np.sort(err), 1)


def test_classic_alone_recovers_the_pose(scenes, textured):
    """No network at all: classic retrieval + matching + PnP gives the poses within a few degrees and mm (median),
    and the retrieved template is one of the views nearest the true viewpoint."""
    mesh, ts = textured
    est = _estimator(ts, "classic")
    assert est.provider is None and est.crop_backend == "opencv"
    ico = icosphere(1)
    adds, rots = [], []
    for T, img, det in scenes:
        (e,) = est.estimate(img, K_IMG, [dataclasses.replace(det, nocs=None, pose=None)])
        assert e.success, e.reason
        assert e.matcher == "classic" and e.inliers >= 8 and 0 < e.score <= 1
        adds.append(_add(mesh, e, T))
        rots.append(rotation_angle_deg(e.R, T[:3, :3]))
        ang = np.degrees(np.arccos(np.clip(ico.vertices[ts.view_vertex] @ viewpoint_of(T, ts.frame.center), -1, 1)))
        assert ang[e.top_template] < np.sort(ang)[3] + 1.0  # among the 3 nearest views
    # A view whose keypoints cluster on a small part of the object constrains the rotation less: the GT pose and one
    # 9 deg off then explain the same 31 matches within 4 px (the worst case here).
    assert max(rots) < 10.0 and np.median(rots) < 2.0, rots
    assert sum(a < 10.0 for a in adds) >= len(scenes) - 1 and np.median(adds) < 3.5, adds
    assert est.last_timings["classic"] > 0


def test_classic_with_the_torch_pnp_backend(scenes, textured):
    """The batched torch RANSAC (the CUDA default) takes the classic problems too (one pooled problem each)."""
    from opformer_mf.estimator.pnp import PnPConfig

    mesh, ts = textured
    est = PoseEstimator(config=EstimatorConfig(crop_size=SIZE, matcher="classic", pnp=PnPConfig(backend="torch")))
    est.add_templates(ts)
    assert est.pnp_backend == "torch"
    good = 0
    for T, img, det in scenes[:3]:
        (e,) = est.estimate(img, K_IMG, [det])
        good += e.success and e.template_index == -1 and _add(mesh, e, T) < 10.0
    assert good >= 2


def test_both_is_never_worse_than_either(scenes, textured):
    """Learned side = the oracle (dense, patch-quantised matches), classic side = keypoints: "both" gets a correct
    pose wherever either does, is never worse than the worse of the two by more than float noise... and on average
    beats each of them (the union fit weighs the precise keypoints and the dense patches)."""
    mesh, ts = textured
    ests = {m: _estimator(ts, m, OracleProvider()) for m in ("learned", "classic", "both")}
    err = {m: [] for m in ests}
    for T, img, det in scenes:
        out = {m: est.estimate(img, K_IMG, [det])[0] for m, est in ests.items()}
        for m, e in out.items():
            assert e.success, (m, e.reason)
            err[m].append(_add(mesh, e, T))
        assert out["both"].matcher == "both" and out["both"].inliers > out["learned"].inliers
        assert err["both"][-1] < 10.0
        assert err["both"][-1] <= max(err["learned"][-1], err["classic"][-1]) + 0.5, err
    assert np.mean(err["both"]) <= min(np.mean(err["learned"]), np.mean(err["classic"])), err


class _ConfusedOracle(OracleProvider):
    """A network that has not learned the object: the oracle's test descriptors shuffled over the patches."""

    def describe(self, crops, views, emb, timings):
        d = super().describe(crops, views, emb, timings)
        perm = torch.randperm(d.image.shape[2], generator=torch.Generator().manual_seed(0))
        return dataclasses.replace(d, image=d.image[:, :, perm])


def test_both_falls_back_to_classic_when_the_network_is_lost(scenes, textured):
    """With garbage learned matches (and votes), "both" still gets the classic pose: the classic side picks its own
    templates (views "union": the votes plus classic retrieval)."""
    mesh, ts = textured
    lost = _estimator(ts, "learned", _ConfusedOracle())
    both = _estimator(ts, "both", _ConfusedOracle(), views="union")
    n_lost = n_both = 0
    for T, img, det in scenes:
        (el,) = lost.estimate(img, K_IMG, [det])
        (eb,) = both.estimate(img, K_IMG, [det])
        n_lost += el.success and _add(mesh, el, T) < 10.0
        n_both += eb.success and _add(mesh, eb, T) < 10.0
    assert n_lost <= 1 and n_both >= len(scenes) - 1, (n_lost, n_both)


def test_untextured_object_fails_cleanly(renderer, textured):
    """A flat-coloured object has (almost) no keypoints: classic gives a failure with a reason, never an exception
    and never a pose; with the oracle beside it, "both" still gives the learned pose."""
    m0, _ = textured
    flat = Mesh(m0.vertices, m0.faces, None, m0.uvs, np.full((8, 8, 3), 170, np.uint8), name="flat")
    ts = templates_from_mesh(flat, obj_id=1, level=0, size=SIZE, progress=False)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [30, -20, 10], degrees=True).as_matrix()
    T[:3, 3] = [10, -5, 400]
    r = renderer.render(flat, K_IMG, T[None])
    mask = r.mask[0]
    v, u = np.nonzero(mask)
    box = np.array([u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1], np.float64)
    nocs = r.nocs(ts.frame.center, ts.frame.radius)[0]
    nocs[~mask] = np.nan
    for det in (Detection(1, box, 1.0, mask), Detection(1, box)):
        (e,) = _estimator(ts, "classic").estimate(r.rgb[0], K_IMG, [det])
        assert not e.success and e.reason and e.matcher == "classic", e.reason
    (eb,) = _estimator(ts, "both", OracleProvider()).estimate(r.rgb[0], K_IMG, [Detection(1, box, 1.0, mask, nocs, T)])
    assert eb.success and eb.matcher == "learned" and rotation_angle_deg(eb.R, T[:3, :3]) < 5.0
    # an object without any template keypoint: a per-instance failure too
    black = Mesh(m0.vertices, m0.faces, None, m0.uvs, np.zeros((8, 8, 3), np.uint8), name="black")
    ts0 = templates_from_mesh(black, obj_id=1, level=0, size=SIZE, progress=False)
    (e0,) = _estimator(ts0, "classic").estimate(r.rgb[0], K_IMG, [Detection(1, box, 1.0, mask)])
    assert not e0.success and e0.reason


def test_orb_is_selectable_and_config_is_checked(scenes, textured):
    mesh, ts = textured
    est = _estimator(ts, "classic", feature="orb")
    ok = 0
    for T, img, det in scenes[:3]:
        (e,) = est.estimate(img, K_IMG, [det])
        ok += e.success and _add(mesh, e, T) < 10.0
    assert ok >= 2
    assert est.objects[1].classic.desc.dtype == np.uint8  # binary descriptors, Hamming distances
    for bad in ({"feature": "surf"}, {"ratio": 0.0}, {"min_inliers": 3}, {"views": "all"}):
        with pytest.raises(ValueError, match="ClassicConfig"):
            ClassicConfig(**bad)
    with pytest.raises(ValueError, match="matcher"):
        EstimatorConfig(matcher="sift")
    with pytest.raises(ValueError, match="provider"):
        PoseEstimator(config=EstimatorConfig(matcher="both"))  # "both" needs a network
