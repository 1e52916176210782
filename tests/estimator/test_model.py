import dataclasses
import json

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from opformer_mf.estimator.backbone import VisionTransformer, vit_tiny_reg4
from opformer_mf.estimator.checkpoint import (
    FORMAT_VERSION,
    ModelFileError,
    load_model,
    read_model_meta,
    save_model,
    weights_fingerprint,
)
from opformer_mf.estimator.training.loss import opformer_loss
from opformer_mf.estimator.model import (
    MultiHeadAttention,
    OPFormer,
    OPFormerConfig,
    TemplateEmbedding,
    patchify_template_nocs,
)
from opformer_mf.estimator.rope import grid_positions, rope_table

TINY_BB = dataclasses.replace(vit_tiny_reg4(), depth=2)
SMALL_D = dict(dim=48, heads=2, ffn_hidden=96)  # head dim 24: RoPE-valid, cheap on 2 CPU cores


def _templates(n: int, size: int, radius: float, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(n, 3, size, size, generator=g)
    nocs = torch.rand(n, 3, size, size, generator=g)
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    c = size / 2
    mask = (((yy - c) ** 2 + (xx - c) ** 2) < radius**2)[None].expand(n, size, size).clone()
    mask[0, :14, :14] = True  # a lone foreground corner patch
    return rgb, nocs, mask


@pytest.fixture(scope="module")
def small_model():
    torch.manual_seed(0)
    return OPFormer(OPFormerConfig(backbone=TINY_BB, **SMALL_D)).eval()


def test_config_defaults_validation_and_dict_roundtrip():
    cfg = OPFormerConfig()
    assert (cfg.dim, cfg.heads, cfg.head_dim, cfg.encoder_layers, cfg.decoder_layers) == (576, 8, 72, 4, 4)
    assert cfg.adapter_dilations == (1, 2, 3, 4) and cfg.adapter_kernel == 3 and cfg.image_size == 420
    assert cfg.output_layers == (2, 3, 4) and cfg.backbone.name == "vit_large_reg4"
    again = OPFormerConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    with pytest.raises(ValueError, match="multiple of 12"):
        OPFormerConfig(heads=9)
    with pytest.raises(ValueError, match="output_layers"):
        OPFormerConfig(output_layers=(2, 5))
    with pytest.raises(ValueError, match="unknown field"):
        OPFormerConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="differs"):
        OPFormer(OPFormerConfig(backbone=TINY_BB, **SMALL_D), backbone=VisionTransformer(vit_tiny_reg4()))


def test_real_width_config_every_block_shapes():
    """d = 576, 8 heads of 72, 4 + 4 layers, on 3 templates of 112 px and two 126 x 98 crops (odd 9 x 7 grid)."""
    torch.manual_seed(0)
    m = OPFormer(OPFormerConfig(backbone=TINY_BB)).eval()
    rgb, nocs, mask = _templates(3, 112, 40)
    feats = m.backbone_features(rgb)
    assert feats.shape == (3, 2, 64, 192) and feats.dtype == torch.float32 and not feats.requires_grad
    tok = m.adapt(feats, (8, 8))
    assert tok.shape == (3, 64, 576)
    pn, fg = patchify_template_nocs(nocs, mask, 14)
    enc = m.encode(tok.reshape(1, -1, 576), pn, fg)
    assert enc.shape == (1, 192, 576)
    with torch.no_grad():
        te = m.encode_templates(rgb, nocs, mask)
        torch.testing.assert_close(te.tokens, enc.detach(), atol=1e-5, rtol=1e-5)
        assert te.tokens.shape == (1, 192, 576) and te.grid == (8, 8) and te.n_templates == 3
        assert te.fg.dtype == torch.bool and torch.equal(te.fg, fg)
        img = torch.rand(2, 3, 126, 98)
        out = m(img, te)
    n_fg = int(te.fg.sum())
    assert 0 < n_fg < 192  # the decoder returns the foreground template patches only
    assert out.image.shape == (2, 3, 63, 576) and out.templates.shape == (2, 3, n_fg, 576)
    assert out.image.dtype == torch.float32 and out.templates.dtype == torch.float32
    assert out.image_grid == (9, 7) and out.template_grid == (8, 8) and out.layers == (2, 3, 4)
    torch.testing.assert_close(out.image.norm(dim=-1), torch.ones(2, 3, 63))
    torch.testing.assert_close(out.templates.norm(dim=-1), torch.ones(2, 3, n_fg))
    full = out.full_templates()
    assert full.shape == (2, 3, 192, 576) and torch.all(full[:, :, ~te.fg] == 0)
    torch.testing.assert_close(full[:, :, te.fg], out.templates)
    # The three layers are different descriptors, and the two crops get different ones.
    assert (out.image[:, 0] - out.image[:, 2]).abs().max() > 1e-3
    assert (out.image[0] - out.image[1]).abs().max() > 1e-3
    n_params = sum(p.numel() for n, p in m.named_parameters() if not n.startswith("backbone."))
    assert n_params == sum(p.numel() for p in m.parameters() if p.requires_grad)


