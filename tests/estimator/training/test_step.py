"""The training step: the batched encoder/decoder equals the model's per-sample path, the sync-free attention equals
the model's, and the template-mask check."""

import sys
from pathlib import Path

import pytest
import torch

from opformer_mf.estimator.model import model_preset
from opformer_mf.estimator.training.config import TrainConfig

S = 112  # the conftest data folder's crop size: 8 x 8 patches


def test_batched_encoder_decoder_equals_the_per_sample_model_path():
    """The training's one-pass encoder/decoder (per-sample key masks) = OPFormer.encode/decode per sample, and the
    loss through both paths is the same."""
    from opformer_mf.estimator.model import OPFormer, per_sample_descriptors
    from opformer_mf.estimator.training.step import TrainStep, sample_descriptors

    torch.manual_seed(0)
    model = OPFormer(model_preset("tiny", S)).eval()
    g = torch.Generator().manual_seed(1)
    b, k, p, d = 3, 2, 64, model.config.dim
    img_tok, tmpl_tok = torch.randn(b, p, d, generator=g), torch.randn(b, k * p, d, generator=g)
    nocs = torch.rand(b, k * p, 3, generator=g)
    fg = torch.rand(b, k * p, generator=g) < torch.tensor([0.3, 0.6, 0.9])[:, None]  # different masks per sample
    with torch.no_grad():
        bi, bt = per_sample_descriptors(model, img_tok, (8, 8), tmpl_tok, nocs, fg)
        for i in range(b):
            si, st = sample_descriptors(model, img_tok[i : i + 1], (8, 8), tmpl_tok[i : i + 1], nocs[i], fg[i], k)
            assert torch.allclose(bi[i], si, atol=1e-5) and torch.allclose(bt[i][:, fg[i]], st[:, fg[i]], atol=1e-5)
        # Masks matter: sample 0 with sample 2's mask gives other descriptors.
        oi, _ = per_sample_descriptors(model, img_tok[:1], (8, 8), tmpl_tok[:1], nocs[:1], fg[2:3])
        assert (oi[0] - bi[0]).abs().max() > 1e-3
    # Whole steps: batched and per-sample give the same loss on a real-shaped batch.
    batch = {
        "image": torch.randint(0, 256, (b, S, S, 3), generator=g, dtype=torch.uint8),
        "tmpl_rgb": torch.randint(0, 256, (b, k, S, S, 3), generator=g, dtype=torch.uint8),
        "img_points": torch.rand(b, p, 3, generator=g) * 50, "img_valid": torch.rand(b, p, generator=g) < 0.7,
        "tmpl_nocs": nocs.reshape(b, k, p, 3), "tmpl_fg": fg.reshape(b, k, p),
        "tmpl_points": torch.rand(b, k, p, 3, generator=g) * 50, "tol": torch.full((b,), 6.0),
    }
    batch["tmpl_valid"] = batch["tmpl_fg"]
    cfg = TrainConfig(data="", model_preset="tiny")
    l1, _ = TrainStep(model, cfg, batched=True)(batch)
    l2, parts = TrainStep(model, cfg, batched=False)(batch)
    assert parts["n_i2t"] > 0 and torch.allclose(l1, l2, atol=1e-4, rtol=1e-4)


