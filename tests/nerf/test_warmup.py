"""The background warm-up of NeRF training (nerf/warmup.py): it runs the kernels a training step and a render use,
touches no global random state, and training with it is the training without it."""

from __future__ import annotations

import sys

import pytest
import torch

from nerf_synthetic import make_views
from opformer_mf.nerf import NerfConfig, train_nerf
from opformer_mf.nerf.warmup import Warmup


def _config(**kw) -> NerfConfig:
    base = dict(steps=6, n_levels=4, log2_hashmap_size=10, base_resolution=4, max_resolution=32.0, hidden_dim=16,
                occ_resolution=16, render_steps=64, target_samples=2048, init_rays=256, min_rays=64, max_rays=512,
                occ_update_every=2, occ_warmup_steps=4, lr_warmup_steps=0, checkpoint_every=0, frame_resolution=16,
                min_steps=0, device="cpu")  # fmt: skip
    base.update(kw)
    return NerfConfig.preset("tiny", **base)


@pytest.fixture(scope="module")
def views():
    return make_views(n=12, size=32)


@pytest.mark.parametrize("position_grads", [False, True])
def test_warmup_runs_its_kernels_without_touching_global_random_state(position_grads):
    torch.manual_seed(5)
    expect = torch.rand(4)
    torch.manual_seed(5)
    w = Warmup(_config(), position_grads=position_grads, kernels=True)  # the CUDA path's work, on the CPU
    waited = w.wait()
    assert w.error is None and waited >= 0.0 and w.seconds["kernels"] > 0.0
    assert torch.equal(torch.rand(4), expect)


def test_training_with_a_warmup_is_training_without(views):
    cfg = _config()
    plain = train_nerf(views, cfg, progress=False)
    w = Warmup(cfg, kernels=True)
    warmed = train_nerf(views, cfg, progress=False, warmup=w)
    for (k, a), b in zip(plain.state_dict().items(), warmed.state_dict().values()):
        assert torch.equal(a, b), k
    assert warmed.train_stats["warmup"]["error"] is None and "waited_s" in warmed.train_stats["warmup"]
    assert set(warmed.train_stats["setup_parts"]) == {"views", "hull_and_model", "optimiser", "pixels", "renderer"}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA")
def test_cuda_warmup_leaves_training_unchanged(views):
    """On CUDA the hash grid's backward adds with atomics, so two runs differ in the last bits: the warmed run must
    stay within that noise (a warm-up drawing from the global generator would change the initialisation)."""
    cfg = _config(device="cuda", steps=20)
    plain = train_nerf(views, cfg, progress=False)
    w = Warmup(cfg)
    warmed = train_nerf(views, cfg, progress=False, warmup=w)
    assert w.error is None and w.seconds["kernels"] > 0.0
    for (k, a), b in zip(plain.named_parameters(), warmed.parameters()):  # the occupancy grid follows from these
        assert torch.allclose(a.float(), b.float(), rtol=0.0, atol=1e-3), k


def test_the_switch_interval_comes_back():
    before = sys.getswitchinterval()
    w = Warmup(_config())
    assert sys.getswitchinterval() <= 5e-4
    w.wait()
    w.wait()
    assert sys.getswitchinterval() == before
