"""One training step: crops + K templates -> descriptors of every output decoder layer -> the paper's loss.

The crops and their K templates go through the backbone + weight adapter in ONE pass; then the template encoder over
each sample's K x P template tokens (3D RoPE from their patch NOCS, its own background keys masked) and the two-way
decoder with its crop, for the whole batch at once (:func:`batched_descriptors`, verified against the per-sample
``OPFormer.encode`` / ``decode`` on the first batch). The loss (``loss.opformer_loss_batched``: L1 template->image +
L2 image->template, tau = 0.01, gamma = 1, lambda = 1, 1) is the mean over the output decoder layers, with targets
from :mod:`.supervision`. Only foreground template patches take part; every crop patch does (the crop's background
is a negative to learn). No host sync per step: the template-mask check runs on the CPU batch.
"""

from __future__ import annotations

import logging
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from opformer_mf.estimator.model import OPFormer, TemplateEmbedding
from opformer_mf.estimator.training.config import TrainConfig
from opformer_mf.estimator.training.loss import opformer_loss_batched
from opformer_mf.estimator.training.supervision import correspondence_targets

__all__ = ["PAD_HEADS_ON_CUDA", "TrainStep", "batched_descriptors", "check_template_masks", "sample_descriptors"]

log = logging.getLogger(__name__)

# Zero-pad attention heads to a multiple of 8 on CUDA: SDPA's fused kernels (memory-efficient, flash) need it, and the
# small preset's heads are 36 wide (d = 144, 4 heads), which otherwise runs the unfused math path ([B, H, L, S]
# scores in memory, 2048 x 2048 per sample in the encoder). Exact: zero q/k columns add 0 to every dot product
# (the scale stays 1/sqrt(36)) and the zero v columns are sliced off.
PAD_HEADS_ON_CUDA = True


def _attend(attn: nn.Module, x_q: Tensor, x_kv: Tensor, rope_q=None, rope_k=None, key_mask: Tensor | None = None,
            pad_heads: bool | None = None) -> Tensor:  # fmt: skip
    """``MultiHeadAttention.forward`` without its ``key_mask`` emptiness check, which is a host sync per call (8 per
    step for the small preset); the training checks the template masks once per batch on the CPU instead
    (:func:`check_template_masks`). Same ops otherwise: q/k/v projection + RoPE (``_qkv``), SDPA, output projection.
    pad_heads: None = on CUDA when :data:`PAD_HEADS_ON_CUDA` (see there)."""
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


def check_template_masks(fg: Tensor) -> None:
    """Every sample needs a foreground template patch (an all-masked attention row is NaN). fg: [B, ...] bool.

    Call it on the CPU copy of the batch (free); on a GPU tensor it is a host sync."""
    empty = ~fg.reshape(fg.shape[0], -1).bool().any(dim=1)
    if bool(empty.any()):
        raise ValueError(f"batch samples {empty.nonzero().squeeze(1).tolist()} have no foreground template patch "
                         "(all template masks empty)")  # fmt: skip