def test_the_step_works_on_the_foreground_template_patches_only_and_gets_the_same_loss():
    """pack_template_patches puts each sample's foreground patches first and pads to the batch's largest count
    (rounded up); the step on those patches gives the loss and gradients of the step on all K P of them."""
    from opformer_mf.estimator.model import OPFormer, pack_template_patches
    from opformer_mf.estimator.training.step import TrainStep

    fg = torch.tensor([[1, 0, 0, 1, 0, 1], [0, 0, 1, 0, 0, 0]], dtype=torch.bool)
    pack = pack_template_patches(fg, multiple=2)
    assert pack.tolist() == [[0, 3, 5, 1], [2, 0, 1, 3]]  # 3 foreground patches at most -> 4 columns
    assert pack_template_patches(fg, multiple=64).shape == (2, 6)  # never more than M

    sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "benchmarks"))
    from bench_train import synthetic_batch

    torch.manual_seed(0)
    model = OPFormer(model_preset("tiny", S))
    batch = synthetic_batch(3, 4, S, torch.device("cpu"), seed=3)
    m = batch["tmpl_fg"][0].numel()
    step = TrainStep(model, TrainConfig(data="", model_preset="tiny"))
    grads = []
    for pk in (batch["tmpl_pack"], torch.arange(m).expand(3, m)):  # the packed patches, then all of them
        desc = step.describe({**batch, "tmpl_pack": pk})
        assert desc["templates"].shape[2] == pk.shape[1] and desc["fg"].shape == pk.shape
        loss, parts = step.loss(desc)
        model.zero_grad()
        loss.backward()
        grads.append((loss.detach(), parts["n_i2t"], model.encoder[0].attn.q_proj.weight.grad.clone()))
    assert batch["tmpl_pack"].shape[1] < m  # 60 % foreground: the packed step does less work
    (l1, n1, g1), (l2, n2, g2) = grads
    assert n1 == n2 > 0 and torch.allclose(l1, l2, atol=1e-5) and torch.allclose(g1, g2, atol=1e-5)


def test_sync_free_attention_equals_the_model_attention_and_head_padding_is_exact():
    """model.masked_attention (no emptiness check; heads zero-padded to a multiple of 8 for the CUDA kernels) = the
    model's MultiHeadAttention, with and without padding, on the small preset's 36-wide heads."""
    from opformer_mf.estimator.model import MultiHeadAttention
    from opformer_mf.estimator.model import masked_attention as _attend
    from opformer_mf.estimator.rope import nocs_rope_frequencies, rope_table

    torch.manual_seed(0)
    attn = MultiHeadAttention(144, 4).eval()
    g = torch.Generator().manual_seed(2)
    x, kv = torch.randn(2, 10, 144, generator=g), torch.randn(2, 30, 144, generator=g)
    rope = rope_table(torch.rand(2, 30, 3, generator=g), nocs_rope_frequencies(36))
    mask = torch.rand(2, 30, generator=g) < 0.5
    mask[:, 0] = True
    with torch.no_grad():
        ref = attn(kv, kv, rope_q=rope, rope_k=rope, key_mask=mask)
        for pad in (False, True):
            out = _attend(attn, kv, kv, rope_q=rope, rope_k=rope, key_mask=mask, pad_heads=pad)
            assert torch.allclose(out, ref, atol=1e-6), pad
        cross = _attend(attn, x, kv, key_mask=mask, pad_heads=True)
        assert torch.allclose(cross, attn(x, kv, key_mask=mask), atol=1e-6)
        # The mask matters (else this would pass with it ignored).
        assert (_attend(attn, x, kv, key_mask=~mask | (torch.arange(30) == 0)) - cross).abs().max() > 1e-3


def test_step_checks_template_masks_and_needs_no_device_sync_for_its_loss():
    """An all-background template set is refused (an all-masked attention row would be NaN); the step's loss and
    every part are device tensors (no .item() in the step)."""
    from opformer_mf.estimator.model import OPFormer
    from opformer_mf.estimator.training.step import TrainStep, check_template_masks

    fg = torch.ones(3, 2, 64, dtype=torch.bool)
    check_template_masks(fg)
    fg[1] = False
    with pytest.raises(ValueError, match=r"samples \[1\]"):
        check_template_masks(fg)
    torch.manual_seed(0)
    model = OPFormer(model_preset("tiny", S))
    sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "benchmarks"))
    from bench_train import synthetic_batch

    batch = synthetic_batch(2, 2, S, torch.device("cpu"))
    step = TrainStep(model, TrainConfig(data="", model_preset="tiny"))
    loss, parts = step(batch)
    assert loss.dim() == 0 and loss.requires_grad
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 for v in parts.values())
    assert set(parts) == {"loss", "loss_t2i", "loss_i2t", "n_t2i", "n_i2t", "acc_t2i", "acc_i2t"}
    batch["tmpl_fg"][0] = False
    with pytest.raises(ValueError, match="no foreground template patch"):
        step(batch)
