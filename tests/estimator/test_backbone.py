import copy
import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from opformer_mf.estimator.backbone import (
    VIT_PRESETS,
    ViTConfig,
    ViTWeightsError,
    VisionTransformer,
    convert_vit_state_dict,
    vit_large_reg4,
    vit_tiny_reg4,
)

SMALL = ViTConfig(name="test_small", dim=48, depth=3, heads=3, n_registers=4, pos_grid=5)


def _randomise(model: VisionTransformer, seed: int = 0) -> VisionTransformer:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    return model


def _to_dinov2_layout(sd: dict, seed: int = 1, chunks: int = 0) -> dict:
    """Our (timm) layout -> facebookresearch/dinov2 layout, written independently of the loader.

    DINOv2 keeps the class token's position embedding as pos_embed[:, 0]; split cls = (cls - p0) + p0 with a random p0.
    """
    g = torch.Generator().manual_seed(seed)
    out = {}
    p0 = torch.randn(1, 1, sd["cls_token"].shape[-1], generator=g)
    out["cls_token"] = sd["cls_token"] - p0
    out["pos_embed"] = torch.cat([p0, sd["pos_embed"]], dim=1)
    out["register_tokens"] = sd["reg_token"]
    out["mask_token"] = torch.randn(1, sd["cls_token"].shape[-1], generator=g)
    depth = 1 + max(int(k.split(".")[1]) for k in sd if k.startswith("blocks."))
    per_chunk = depth // chunks if chunks else None
    for k, v in sd.items():
        if k in ("cls_token", "pos_embed", "reg_token"):
            continue
        if per_chunk and k.startswith("blocks."):
            i = int(k.split(".")[1])
            k = f"blocks.{i // per_chunk}.{k[len('blocks.'):]}"  # BlockChunk keeps the global block index
        out[k] = v.clone()
    return out


