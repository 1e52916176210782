"""nerf/adam.py: the NeRF trainer's Adam gives torch.optim.Adam's steps (fused op and plain formula), skips steps with
inf gradients under GradScaler, round-trips its state through weights_only checkpoints, reads torch Adam's state
(older checkpoints), and training with it never imports torch._dynamo."""

from __future__ import annotations

import io
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nerf_synthetic import make_views
from opformer_mf.nerf import train_nerf
from opformer_mf.nerf.adam import Adam
from test_trainer import micro_config

BETAS, EPS = (0.9, 0.99), 1e-15


def _model(device: str = "cpu") -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return [torch.randn(shape, generator=g).to(device).requires_grad_() for shape in ((40, 8), (8,), (3,))]


def _groups(ps: list[torch.Tensor]) -> list[dict]:
    """As the trainer's: no decay on the first group, L2 weight decay on the second, another lr on the third."""
    return [{"params": [ps[0]], "lr": 1e-2, "weight_decay": 0.0}, {"params": [ps[1]], "lr": 1e-2, "weight_decay": 0.1},
            {"params": [ps[2]], "lr": 3e-3, "weight_decay": 0.0}]  # fmt: skip


def _loss(ps: list[torch.Tensor], k: int) -> torch.Tensor:
    x = torch.randn(16, 40, generator=torch.Generator().manual_seed(100 + k)).to(ps[0].device)
    return ((x @ ps[0] + ps[1]).tanh().square().sum() + (ps[2] - 1.0).square().sum()) * 10.0


def _factor(k: int) -> float:
    return min(1.0, (k + 1) / 3) * math.exp(-0.1 * k)  # a warm-up then a decay, as the trainer's _lr_lambda


def _train(opt, ps, steps: range, scaler=None) -> None:
    for k in steps:
        opt.zero_grad(set_to_none=True)
        loss = _loss(ps, k)
        if scaler is None:
            loss.backward()
            opt.step()
        else:
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
        if isinstance(opt, Adam):
            opt.set_lr_factor(_factor(k + 1))
        else:
            opt.sched.step()


def _torch_adam(ps, fused: bool = False):
    opt = torch.optim.Adam(_groups(ps), betas=BETAS, eps=EPS, fused=fused)
    opt.sched = torch.optim.lr_scheduler.LambdaLR(opt, _factor)
    return opt


def _ours(ps, fused: bool) -> Adam:
    opt = Adam(_groups(ps), betas=BETAS, eps=EPS, fused=fused)
    opt.set_lr_factor(_factor(0))
    return opt


@pytest.mark.parametrize("fused", [True, False])
def test_steps_equal_torch_adam(fused):
    ref, ps = _model(), _model()
    _train(_torch_adam(ref), ref, range(12))
    _train(_ours(ps, fused), ps, range(12))
    for a, b in zip(ps, ref):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    assert all((b - b0).abs().max() > 1e-3 for b, b0 in zip(ref, _model()))  # the steps moved every parameter


def test_fused_op_and_formula_agree_with_weight_decay():
    a, b = _model(), _model()
    oa, ob = _ours(a, True), _ours(b, False)
    _train(oa, a, range(8))
    _train(ob, b, range(8))
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-7)
    for x, y in zip(a, b):
        torch.testing.assert_close(oa.state[x]["exp_avg_sq"], ob.state[y]["exp_avg_sq"], rtol=1e-5, atol=1e-12)
        assert float(oa.state[x]["step"]) == float(ob.state[y]["step"]) == 8.0


def _scalers_step(opt, ps, scaler, poison: bool) -> None:
    opt.zero_grad(set_to_none=True)
    scaler.scale(_loss(ps, 0)).backward()
    if poison:
        ps[1].grad[0] = float("inf")
    scaler.step(opt)
    scaler.update()


@pytest.mark.parametrize("fused", [True, False])
def test_inf_gradients_skip_the_step_under_grad_scaler(fused):
    ps = _model()
    opt = _ours(ps, fused)
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**10)
    _scalers_step(opt, ps, scaler, poison=False)
    before = [p.detach().clone() for p in ps]
    moments = [opt.state[p]["exp_avg"].clone() for p in ps]
    _scalers_step(opt, ps, scaler, poison=True)
    assert scaler.get_scale() == 2.0**9  # the scaler saw the inf
    for p, b, m in zip(ps, before, moments):
        assert torch.equal(p.detach(), b) and torch.equal(opt.state[p]["exp_avg"], m)
        assert float(opt.state[p]["step"]) == 1.0
    _scalers_step(opt, ps, scaler, poison=False)
    assert not torch.equal(ps[0].detach(), before[0])