def test_42_templates_at_420px(small_model):
    """The paper's inference setting: 42 x 30 x 30 = 37800 template tokens in one encoder sequence."""
    m = small_model
    rgb, nocs, mask = _templates(42, 420, 90)
    with torch.no_grad():
        feats = m.backbone_features(rgb[:2])
        assert feats.shape == (2, 2, 900, 192)
        assert m.adapt(feats, (30, 30)).shape == (2, 900, 48)
        te = m.encode_templates(rgb, nocs, mask, chunk_size=8)
        assert te.tokens.shape == (1, 37800, 48) and te.nocs.shape == (37800, 3) and te.fg.shape == (37800,)
        n_fg = int(te.fg.sum())
        assert 0 < n_fg < 37800 // 2
        out = m(torch.rand(1, 3, 420, 420), te)
    assert out.image.shape == (1, 3, 900, 48) and out.templates.shape == (1, 3, n_fg, 48)
    assert torch.isfinite(out.templates).all()
    torch.testing.assert_close(out.templates.norm(dim=-1), torch.ones(1, 3, n_fg))


def test_layer_concatenations_downstream_are_views_not_copies(small_model):
    """The backbone's all-layer tokens and the decoder's descriptors are stored patch-major, so the adapter's and
    the matching's per-patch concatenation of layers read them in place; the values equal a per-layer stack."""
    from opformer_mf.estimator.matching import _select_layers

    m = small_model
    rgb, nocs, mask = _templates(4, 56, 20)
    x = torch.rand(2, 3, 56, 56)
    with torch.no_grad():
        feats = m.backbone_features(x)
        assert feats.shape == (2, 2, 16, 192)
        assert feats.transpose(1, 2).reshape(2, 16, -1).data_ptr() == feats.data_ptr()
        ref, h = [], m.backbone.prepare_tokens(x)
        for blk in m.backbone.blocks:
            h = blk(h)
            ref.append(m.backbone.norm(h)[:, m.backbone.num_prefix_tokens :])
        torch.testing.assert_close(feats, torch.stack(ref, dim=1))
        out = m(x, m.encode_templates(rgb, nocs, mask))
    for d in (out.image, out.templates):
        assert _select_layers(d, None).data_ptr() == d.data_ptr()
        torch.testing.assert_close(_select_layers(d, None), torch.cat(d.unbind(1), dim=-1))
    # inference writes the descriptors into buffers, training stacks them (autograd): the same numbers
    tok, grid = m.embed_images(x)
    te = m.encode_templates(rgb, nocs, mask)
    with torch.no_grad():
        a = m.decode(tok, grid, te)
    b = m.decode(tok, grid, te)
    assert b.templates.requires_grad and not a.templates.requires_grad
    torch.testing.assert_close(a.image, b.image.detach(), rtol=0, atol=0)
    torch.testing.assert_close(a.templates, b.templates.detach(), rtol=0, atol=0)


