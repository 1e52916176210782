"""Our own ViT with the exact architecture of DINOv2 ViT-L/14 with 4 registers (timm ``vit_large_patch14_reg4_dinov2``).

Why our own: timm is not a dependency (it drags torchvision and a CUDA torch). Parameter names follow timm's layout
(``cls_token``, ``reg_token``, ``pos_embed``, ``patch_embed.proj``, ``blocks.N.{norm1, attn.qkv, attn.proj, ls1.gamma,
norm2, mlp.fc1, mlp.fc2, ls2.gamma}``, ``norm``), so a timm state dict loads as is and an original DINOv2 one
(facebookresearch/dinov2) loads through :func:`convert_vit_state_dict`, the same mapping timm's ``_convert_dinov2``
does: the class token's position embedding is folded into ``cls_token`` (``cls + pos_embed[:, 0]``), the remaining
``pos_embed[:, 1:]`` covers patches only, ``register_tokens`` -> ``reg_token``, ``mask_token`` is dropped.

Forward (identical to DINOv2 ``prepare_tokens_with_masks`` + blocks):
  x = ImageNet-normalise(images); patches = conv14x14(x) + bicubic-resampled pos_embed (37 x 37 -> Hp x Wp,
  antialiased, float32: DINOv2's ``interpolate_antialias=True, interpolate_offset=0`` for the register models,
  timm's ``resample_abs_pos_embed``); tokens = [cls, 4 registers, patches] (no pos-embed on registers);
  pre-norm blocks x += ls1 * attn(norm1(x)); x += ls2 * mlp(norm2(x)) with exact GELU, LayerNorm eps 1e-6.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "VIT_PRESETS",
    "ViTConfig",
    "ViTWeightsError",
    "VisionTransformer",
    "check_state_dict",
    "convert_vit_state_dict",
    "load_vit_state_dict",
    "read_weights_file",
    "vit_base_reg4",
    "vit_large_reg4",
    "vit_layer",
    "vit_small_reg4",
    "vit_tiny_reg4",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ViTConfig:
    """Architecture of a DINOv2-style ViT. Defaults = ViT-L/14 with 4 registers (the paper's backbone)."""

    name: str = "vit_large_reg4"
    dim: int = 1024
    depth: int = 24
    heads: int = 16
    patch_size: int = 14
    mlp_ratio: float = 4.0
    n_registers: int = 4
    pos_grid: int = 37  # learned pos-embed grid: 518 px / 14
    layerscale_init: float | None = 1e-5  # None: no LayerScale (then no ls*.gamma keys)
    qkv_bias: bool = True
    ln_eps: float = 1e-6
    pos_interp_antialias: bool = True  # DINOv2 register models and timm: True
    pos_interp_offset: float = 0.0  # DINOv2 models without registers use 0.1 (scale_factor kludge)

    def __post_init__(self) -> None:
        if self.dim % self.heads != 0:
            raise ValueError(f"ViTConfig {self.name}: dim {self.dim} is not divisible by heads {self.heads}")
        if min(self.dim, self.depth, self.heads, self.patch_size, self.pos_grid) <= 0 or self.n_registers < 0:
            raise ValueError(f"ViTConfig {self.name}: sizes must be positive, got {self}")

    @property
    def mlp_hidden(self) -> int:
        return int(self.dim * self.mlp_ratio)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ViTConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"ViTConfig: unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**dict(d))


def vit_large_reg4() -> ViTConfig:
    """DINOv2 ViT-L/14 + 4 registers (timm ``vit_large_patch14_reg4_dinov2``): 304M parameters."""
    return ViTConfig()


def vit_base_reg4() -> ViTConfig:
    return ViTConfig(name="vit_base_reg4", dim=768, depth=12, heads=12)


def vit_small_reg4() -> ViTConfig:
    return ViTConfig(name="vit_small_reg4", dim=384, depth=12, heads=6)


def vit_tiny_reg4() -> ViTConfig:
    """ViT-Ti/14 + 4 registers; for tests (with ``dataclasses.replace(depth=...)``) and weights trained here."""
    return ViTConfig(name="vit_tiny_reg4", dim=192, depth=12, heads=3)


VIT_PRESETS = {
    "vit_large_reg4": vit_large_reg4,
    "vit_base_reg4": vit_base_reg4,
    "vit_small_reg4": vit_small_reg4,
    "vit_tiny_reg4": vit_tiny_reg4,
}


class ViTWeightsError(ValueError):
    """A checkpoint does not match the ViT architecture (lists missing / unexpected / mis-shaped keys)."""


# --------------------------------------------------------------------------------------------------------- modules
class PatchEmbed(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, cfg.dim, kernel_size=cfg.patch_size, stride=cfg.patch_size)

    def forward(self, x: Tensor) -> Tensor:  # [B, 3, H, W] -> [B, Hp * Wp, D]
        return self.proj(x).flatten(2).transpose(1, 2)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Attention(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.heads = cfg.heads
        self.qkv = nn.Linear(cfg.dim, 3 * cfg.dim, bias=cfg.qkv_bias)
        self.proj = nn.Linear(cfg.dim, cfg.dim)

    def forward(self, x: Tensor) -> Tensor:  # [B, N, D]
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # [B, H, N, Dh]
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.dim, cfg.mlp_hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(cfg.mlp_hidden, cfg.dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        ls = cfg.layerscale_init
        self.norm1 = nn.LayerNorm(cfg.dim, eps=cfg.ln_eps)
        self.attn = Attention(cfg)
        self.ls1 = LayerScale(cfg.dim, ls) if ls else nn.Identity()
        self.norm2 = nn.LayerNorm(cfg.dim, eps=cfg.ln_eps)
        self.mlp = Mlp(cfg)
        self.ls2 = LayerScale(cfg.dim, ls) if ls else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        x = _residual(x, self.ls1, self.attn(self.norm1(x)))
        return _residual(x, self.ls2, self.mlp(self.norm2(x)))


def vit_layer(blk: Block, norm: nn.Module | None, x: Tensor, prefix: int, dtype: torch.dtype
              ) -> tuple[Tensor, Tensor]:  # fmt: skip
    """One block and what ``forward_layers`` keeps of it: (x [B, N, D], its patch tokens through ``norm`` in
    ``dtype`` [B, N - prefix, D])."""
    x = blk(x)
    return x, (norm(x) if norm is not None else x)[:, prefix:].to(dtype)


LayerFn = Callable[[Block, "nn.Module | None", Tensor, int, torch.dtype], tuple[Tensor, Tensor]]


def _residual(x: Tensor, ls: nn.Module, y: Tensor) -> Tensor:
    """x + ls(y); with LayerScale one addcmul kernel (x + y * gamma) instead of a multiply and an add over the
    residual stream (which is float32 under autocast: 2 x 24 passes over 37 MB for ten 420 px crops)."""
    if isinstance(ls, LayerScale):
        return torch.addcmul(x, y, ls.gamma)
    return x + ls(y)


class VisionTransformer(nn.Module):
    """DINOv2-architecture ViT returning every layer's patch tokens. Frozen (no grad, eval) by default."""

    def __init__(self, config: ViTConfig | None = None, *, frozen: bool = True) -> None:
        super().__init__()
        cfg = config or vit_large_reg4()
        self.config = cfg
        self.patch_embed = PatchEmbed(cfg)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.dim))  # pos-embed of the class token folded in
        self.reg_token = nn.Parameter(torch.zeros(1, cfg.n_registers, cfg.dim)) if cfg.n_registers else None
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.pos_grid * cfg.pos_grid, cfg.dim))  # patches only
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim, eps=cfg.ln_eps)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.weights_source: dict[str, Any] | None = None  # set by load_pretrained
        self._init_weights()
        self.frozen = False
        if frozen:
            self.freeze()

    # ---------------------------------------------------------------------------------------------- state
    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.reg_token is not None:
            nn.init.normal_(self.reg_token, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def freeze(self) -> VisionTransformer:
        self.frozen = True
        self.requires_grad_(False)
        return self.eval()

    def unfreeze(self) -> VisionTransformer:
        self.frozen = False
        self.requires_grad_(True)
        return self

    def train(self, mode: bool = True) -> VisionTransformer:
        # A frozen backbone stays in eval mode even inside a model put into training mode.
        return super().train(mode and not self.frozen)

    def load_pretrained(self, path: str | Path) -> VisionTransformer:
        """Load DINOv2- or timm-layout weights from a local safetensors / torch file (never executes code)."""
        path = Path(path)
        sd = read_weights_file(path)
        try:
            load_vit_state_dict(self, sd)
        except ViTWeightsError as e:
            raise ViTWeightsError(f"{path}: {e}") from None
        self.weights_source = {"path": str(path), "name": path.name}
        return self

    # -------------------------------------------------------------------------------------------- forward
    @property
    def num_prefix_tokens(self) -> int:
        return 1 + self.config.n_registers

    def check_image_size(self, h: int, w: int) -> tuple[int, int]:
        p = self.config.patch_size
        if h % p or w % p or h <= 0 or w <= 0:
            raise ValueError(f"image size {h}x{w} is not a positive multiple of the patch size {p}")
        return h // p, w // p

    def interpolated_pos_embed(self, hp: int, wp: int) -> Tensor:
        """Patch position embeddings resampled to the (hp, wp) grid.  # [1, hp * wp, D] float32"""
        g = self.config.pos_grid
        pos = self.pos_embed.float()
        if (hp, wp) == (g, g):
            return pos
        grid = pos.reshape(1, g, g, -1).permute(0, 3, 1, 2)
        off = self.config.pos_interp_offset
        if off:
            # DINOv2 (no registers): scale factor with an offset; output size floor(g * (n + off) / g) = n.
            kw: dict[str, Any] = {"scale_factor": ((hp + off) / g, (wp + off) / g)}
        else:
            kw = {"size": (hp, wp)}
        grid = F.interpolate(grid, mode="bicubic", antialias=self.config.pos_interp_antialias, **kw)
        if tuple(grid.shape[-2:]) != (hp, wp):
            raise RuntimeError(f"pos-embed resampling gave {tuple(grid.shape[-2:])}, expected {(hp, wp)}")
        return grid.permute(0, 2, 3, 1).reshape(1, hp * wp, -1)

    def prepare_tokens(self, images: Tensor) -> Tensor:
        """[B, 3, H, W] in [0, 1] -> tokens [B, 1 + R + Hp * Wp, D] (cls, registers, patches)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be [B, 3, H, W], got shape {tuple(images.shape)}")
        hp, wp = self.check_image_size(images.shape[-2], images.shape[-1])
        x = (images - self.mean.to(images.dtype)) / self.std.to(images.dtype)
        w = self.patch_embed.proj.weight.dtype
        if w != x.dtype and w in (torch.bfloat16, torch.float16):  # 16-bit weights: normalised first, then cast
            x = x.to(w)
        x = self.patch_embed(x)
        x = x + self.interpolated_pos_embed(hp, wp).to(x.dtype)
        b = x.shape[0]
        prefix = [self.cls_token.expand(b, -1, -1).to(x.dtype)]
        if self.reg_token is not None:
            prefix.append(self.reg_token.expand(b, -1, -1).to(x.dtype))
        return torch.cat(prefix + [x], dim=1)

    def forward_layers(self, images: Tensor, layers: Sequence[int] | None = None, norm: bool = True,
                       layer_fn: LayerFn | None = None) -> Tensor:  # fmt: skip
        """Patch tokens of every (or the given, 0-based) block.

        images: [B, 3, H, W] float in [0, 1] (ImageNet normalisation happens here), H and W multiples of 14.
        norm: apply the final LayerNorm to each layer's tokens (DINOv2 ``get_intermediate_layers(norm=True)``).
        layer_fn: runs a kept layer (default :func:`vit_layer`; e.g. ``torch.compile(vit_layer)``, which fuses a
        block's elementwise work: one compiled graph serves all blocks).
        Returns [B, n_layers, Hp * Wp, D] (cls and register tokens excluded).
        """
        run = layer_fn or vit_layer
        take = list(range(self.config.depth)) if layers is None else [int(i) for i in layers]
        bad = [i for i in take if not 0 <= i < self.config.depth]
        if bad:
            raise ValueError(f"layers {bad} out of range for a ViT of depth {self.config.depth}")
        slots: dict[int, list[int]] = {}
        for j, i in enumerate(take):
            slots.setdefault(i, []).append(j)
        dev = images.device.type
        low = self.pos_embed.dtype if self.pos_embed.dtype in (torch.bfloat16, torch.float16) else None
        # Weights cast to a 16-bit dtype (``to(torch.bfloat16)``, what the estimator does on CUDA) run in it without
        # autocast: the residual stream, LayerNorm outputs and LayerScale products stay 16-bit (LayerNorm still
        # accumulates its statistics in float32), where autocast would keep a float32 stream and recast every
        # projection's input (faster: BENCHMARKS.md, estimator latency).
        amp = torch.autocast(dev, enabled=False) if low is not None else nullcontext()
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen), amp:
            x = self.prepare_tokens(images)
            b, n = x.shape[0], x.shape[1] - self.num_prefix_tokens
            # Patch-major storage [B, P, n_layers, D], returned as a [B, n_layers, P, D] view: the adapter's per-patch
            # concatenation of all layers is then a view, not a copy of ViT-L's 24 layers. Under autocast the final
            # LayerNorm gives float32, which the adapter's Linear would cast to the autocast dtype anyway: store
            # that dtype (the same numbers, half the bytes).
            dtype = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else x.dtype
            out = x.new_empty(b, n, len(take), x.shape[-1], dtype=dtype)
            for i, blk in enumerate(self.blocks[: max(take) + 1]):
                if i not in slots:
                    x = blk(x)
                    continue
                x, y = run(blk, self.norm if norm else None, x, self.num_prefix_tokens, dtype)
                for j in slots[i]:
                    out[:, :, j] = y
            return out.transpose(1, 2)

    def forward(self, images: Tensor) -> Tensor:
        return self.forward_layers(images)


# ------------------------------------------------------------------------------------------------------ loading
_WRAPPER_KEYS = ("state_dict", "model", "teacher", "student", "module")
_STRIP_PREFIXES = ("module.", "_orig_mod.", "backbone.", "teacher.backbone.")
_IGNORED = re.compile(r"^(mask_token|head\.(weight|bias))$")  # DINOv2 masking token, classifier head


def read_weights_file(path: str | Path) -> dict[str, Tensor]:
    """Read a state dict from ``.safetensors`` or a torch file with ``torch.load(weights_only=True)``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except Exception as e:  # safetensors raises its own error types
            raise ViTWeightsError(f"{path}: not a readable safetensors file ({e})") from None
    try:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError:  # legacy (non-zip) torch files cannot be memory-mapped
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ViTWeightsError(f"{path}: cannot read as a weights-only torch file ({e})") from None
    if not isinstance(obj, Mapping):
        raise ViTWeightsError(f"{path}: expected a state dict, got {type(obj).__name__}")
    return dict(obj)


def _unwrap(sd: Mapping[str, Any]) -> dict[str, Tensor]:
    for key in _WRAPPER_KEYS:
        if key in sd and isinstance(sd[key], Mapping) and not isinstance(sd[key], Tensor):
            return _unwrap(sd[key])
    out = {k: v for k, v in sd.items() if isinstance(v, Tensor)}
    for prefix in _STRIP_PREFIXES:
        if out and all(k.startswith(prefix) for k in out):
            out = {k[len(prefix) :]: v for k, v in out.items()}
    return out


def convert_vit_state_dict(state_dict: Mapping[str, Any], config: ViTConfig) -> dict[str, Tensor]:
    """Map a DINOv2 (facebookresearch) or timm state dict to this module's (timm) layout.

    DINOv2: ``register_tokens`` -> ``reg_token``; ``pos_embed`` [1, 1 + g*g, D] -> class-token part folded into
    ``cls_token``, patch part kept; chunked blocks ``blocks.C.N.*`` -> ``blocks.N.*``; SwiGLU names ``mlp.w12/w3``
    -> ``mlp.fc1/fc2`` (as timm); ``mask_token`` and a classifier ``head`` are dropped.
    timm: already this layout (a ``pos_embed`` that still holds a class-token slot is folded the same way).
    """
    sd = _unwrap(state_dict)
    out: dict[str, Tensor] = {}
    for k, v in sd.items():
        if _IGNORED.match(k):
            continue
        k = re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", k)  # DINOv2 BlockChunk (keeps the global index)
        k = re.sub(r"^(blocks\.\d+\.mlp)\.w12\.", r"\1.fc1.", k)
        k = re.sub(r"^(blocks\.\d+\.mlp)\.w3\.", r"\1.fc2.", k)
        if k == "register_tokens":
            k = "reg_token"
        out[k] = v
    pos = out.get("pos_embed")
    n_grid = config.pos_grid * config.pos_grid
    if pos is not None and pos.dim() == 3 and pos.shape[1] == n_grid + 1:
        out["pos_embed"] = pos[:, 1:]
        if "cls_token" in out:
            out["cls_token"] = out["cls_token"] + pos[:, :1].to(out["cls_token"].dtype)
    return out


def _format_keys(keys: Sequence[str], limit: int = 12) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:limit])
    return shown + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def check_state_dict(expected: Mapping[str, Tensor], given: Mapping[str, Tensor], what: str) -> None:
    """Raise :class:`ViTWeightsError` naming every missing, unexpected and mis-shaped key."""
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    shapes = [
        f"{k}: file {tuple(given[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in expected
        if k in given and tuple(given[k].shape) != tuple(expected[k].shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing keys ({len(missing)}): {_format_keys(missing)}")
    if unexpected:
        problems.append(f"unexpected keys ({len(unexpected)}): {_format_keys(unexpected)}")
    if shapes:
        problems.append(f"shape mismatches ({len(shapes)}): " + "; ".join(shapes[:12]))
    if problems:
        raise ViTWeightsError(f"{what} does not match: " + " | ".join(problems))


def load_vit_state_dict(model: VisionTransformer, state_dict: Mapping[str, Any]) -> None:
    """Load a DINOv2- or timm-layout state dict into ``model`` after a strict key / shape check."""
    sd = convert_vit_state_dict(state_dict, model.config)
    expected = model.state_dict()
    check_state_dict(expected, sd, f"ViT checkpoint for {model.config.name}")
    with torch.no_grad():
        for k, t in expected.items():
            t.copy_(sd[k].to(t.dtype))