def test_state_dict_round_trip_resumes_identically():
    straight = _model()
    _train(_ours(straight, True), straight, range(10))
    ps = _model()
    opt = _ours(ps, True)
    _train(opt, ps, range(5))
    buf = io.BytesIO()
    torch.save({"params": [p.detach() for p in ps], "optimizer": opt.state_dict()}, buf)
    buf.seek(0)
    ck = torch.load(buf, weights_only=True)
    ps2 = [p.clone().requires_grad_() for p in ck["params"]]
    opt2 = Adam(_groups(ps2), betas=BETAS, eps=EPS)
    opt2.load_state_dict(ck["optimizer"])
    assert opt2.lr_factor == pytest.approx(_factor(5))
    assert opt2.param_groups[2]["lr"] == pytest.approx(3e-3 * _factor(5))
    _train(opt2, ps2, range(5, 10))
    for a, b in zip(ps2, straight):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="parameters per group"):
        Adam([{"params": ps2}], betas=BETAS).load_state_dict(ck["optimizer"])
    with pytest.raises(ValueError, match="does not match"):
        Adam(_groups([ps2[0], ps2[2], ps2[1]])).load_state_dict(ck["optimizer"])


def test_reads_a_torch_adam_state_dict():
    """Checkpoints written with torch.optim.Adam hold its state_dict: the continuation is torch's own."""
    ref, ps = _model(), _model()
    topt = _torch_adam(ref)
    _train(topt, ref, range(4))
    for p, r in zip(ps, ref):
        p.data.copy_(r.detach())
    opt = Adam(_groups(ps), betas=BETAS, eps=EPS, fused=False)
    opt.load_state_dict(torch.load(io.BytesIO(_saved(topt.state_dict())), weights_only=True))
    opt.set_lr_factor(_factor(4))
    _train(topt, ref, range(4, 8))
    _train(opt, ps, range(4, 8))
    for a, b in zip(ps, ref):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def _saved(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_fused_torch_adam_under_grad_scaler():
    ref, ps = _model("cuda"), _model("cuda")
    _train(_torch_adam(ref, fused=True), ref, range(6), torch.amp.GradScaler("cuda", init_scale=2.0**10))
    _train(_ours(ps, True), ps, range(6), torch.amp.GradScaler("cuda", init_scale=2.0**10))
    for a, b in zip(ps, ref):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


TRAIN_SCRIPT = """
import sys
from nerf_synthetic import make_views
from opformer_mf.nerf import NerfConfig, train_nerf
cfg = NerfConfig.preset(sys.argv[2], steps=2, n_levels=4, log2_hashmap_size=10, base_resolution=4, max_resolution=32.0,
                        hidden_dim=16, occ_resolution=16, render_steps=64, target_samples=2048, init_rays=256,
                        min_rays=64, max_rays=512, occ_update_every=2, occ_warmup_steps=4, lr_warmup_steps=0,
                        checkpoint_every=1, frame_resolution=16, min_steps=0, device=sys.argv[3])
model = train_nerf(make_views(n=12, size=32), cfg, out_dir=sys.argv[1], progress=False)
assert model.train_stats["steps"] == 2
print("dynamo imported:", "torch._dynamo" in sys.modules)
"""


@pytest.mark.parametrize("preset, device", [("tiny", "cpu"), pytest.param("fast", "cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])  # fmt: skip
def test_training_never_imports_dynamo(tmp_path, preset, device):
    """The CUDA preset (CUDA-graph step, fused kernels) as well as the CPU one."""
    here = Path(__file__).parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(here), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", TRAIN_SCRIPT, str(tmp_path), preset, device], capture_output=True,
                       text=True, env=env, check=False, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert "dynamo imported: False" in r.stdout, r.stdout


def test_trainer_resumes_exactly_mid_schedule(tmp_path):
    """With a warm-up and a decay (the lr follows the step): the step-4 checkpoint of an 8-step run, resumed, gives
    the straight run, camera corrections included."""
    views = make_views(n=12, size=32)
    cfg = micro_config(lr_warmup_steps=3, lr_final_factor=0.1, camera_opt="on", keep_checkpoints=3)
    straight = train_nerf(views, cfg, out_dir=tmp_path / "a", progress=False)
    (tmp_path / "b" / "checkpoints").mkdir(parents=True)
    shutil.copy(tmp_path / "a" / "checkpoints" / "step_0000004.pt", tmp_path / "b" / "checkpoints")
    resumed = train_nerf(views, cfg, out_dir=tmp_path / "b", progress=False)
    for (k, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), k
    ck = torch.load(tmp_path / "b" / "checkpoints" / "step_0000008.pt", weights_only=True)
    assert ck["optimizer"]["lr_factor"] == pytest.approx(0.1)  # the schedule's end
    assert ck["optimizer"]["param_groups"][2]["lr"] == pytest.approx(0.1 * cfg.camera_opt_lr)
