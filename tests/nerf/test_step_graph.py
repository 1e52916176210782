"""The training step's graph half: padding changes no loss or gradient (CPU); graphs replay the eager step (CUDA)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opformer_mf.nerf.config import NerfConfig
from opformer_mf.nerf.model import NerfModel
from opformer_mf.nerf.step_graph import StepBatch, StepGraphs, pad_batch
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
