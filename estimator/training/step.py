"""One training step: crops + K templates -> descriptors of every output decoder layer -> the paper's loss.

The crops and their K templates go through the backbone + weight adapter in ONE pass; then the template encoder over
each sample's K x P template tokens (3D RoPE from their patch NOCS, its own background keys masked) and the two-way
decoder with its crop, for the whole batch at once (:func:`per_sample_descriptors`, verified against the per-sample
``OPFormer.encode`` / ``decode`` on the first batch). The loss (``loss.opformer_loss_batched``: L1 template->image +
L2 image->template, tau = 0.01, gamma = 1, lambda = 1, 1) is the mean over the output decoder layers, with targets
from :mod:`.supervision`. Only foreground template patches take part; every crop patch does (the crop's background
is a negative to learn). The encoder, the decoder and the loss run on each sample's foreground template patches
only, gathered after the backbone (:func:`pack_template_patches`): background ones are masked keys and padding in
the loss, so this changes the work and not the result. No host sync per step: the template-mask check and the
packing index are made on the CPU batch.
"""

from __future__ import annotations

import logging
import math

import torch
from torch import Tensor, nn

from opformer_mf.estimator.model import (OPFormer, TemplateEmbedding, gather_patches, pack_template_patches,
                                         per_sample_descriptors)
from opformer_mf.estimator.training.config import TrainConfig
from opformer_mf.estimator.training.loss import opformer_loss_batched
from opformer_mf.estimator.training.supervision import correspondence_targets

__all__ = ["TrainStep", "check_template_masks", "sample_descriptors"]

log = logging.getLogger(__name__)

def check_template_masks(fg: Tensor) -> None:
    """Every sample needs a foreground template patch (an all-masked attention row is NaN). fg: [B, ...] bool.

    Call it on the CPU copy of the batch (free); on a GPU tensor it is a host sync."""
    empty = ~fg.reshape(fg.shape[0], -1).bool().any(dim=1)
    if bool(empty.any()):
        raise ValueError(f"batch samples {empty.nonzero().squeeze(1).tolist()} have no foreground template patch "
                         "(all template masks empty)")  # fmt: skip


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
    batched: encoder + decoder for the whole batch at once (:func:`per_sample_descriptors`); False = per sample.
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
    def check_batched(self, img_tok: Tensor, grid, tmpl_tok: Tensor, nocs: Tensor, fg: Tensor, k: int,
                      pack: Tensor) -> float:  # fmt: skip
        """Max |batched - per-sample| descriptor difference on the first two samples, float32 (no autocast): the
        batched path on the packed foreground patches against ``OPFormer.encode`` / ``decode`` on all of them."""
        n = min(2, img_tok.shape[0])
        pack = pack[:n]
        with torch.autocast(img_tok.device.type, enabled=False):
            tmpl, tmpl_nocs = gather_patches(tmpl_tok[:n].float(), pack), gather_patches(nocs[:n], pack)
            bi, bt = per_sample_descriptors(self.model, img_tok[:n].float(), grid, tmpl, tmpl_nocs,
                                            fg[:n].gather(1, pack))  # fmt: skip
            err = 0.0
            for i in range(n):
                si, st = sample_descriptors(self.model, img_tok[i : i + 1].float(), grid, tmpl_tok[i : i + 1].float(),
                                            nocs[i], fg[i], k)  # fmt: skip
                keep = fg[i].gather(0, pack[i])
                ref = st[:, pack[i]]
                err = max(err, float((bi[i] - si).abs().max()), float((bt[i][:, keep] - ref[:, keep]).abs().max()))
        return err

    def describe(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Forward through the model + the targets: descriptors of the output layers (image [B, L, P, d],
        templates [B, L, Mp, d], float32), fg [B, Mp], t2i [B, Mp], i2t [B, P, Mp], on the template patches that
        ``batch["tmpl_pack"]`` [B, Mp] names (:func:`pack_template_patches`; made here if absent, a host sync on a
        GPU batch). The per-sample reference path keeps all M = K P patches."""
        m = self.model
        img = batch["image"]  # [B, S, S, 3] uint8
        tm = batch["tmpl_rgb"]  # [B, K, S, S, 3] uint8
        b, k = tm.shape[:2]
        fg = batch["tmpl_fg"].reshape(b, -1).bool()
        if fg.device.type == "cpu":
            check_template_masks(fg)  # free here; the training loop checks its batches before the transfer
        pack = batch.get("tmpl_pack")
        if pack is None:
            pack = pack_template_patches(fg)
        pack = pack.to(fg.device)
        x = torch.cat([img, tm.flatten(0, 1)]).permute(0, 3, 1, 2).float().div_(255.0)
        tokens, grid = self.embed(x)  # [B + B K, P, d]
        p = grid[0] * grid[1]
        img_tok = tokens[:b]
        tmpl_tok = tokens[b:].reshape(b, k * p, -1)
        nocs = batch["tmpl_nocs"].reshape(b, k * p, 3).float()
        points, valid = batch["tmpl_points"].reshape(b, k * p, 3), batch["tmpl_valid"].reshape(b, k * p)
        if self.batched:
            points, valid = gather_patches(points, pack), valid.gather(1, pack)
        with torch.no_grad():
            t2i, i2t = correspondence_targets(batch["img_points"], batch["img_valid"], points, valid,
                                              batch["tol"])  # fmt: skip
        if not self.checked:
            err = self.check_batched(img_tok.detach(), grid, tmpl_tok.detach(), nocs, fg, k, pack)
            self.checked = True
            if not err < 1e-3:
                log.warning("batched encoder/decoder differs from OPFormer.encode/decode by %.3g: using the "
                            "per-sample path (slower)", err)  # fmt: skip
                self.batched = False
                return self.describe(batch)
        if self.batched:
            fg = fg.gather(1, pack)
            tmpl, tmpl_nocs = gather_patches(tmpl_tok, pack), gather_patches(nocs, pack)
            img_d, tmpl_d = per_sample_descriptors(m, img_tok, grid, tmpl, tmpl_nocs, fg)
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