def batched_descriptors(model: OPFormer, img_tok: Tensor, grid: tuple[int, int], tmpl_tok: Tensor, nocs: Tensor,
                        fg: Tensor) -> tuple[Tensor, Tensor]:  # fmt: skip
    """Template encoder + decoder for B samples with B DIFFERENT template sets at once.

    ``OPFormer.encode`` / ``decode`` take one template set shared by the batch (background keys dropped with
    ``index_select``); here each sample masks its own background keys with a boolean SDPA mask (masked keys get
    weight exactly 0, so the result is the same up to float rounding). The block structure mirrors
    ``EncoderBlock.forward`` / ``DecoderLayer.forward``; :class:`TrainStep` compares both paths on its first batch
    and falls back to the per-sample one if they ever disagree. No host sync: the caller guarantees that every
    sample has a foreground template patch (:func:`check_template_masks`).

    img_tok [B, P, d], tmpl_tok [B, M, d] (adapter outputs), nocs [B, M, 3], fg [B, M] bool
    -> (image [B, L, P, d], templates [B, L, M, d]) L2-normalised float32 of the output layers.
    """
    from opformer_mf.estimator.rope import grid_positions, rope_table

    rope3 = rope_table(nocs.float(), model.freqs3d)  # [B, 1, M, Dh/2]
    x = tmpl_tok
    for blk in model.encoder:
        x = blk.norm1(x + _attend(blk.attn, x, x, rope_q=rope3, rope_k=rope3, key_mask=fg))
        x = blk.norm2(x + blk.ffn(x))
    rope2 = rope_table(grid_positions(grid[0], grid[1], device=img_tok.device), model.freqs2d)
    img, tmpl = img_tok, x.to(img_tok.dtype)
    outs_i, outs_t = [], []
    for li, layer in enumerate(model.decoder, start=1):
        img = layer.norm_self(img + _attend(layer.self_attn, img, img, rope_q=rope2, rope_k=rope2))
        img = layer.norm_img_to_tmpl(img + _attend(layer.cross_img_to_tmpl, img, tmpl, key_mask=fg))
        tmpl = layer.norm_tmpl_to_img(tmpl + _attend(layer.cross_tmpl_to_img, tmpl, img))
        if layer.has_ffn:
            img = layer.norm_ffn_img(img + layer.ffn_img(img))
            tmpl = layer.norm_ffn_tmpl(tmpl + layer.ffn_tmpl(tmpl))
        if li in model.config.output_layers:
            outs_i.append(F.normalize(img.float(), dim=-1))
            outs_t.append(F.normalize(tmpl.float(), dim=-1))
    return torch.stack(outs_i, dim=1), torch.stack(outs_t, dim=1)


def sample_descriptors(model: OPFormer, img_tok: Tensor, grid: tuple[int, int], tmpl_tok: Tensor, nocs: Tensor,
                       fg: Tensor, n_templates: int) -> tuple[Tensor, Tensor]:  # fmt: skip
    """One sample through the model's own API: img_tok [1, P, d], tmpl_tok [1, M, d] -> ([L, P, d], [L, M, d])."""
    enc = model.encode(tmpl_tok, nocs, fg)
    desc = model.decode(img_tok, grid, TemplateEmbedding(enc, nocs, fg, n_templates, grid))
    return desc.image[0], desc.full_templates()[0]


