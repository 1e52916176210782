"""OPFormer: frozen DINOv2 features -> weight adapter -> template encoder (3D NOCS RoPE) -> two-way decoder (2D RoPE).

Shapes use N templates of (H, W) px -> (Hp, Wp) = (H / 14, W / 14) patches, M = N * Hp * Wp template tokens, and a
test image batch of B crops of (H', W') px -> P = H'/14 * W'/14 image tokens; d = 576, 8 heads of 72.

Decisions where the paper is silent (METHOD.md lists the rest):

* Backbone tokens go through the ViT's final LayerNorm before the adapter (``backbone_norm``), as DINOv2's
  ``get_intermediate_layers(norm=True)`` does: raw ViT-L residual streams carry a few huge channels that would
  dominate the concatenation.
* Adapter: concat of all layers per patch (layer-major) -> Linear -> (d, Hp, Wp) -> four 3x3 convs with dilation
  1, 2, 3, 4 and zero "same" padding, no activation -> sum -> LayerNorm.
* Template patch NOCS = mean NOCS of the foreground pixels inside the 14 x 14 patch; a patch with no foreground pixel
  is background: it is never used as a key (encoder self-attention, image -> template cross-attention). In the encoder
  it is still a query (its output is cached with the rest); the decoder drops it, so :class:`Descriptors` hold
  foreground template patches only. Image descriptors and foreground template descriptors do not depend on
  background tokens (tested).
* Masking is done by selecting the foreground keys (``index_select``) rather than by a boolean attention mask: it is
  exact (masked keys get weight exactly 0), keeps SDPA on its fused kernels (flash / memory-efficient, no [L, S]
  mask), and skips projecting background keys. All images of a batch share one template set, so the key set is
  shared; a per-batch boolean ``key_mask`` path exists in :class:`MultiHeadAttention` for other callers.
* Post-norm everywhere (x = LN(x + f(x))); SwiGLU FFN hidden width 1536 (= 8/3 d); the decoder has no FFN by
  default (the paper lists only self-attention and the two cross-attentions; ``decoder_ffn=True`` adds SwiGLU FFNs).
* Decoder order per layer: image self-attention (2D RoPE), image -> templates (queries image), templates -> image
  (queries templates, seeing the updated image tokens). Output = L2-normalised tokens after decoder layers 2, 3, 4,
  returned in float32 (at tau = 0.01 bf16 descriptors would move logits by ~0.4).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .backbone import LayerFn, ViTConfig, VisionTransformer, vit_large_reg4
from .rope import RopeTable, apply_rope, grid_positions, grid_rope_frequencies, nocs_rope_frequencies, rope_table

__all__ = [
    "PAD_HEADS_ON_CUDA",
    "Descriptors",
    "MultiHeadAttention",
    "OPFormer",
    "OPFormerConfig",
    "TemplateEmbedding",
    "count_parameters",
    "decoder_step",
    "masked_attention",
    "gather_patches",
    "pack_template_patches",
    "patchify_template_nocs",
    "per_sample_descriptors",
]

# Zero-pad attention heads to a multiple of 8 on CUDA in :func:`masked_attention`: SDPA's fused kernels
# (memory-efficient, flash) need it, and the small preset's heads are 36 wide (d = 144, 4 heads), which otherwise runs
# the unfused math path ([B, H, L, S] scores in memory, 2048 x 2048 per sample in the encoder). Exact: zero q/k
# columns add 0 to every dot product (the scale stays 1/sqrt(36)) and the zero v columns are sliced off.
PAD_HEADS_ON_CUDA = True


# ------------------------------------------------------------------------------------------------------ config
@dataclass(frozen=True)
class OPFormerConfig:
    dim: int = 576
    heads: int = 8
    encoder_layers: int = 4
    decoder_layers: int = 4
    ffn_hidden: int = 1536  # SwiGLU hidden width (8/3 * dim)
    adapter_dilations: tuple[int, ...] = (1, 2, 3, 4)
    adapter_kernel: int = 3
    backbone: ViTConfig = field(default_factory=vit_large_reg4)
    backbone_norm: bool = True
    image_size: int = 420  # default template / crop size (px); any multiple of the patch size works
    output_layers: tuple[int, ...] = (2, 3, 4)  # 1-based decoder layers whose outputs are the descriptors
    rope3d_base: float = 10000.0
    rope2d_base: float = 100.0
    decoder_ffn: bool = False
    ln_eps: float = 1e-5

    def __post_init__(self) -> None:
        object.__setattr__(self, "adapter_dilations", tuple(int(x) for x in self.adapter_dilations))
        object.__setattr__(self, "output_layers", tuple(int(x) for x in self.output_layers))
        if isinstance(self.backbone, Mapping):
            object.__setattr__(self, "backbone", ViTConfig.from_dict(self.backbone))
        problems = []
        if self.dim <= 0 or self.heads <= 0 or self.dim % self.heads:
            problems.append(f"dim {self.dim} must be a positive multiple of heads {self.heads}")
        elif self.head_dim % 12:
            problems.append(f"head dim {self.head_dim} must be a multiple of 12 (3D RoPE: 6, 2D RoPE: 4)")
        if self.encoder_layers < 0 or self.decoder_layers < 1:
            problems.append("need encoder_layers >= 0 and decoder_layers >= 1")
        if not self.output_layers or any(not 1 <= i <= self.decoder_layers for i in self.output_layers):
            problems.append(f"output_layers {self.output_layers} must lie in 1..{self.decoder_layers}")
        if not self.adapter_dilations or min(self.adapter_dilations) < 1:
            problems.append(f"adapter_dilations {self.adapter_dilations} must be >= 1")
        if self.adapter_kernel < 1 or self.adapter_kernel % 2 == 0:
            problems.append(f"adapter_kernel {self.adapter_kernel} must be odd")
        if self.image_size % self.backbone.patch_size:
            problems.append(f"image_size {self.image_size} is not a multiple of {self.backbone.patch_size}")
        if problems:
            raise ValueError("OPFormerConfig: " + "; ".join(problems))

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["adapter_dilations"] = list(self.adapter_dilations)
        d["output_layers"] = list(self.output_layers)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> OPFormerConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"OPFormerConfig: unknown field(s) {unknown}; known: {sorted(known)}")
        d = dict(d)
        if "backbone" in d and isinstance(d["backbone"], Mapping):
            d["backbone"] = ViTConfig.from_dict(d["backbone"])
        return cls(**d)


# ----------------------------------------------------------------------------------------------- containers
@dataclass
class TemplateEmbedding:
    """Cacheable template side: adapter + encoder output of one object's N templates."""

    tokens: Tensor  # [1, M, d] template encoder output
    nocs: Tensor  # [M, 3] float32 patch NOCS (mean over foreground pixels; 0 for background)
    fg: Tensor  # [M] bool, patch holds at least one foreground pixel
    n_templates: int
    grid: tuple[int, int]  # (Hp, Wp) of each template

    # fg_index, computed once: nonzero() waits for the device, and the decoder runs once per image chunk
    _fg_index: Tensor | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def fg_index(self) -> Tensor:  # [M_fg] long, on fg's device
        if self._fg_index is None or self._fg_index.device != self.fg.device:
            self._fg_index = self.fg.nonzero().squeeze(1)
        return self._fg_index

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> TemplateEmbedding:
        return dataclasses.replace(
            self,
            tokens=self.tokens.to(device=device, dtype=dtype),
            nocs=self.nocs.to(device=device),
            fg=self.fg.to(device=device),
        )

    def tensors(self) -> dict[str, Tensor]:
        """Plain tensors (e.g. for ``safetensors.torch.save_file``); inverse of :meth:`from_tensors`."""
        return {
            "tokens": self.tokens.detach().contiguous(),
            "nocs": self.nocs.contiguous(),
            "fg": self.fg.contiguous(),
            "n_templates": torch.tensor(self.n_templates, dtype=torch.int64),
            "grid": torch.tensor(self.grid, dtype=torch.int64),
        }

    @classmethod
    def from_tensors(cls, t: Mapping[str, Tensor]) -> TemplateEmbedding:
        missing = {"tokens", "nocs", "fg", "n_templates", "grid"} - set(t)
        if missing:
            raise ValueError(f"TemplateEmbedding: missing tensors {sorted(missing)}")
        n, grid = int(t["n_templates"]), tuple(int(x) for x in t["grid"].tolist())
        m = n * grid[0] * grid[1]
        if t["tokens"].dim() != 3 or t["tokens"].shape[1] != m or t["nocs"].shape != (m, 3) or t["fg"].shape != (m,):
            raise ValueError(
                f"TemplateEmbedding: inconsistent shapes tokens {tuple(t['tokens'].shape)}, "
                f"nocs {tuple(t['nocs'].shape)}, fg {tuple(t['fg'].shape)} for {n} templates of {grid} patches"
            )
        return cls(t["tokens"], t["nocs"].float(), t["fg"].bool(), n, (grid[0], grid[1]))


