"""Pose refinement on rendered scenes with known poses: render-and-compare (oracle descriptors, CAD renderer), depth
ICP (also 40 % occluded), the keep-only-if-the-score-rises rule with a wrong object, bad input, the overlay."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from opformer_mf.estimator.icp import ICPConfig, icp_point_to_plane, surface_points
from opformer_mf.estimator.overlay import COARSE_COLOUR, REFINED_COLOUR, draw_refinement_overlay
from opformer_mf.bop.results import Detection
from opformer_mf.estimator.oracle import OracleProvider
from opformer_mf.estimator.pnp import PoseEstimate
from opformer_mf.estimator.refine import (
    RefineConfig,
    RefineInputError,
    check_depth,
    load_depth,
    refine,
    resolve_mode,
)
from opformer_mf.files import write_png16
from opformer_mf.geometry import make_K, rotation_angle_deg
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.templates.renderable import MeshRenderable, RenderableError, load_renderable
from opformer_mf.templates.renderer import Renderer

W, H = 400, 240
K_IMG = make_K(600.0, 600.0, 199.5, 119.5)
DEPTH_SCALE = 0.1  # mm per unit of the uint16 depth image


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(W, H)
    yield r
    r.close()


@pytest.fixture(scope="module")
def obj():
    o = MeshRenderable(make_textured_object(1))  # a 100 mm object
    yield o
    o.close()


def _gt_poses():
    """Two instances side by side at 500 mm."""
    out = []
    for seed, x in ((0, -80.0), (1, 80.0)):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
        T[:3, 3] = [x, -5.0, 500.0]
        out.append(T)
    return out


def _perturb(T, deg, mm, rng, direction=None):
    axis = rng.normal(size=3)
    d = rng.normal(size=3) if direction is None else np.asarray(direction, float)
    P = T.copy()
    P[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix() @ T[:3, :3]
    P[:3, 3] = T[:3, 3] + mm * d / np.linalg.norm(d)
    return P


def _scene(renderer, obj, poses, extra=(), mask=True):
    """Image, uint16 depth and detections (visible mask, box, GT NOCS for the oracle) of obj at ``poses``, with
    ``extra`` (mesh, pose) pairs rendered too (occluders, background)."""
    meshes = [obj.mesh] * len(poses) + [m for m, _ in extra]
    sc = renderer.render_scene(meshes, list(poses) + [T for _, T in extra], K_IMG)
    nocs_all = sc.nocs([obj.frame.center] * len(meshes), [obj.frame.radius] * len(meshes))
    dets = []
    for i in range(len(poses)):
        vis = sc.instance == i
        v, u = np.nonzero(vis)
        box = np.array([u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1], float)
        nocs = np.where(vis[..., None], nocs_all, np.nan).astype(np.float32)
        dets.append(Detection(1, box, 1.0, vis if mask else None, nocs))
    return sc.rgb, np.round(sc.depth / DEPTH_SCALE).astype(np.uint16), dets, sc


def _errors(T, gt):
    ray = gt[:3, 3] / np.linalg.norm(gt[:3, 3])
    d = T[:3, 3] - gt[:3, 3]
    return rotation_angle_deg(T[:3, :3], gt[:3, :3]), float(np.linalg.norm(d)), float(abs(d @ ray))


# ------------------------------------------------------------------------------------------------ rgb
@pytest.fixture(scope="module")
def rgb_run(renderer, obj):
    gts = _gt_poses()
    image, _, dets, _ = _scene(renderer, obj, gts)
    rng = np.random.default_rng(3)
    coarse = [_perturb(T, 5.0, 10.0, rng) for T in gts]
    res = refine(image, K_IMG, dets, coarse, obj, config=RefineConfig(mode="rgb"), provider=OracleProvider())
    return image, gts, coarse, res


def test_render_and_compare_recovers_a_perturbed_pose(rgb_run):
    """5 deg / 10 mm off -> within 1 deg / 3 mm, both instances of the image in one batch (the coarse chain's own
    floor at this size is ~0.7 deg / 4 mm: the sub-patch step is what gets below it)."""
    _, gts, coarse, res = rgb_run
    assert res.mode == "rgb" and len(res.instances) == 2
    for r, T0, gt in zip(res.instances, coarse, gts):
        assert _errors(T0, gt)[:2] == pytest.approx((5.0, 10.0))
        rot, trans, _ = _errors(r.T, gt)
        assert rot < 1.0 and trans < 3.0, (rot, trans, r)
        assert r.mode == "rgb" and r.changed and r.iterations >= 1 and r.score > r.score_coarse
        assert r.steps >= r.iterations + 1
    s = res.summary()
    assert s["changed"] == 2 and s["seconds_per_instance_step"] > 0 and s["timings"]["render"] > 0


def test_refinement_overlay_shows_coarse_refined_and_truth(rgb_run, obj):
    image, gts, _, res = rgb_run
    img = draw_refinement_overlay(image, K_IMG, res, {1: obj.mesh}, gt=[(1, T) for T in gts])
    head = img.shape[0] - H
    assert img.shape[1:] == (2 * W, 3) and 10 < head < 40
    left, right = img[head:, :W], img[head:, W:]
    has = lambda panel, c: (np.abs(panel.astype(int) - c).sum(-1) < 40).sum() > 30  # noqa: E731
    assert has(left, COARSE_COLOUR) and not has(left, REFINED_COLOUR)
    assert has(right, REFINED_COLOUR) and not has(right, COARSE_COLOUR)
    plain = draw_refinement_overlay(image, K_IMG, res, {1: obj.mesh})  # without ground truth
    gt_px = (img != plain).any(-1)[head:] & (img[head:].min(-1) > 150)  # changed, and drawn in near-white
    assert gt_px[:, :W].sum() > 100 and gt_px[:, W:].sum() > 100
    assert img[:head].max() > 100  # the legend text


# ------------------------------------------------------------------------------------------------ depth
def test_depth_icp_recovers_the_distance_along_the_ray(renderer, obj):
    gts = _gt_poses()
    image, depth, dets, _ = _scene(renderer, obj, gts)
    rng = np.random.default_rng(5)
    coarse = [_perturb(gts[0], 5.0, 10.0, rng, direction=gts[0][:3, 3]), _perturb(gts[1], 5.0, 10.0, rng)]
    res = refine(image, K_IMG, dets, coarse, obj, depth=depth, depth_scale=DEPTH_SCALE,
                 config=RefineConfig(mode="auto"))  # fmt: skip
    assert res.mode == "depth"
    for r, T0, gt in zip(res.instances, coarse, gts):
        rot, trans, ray = _errors(r.T, gt)
        assert ray < 1.0 and trans < 1.0 and rot < 0.5, (rot, trans, ray, r)
        assert r.changed and r.score > r.score_coarse
    assert _errors(coarse[0], gts[0])[2] == pytest.approx(10.0)


def test_depth_icp_converges_on_an_occluded_instance(renderer, obj):
    """40 % of the object hidden by a box in front, a wall behind, and only a box as the detection (no mask): the
    gate and the robust weights have to keep the occluder and the wall out."""
    gt = _gt_poses()[0]
    occluder = make_textured_object(7, kind="box", size_mm=90.0)
    To = np.eye(4)
    To[:3, 3] = gt[:3, 3] + [46.0, 0.0, -110.0]
    wall = make_textured_object(8, kind="box", size_mm=1500.0)
    Tw = np.eye(4)
    Tw[:3, 3] = [0.0, 0.0, 1100.0]
    image, depth, dets, sc = _scene(renderer, obj, [gt], extra=[(occluder, To), (wall, Tw)], mask=False)
    alone = renderer.render(obj.mesh, K_IMG, gt[None]).mask[0]
    hidden = 1.0 - (sc.instance == 0).sum() / alone.sum()
    assert 0.35 < hidden < 0.5, hidden
    coarse = _perturb(gt, 5.0, 10.0, np.random.default_rng(9))
    res = refine(image, K_IMG, dets, [coarse], obj, depth=depth, depth_scale=DEPTH_SCALE,
                 config=RefineConfig(mode="depth"))  # fmt: skip
    rot, trans, ray = _errors(res.instances[0].T, gt)
    assert ray < 1.0 and trans < 2.0 and rot < 1.0, (rot, trans, ray, res.instances[0])


def test_icp_torch_cpu_path_aligns_a_batch():
    """icp_point_to_plane on its own: a tilted plane and a sphere cap, shifted 8 mm, in one batch."""
    Kt = torch.tensor(make_K(300.0, 300.0, 63.5, 47.5), dtype=torch.float64)
    Hh, Ww = 96, 128
    v, u = torch.meshgrid(torch.arange(Hh, dtype=torch.float64), torch.arange(Ww, dtype=torch.float64), indexing="ij")
    # observed: a sphere of radius 60 centred at z = 400 (front surface)
    x, y = (u - 63.5) / 300.0, (v - 47.5) / 300.0
    n2 = x * x + y * y + 1.0
    b = 400.0 / n2
    disc = b * b - (400.0**2 - 60.0**2) / n2
    depth = torch.where(disc > 0, b - torch.sqrt(disc.clamp_min(0)), torch.zeros_like(b))
    # model points: the same cap in the object frame (origin = sphere centre), seen from the camera
    g = np.random.default_rng(0)
    d = g.normal(size=(400, 3))
    d[:, 2] = -np.abs(d[:, 2]) - 1.0
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = torch.from_numpy(60.0 * d)[None].expand(2, -1, -1).clone()
    N = torch.from_numpy(d)[None].expand(2, -1, -1).clone()
    T0 = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T0[0, :3, 3] = torch.tensor([0.0, 0.0, 408.0])
    T0[1, :3, 3] = torch.tensor([5.0, -3.0, 394.0])
    masks = torch.ones(2, Hh, Ww, dtype=torch.bool)
    res = icp_point_to_plane(P, N, torch.ones(2, 400, dtype=torch.bool), T0, depth, Kt, masks,
                             torch.full((2,), 60.0, dtype=torch.float64), ICPConfig(steps=15))  # fmt: skip
    assert torch.allclose(res.T[:, :3, 3], torch.tensor([0.0, 0.0, 400.0], dtype=torch.float64), atol=0.3)
    assert (res.inliers > 100).all()


def _icp_batch(renderer, obj, B: int, seed: int = 0) -> tuple:
    """ICP inputs of B perturbed copies of one instance (each its own perturbation), float64 numpy."""
    gt = _gt_poses()[0]
    rb = obj.render(K_IMG, gt[None], W, H)
    P, N, V = surface_points(rb.xyz, rb.depth, gt[None], 300, 5.0)
    rng = np.random.default_rng(seed)
    T0 = np.stack([_perturb(gt, 3.0, 6.0, rng) for _ in range(B)])
    rep = lambda a: np.repeat(a, B, axis=0)  # noqa: E731
    return (rep(P), rep(N), rep(V), T0, rb.depth[0].astype(np.float64), K_IMG, rep(rb.mask),
            np.full(B, obj.frame.radius))  # fmt: skip


def test_icp_padded_batch_leaves_the_real_instances_as_they_were(renderer, obj):
    """The CUDA graph path pads the batch with empty instances: on the eager loop, the first B results of the padded
    batch are those of the batch alone, and the padding keeps its identity pose."""
    from opformer_mf.estimator.icp import _icp, _pad_batch

    args = tuple(torch.from_numpy(np.asarray(a)) for a in _icp_batch(renderer, obj, 3))
    cfg = ICPConfig()
    alone, padded = _icp(*args, cfg), _icp(*_pad_batch(args, 4), cfg)
    assert torch.equal(alone.T, padded.T[:3]) and torch.equal(alone.inliers, padded.inliers[:3])
    assert torch.equal(padded.T[3], torch.eye(4, dtype=torch.float64)) and padded.inliers[3] == 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA")
def test_icp_cuda_graph_matches_the_eager_loop(renderer, obj):
    """The captured graph, replayed for batches of 3 (padded to 4), 4 and 3 again with new poses, gives what the
    eager loop gives on the same device (a stale input buffer or a wrong slice would not)."""
    for seed, B in enumerate((3, 4, 3)):
        args = tuple(torch.from_numpy(np.asarray(a)).cuda() for a in _icp_batch(renderer, obj, B, seed))
        eager = icp_point_to_plane(*args, ICPConfig(cuda_graph=False))
        graph = icp_point_to_plane(*args, ICPConfig())
        assert torch.allclose(eager.T, graph.T, atol=1e-9), B
        assert torch.equal(eager.inliers, graph.inliers)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA")
def test_icp_cuda_matches_cpu(renderer, obj):
    gt = _gt_poses()[0]
    rb = obj.render(K_IMG, gt[None], W, H)
    P, N, V = surface_points(rb.xyz, rb.depth, gt[None], 300, 5.0)
    T0 = _perturb(gt, 3.0, 6.0, np.random.default_rng(1))[None]
    out = []
    for dev in ("cpu", "cuda"):
        f = lambda a: torch.from_numpy(np.asarray(a)).to(dev)  # noqa: E731
        r = icp_point_to_plane(f(P), f(N), f(V), f(T0), f(rb.depth[0].astype(np.float64)), f(K_IMG),
                               f(rb.mask), torch.full((1,), obj.frame.radius, dtype=torch.float64, device=dev))
        out.append(r.T.cpu())
    assert torch.allclose(out[0], out[1], atol=1e-6)


# ------------------------------------------------------------------------------------------------ the score rule
def test_a_wrong_object_never_changes_a_pose_without_a_better_score(renderer, obj):
    """The coarse pose is the true one; the object rendered is another one. Updates are tried and not kept: the poses
    come back unchanged (the same array) with their coarse score."""
    gts = _gt_poses()
    image, _, dets, _ = _scene(renderer, obj, gts)
    wrong = MeshRenderable(make_textured_object(2), frame=obj.frame)
    res = refine(image, K_IMG, dets, gts, wrong, config=RefineConfig(mode="rgb"), provider=OracleProvider())
    wrong.close()
    for r, gt in zip(res.instances, gts):
        assert r.steps >= 1 and not r.changed and r.T is r.T_coarse and r.iterations == 0
        assert r.score == r.score_coarse
        assert "not kept" in r.reason or "too far" in r.reason, r.reason
    assert any("not kept" in r.reason for r in res.instances)  # a candidate was scored and refused


# ------------------------------------------------------------------------------------------------ inputs
def test_bad_input_is_one_clear_error_each(tmp_path, renderer, obj):
    image = np.zeros((H, W, 3), np.uint8)
    det = [Detection(1, np.array([100.0, 60.0, 80.0, 80.0]))]
    T = [_gt_poses()[0]]
    cfg = RefineConfig(mode="depth")
    with pytest.raises(RefineInputError, match=r"is 320x240 but the image is 400x240"):
        refine(image, K_IMG, det, T, obj, depth=np.ones((240, 320), np.float32), config=cfg)
    nan = np.full((H, W), 500.0, np.float32)
    nan[3, 4] = np.nan
    with pytest.raises(RefineInputError, match="NaN"):
        refine(image, K_IMG, det, T, obj, depth=nan, config=cfg)
    with pytest.raises(RefineInputError, match="depth scale"):
        refine(image, K_IMG, det, T, obj, depth=np.ones((H, W), np.uint16), config=cfg)
    write_png16(tmp_path / "d.png", np.ones((H, W), np.uint16))
    with pytest.raises(RefineInputError, match="depth scale"):
        load_depth(tmp_path / "d.png", None)
    assert load_depth(tmp_path / "d.png", 0.5, (H, W)).max() == pytest.approx(0.5)
    (tmp_path / "obj.bin").write_bytes(b"\x00" * 64)
    with pytest.raises(RenderableError, match="not a NeRF or a mesh"):
        load_renderable(tmp_path / "obj.bin")
    with pytest.raises(RefineInputError, match="needs a depth image"):
        refine(image, K_IMG, det, T, obj, config=cfg)
    with pytest.raises(RefineInputError, match="descriptor provider"):
        refine(image, K_IMG, det, T, obj, config=RefineConfig(mode="rgb"))
    with pytest.raises(ValueError, match="2 coarse poses for 1 detections"):
        refine(image, K_IMG, det, T * 2, obj)
    with pytest.raises(ValueError, match="mode"):
        RefineConfig(mode="icp")


def test_modes_failures_and_apply(renderer, obj):
    assert resolve_mode("auto", True, True, True) == "depth"
    assert resolve_mode("auto", False, True, True) == "rgb"
    assert resolve_mode("auto", False, True, False) == "none" and resolve_mode("auto", True, False, True) == "none"
    assert check_depth(np.full((2, 3), 7, np.uint16), (2, 3), 0.25).dtype == np.float32
    image = np.zeros((H, W, 3), np.uint8)
    dets = [Detection(1, np.array([100.0, 60.0, 80.0, 80.0])), Detection(1, np.array([10.0, 10.0, 5.0, 5.0]))]
    gt = _gt_poses()[0]
    ok = PoseEstimate(1, gt[:3, :3].copy(), gt[:3, 3].copy(), 0.5, 30, 0, True, det_index=0)
    bad = PoseEstimate.failure(1, "too few matches", det_index=1)
    res = refine(image, K_IMG, dets, [ok, bad], obj, config=RefineConfig(mode="none"))
    assert res.mode == "none" and [r.mode for r in res.instances] == ["none", "none"]
    assert res.instances[1].reason == "no coarse pose" and not any(r.changed for r in res.instances)
    res.instances[0].T = res.instances[0].T.copy()
    res.instances[0].T[2, 3] += 4.0
    new = res.apply([ok, bad])
    assert new[0].t[2] == pytest.approx(gt[2, 3] + 4.0) and new[1] is bad and ok.t[2] == gt[2, 3]
    rec = res.instances[0].record()
    assert rec["changed"] and rec["t_coarse"] == gt[:3, 3].tolist() and rec["mode"] == "none"
