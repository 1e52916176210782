"""Refinement of all instances of an image together (renders and descriptors per object, one PnP / one ICP for all)
gives each instance what refining it alone gives; the CUDA path gives what the CPU path gives."""

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from opformer_mf.bop.results import Detection
from opformer_mf.estimator.oracle import OracleProvider
from opformer_mf.estimator.refine import RefineConfig, refine
from opformer_mf.geometry import make_K, rotation_angle_deg
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.templates.renderable import MeshRenderable
from opformer_mf.templates.renderer import Renderer

W, H = 480, 240
K_IMG = make_K(600.0, 600.0, 239.5, 119.5)


@pytest.fixture(scope="module")
def scene():
    """Objects 1, 2, 1 side by side at 520 mm; coarse poses 5 deg / 10 mm off; GT masks and NOCS."""
    a, b = MeshRenderable(make_textured_object(1)), MeshRenderable(make_textured_object(3))
    objs = {1: a, 2: b}
    ids = (1, 2, 1)
    gts, coarse = [], []
    rng = np.random.default_rng(4)
    for k, x in enumerate((-125.0, 0.0, 125.0)):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=10 + k).as_matrix()
        T[:3, 3] = [x, 0.0, 520.0]
        gts.append(T)
        ax, d = rng.normal(size=3), rng.normal(size=3)
        P = T.copy()
        P[:3, :3] = Rotation.from_rotvec(np.radians(5.0) * ax / np.linalg.norm(ax)).as_matrix() @ T[:3, :3]
        P[:3, 3] += 10.0 * d / np.linalg.norm(d)
        coarse.append(P)
    with Renderer(W, H) as r:
        sc = r.render_scene([objs[o].mesh for o in ids], gts, K_IMG)
    nocs = sc.nocs([objs[o].frame.center for o in ids], [objs[o].frame.radius for o in ids])
    dets = []
    for k, o in enumerate(ids):
        vis = sc.instance == k
        v, u = np.nonzero(vis)
        box = np.array([u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1], float)
        dets.append(Detection(o, box, 1.0, vis, np.where(vis[..., None], nocs, np.nan).astype(np.float32)))
    yield sc.rgb, sc.depth, dets, coarse, gts, objs
    a.close()
    b.close()


def _run(scene, mode: str, device: str = "cpu", alone: bool = False):
    image, depth, dets, coarse, _, objs = scene
    cfg = RefineConfig(mode=mode, device=device)
    kw = {"depth": depth if mode == "depth" else None, "config": cfg, "provider": OracleProvider(device=device)}
    if not alone:
        return refine(image, K_IMG, dets, coarse, objs, **kw).instances
    return [refine(image, K_IMG, [d], [c], objs, **kw).instances[0] for d, c in zip(dets, coarse)]


@pytest.mark.parametrize("mode", ["rgb", "depth"])
def test_instances_of_several_objects_refine_together_as_alone(scene, mode, one_torch_thread):
    together, alone = _run(scene, mode), _run(scene, mode, alone=True)
    gts = scene[4]
    assert [r.obj_id for r in together] == [1, 2, 1] and all(r.mode == mode for r in together)
    for r, s, gt in zip(together, alone, gts):
        # equal up to float32 rounding of products whose blocking depends on the batch size
        np.testing.assert_allclose(r.T[:3, :3], s.T[:3, :3], atol=1e-5, rtol=0)
        np.testing.assert_allclose(r.T[:3, 3], s.T[:3, 3], atol=1e-3, rtol=0)
        assert (r.steps, r.iterations) == (s.steps, s.iterations) and r.score == pytest.approx(s.score, abs=1e-5)
        assert r.changed and rotation_angle_deg(r.T[:3, :3], gt[:3, :3]) < 2.0  # refined, not merely equal


WEIGHTS = Path(__file__).resolve().parents[2] / "estimator" / "weights" / "opformer_small.safetensors"


@pytest.mark.skipif(not WEIGHTS.is_file(), reason="no shipped weights in this checkout")
def test_rgb_refinement_with_the_model_does_not_depend_on_the_other_instances(scene, one_torch_thread):
    """With the network's descriptors each crop (and each render as an image) is decoded against its own render
    only (ModelProvider.describe_own), so an instance refines alike with or without the others of its image."""
    from opformer_mf.estimator.checkpoint import load_model
    from opformer_mf.estimator.pipeline import ModelProvider

    image, _, dets, coarse, _, objs = scene
    provider = ModelProvider(load_model(WEIGHTS)[0], device="cpu")
    kw = {"config": RefineConfig(mode="rgb", device="cpu", iterations=1), "provider": provider}
    together = refine(image, K_IMG, dets, coarse, objs, **kw).instances
    alone = [refine(image, K_IMG, [d], [c], objs, **kw).instances[0] for d, c in zip(dets, coarse)]
    for r, s in zip(together, alone):
        np.testing.assert_allclose(r.T[:3, :3], s.T[:3, :3], atol=1e-5, rtol=0)
        np.testing.assert_allclose(r.T[:3, 3], s.T[:3, 3], atol=1e-3, rtol=0)
        assert (r.steps, r.iterations) == (s.steps, s.iterations) and r.score == pytest.approx(s.score, abs=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA")
@pytest.mark.parametrize("mode", ["rgb", "depth"])
def test_cuda_refinement_matches_the_cpu(scene, mode):
    """Crops by grid_sample, batched PnP RANSAC and ICP on the GPU: the same poses up to sampling and RANSAC (and an
    update accepted on one side of the score threshold and not the other)."""
    cpu, gpu = _run(scene, mode), _run(scene, mode, device="cuda")
    for r, g in zip(cpu, gpu):
        assert g.mode == mode and g.changed and g.steps >= 2
        assert rotation_angle_deg(r.T[:3, :3], g.T[:3, :3]) < 0.5
        assert np.linalg.norm(r.T[:3, 3] - g.T[:3, 3]) < 1.0