@dataclass
class Descriptors:
    """L2-normalised float32 descriptors of the selected decoder layers."""

    image: Tensor  # [B, n_out, P, d]
    templates: Tensor  # [B or 1, n_out, M_fg, d]: the foreground template patches only, in template_fg's order
    template_fg: Tensor  # [M] bool
    image_grid: tuple[int, int]
    template_grid: tuple[int, int]
    n_templates: int
    layers: tuple[int, ...]  # 1-based decoder layers, e.g. (2, 3, 4)

    def full_templates(self) -> Tensor:  # [B or 1, n_out, M, d], zeros at background patches
        """Template descriptors at every patch position (background patches have none: zeros)."""
        t = self.templates
        full = t.new_zeros(*t.shape[:2], self.template_fg.numel(), t.shape[-1])
        return full.index_copy_(2, self.template_fg.nonzero().squeeze(1).to(t.device), t)


# ---------------------------------------------------------------------------------------------------- blocks
class MultiHeadAttention(nn.Module):
    """Multi-head attention via SDPA, with optional RoPE on queries / keys and key selection.

    key_index: [S'] long, keys kept for every batch element (the others get weight exactly 0).
    key_mask: [B or 1, S] bool, True = attend (per-batch alternative; SDPA boolean mask).
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = dim // heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def _split(self, x: Tensor) -> Tensor:  # [B, L, d] -> [B, H, L, Dh]
        return x.unflatten(-1, (self.heads, self.head_dim)).transpose(1, 2)

    def _qkv(
        self,
        x_q: Tensor,
        x_kv: Tensor,
        rope_q: RopeTable | None,
        rope_k: RopeTable | None,
        key_index: Tensor | None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        # Under autocast every projection would cast its float32 input again: cast once (the same values).
        shared = x_q is x_kv
        x_kv = _amp_cast(x_kv)
        x_q = x_kv if shared else _amp_cast(x_q)
        if key_index is not None:
            x_kv = x_kv.index_select(1, key_index)
            if rope_k is not None:
                rope_k = (rope_k[0].index_select(2, key_index), rope_k[1].index_select(2, key_index))
        q, k, v = self._split(self.q_proj(x_q)), self._split(self.k_proj(x_kv)), self._split(self.v_proj(x_kv))
        if rope_q is not None:
            q = apply_rope(q, rope_q)
        if rope_k is not None:
            k = apply_rope(k, rope_k)
        # One template set shared by a batch of images: project the shared side once, then broadcast it.
        if k.shape[0] != q.shape[0] and k.shape[0] == 1:
            k, v = k.expand(q.shape[0], -1, -1, -1), v.expand(q.shape[0], -1, -1, -1)
        elif q.shape[0] != k.shape[0] and q.shape[0] == 1:
            q = q.expand(k.shape[0], -1, -1, -1)
        return q, k, v

    def forward(
        self,
        x_q: Tensor,  # [B, L, d]
        x_kv: Tensor,  # [B or 1, S, d]
        *,
        rope_q: RopeTable | None = None,
        rope_k: RopeTable | None = None,
        key_index: Tensor | None = None,
        key_mask: Tensor | None = None,
    ) -> Tensor:  # [B, L, d]
        if key_index is not None and key_mask is not None:
            raise ValueError("pass key_index or key_mask, not both")
        q, k, v = self._qkv(x_q, x_kv, rope_q, rope_k, key_index)
        if k.shape[2] == 0:
            raise ValueError("attention with no keys (every key masked out)")
        mask = None
        if key_mask is not None:
            if not bool(key_mask.any(dim=-1).all()):
                raise ValueError("attention key_mask masks every key of some batch element")
            mask = key_mask.bool()[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out_proj(out.transpose(1, 2).flatten(2))

    def attention_weights(
        self,
        x_q: Tensor,
        x_kv: Tensor,
        *,
        rope_q: RopeTable | None = None,
        rope_k: RopeTable | None = None,
        key_index: Tensor | None = None,
    ) -> Tensor:
        """Explicit softmax weights over ALL S keys (excluded keys: 0); for tests and visualisation.  # [B,H,L,S]"""
        q, k, _ = self._qkv(x_q, x_kv, rope_q, rope_k, key_index)
        w = torch.softmax((q.float() @ k.float().transpose(-1, -2)) * self.head_dim**-0.5, dim=-1)
        if key_index is None:
            return w
        full = w.new_zeros(*w.shape[:-1], x_kv.shape[1])
        return full.index_copy(-1, key_index, w)