def _reference_forward(sd: dict, cfg: ViTConfig, images: torch.Tensor) -> torch.Tensor:
    """Straight-line DINOv2 ViT from a DINOv2-layout state dict (explicit softmax, no module code shared)."""
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    x = (images - mean) / std
    b, _, h, w = x.shape
    hp, wp = h // cfg.patch_size, w // cfg.patch_size
    x = F.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=cfg.patch_size)
    x = x.flatten(2).transpose(1, 2)
    pos = sd["pos_embed"]
    g = int(math.isqrt(pos.shape[1] - 1))
    patch_pos = pos[:, 1:].reshape(1, g, g, -1).permute(0, 3, 1, 2)
    if (hp, wp) != (g, g):
        patch_pos = F.interpolate(patch_pos, size=(hp, wp), mode="bicubic", antialias=True)
    x = x + patch_pos.permute(0, 2, 3, 1).reshape(1, hp * wp, -1)
    cls = sd["cls_token"] + pos[:, :1]
    x = torch.cat([cls.expand(b, -1, -1), sd["register_tokens"].expand(b, -1, -1), x], dim=1)
    d, nh = cfg.dim, cfg.heads
    outs = []
    for i in range(cfg.depth):
        p = f"blocks.{i}."
        y = F.layer_norm(x, (d,), sd[p + "norm1.weight"], sd[p + "norm1.bias"], eps=1e-6)
        qkv = F.linear(y, sd[p + "attn.qkv.weight"], sd[p + "attn.qkv.bias"]).reshape(b, -1, 3, nh, d // nh)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // nh), dim=-1)
        y = (att @ v).transpose(1, 2).reshape(b, -1, d)
        y = F.linear(y, sd[p + "attn.proj.weight"], sd[p + "attn.proj.bias"])
        x = x + sd[p + "ls1.gamma"] * y
        y = F.layer_norm(x, (d,), sd[p + "norm2.weight"], sd[p + "norm2.bias"], eps=1e-6)
        y = F.linear(F.gelu(F.linear(y, sd[p + "mlp.fc1.weight"], sd[p + "mlp.fc1.bias"])),
                     sd[p + "mlp.fc2.weight"], sd[p + "mlp.fc2.bias"])
        x = x + sd[p + "ls2.gamma"] * y
        outs.append(F.layer_norm(x, (d,), sd["norm.weight"], sd["norm.bias"], eps=1e-6)[:, 1 + 4 :])
    return torch.stack(outs, dim=1)


def test_presets_match_dinov2_architectures():
    large = vit_large_reg4()
    assert (large.dim, large.depth, large.heads, large.patch_size, large.mlp_hidden) == (1024, 24, 16, 14, 4096)
    assert (large.n_registers, large.pos_grid, large.ln_eps) == (4, 37, 1e-6)
    assert VIT_PRESETS["vit_small_reg4"]().dim == 384 and VIT_PRESETS["vit_small_reg4"]().heads == 6
    tiny = vit_tiny_reg4()
    assert (tiny.dim, tiny.heads) == (192, 3) and tiny.depth <= 12
    # Parameter count of ViT-L/14-reg4 (timm: 304.37M), on the meta device (no 1.2 GB of weights):
    # patch embed + cls + 4 registers + 37*37 pos + 24 blocks + final norm.
    block = 2 * 1024 + (1024 * 3072 + 3072) + (1024 * 1024 + 1024) + 1024 + 2 * 1024 \
        + (1024 * 4096 + 4096) + (4096 * 1024 + 1024) + 1024
    expected = (1024 * 3 * 14 * 14 + 1024) + 1024 + 4 * 1024 + 37 * 37 * 1024 + 24 * block + 2 * 1024
    with torch.device("meta"):
        n = sum(p.numel() for p in VisionTransformer(large).parameters())
    assert n == expected == 304_370_688


def test_frozen_by_default():
    m = VisionTransformer(SMALL)
    assert not any(p.requires_grad for p in m.parameters())
    m.train()
    assert not m.training
    m.unfreeze().train()
    assert m.training and all(p.requires_grad for p in m.parameters())


def test_matches_independent_reference_and_both_layouts_load(tmp_path):
    src = _randomise(VisionTransformer(SMALL))
    images = torch.rand(2, 3, 98, 84)  # 7 x 6 patches: the 5 x 5 pos-embed is resampled
    expected = src.forward_layers(images)
    assert expected.shape == (2, SMALL.depth, 42, SMALL.dim)

    timm_sd = {k: v.clone() for k, v in src.state_dict().items()}
    dino_sd = _to_dinov2_layout(timm_sd)
    dino_chunked = _to_dinov2_layout(timm_sd, chunks=3)
    assert "blocks.2.2.norm1.weight" in dino_chunked

    # The architecture itself, against a straight-line reimplementation from the DINOv2 layout.
    torch.testing.assert_close(expected, _reference_forward(dino_sd, SMALL, images), atol=1e-4, rtol=1e-4)

    save_file(dino_sd, str(tmp_path / "dinov2.safetensors"))
    torch.save(dino_chunked, tmp_path / "dinov2_chunked.pth")
    torch.save(timm_sd, tmp_path / "timm.pth")
    save_file(timm_sd, str(tmp_path / "timm.safetensors"))
    for name in ("dinov2.safetensors", "dinov2_chunked.pth", "timm.pth", "timm.safetensors"):
        dst = VisionTransformer(SMALL).load_pretrained(tmp_path / name)
        assert dst.weights_source["name"] == name
        torch.testing.assert_close(dst.forward_layers(images), expected, atol=1e-5, rtol=1e-5)
    # timm layout is ours: bit-identical.
    dst = VisionTransformer(SMALL).load_pretrained(tmp_path / "timm.pth")
    assert torch.equal(dst.forward_layers(images), expected)


def test_wrapped_and_prefixed_checkpoints(tmp_path):
    src = _randomise(VisionTransformer(SMALL), seed=3)
    sd = {f"module.{k}": v for k, v in src.state_dict().items()}
    torch.save({"model": sd, "epoch": 3}, tmp_path / "wrapped.pth")
    dst = VisionTransformer(SMALL).load_pretrained(tmp_path / "wrapped.pth")
    x = torch.rand(1, 3, 70, 70)
    assert torch.equal(dst.forward_layers(x), src.forward_layers(x))


def test_key_errors_are_listed(tmp_path):
    sd = dict(VisionTransformer(SMALL).state_dict())
    m = VisionTransformer(SMALL)
    bad = dict(sd)
    del bad["blocks.1.attn.qkv.weight"]
    bad["blocks.1.attn.extra"] = torch.zeros(1)
    with pytest.raises(ViTWeightsError) as e:
        from opformer_mf.estimator.backbone import load_vit_state_dict

        load_vit_state_dict(m, bad)
    assert "blocks.1.attn.qkv.weight" in str(e.value) and "blocks.1.attn.extra" in str(e.value)
    assert "missing" in str(e.value) and "unexpected" in str(e.value)

    wrong = dict(sd)
    wrong["norm.weight"] = torch.zeros(7)
    torch.save(wrong, tmp_path / "wrong.pth")
    with pytest.raises(ViTWeightsError, match=r"wrong\.pth.*norm\.weight: file \(7,\) vs model \(48,\)"):
        VisionTransformer(SMALL).load_pretrained(tmp_path / "wrong.pth")

    no_reg = _to_dinov2_layout(sd)
    del no_reg["register_tokens"]  # a DINOv2 checkpoint without registers
    with pytest.raises(ViTWeightsError, match="reg_token"):
        load_vit_state_dict(m, no_reg)

    with pytest.raises(FileNotFoundError):
        VisionTransformer(SMALL).load_pretrained(tmp_path / "nope.pth")
    (tmp_path / "junk.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(ViTWeightsError, match="junk"):
        VisionTransformer(SMALL).load_pretrained(tmp_path / "junk.safetensors")


def test_dinov2_conversion_folds_class_position():
    sd = dict(VisionTransformer(SMALL).state_dict())
    conv = convert_vit_state_dict(_to_dinov2_layout(sd), SMALL)
    assert set(conv) == set(sd)
    assert conv["pos_embed"].shape == (1, 25, SMALL.dim)
    torch.testing.assert_close(conv["cls_token"], sd["cls_token"])


@pytest.mark.parametrize("hw", [(420, 420), (14 * 7, 14 * 11), (14 * 3, 14 * 5)])
def test_output_shapes(hw):
    cfg = dataclasses.replace(vit_tiny_reg4(), depth=2)
    m = VisionTransformer(cfg)
    h, w = hw
    out = m.forward_layers(torch.rand(1, 3, h, w))
    assert out.shape == (1, 2, (h // 14) * (w // 14), 192)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    assert not out.requires_grad
    sel = m.forward_layers(torch.rand(1, 3, h, w), layers=[1], norm=False)
    assert sel.shape == (1, 1, (h // 14) * (w // 14), 192)


def test_bf16_weights_run_in_bf16_without_autocast():
    """Weights cast to bf16 (what the estimator does on CUDA) run in bf16 whether or not autocast is on around the
    call, normalise the image in float32 first, and stay close to the float32 weights' tokens."""
    torch.manual_seed(0)
    m = _randomise(VisionTransformer(SMALL))
    x = torch.rand(2, 3, 70, 56)
    ref = m.forward_layers(x)
    m16 = copy.deepcopy(m).to(torch.bfloat16)
    out = m16.forward_layers(x)
    with torch.autocast("cpu", dtype=torch.float16):  # an outer autocast of another dtype must not leak in
        out_amp = m16.forward_layers(x)
    assert out.dtype == out_amp.dtype == torch.bfloat16 and out.shape == ref.shape
    torch.testing.assert_close(out_amp, out)
    cos = F.cosine_similarity(out.float(), ref, dim=-1)
    assert float(cos.min()) > 0.99, float(cos.min())
    # float32 weights keep the float32 path
    torch.testing.assert_close(m.forward_layers(x), ref)


def test_pos_embed_resampling():
    m = _randomise(VisionTransformer(SMALL))
    g = SMALL.pos_grid
    assert torch.equal(m.interpolated_pos_embed(g, g), m.pos_embed)  # native grid: untouched
    grid = m.pos_embed.reshape(1, g, g, -1).permute(0, 3, 1, 2)
    ref = F.interpolate(grid, size=(3, 8), mode="bicubic", antialias=True).permute(0, 2, 3, 1).reshape(1, 24, -1)
    torch.testing.assert_close(m.interpolated_pos_embed(3, 8), ref)


def test_bad_inputs():
    m = VisionTransformer(SMALL)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        m.forward_layers(torch.rand(1, 3, 100, 98))
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        m.forward_layers(torch.rand(3, 98, 98))
    with pytest.raises(ValueError, match="out of range"):
        m.forward_layers(torch.rand(1, 3, 28, 28), layers=[5])