def test_masked_keys_get_zero_attention_weight():
    torch.manual_seed(1)
    att = MultiHeadAttention(24, 2)
    xq, xkv = torch.randn(2, 5, 24), torch.randn(1, 9, 24)
    keep = torch.tensor([True, False, True, True, False, False, True, False, True])
    idx = keep.nonzero().squeeze(1)
    w = att.attention_weights(xq, xkv, key_index=idx)
    assert w.shape == (2, 2, 5, 9)
    assert torch.all(w[..., ~keep] == 0) and torch.all(w[..., keep] > 0)
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 2, 5))
    # SDPA with selected keys == SDPA with a boolean mask == explicit weights @ V.
    by_index = att(xq, xkv, key_index=idx)
    by_mask = att(xq, xkv, key_mask=keep[None])
    v = att.v_proj(xkv).unflatten(-1, (2, 12)).transpose(1, 2)
    manual = att.out_proj((w @ v).transpose(1, 2).flatten(2))
    torch.testing.assert_close(by_index, by_mask, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(by_index, manual, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="every key"):
        att(xq, xkv, key_mask=torch.zeros(1, 9, dtype=torch.bool))


def test_background_template_tokens_cannot_leak(small_model):
    m = small_model
    rgb, nocs, mask = _templates(3, 84, 25)
    with torch.no_grad():
        te = m.encode_templates(rgb, nocs, mask)
        bg = ~te.fg
        assert bg.any()
        # Encoder: background inputs never reach foreground outputs.
        tok, _ = m.embed_images(rgb)
        tok = tok.reshape(1, -1, 48)
        noisy = tok.clone()
        noisy[0, bg] += 5 * torch.randn(int(bg.sum()), 48)
        a, b = m.encode(tok, te.nocs, te.fg), m.encode(noisy, te.nocs, te.fg)
        torch.testing.assert_close(a[0, te.fg], b[0, te.fg], atol=1e-5, rtol=1e-5)
        assert (a[0, bg] - b[0, bg]).abs().max() > 1e-3  # background queries themselves do change
        # Decoder: background template tokens never reach image or foreground template descriptors.
        img = torch.rand(1, 3, 84, 84)
        te2 = dataclasses.replace(te, tokens=te.tokens.clone())
        te2.tokens[0, bg] = 5 * torch.randn(int(bg.sum()), 48)
        o1, o2 = m(img, te), m(img, te2)
    torch.testing.assert_close(o1.image, o2.image, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(o1.templates, o2.templates, atol=1e-5, rtol=1e-5)


def test_decoder_on_foreground_templates_equals_the_full_sequence(small_model):
    """The decoder runs on foreground template tokens only; the same layers run on every template token (background
    ones as queries, foreground ones as keys, the set expanded per image) give the same descriptors."""
    m = small_model
    rgb, nocs, mask = _templates(4, 84, 25)
    with torch.no_grad():
        te = m.encode_templates(rgb, nocs, mask)
        assert (~te.fg).any()
        img = torch.rand(3, 3, 84, 70, generator=torch.Generator().manual_seed(2))
        out = m(img, te)
        tok, grid = m.embed_images(img)
        rope = rope_table(grid_positions(*grid), m.freqs2d)
        x, t = tok, te.tokens.expand(3, -1, -1)
        ref_img, ref_t = [], []
        for i, layer in enumerate(m.decoder, start=1):
            x, t = layer(x, t, rope, te.fg_index)
            if i in m.config.output_layers:
                ref_img.append(F.normalize(x, dim=-1))
                ref_t.append(F.normalize(t, dim=-1))
    torch.testing.assert_close(out.image, torch.stack(ref_img, 1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.templates, torch.stack(ref_t, 1)[:, :, te.fg], atol=1e-5, rtol=1e-5)


def test_positions_matter(small_model):
    """3D RoPE: same tokens, other NOCS -> other encoding; 2D RoPE: the decoder sees image token order."""
    import copy

    m = copy.deepcopy(small_model)
    with torch.no_grad():  # at init (std 0.02) attention is nearly uniform and positions barely register
        for mod in m.modules():
            if isinstance(mod, MultiHeadAttention):
                mod.q_proj.weight.mul_(30)
                mod.k_proj.weight.mul_(30)
    rgb, nocs, mask = _templates(2, 56, 20)
    with torch.no_grad():
        te = m.encode_templates(rgb, nocs, mask)
        te_other = m.encode_templates(rgb, nocs.flip(-1), mask)
        assert (te.tokens - te_other.tokens)[0, te.fg].abs().max() > 1e-3
        tok, grid = m.embed_images(torch.rand(1, 3, 56, 56))
        perm = torch.randperm(tok.shape[1])
        d1 = m.decode(tok, grid, te).image[0, :, perm]
        d2 = m.decode(tok[:, perm], grid, te).image[0]
        assert (d1 - d2).abs().max() > 1e-3


def test_chunked_backbone_equals_single_pass(small_model):
    rgb, nocs, mask = _templates(5, 56, 20)
    with torch.no_grad():
        a = small_model.encode_templates(rgb, nocs, mask, chunk_size=2)
        b = small_model.encode_templates(rgb, nocs, mask, chunk_size=5)
    torch.testing.assert_close(a.tokens, b.tokens, atol=1e-5, rtol=1e-5)


def test_patchify_template_nocs_by_hand():
    nocs = torch.zeros(1, 3, 4, 4)
    nocs[0, 0] = torch.arange(16, dtype=torch.float32).reshape(4, 4) / 16
    mask = torch.zeros(1, 4, 4, dtype=torch.bool)
    mask[0, 0, 0] = mask[0, 0, 1] = True  # two fg pixels in patch (0, 0)
    mask[0, 3, 3] = True  # one fg pixel in patch (1, 1)
    pn, fg = patchify_template_nocs(nocs, mask, 2)
    assert fg.tolist() == [True, False, False, True]
    torch.testing.assert_close(pn[0], torch.tensor([0.5 / 16, 0.0, 0.0]))  # mean of 0/16 and 1/16
    torch.testing.assert_close(pn[3], torch.tensor([15 / 16, 0.0, 0.0]))
    assert torch.all(pn[1:3] == 0)


def test_gradients_reach_trainable_parts_only():
    torch.manual_seed(0)
    m = OPFormer(OPFormerConfig(backbone=TINY_BB, **SMALL_D)).train()
    assert not m.backbone.training  # frozen backbone stays in eval
    rgb, nocs, mask = _templates(2, 56, 20)
    te = m.encode_templates(rgb, nocs, mask)
    out = m(torch.rand(1, 3, 56, 56), te)
    img, tmpl = out.image[0, -1], out.full_templates()[0, -1]  # [16, d], [32, d]
    t2i = torch.full((32,), -1)
    t2i[te.fg.nonzero().squeeze(1)[:6]] = torch.arange(6)
    i2t = torch.zeros(16, 32, dtype=torch.bool)
    i2t[torch.arange(6), te.fg.nonzero().squeeze(1)[:6]] = True
    loss, _ = opformer_loss(img, tmpl, t2i, i2t)
    loss.backward()
    for name, p in m.named_parameters():
        if name.startswith("backbone."):
            assert p.grad is None
    for part in (m.adapter.reduce.weight, m.adapter.convs[3].weight, m.encoder[0].attn.q_proj.weight,
                 m.decoder[0].self_attn.q_proj.weight, m.decoder[3].cross_tmpl_to_img.v_proj.weight):
        assert part.grad is not None and torch.isfinite(part.grad).all() and part.grad.abs().sum() > 0


def test_bad_inputs(small_model):
    m = small_model
    rgb, nocs, mask = _templates(2, 56, 20)
    with torch.no_grad():
        with pytest.raises(ValueError, match="no template patch has foreground"):
            m.encode_templates(rgb, nocs, torch.zeros_like(mask))
        with pytest.raises(ValueError, match="multiple of the patch size"):
            m.encode_templates(rgb[..., :50, :50], nocs[..., :50, :50], mask[..., :50, :50])
        with pytest.raises(ValueError, match="template_nocs"):
            m.encode_templates(rgb, nocs[:1], mask)
        with pytest.raises(ValueError, match="template_mask"):
            m.encode_templates(rgb, nocs, mask[:, :28])
        te = m.encode_templates(rgb, nocs, mask)
        with pytest.raises(ValueError, match="multiple of the patch size"):
            m(torch.rand(1, 3, 60, 56), te)


def test_template_embedding_roundtrip(small_model, tmp_path):
    rgb, nocs, mask = _templates(2, 56, 20)
    with torch.no_grad():
        te = small_model.encode_templates(rgb, nocs, mask)
    save_file(te.tensors(), str(tmp_path / "emb.safetensors"))
    back = TemplateEmbedding.from_tensors(load_file(str(tmp_path / "emb.safetensors")))
    assert back.n_templates == 2 and back.grid == (4, 4)
    assert torch.equal(back.tokens, te.tokens) and torch.equal(back.fg, te.fg) and torch.equal(back.nocs, te.nocs)
    bad = te.tensors()
    bad["fg"] = bad["fg"][:-1]
    with pytest.raises(ValueError, match="inconsistent"):
        TemplateEmbedding.from_tensors(bad)


# ------------------------------------------------------------------------------------------------ checkpoint
def _outputs(m: OPFormer):
    rgb, nocs, mask = _templates(2, 56, 20, seed=5)
    with torch.no_grad():
        return m(torch.rand(1, 3, 56, 42, generator=torch.Generator().manual_seed(6)),
                 m.encode_templates(rgb, nocs, mask)).image


def test_checkpoint_roundtrip_with_backbone(small_model, tmp_path):
    path = save_model(tmp_path / "m.safetensors", small_model, {"trained_on": "unit-test", "steps": 7})
    header = read_model_meta(path)
    assert header["format_version"] == FORMAT_VERSION and header["includes_backbone"]  # random backbone: kept
    assert header["meta"]["trained_on"] == "unit-test" and header["meta"]["steps"] == 7 and "date" in header["meta"]
    loaded, header2 = load_model(path)
    assert loaded.config == small_model.config and header2["meta"] == header["meta"]
    assert weights_fingerprint(loaded) == weights_fingerprint(small_model)
    assert torch.equal(_outputs(loaded), _outputs(small_model))
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write left nothing behind


def test_checkpoint_without_backbone_needs_matching_weights(tmp_path):
    torch.manual_seed(2)
    m = OPFormer(OPFormerConfig(backbone=TINY_BB, **SMALL_D)).eval()
    save_file(dict(m.backbone.state_dict()), str(tmp_path / "dino.safetensors"))
    m.backbone.load_pretrained(tmp_path / "dino.safetensors")
    path = save_model(tmp_path / "m.safetensors", m, {"steps": 1})
    assert not read_model_meta(path)["includes_backbone"]
    assert not any(k.startswith("backbone.") for k in load_file(str(path)))
    with pytest.raises(ModelFileError, match="backbone_weights"):
        load_model(path)
    loaded, _ = load_model(path, backbone_weights=tmp_path / "dino.safetensors")
    assert torch.equal(_outputs(loaded), _outputs(m))
    other = {k: v + 0.01 for k, v in m.backbone.state_dict().items()}
    save_file(other, str(tmp_path / "other.safetensors"))
    with pytest.raises(ModelFileError, match="differ"):
        load_model(path, backbone_weights=tmp_path / "other.safetensors")
    load_model(path, backbone_weights=tmp_path / "other.safetensors", check_backbone=False)


def test_checkpoint_validation_errors(small_model, tmp_path):
    path = save_model(tmp_path / "m.safetensors", small_model, {"steps": 0})
    tensors = load_file(str(path))
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata())

    def write(name, t, md):
        save_file(t, str(tmp_path / name), metadata=md)
        return tmp_path / name

    with pytest.raises(ModelFileError, match="version '99'"):
        load_model(write("v.safetensors", tensors, {**meta, "format_version": "99"}))
    with pytest.raises(ModelFileError, match="not an opformer-mf model"):
        load_model(write("f.safetensors", tensors, {"format": "something-else"}))
    missing = {k: v for k, v in tensors.items() if k != "decoder.1.self_attn.q_proj.weight"}
    with pytest.raises(ModelFileError, match=r"missing keys.*decoder\.1\.self_attn\.q_proj\.weight"):
        load_model(write("k.safetensors", missing, meta))
    extra = {**tensors, "decoder.9.foo": torch.zeros(2)}
    with pytest.raises(ModelFileError, match=r"unexpected keys.*decoder\.9\.foo"):
        load_model(write("u.safetensors", extra, meta))
    shaped = {**tensors, "adapter.norm.weight": torch.zeros(7)}
    with pytest.raises(ModelFileError, match=r"adapter\.norm\.weight: file \(7,\) vs model \(48,\)"):
        load_model(write("s.safetensors", shaped, meta))
    cfg = json.loads(meta["config"])
    cfg["dim"] = 50
    with pytest.raises(ModelFileError, match="invalid config"):
        load_model(write("c.safetensors", tensors, {**meta, "config": json.dumps(cfg)}))
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "absent.safetensors")


def test_fingerprint_tracks_weights_and_config(small_model):
    a = weights_fingerprint(small_model)
    assert a == weights_fingerprint(small_model) and len(a) == 64
    m = OPFormer(small_model.config)
    m.load_state_dict(small_model.state_dict())
    assert weights_fingerprint(m) == a
    with torch.no_grad():
        m.decoder[2].norm_self.bias[0] += 1e-3
    assert weights_fingerprint(m) != a


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(small_model):
    ref = _outputs(small_model)
    import copy

    gpu = copy.deepcopy(small_model).cuda()
    rgb, nocs, mask = _templates(2, 56, 20, seed=5)
    with torch.no_grad():
        te = gpu.encode_templates(rgb.cuda(), nocs.cuda(), mask.cuda())
        out = gpu(torch.rand(1, 3, 56, 42, generator=torch.Generator().manual_seed(6)).cuda(), te).image.cpu()
    torch.testing.assert_close(out, ref, atol=2e-3, rtol=2e-3)
    assert F.cosine_similarity(out.flatten(), ref.flatten(), dim=0) > 0.9999


def test_bf16_decoder_weights_run_without_autocast(small_model):
    """Decoder weights cast to bf16 (EstimatorConfig.decoder_dtype): decode runs the layers in bf16 whatever autocast
    says around it, and its float32 unit descriptors stay close to those of the float32 decoder."""
    import copy

    m = small_model
    rgb, nocs, mask = _templates(3, 56, 20, seed=2)
    with torch.no_grad():
        te = m.encode_templates(rgb, nocs, mask)
        tok = m.adapt(m.backbone_features(torch.rand(2, 3, 56, 56, generator=torch.Generator().manual_seed(3))),
                      (4, 4))  # fmt: skip
        ref = m.decode(tok, (4, 4), te)
        m16 = copy.deepcopy(m)
        m16.decoder.to(torch.bfloat16)
        out = m16.decode(tok, (4, 4), te)
        with torch.autocast("cpu", dtype=torch.float16):  # must not leak into the bf16 layers
            out_amp = m16.decode(tok, (4, 4), te)
    for part in ("image", "templates"):
        a, b, c = getattr(ref, part), getattr(out, part), getattr(out_amp, part)
        assert b.dtype == torch.float32 and b.shape == a.shape
        torch.testing.assert_close(c, b)
        cos = (a * b).sum(-1)
        assert float(cos.min()) > 0.99, (part, float(cos.min()))


def test_layer_fns_trace_with_dynamo_and_give_the_eager_outputs(small_model):
    """EstimatorConfig.compile hands torch.compile(vit_layer) / torch.compile(decoder_step) to the backbone and the
    decoder. Traced here with dynamo's aot_eager backend (the same graphs, no kernel compile) over two batch sizes
    and the 24 -> 2 blocks / 4 decoder layers that share one compiled function."""
    from opformer_mf.estimator.backbone import vit_layer
    from opformer_mf.estimator.model import decoder_step

    m = small_model
    rgb, nocs, mask = _templates(4, 56, 20)
    vl = torch.compile(vit_layer, backend="aot_eager")
    ds = torch.compile(decoder_step, backend="aot_eager")
    with torch.no_grad():
        te = m.encode_templates(rgb, nocs, mask)
        for b in (2, 3):
            x = torch.rand(b, 3, 56, 56)
            f0, f1 = m.backbone_features(x), m.backbone_features(x, layer_fn=vl)
            torch.testing.assert_close(f1, f0, rtol=1e-5, atol=1e-5)
            tok, grid = m.adapt(f0, (4, 4)), (4, 4)
            d0, d1 = m.decode(tok, grid, te), m.decode(tok, grid, te, layer_fn=ds)
            torch.testing.assert_close(d1.image, d0.image, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(d1.templates, d0.templates, rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (inductor compiles for ~a minute)")
def test_cuda_compiled_layers_match_eager_under_autocast(small_model):
    """The real inductor path of EstimatorConfig.compile: bf16 autocast, two batch sizes (a recompile with dynamic
    shapes), outputs within bf16 noise of the eager layers."""
    import copy

    from opformer_mf.estimator.backbone import vit_layer
    from opformer_mf.estimator.model import decoder_step

    gpu = copy.deepcopy(small_model).cuda()
    rgb, nocs, mask = _templates(4, 56, 20)
    vl, ds = torch.compile(vit_layer), torch.compile(decoder_step)
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
        te = gpu.encode_templates(rgb.cuda(), nocs.cuda(), mask.cuda())
        for b in (2, 3):
            x = torch.rand(b, 3, 56, 56, device="cuda")
            f0, f1 = gpu.backbone_features(x), gpu.backbone_features(x, layer_fn=vl)
            assert (f1.float() - f0.float()).abs().max() < 0.05
            tok = gpu.adapt(f0, (4, 4))
            d0, d1 = gpu.decode(tok, (4, 4), te), gpu.decode(tok, (4, 4), te, layer_fn=ds)
            for a, c in ((d0.image, d1.image), (d0.templates, d1.templates)):
                assert F.cosine_similarity(a.flatten(), c.flatten(), dim=0) > 0.999