def _amp_cast(x: Tensor) -> Tensor:
    """x in the autocast dtype when autocast is on for its device and x is float32 (what autocast's matmuls would
    cast it to), else x."""
    dev = x.device.type
    if x.dtype == torch.float32 and torch.is_autocast_enabled(dev):
        return x.to(torch.get_autocast_dtype(dev))
    return x


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        a, b = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(a) * b)


class WeightAdapter(nn.Module):
    """All backbone layers per patch -> Linear -> 4 parallel dilated convs -> sum -> LayerNorm."""

    def __init__(self, cfg: OPFormerConfig) -> None:
        super().__init__()
        b = cfg.backbone
        self.n_layers, self.in_dim = b.depth, b.dim
        self.reduce = nn.Linear(b.depth * b.dim, cfg.dim)
        k = cfg.adapter_kernel
        self.convs = nn.ModuleList(
            nn.Conv2d(cfg.dim, cfg.dim, k, padding=dil * (k // 2), dilation=dil) for dil in cfg.adapter_dilations
        )
        self.norm = nn.LayerNorm(cfg.dim, eps=cfg.ln_eps)

    def forward(self, features: Tensor, grid: tuple[int, int]) -> Tensor:
        """features [B, L, Hp * Wp, D] -> [B, Hp * Wp, d]."""
        b, n_layers, p, d_in = features.shape
        hp, wp = grid
        if (n_layers, d_in) != (self.n_layers, self.in_dim) or p != hp * wp:
            raise ValueError(
                f"adapter expects [B, {self.n_layers}, {hp}*{wp}, {self.in_dim}] features, got {tuple(features.shape)}"
            )
        x = self.reduce(features.transpose(1, 2).reshape(b, p, n_layers * d_in))  # concat per patch, layer-major
        x = x.transpose(1, 2).reshape(b, -1, hp, wp)
        y = self.convs[0](x)
        for conv in self.convs[1:]:
            y = y + conv(x)
        return self.norm(y.flatten(2).transpose(1, 2))


class EncoderBlock(nn.Module):
    """Post-norm: x = LN(x + SelfAttn_RoPE3D(x)); x = LN(x + SwiGLU(x))."""

    def __init__(self, cfg: OPFormerConfig) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(cfg.dim, cfg.heads)
        self.norm1 = nn.LayerNorm(cfg.dim, eps=cfg.ln_eps)
        self.ffn = SwiGLU(cfg.dim, cfg.ffn_hidden)
        self.norm2 = nn.LayerNorm(cfg.dim, eps=cfg.ln_eps)

    def forward(self, x: Tensor, rope: RopeTable, key_index: Tensor | None) -> Tensor:
        x = self.norm1(x + self.attn(x, x, rope_q=rope, rope_k=rope, key_index=key_index))
        return self.norm2(x + self.ffn(x))


class DecoderLayer(nn.Module):
    """Image self-attention (2D RoPE) -> image->templates -> templates->image, each followed by LayerNorm."""

    def __init__(self, cfg: OPFormerConfig) -> None:
        super().__init__()
        d, h = cfg.dim, cfg.heads
        self.self_attn = MultiHeadAttention(d, h)
        self.norm_self = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.cross_img_to_tmpl = MultiHeadAttention(d, h)  # queries: image tokens
        self.norm_img_to_tmpl = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.cross_tmpl_to_img = MultiHeadAttention(d, h)  # queries: template tokens
        self.norm_tmpl_to_img = nn.LayerNorm(d, eps=cfg.ln_eps)
        if cfg.decoder_ffn:
            self.ffn_img, self.norm_ffn_img = SwiGLU(d, cfg.ffn_hidden), nn.LayerNorm(d, eps=cfg.ln_eps)
            self.ffn_tmpl, self.norm_ffn_tmpl = SwiGLU(d, cfg.ffn_hidden), nn.LayerNorm(d, eps=cfg.ln_eps)
        self.has_ffn = cfg.decoder_ffn

    def forward(
        self, img: Tensor, tmpl: Tensor, rope_img: RopeTable, tmpl_keys: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        img = self.norm_self(img + self.self_attn(img, img, rope_q=rope_img, rope_k=rope_img))
        # The template tokens are keys / values of the first cross-attention and queries of the second: under
        # autocast, one cast of them (10 x 16,856 x 576 at 420 px) instead of three.
        tmpl_in = _amp_cast(tmpl)
        img = self.norm_img_to_tmpl(img + self.cross_img_to_tmpl(img, tmpl_in, key_index=tmpl_keys))
        tmpl = self.norm_tmpl_to_img(tmpl + self.cross_tmpl_to_img(tmpl_in, img))
        if self.has_ffn:
            img = self.norm_ffn_img(img + self.ffn_img(img))
            tmpl = self.norm_ffn_tmpl(tmpl + self.ffn_tmpl(tmpl))
        return img, tmpl


def decoder_step(layer: DecoderLayer, img: Tensor, tmpl: Tensor, rope: RopeTable, normalize: bool
                 ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:  # fmt: skip
    """One decoder layer (foreground template tokens, no key selection) and, with ``normalize``, its outputs
    L2-normalised in float32: (img, tmpl, img descriptors or None, template descriptors or None)."""
    img, tmpl = layer(img, tmpl, rope, None)
    if not normalize:
        return img, tmpl, None, None
    return img, tmpl, F.normalize(img.float(), dim=-1), F.normalize(tmpl.float(), dim=-1)


DecoderStepFn = Callable[[DecoderLayer, Tensor, Tensor, RopeTable, bool], tuple]


def _normalize_into(x: Tensor, out: Tensor, eps: float = 1e-12) -> None:
    """out = F.normalize(x.float(), dim=-1), written in place (out may be a strided view)."""
    x = x.float()
    torch.div(x, x.norm(dim=-1, keepdim=True).clamp_min(eps), out=out)


def patchify_template_nocs(nocs: Tensor, mask: Tensor, patch: int) -> tuple[Tensor, Tensor]:
    """Per-patch NOCS and foreground flag.

    nocs: [N, 3, H, W] in [0, 1]; mask: [N, H, W] bool -> (patch NOCS [N * Hp * Wp, 3] float32 = mean over the
    patch's foreground pixels, 0 where none; fg [N * Hp * Wp] bool = the patch has a foreground pixel).
    """
    m = mask.to(torch.float32)[:, None]  # [N, 1, H, W]
    frac = F.avg_pool2d(m, patch)  # [N, 1, Hp, Wp] foreground fraction
    mean = F.avg_pool2d(nocs.float() * m, patch) / frac.clamp_min(1e-12)
    fg = frac[:, 0] > 0
    mean = torch.where(fg[:, None], mean, torch.zeros_like(mean))
    return mean.permute(0, 2, 3, 1).reshape(-1, 3), fg.reshape(-1)


# ----------------------------------------------------------------------------------------------------- model
class OPFormer(nn.Module):
    def __init__(self, config: OPFormerConfig | None = None, backbone: VisionTransformer | None = None) -> None:
        super().__init__()
        cfg = config or OPFormerConfig()
        self.config = cfg
        if backbone is not None and backbone.config != cfg.backbone:
            raise ValueError(f"backbone config {backbone.config} differs from OPFormerConfig.backbone {cfg.backbone}")
        self.backbone = backbone if backbone is not None else VisionTransformer(cfg.backbone, frozen=True)
        self.adapter = WeightAdapter(cfg)
        self.encoder = nn.ModuleList(EncoderBlock(cfg) for _ in range(cfg.encoder_layers))
        self.decoder = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.decoder_layers))
        self.register_buffer("freqs3d", nocs_rope_frequencies(cfg.head_dim, cfg.rope3d_base), persistent=False)
        self.register_buffer("freqs2d", grid_rope_frequencies(cfg.head_dim, cfg.rope2d_base), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        for name, m in self.named_modules():
            if name.startswith("backbone"):
                continue
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    @property
    def patch_size(self) -> int:
        return self.config.backbone.patch_size

    # --------------------------------------------------------------------------------- timing-friendly parts
    def backbone_features(self, images: Tensor, layer_fn: LayerFn | None = None) -> Tensor:
        """[B, 3, H, W] in [0, 1] -> all layers' patch tokens [B, L, Hp * Wp, D] (no grad while frozen)."""
        return self.backbone.forward_layers(images, norm=self.config.backbone_norm, layer_fn=layer_fn)

    def adapt(self, features: Tensor, grid: tuple[int, int]) -> Tensor:
        """Weight adapter: [B, L, Hp * Wp, D] -> [B, Hp * Wp, d]."""
        return self.adapter(features, grid)

    def embed_images(self, images: Tensor, chunk_size: int | None = None) -> tuple[Tensor, tuple[int, int]]:
        """Backbone + adapter, optionally in chunks (all-layer features of ViT-L are 94 MB per 420 px image).

        Returns ([B, Hp * Wp, d], (Hp, Wp)).
        """
        grid = self.backbone.check_image_size(images.shape[-2], images.shape[-1])
        n = images.shape[0]
        step = n if not chunk_size else max(1, int(chunk_size))
        parts = [self.adapt(self.backbone_features(images[i : i + step]), grid) for i in range(0, n, step)]
        return torch.cat(parts, dim=0), grid

    def encode(self, tokens: Tensor, nocs: Tensor, fg: Tensor) -> Tensor:
        """Template encoder over all templates' tokens as one sequence.

        tokens: [1, M, d] adapter output; nocs: [M, 3] patch NOCS; fg: [M] bool (background = never a key).
        Returns [1, M, d].
        """
        if tokens.dim() != 3 or nocs.shape != (tokens.shape[1], 3) or fg.shape != (tokens.shape[1],):
            raise ValueError(
                f"encode: tokens {tuple(tokens.shape)}, nocs {tuple(nocs.shape)}, fg {tuple(fg.shape)} disagree"
            )
        if not bool(fg.any()):
            raise ValueError("encode: no template patch has foreground (all template masks are empty)")
        keys = fg.nonzero().squeeze(1)
        rope = rope_table(nocs, self.freqs3d)
        x = tokens
        for blk in self.encoder:
            x = blk(x, rope, keys)
        return x

    def encode_templates(
        self, template_rgb: Tensor, template_nocs: Tensor, template_mask: Tensor, chunk_size: int = 8
    ) -> TemplateEmbedding:
        """One object's N templates -> cacheable :class:`TemplateEmbedding`.

        template_rgb: [N, 3, H, W] float in [0, 1]; template_nocs: [N, 3, H, W] float in [0, 1];
        template_mask: [N, H, W] bool (nonzero = foreground). chunk_size: templates per backbone pass.
        """
        n = template_rgb.shape[0]
        if template_rgb.dim() != 4 or template_rgb.shape[1] != 3:
            raise ValueError(f"template_rgb must be [N, 3, H, W], got {tuple(template_rgb.shape)}")
        hw = tuple(template_rgb.shape[-2:])
        if tuple(template_nocs.shape) != (n, 3, *hw):
            raise ValueError(f"template_nocs must be [{n}, 3, {hw[0]}, {hw[1]}], got {tuple(template_nocs.shape)}")
        if tuple(template_mask.shape) != (n, *hw):
            raise ValueError(f"template_mask must be [{n}, {hw[0]}, {hw[1]}], got {tuple(template_mask.shape)}")
        tokens, grid = self.embed_images(template_rgb, chunk_size)  # [N, P, d]
        nocs, fg = patchify_template_nocs(template_nocs.to(tokens.device), template_mask.to(tokens.device) != 0,
                                          self.patch_size)
        tokens = tokens.reshape(1, -1, tokens.shape[-1])
        return TemplateEmbedding(self.encode(tokens, nocs, fg), nocs, fg, n, (grid[0], grid[1]))

    def decode(self, image_tokens: Tensor, image_grid: tuple[int, int], templates: TemplateEmbedding,
               layer_fn: DecoderStepFn | None = None) -> Descriptors:  # fmt: skip
        """Two-way decoder. image_tokens: [B, P, d] adapter output of the test crops.

        layer_fn (inference only): runs a layer and normalises its outputs (default :func:`decoder_step`; e.g.
        ``torch.compile(decoder_step)``, one compiled graph for all layers)."""
        b, p, _ = image_tokens.shape
        hp, wp = image_grid
        if p != hp * wp:
            raise ValueError(f"decode: {p} image tokens for a {hp}x{wp} grid")
        if templates.fg_index.numel() == 0:
            raise ValueError("decode: the template embedding has no foreground patch")
        rope = rope_table(grid_positions(hp, wp, device=image_tokens.device), self.freqs2d)
        dev = image_tokens.device.type
        low = self.decoder[0].norm_self.weight.dtype
        if low in (torch.bfloat16, torch.float16):
            # Decoder weights cast to 16 bits (EstimatorConfig.decoder_dtype) run in that dtype without autocast:
            # its float32 residual streams over 10 x 16,856 template tokens are what autocast costs here.
            with torch.autocast(dev, enabled=False):
                return self._decode(image_tokens.to(low), image_grid, templates, rope, layer_fn)
        return self._decode(image_tokens, image_grid, templates, rope, layer_fn)

    def _decode(self, image_tokens: Tensor, image_grid: tuple[int, int], templates: TemplateEmbedding,
                rope: RopeTable, layer_fn: DecoderStepFn | None) -> Descriptors:  # fmt: skip
        hp, wp = image_grid
        img = image_tokens
        # Only foreground template tokens enter the decoder: background ones are never keys, and as queries their
        # outputs reach nothing (no template self-attention here), so dropping them is exact and saves their share of
        # the template-side work. The set starts as [1, M_fg, d], shared by the batch: layer 1 projects it once.
        tmpl = templates.tokens.index_select(1, templates.fg_index.to(templates.tokens.device))
        tmpl = tmpl.to(device=image_tokens.device, dtype=image_tokens.dtype)
        # Outputs are written, L2-normalised in float32, into patch-major [B, X, L, d] buffers, returned as [B, L, X, d]
        # views: matching concatenates the layers of a patch (one matmul over L * d channels), which is then a view,
        # and no stack copies the (1.2 GB at 420 px x 10 crops) template descriptors.
        # (Training keeps autograd's normalise + stack: out= writes are not differentiable.)
        layers = self.config.output_layers
        outs: list[tuple[Tensor, Tensor]] = []
        out_img = out_tmpl = None
        grad = torch.is_grad_enabled()
        for i, layer in enumerate(self.decoder, start=1):
            if layer_fn is not None and not grad:
                img, tmpl, n_img, n_tmpl = layer_fn(layer, img, tmpl, rope, i in layers)
            else:
                img, tmpl = layer(img, tmpl, rope, None)
                n_img = n_tmpl = None
            if i not in layers:
                continue
            if grad:
                outs.append((F.normalize(img.float(), dim=-1), F.normalize(tmpl.float(), dim=-1)))
                continue
            j = layers.index(i)
            if out_img is None:
                out_img = img.new_empty(*img.shape[:2], len(layers), img.shape[-1], dtype=torch.float32)
                out_tmpl = tmpl.new_empty(*tmpl.shape[:2], len(layers), tmpl.shape[-1], dtype=torch.float32)
            if n_img is None:
                _normalize_into(img, out_img[:, :, j])
                _normalize_into(tmpl, out_tmpl[:, :, j])
            else:
                out_img[:, :, j] = n_img
                out_tmpl[:, :, j] = n_tmpl
        if grad:
            out_img = torch.stack([o[0] for o in outs], dim=2)
            out_tmpl = torch.stack([o[1] for o in outs], dim=2)
        return Descriptors(
            image=out_img.transpose(1, 2),
            templates=out_tmpl.transpose(1, 2),
            template_fg=templates.fg,
            image_grid=(hp, wp),
            template_grid=templates.grid,
            n_templates=templates.n_templates,
            layers=self.config.output_layers,
        )

    def forward(self, image: Tensor, templates: TemplateEmbedding) -> Descriptors:
        """image: [B, 3, H, W] float in [0, 1] test crops (multiples of 14) -> :class:`Descriptors`."""
        tokens, grid = self.embed_images(image)
        return self.decode(tokens, grid, templates)

    # ------------------------------------------------------------------------------------------- helpers
    def trainable_state_dict(self) -> dict[str, Tensor]:
        """State dict without the frozen backbone (what training changes)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("backbone.")}


# ---------------------------------------------------------------------------------------- per-sample templates
def masked_attention(attn: MultiHeadAttention, x_q: Tensor, x_kv: Tensor, rope_q=None, rope_k=None,
                     key_mask: Tensor | None = None, pad_heads: bool | None = None) -> Tensor:  # fmt: skip
    """``MultiHeadAttention.forward`` with a per-sample boolean ``key_mask`` [B, S] and without its emptiness check,
    which is a host sync per call; the callers guarantee a key per sample. Same ops otherwise: q/k/v projection +
    RoPE (``_qkv``), SDPA, output projection. pad_heads: None = on CUDA when :data:`PAD_HEADS_ON_CUDA` (see there)."""
    q, k, v = attn._qkv(x_q, x_kv, rope_q, rope_k, None)
    mask = None if key_mask is None else key_mask.bool()[:, None, None, :]
    hd = q.shape[-1]
    if pad_heads is None:
        pad_heads = PAD_HEADS_ON_CUDA and q.is_cuda
    if pad_heads and hd % 8:
        extra = 8 - hd % 8
        q, k, v = (F.pad(t, (0, extra)) for t in (q, k, v))
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=hd**-0.5)[..., :hd]
    else:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return attn.out_proj(out.transpose(1, 2).flatten(2))


def pack_template_patches(fg: Tensor, multiple: int = 64) -> Tensor:
    """Where each sample's foreground template patches are: fg [B, M] bool -> index [B, Mp] long, each row its
    foreground patches first (in order), then background ones as padding; Mp = the batch's largest foreground count
    rounded up to ``multiple`` (few distinct shapes), at most M.

    :func:`per_sample_descriptors` on these Mp patches (their tokens, NOCS and ``fg.gather(1, index)`` as the key
    mask) gives the foreground patches' descriptors of a run on all M: background patches are masked keys, and
    dropping them changes only the work (about half of a template's patches are background). A host sync on a GPU
    tensor: training makes it on the CPU batch."""
    fg = fg.reshape(fg.shape[0], -1).bool()
    m = fg.shape[1]
    n = int(fg.sum(1).max()) if fg.numel() else 0
    mp = min(-(-max(n, 1) // multiple) * multiple, m)
    return torch.argsort((~fg).to(torch.uint8), dim=1, stable=True)[:, :mp]


def gather_patches(x: Tensor, index: Tensor) -> Tensor:
    """x [B, M, C] -> [B, Mp, C]: the patches ``index`` [B, Mp] long names (:func:`pack_template_patches`)."""
    return x.gather(1, index[..., None].expand(-1, -1, x.shape[-1]))


def per_sample_descriptors(model: OPFormer, img_tok: Tensor, grid: tuple[int, int], tmpl_tok: Tensor, nocs: Tensor,
                           fg: Tensor, template_of: Tensor | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
    """Template encoder + decoder for B crops with B DIFFERENT template sets at once (training: each sample its K
    templates; refinement: each crop its own render).

    ``OPFormer.encode`` / ``decode`` take one template set shared by the batch (background keys dropped with
    ``index_select``); here each sample masks its own background keys with a boolean SDPA mask (masked keys get
    weight exactly 0, so the result is the same up to float rounding). The block structure mirrors
    ``EncoderBlock.forward`` / ``DecoderLayer.forward``. No host sync: every sample needs a foreground template
    patch, which the caller guarantees.

    img_tok [B, P, d], tmpl_tok [B, M, d] (adapter outputs), nocs [B, M, 3], fg [B, M] bool
    -> (image [B, L, P, d], templates [B, L, M, d]) L2-normalised float32 of the output layers.
    ``template_of`` [B] long: tmpl_tok, nocs and fg hold T template sets [T, M, ...] and crop b takes set
    ``template_of[b]``; each set goes through the encoder once however many crops share it.
    """
    rope3 = rope_table(nocs.float(), model.freqs3d)  # [T, 1, M, Dh/2]
    x = tmpl_tok
    for blk in model.encoder:
        x = blk.norm1(x + masked_attention(blk.attn, x, x, rope_q=rope3, rope_k=rope3, key_mask=fg))
        x = blk.norm2(x + blk.ffn(x))
    if template_of is not None:
        x, fg = x.index_select(0, template_of), fg.index_select(0, template_of)
    rope2 = rope_table(grid_positions(grid[0], grid[1], device=img_tok.device), model.freqs2d)
    img, tmpl = img_tok, x.to(img_tok.dtype)
    outs_i, outs_t = [], []
    for li, layer in enumerate(model.decoder, start=1):
        img = layer.norm_self(img + masked_attention(layer.self_attn, img, img, rope_q=rope2, rope_k=rope2))
        img = layer.norm_img_to_tmpl(img + masked_attention(layer.cross_img_to_tmpl, img, tmpl, key_mask=fg))
        tmpl = layer.norm_tmpl_to_img(tmpl + masked_attention(layer.cross_tmpl_to_img, tmpl, img))
        if layer.has_ffn:
            img = layer.norm_ffn_img(img + layer.ffn_img(img))
            tmpl = layer.norm_ffn_tmpl(tmpl + layer.ffn_tmpl(tmpl))
        if li in model.config.output_layers:
            outs_i.append(F.normalize(img.float(), dim=-1))
            outs_t.append(F.normalize(tmpl.float(), dim=-1))
    return torch.stack(outs_i, dim=1), torch.stack(outs_t, dim=1)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def model_preset(name: str, image_size: int) -> OPFormerConfig:
    """Architectures by name.

    * ``tiny``: tests / CPU smoke runs: ViT 48-d x 2 blocks, d = 48 (2 heads), 1 encoder block, 2 decoder layers
      (outputs 1, 2); 0.26 M parameters.
    * ``small``: trainable from scratch in minutes on one GPU and < 15 MB as float16: ViT 192-d x 6 blocks (3 heads,
      4 registers), d = 144 (4 heads of 36), SwiGLU 384, 4 encoder blocks, 4 decoder layers (outputs 2, 3, 4),
      adapter 4 dilated 3x3 convs; 5.8 M parameters, 11 MiB as float16.
    * ``large``: the paper: frozen DINOv2 ViT-L/14-reg4 (pass ``--backbone-weights``), d = 576, 8 heads.

    Scratch ViTs use LayerScale 0.1 (CaiT's value for shallow nets) instead of DINOv2's 1e-5, so the blocks do
    something from the first step; their position-embedding grid is the training grid (no resampling).
    """
    g = image_size // 14
    if name == "tiny":
        bb = ViTConfig(name="vit_tiny_test", dim=48, depth=2, heads=2, pos_grid=g, layerscale_init=0.1)
        return OPFormerConfig(dim=48, heads=2, encoder_layers=1, decoder_layers=2, ffn_hidden=96, backbone=bb,
                              image_size=image_size, output_layers=(1, 2))  # fmt: skip
    if name == "small":
        bb = ViTConfig(name="vit_small_scratch", dim=192, depth=6, heads=3, pos_grid=g, layerscale_init=0.1)
        return OPFormerConfig(dim=144, heads=4, encoder_layers=4, decoder_layers=4, ffn_hidden=384, backbone=bb,
                              image_size=image_size)  # fmt: skip
    if name == "large":
        return OPFormerConfig(backbone=vit_large_reg4(), image_size=image_size)
    raise ValueError(f"unknown model preset {name!r}; choose tiny, small or large")
