"""The training step's graph half: padding changes no loss or gradient (CPU); graphs replay the eager step (CUDA)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opformer_mf.nerf.config import NerfConfig
from opformer_mf.nerf.model import NerfModel
from opformer_mf.nerf.step_graph import StepBatch, StepGraphs, capture_failure, pad_batch
from opformer_mf.nerf.trainer import _batch_loss
from opformer_mf.nocs import ObjectFrame

FRAME = ObjectFrame(center=np.zeros(3), radius=50.0)


def _model(dev: str) -> NerfModel:
    torch.manual_seed(0)
    cfg = NerfConfig.preset("tiny", device=dev)
    model = NerfModel(cfg, FRAME).to(dev)
    with torch.no_grad():  # a blob of density so that rays carry weight
        model.field.encoding.params.normal_(0, 0.5)
    return model


def _batch(model: NerfModel, n: int, seed: int) -> StepBatch:
    dev = model.device
    g = torch.Generator(device=dev).manual_seed(seed)
    o = torch.nn.functional.normalize(torch.randn(n, 3, device=dev, generator=g), dim=-1) * 2.5
    d = torch.nn.functional.normalize(torch.rand(n, 3, device=dev, generator=g) * 0.8 - 0.4 - o, dim=-1)
    with model.autocast():
        s = model.renderer().sample(o, d, stratified=True, generator=g)
    fg = (torch.rand(n, device=dev, generator=g) < 0.6).float()
    return StepBatch(o, d, s, torch.rand(n, 3, device=dev, generator=g), torch.rand(n, 3, device=dev, generator=g),
                     fg, (torch.rand(n, device=dev, generator=g) < 0.8).float(), torch.full((), 1.0 / n, device=dev))


def _loss_and_grads(model: NerfModel, b: StepBatch):
    model.zero_grad(set_to_none=True)
    with model.autocast():
        loss, mse, _ = _batch_loss(model.renderer(), model.config, b)
    loss.backward()
    return loss.detach(), mse.detach(), [p.grad.clone() for p in model.field.parameters()]


@pytest.mark.parametrize("distortion", [0.0, 0.1])
def test_padded_batch_gives_the_same_loss_and_gradients(distortion):
    model = _model("cpu")
    model.config.distortion_loss_weight = distortion
    b = _batch(model, 300, seed=1)
    assert b.samples.n_samples > 500
    loss, mse, grads = _loss_and_grads(model, b)
    p = pad_batch(b, 300 + 37, b.samples.n_samples + 101)
    assert p.origins.shape[0] == 337 and p.samples.n_samples == b.samples.n_samples + 101
    loss_p, mse_p, grads_p = _loss_and_grads(model, p)
    torch.testing.assert_close(loss_p, loss, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(mse_p, mse, rtol=1e-5, atol=1e-7)
    for g, gp in zip(grads, grads_p):
        torch.testing.assert_close(gp, g, rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="cannot pad"):
        pad_batch(b, 299, b.samples.n_samples)


def test_a_failed_capture_is_reported_by_its_first_error():
    """Ending a capture after an op inside it raised fails too; the op's error is what the message names."""
    try:
        try:
            raise RuntimeError("operation not permitted when stream is capturing\nmore detail")
        except RuntimeError:
            raise RuntimeError("CUDA error: operation failed due to a previous error during capture")
    except RuntimeError as e:
        msg = capture_failure(e, (4096, 65536), 30)
    assert msg == ("RuntimeError inside the capture of (rays, samples) (4096, 65536) after 30 captures: operation "
                   "not permitted when stream is capturing"), msg
    alone = capture_failure(ValueError("no"), (1, 2), 0)
    assert alone == "ValueError capturing (rays, samples) (1, 2) after 0 captures: no", alone


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_step_graphs_replay_the_eager_step():
    model = _model("cuda")
    params = list(model.field.parameters())
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    graphs = StepGraphs(lambda b: _batch_loss(model.renderer(), model.config, b)[:2], params, scaler,
                        autocast=model.autocast)
    sizes = [4000, 4100, 4000, 7000, 4050, 7000]  # first sight of a size, then replays of it
    for i, n in enumerate(sizes):
        b = _batch(model, n, seed=10 + i)
        loss, mse, grads = _loss_and_grads(model, b)
        model.zero_grad(set_to_none=True)
        g_loss, g_mse = graphs(b)
        torch.testing.assert_close(g_loss, loss, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(g_mse, mse, rtol=1e-4, atol=1e-6)
        for g, p in zip(grads, params):  # fp16 autocast: GEMM reductions differ with the padded row count
            assert (p.grad - g).norm() <= 1e-2 * g.norm() + 1e-8, (i, (p.grad - g).norm(), g.norm())
    assert graphs.failed is None, graphs.failed
    assert graphs.captures >= 2 and graphs.replays >= 3, (graphs.captures, graphs.replays)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_failed_capture_leaves_the_steps_eager_and_right():
    """A capture that fails (here: a sync inside it, as any op a graph cannot hold) is logged, and every later step,
    sizes captured before included, is the eager step: the same gradients, and tensors made after the failure keep
    their values (torch <= 2.12 may leave the allocator in the graphs' pool, where a replay would overwrite them)."""
    model = _model("cuda")
    params = list(model.field.parameters())
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    fail = {"now": False}

    def loss_fn(b):
        if fail["now"] and torch.cuda.is_current_stream_capturing():
            torch.cuda.synchronize()  # not allowed while capturing: this capture fails
        return _batch_loss(model.renderer(), model.config, b)[:2]

    graphs = StepGraphs(loss_fn, params, scaler, autocast=model.autocast)
    kept, replays = [], None
    for i, n in enumerate([4000, 4000, 7000, 4000, 9000, 7000, 4000]):  # 7000's capture fails; 4000 had a graph
        fail["now"] = n == 7000 and graphs.failed is None
        b = _batch(model, n, seed=30 + i)
        loss, _, grads = _loss_and_grads(model, b)
        model.zero_grad(set_to_none=True)
        g_loss, _ = graphs(b)
        torch.testing.assert_close(g_loss, loss, rtol=1e-4, atol=1e-6)
        for g, p in zip(grads, params):
            assert (p.grad - g).norm() <= 1e-2 * g.norm() + 1e-8, (i, (p.grad - g).norm(), g.norm())
        kept.append((torch.full((n,), float(i), device="cuda"), float(i)))
        for t, v in kept:
            assert bool((t == v).all()), (i, v)
        if graphs.failed is not None:
            replays = graphs.replays if replays is None else replays
            assert graphs.replays == replays, "a graph was replayed after the failed capture"
    assert graphs.failed is not None and "(rays, samples) (" in graphs.failed, graphs.failed
    assert graphs.captures >= 1 and replays >= 1, (graphs.captures, replays)
    assert not torch.equal(torch.rand(16, device="cuda"), torch.rand(16, device="cuda"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_step_graphs_replay_the_eager_step_with_camera_refinement():
    """The corrected rays are recomputed inside the graph from the batch's pixels: the corrections' gradients of a
    replay match the eager step's; the coarse-to-fine level weights, updated in place between steps, are read by
    the replays as by the eager step."""
    from nerf_synthetic import make_views

    from opformer_mf.nerf.camera_opt import CameraCorrection
    from opformer_mf.nerf.rays import Cameras
    from opformer_mf.nerf.trainer import coarse_to_fine_weights

    model = _model("cuda")
    n_levels = model.field.encoding.n_levels
    model.field.set_level_weights(coarse_to_fine_weights(n_levels, 2, 0.0).cuda())  # before the first capture
    v = make_views(6, 32, distance=120.0)
    cams = Cameras.create(v.K, v.T_cam_from_obj, FRAME, "cuda")
    corr = CameraCorrection(cams, v.K).cuda()
    with torch.no_grad():
        corr.pose.normal_(0, 1.0)
        corr.intrinsics.copy_(torch.tensor([0.3, -0.2, 0.5]))
    params = list(model.field.parameters()) + corr.trainable()
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    graphs = StepGraphs(lambda b: _batch_loss(model.renderer(), model.config, b, (corr, cams))[:2], params, scaler,
                        autocast=model.autocast)  # fmt: skip
    for i, n in enumerate([3000, 3000, 5000, 3000]):
        model.field.set_level_weights(coarse_to_fine_weights(n_levels, 2, 0.3 * i).cuda())
        g = torch.Generator(device="cuda").manual_seed(20 + i)
        view = torch.randint(6, (n,), device="cuda", generator=g)
        u, w = torch.rand(n, device="cuda", generator=g) * 31, torch.rand(n, device="cuda", generator=g) * 31
        with torch.no_grad():
            o, d, _ = corr.rays(cams, view, u, w)
        with model.autocast():
            s = model.renderer().sample(o, d, stratified=True, generator=g)
        b = StepBatch(o, d, s, torch.rand(n, 3, device="cuda", generator=g),
                      torch.rand(n, 3, device="cuda", generator=g), torch.ones(n, device="cuda"),
                      torch.ones(n, device="cuda"), torch.full((), 1.0 / n, device="cuda"),
                      view=view, u=u, v=w)  # fmt: skip
        for p in params:
            p.grad = None
        with model.autocast():
            loss = _batch_loss(model.renderer(), model.config, b, (corr, cams))[0]
        loss.backward()
        eager = [p.grad.clone() for p in corr.trainable()]
        for p in params:
            p.grad = None
        g_loss, _ = graphs(b)
        torch.testing.assert_close(g_loss, loss.detach(), rtol=1e-4, atol=1e-6)
        for e, p in zip(eager, corr.trainable()):
            assert e.abs().max() > 0 and (p.grad - e).norm() <= 2e-2 * e.norm() + 1e-8, (i, p.grad, e)
    assert graphs.failed is None and graphs.replays >= 2, (graphs.failed, graphs.replays)