class TrainStep(nn.Module):
    """Batch -> (loss, detached parts). Wraps the model so DistributedDataParallel sees one forward per step.

    loss_layers: "each" = mean of the loss over every output decoder layer (default); "concat" = one loss on the
    layer-concatenated descriptors / sqrt(L), whose dot product is exactly the layer-averaged cosine that matching
    uses (fewer loss evaluations); "last" = the last output layer only.
    batched: encoder + decoder for the whole batch at once (:func:`batched_descriptors`); False = per sample.
    """

    def __init__(self, model: OPFormer, cfg: TrainConfig, batched: bool = True) -> None:
        super().__init__()
        self.model = model
        self.tau, self.gamma, self.lambdas = cfg.tau, cfg.gamma, tuple(cfg.lambdas)
        if cfg.loss_layers not in ("each", "concat", "last"):
            raise ValueError(f"loss_layers must be each, concat or last, got {cfg.loss_layers!r}")
        self.loss_layers = cfg.loss_layers
        self.batched = batched
        self.checked = not batched

    def embed(self, images: Tensor) -> tuple[Tensor, tuple[int, int]]:
        return self.model.embed_images(images)

    @torch.no_grad()
    def check_batched(self, img_tok: Tensor, grid, tmpl_tok: Tensor, nocs: Tensor, fg: Tensor, k: int) -> float:
        """Max |batched - per-sample| descriptor difference on the first two samples, float32 (no autocast)."""
        n = min(2, img_tok.shape[0])
        with torch.autocast(img_tok.device.type, enabled=False):
            bi, bt = batched_descriptors(self.model, img_tok[:n].float(), grid, tmpl_tok[:n].float(), nocs[:n], fg[:n])
            err = 0.0
            for i in range(n):
                si, st = sample_descriptors(self.model, img_tok[i : i + 1].float(), grid, tmpl_tok[i : i + 1].float(),
                                            nocs[i], fg[i], k)  # fmt: skip
                keep = fg[i]
                err = max(err, float((bi[i] - si).abs().max()), float((bt[i][:, keep] - st[:, keep]).abs().max()))
        return err

    def describe(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Forward through the model + the targets: descriptors of the output layers (image [B, L, P, d],
        templates [B, L, M, d], float32), fg [B, M], t2i [B, M], i2t [B, P, M]."""
        m = self.model
        img = batch["image"]  # [B, S, S, 3] uint8
        tm = batch["tmpl_rgb"]  # [B, K, S, S, 3] uint8
        b, k = tm.shape[:2]
        fg = batch["tmpl_fg"].reshape(b, -1).bool()
        if fg.device.type == "cpu":
            check_template_masks(fg)  # free here; the training loop checks its batches before the transfer
        x = torch.cat([img, tm.flatten(0, 1)]).permute(0, 3, 1, 2).float().div_(255.0)
        tokens, grid = self.embed(x)  # [B + B K, P, d]
        p = grid[0] * grid[1]
        img_tok = tokens[:b]
        tmpl_tok = tokens[b:].reshape(b, k * p, -1)
        nocs = batch["tmpl_nocs"].reshape(b, k * p, 3).float()
        with torch.no_grad():
            t2i, i2t = correspondence_targets(batch["img_points"], batch["img_valid"],
                                              batch["tmpl_points"].reshape(b, k * p, 3),
                                              batch["tmpl_valid"].reshape(b, k * p), batch["tol"])  # fmt: skip
        if not self.checked:
            err = self.check_batched(img_tok.detach(), grid, tmpl_tok.detach(), nocs, fg, k)
            self.checked = True
            if not err < 1e-3:
                log.warning("batched encoder/decoder differs from OPFormer.encode/decode by %.3g: using the "
                            "per-sample path (slower)", err)  # fmt: skip
                self.batched = False
        if self.batched:
            img_d, tmpl_d = batched_descriptors(m, img_tok, grid, tmpl_tok, nocs, fg)
        else:  # reference path: the model's own per-sample API (background template tokens are still outputs)
            per = [sample_descriptors(m, img_tok[i : i + 1], grid, tmpl_tok[i : i + 1], nocs[i], fg[i], k)
                   for i in range(b)]  # fmt: skip
            img_d, tmpl_d = torch.stack([d[0] for d in per]), torch.stack([d[1] for d in per])
        return {"image": img_d, "templates": tmpl_d, "fg": fg, "t2i": t2i, "i2t": i2t}

    def loss(self, desc: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """The loss of every (sample, layer) problem in one pass (:func:`opformer_loss_batched`); background template
        patches are padding (neither anchors nor candidates), exactly as if dropped. Loss = mean over samples and
        layers; parts = their means (detached, on the device: no host sync)."""
        di, dt = desc["image"], desc["templates"]  # [B, L, P, d], [B, L, M, d]
        if self.loss_layers == "concat":
            n_l = di.shape[1]
            di = di.permute(0, 2, 1, 3).flatten(2)[:, None] / math.sqrt(n_l)  # [B, 1, P, L d]
            dt = dt.permute(0, 2, 1, 3).flatten(2)[:, None] / math.sqrt(n_l)
        elif self.loss_layers == "last":
            di, dt = di[:, -1:], dt[:, -1:]
        losses, parts = opformer_loss_batched(di, dt, desc["t2i"][:, None], desc["i2t"][:, None], desc["fg"][:, None],
                                              tau=self.tau, gamma=self.gamma, lambdas=self.lambdas)  # fmt: skip
        total = losses.mean()
        out = {key: v.mean() for key, v in parts.items()}
        out["loss"] = total.detach()
        return total, out

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        return self.loss(self.describe(batch))

