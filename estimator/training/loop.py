"""Train OPFormer on synthetic crops: one object, K of its templates and one image per sample (paper, "Training").

Run ``python -m opformer_mf.estimator.training.loop --help`` for every option; the same command runs single-process (CPU or
one GPU) or under ``torchrun --nproc-per-node=N`` (DistributedDataParallel: NCCL on CUDA, gloo on CPU; each rank
streams its own part of the shards; rank 0 logs, validates and checkpoints).

A step: the crops and their K templates go through the backbone + weight adapter in ONE pass (all images and
templates of the batch together); then the template encoder over each sample's K x P template tokens (3D RoPE from
their patch NOCS, its own background keys masked) and the two-way decoder with its crop, for the whole batch at once
(:func:`batched_descriptors`, verified against the per-sample ``OPFormer.encode`` / ``decode`` on the first batch);
per sample, the loss is
``estimator/loss.py`` (``opformer_loss``: L1 template->image + L2 image->template, tau = 0.01, gamma = 1,
lambda = 1, 1; computed for all samples and layers in one pass by ``opformer_loss_batched``) on the descriptors of
every output decoder layer (2, 3, 4; decision: the mean over those layers, so each layer used for matching is trained
to match), with targets from :mod:`.supervision`. Only foreground template
patches take part (background ones are never matched at inference either); every crop patch does (the background of
the crop is a negative to learn).

Host syncs: none per step outside the ``--log-every`` metric lines (the template-mask check runs on the CPU batch
before its non-blocking transfer from pinned memory; losses and metrics stay on the device until logged).

Optimisation: AdamW (no weight decay on biases, norms, LayerScale, tokens, position embeddings), linear warm-up then
cosine annealing to ``min_lr``, gradient clipping, bf16 autocast on CUDA (float32 master weights; descriptors and loss
in float32).

Run folder (``--out``): ``checkpoints/last.pt`` (model + optimizer + scheduler + step + every rank's RNG; written
atomically every ``--ckpt-every`` steps and at the end; ``--resume`` (default) continues from it), ``model.safetensors``
(``checkpoint.save_model``: weights + config + training metadata, float16 by default), ``metrics.jsonl`` (one JSON
line per log / validation), ``plot.png`` (loss and validation curves, drawn with cv2), ``config.json``.

Validation (every ``--val-every`` steps, rank 0) on held-out scenes of UNSEEN procedural objects (seeds from
1,000,000 on; training objects use 0..): ``val/match_acc`` = fraction of visible crop patches whose best match over
ALL templates of the object (layer-averaged cosine, foreground template patches) lies within the supervision
tolerance of the true surface point; and, with ``--val-pose``, the full ``PoseEstimator`` (matching, PnP) on each
crop with its ground-truth visible box, scored with the BOP toolkit's MSSD / MSPD (``opformer_mf.bop.errors``):
``val/ar_mssd`` (recall at 0.05..0.5 x diameter), ``val/ar_mspd`` (recall at 5..50 px x 640 / width, in the scene
camera), ``val/ar`` = their mean (BOP19's AR without VSD: no depth test images here).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import random
import sys
import tempfile
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

from opformer_mf.estimator.backbone import ViTConfig, vit_large_reg4
from opformer_mf.estimator.training.loss import opformer_loss_batched
from opformer_mf.estimator.model import OPFormer, OPFormerConfig, TemplateEmbedding, count_parameters, model_preset
from opformer_mf.estimator.training.supervision import DEFAULT_TOL_FACTOR, correspondence_targets

__all__ = ["TrainConfig", "TrainStep", "batched_descriptors", "build_parser", "check_template_masks", "draw_plot",
           "main", "model_preset", "train"]

log = logging.getLogger(__name__)

STATE_FORMAT = "opformer-mf.train-state"
STATE_VERSION = 1
VAL_OBJECT_SEED = 1_000_000


# ==================================================================================================================
# config
# ==================================================================================================================
@dataclass
class TrainConfig:
    data: str = ""  # training-data folder (train_data CLI)
    out: str = "runs/opformer"  # run folder
    steps: int = 2000
    batch: int = 8  # samples per step PER PROCESS
    lr: float = 3e-4
    min_lr: float = 1e-6
    warmup: int = 200
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 1.0  # max global gradient norm (0 = off)
    model_preset: str = "small"
    backbone_weights: str | None = None  # local DINOv2 / timm checkpoint (large preset)
    init_weights: str | None = None  # model.safetensors to start from (fresh optimizer); ignored when resuming
    train_backbone: bool | None = None  # None: train it iff it is not loaded from --backbone-weights
    templates_per_step: int = 8  # K
    near_templates: int | None = None  # among K: views nearest the crop's viewpoint (default ceil(K / 2))
    tau: float = 0.01
    gamma: float = 1.0
    lambdas: tuple[float, float] = (1.0, 1.0)
    tol_factor: float = DEFAULT_TOL_FACTOR
    loss_layers: str = "each"  # each | concat | last (see TrainStep)
    batched: bool = True  # encoder + decoder of the whole batch in one pass (see batched_descriptors)
    augment: float = 1.0  # augmentation strength (0 = off)
    amp: str = "auto"  # auto (bf16 on CUDA) | bf16 | off
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    workers: int = 4  # DataLoader workers per process
    online: bool = False  # render samples in the workers instead of reading shards
    val_every: int = 500  # 0 = never
    val_objects: int = 4
    val_images: int = 24
    val_level: int = 1  # icosphere level of the validation templates (1 = 42, the paper's inference default)
    val_pose: bool = True
    val_data: str | None = None  # pre-made validation folder (default: <out>/val, made on the first run)
    ckpt_every: int = 500
    log_every: int = 10
    seed: int = 0
    resume: bool = True
    max_minutes: float | None = None  # stop (checkpoint + export) after this much training wall time, over resumes
    time_schedule: bool = False  # with max_minutes: the cosine also follows the elapsed fraction of that time
    export_dtype: str = "float16"  # model.safetensors floats: float16 | bfloat16 | float32
    compile: bool = False  # torch.compile the backbone + adapter pass
    progress: bool = True
    write_rank_hashes: bool = False  # every rank writes rank_hash_<r>.txt (weights fingerprint) at the end

    def __post_init__(self) -> None:
        self.betas = tuple(self.betas)
        self.lambdas = tuple(self.lambdas)
        if self.amp not in ("auto", "bf16", "off"):
            raise ValueError(f"amp must be auto, bf16 or off, got {self.amp!r}")
        if self.export_dtype not in ("float16", "bfloat16", "float32"):
            raise ValueError(f"export_dtype must be float16, bfloat16 or float32, got {self.export_dtype!r}")
        if self.steps < 1 or self.batch < 1 or self.templates_per_step < 1:
            raise ValueError("steps, batch and templates_per_step must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ==================================================================================================================
# the step
# ==================================================================================================================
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


# ==================================================================================================================
# distributed helpers
# ==================================================================================================================
@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    enabled: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_arg: str) -> tuple[DistInfo, torch.device]:
    env = os.environ
    info = DistInfo()
    if "RANK" in env and "WORLD_SIZE" in env:
        info = DistInfo(int(env["RANK"]), int(env["WORLD_SIZE"]), int(env.get("LOCAL_RANK", 0)), True)
    want = device_arg
    if want == "auto":
        want = "cuda" if torch.cuda.is_available() else "cpu"
    if want.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError(f"--device {device_arg}: CUDA is not available")
        device = torch.device("cuda", info.local_rank if info.enabled else (torch.device(want).index or 0))
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if info.enabled:
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend, rank=info.rank, world_size=info.world)
        if device.type == "cpu":
            local = int(env.get("LOCAL_WORLD_SIZE", info.world))
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(local, 1)))
    return info, device


def _all_gather_objects(info: DistInfo, obj: Any) -> list[Any]:
    if not info.enabled or info.world == 1:
        return [obj]
    out: list[Any] = [None] * info.world
    dist.all_gather_object(out, obj)
    return out


# ==================================================================================================================
# schedule, optimizer, state
# ==================================================================================================================
def lr_factor(step: int, warmup: int, total: int, min_ratio: float, time_fraction: float = 0.0) -> float:
    """Multiplier of the base lr at ``step`` (0-based count of finished steps): linear warm-up, then cosine.

    time_fraction: elapsed fraction of a time budget; the cosine follows whichever of step and time is further, so a
    run stopped by ``--max-minutes`` still ends at ``min_lr``.
    """
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    t = min(1.0, max((step - warmup) / span, time_fraction))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * t))


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if p.ndim <= 1 or name.endswith(("cls_token", "reg_token", "pos_embed")):
            no_decay.append(p)
        else:
            decay.append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas)


def _rng_state() -> dict[str, Any]:
    st = {"torch": torch.get_rng_state(), "numpy": json.dumps(_np_state()), "python": json.dumps(random.getstate())}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _np_state() -> Any:
    s = np.random.get_state()
    return [s[0], s[1].tolist(), int(s[2]), int(s[3]), float(s[4])]


def _set_rng_state(st: dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    s = json.loads(st["numpy"])
    np.random.set_state((s[0], np.asarray(s[1], dtype=np.uint32), s[2], s[3], s[4]))
    py = json.loads(st["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in st and torch.cuda.is_available() and len(st["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(st["cuda"])


def _atomic_torch_save(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _model_state(model: OPFormer) -> tuple[dict[str, Tensor], bool]:
    """(state dict, includes backbone): a frozen pretrained backbone is left out (it comes from its own file)."""
    if model.backbone.frozen and model.backbone.weights_source is not None:
        return model.trainable_state_dict(), False
    return model.state_dict(), True


# ==================================================================================================================
# plot (no matplotlib: numpy + cv2)
# ==================================================================================================================
_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not np.isfinite([lo, hi]).all() or hi <= lo:
        return [lo]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw), default=raw)
    t = math.ceil(lo / step) * step
    out = []
    while t <= hi + 1e-9 * step:
        out.append(t)
        t += step
    return out


def _panel(img: np.ndarray, x0: int, y0: int, w: int, h: int, series: dict[str, tuple[np.ndarray, np.ndarray]],
           title: str, log_y: bool, y_range: tuple[float, float] | None, xlim: tuple[float, float]) -> None:  # fmt: skip
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    L, R, T, B = 70, 150, 28, 40  # margins
    px0, py0, px1, py1 = x0 + L, y0 + T, x0 + w - R, y0 + h - B
    cv2.rectangle(img, (px0, py0), (px1, py1), (0, 0, 0), 1)
    cv2.putText(img, title, (px0, y0 + 20), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    ys = [np.asarray(v[1], np.float64) for v in series.values() if len(v[1])]
    ys = [y[np.isfinite(y) & ((y > 0) if log_y else True)] for y in ys]
    ys = [y for y in ys if len(y)]
    if not ys:
        cv2.putText(img, "no data yet", (px0 + 10, py0 + 30), font, 0.5, (120, 120, 120), 1, cv2.LINE_AA)
        return
    allv = np.concatenate(ys)
    lo, hi = (y_range if y_range is not None else (float(allv.min()), float(allv.max())))
    f = (lambda v: np.log10(np.maximum(v, 1e-12))) if log_y else (lambda v: np.asarray(v, np.float64))
    flo, fhi = float(f(lo)), float(f(hi))
    if fhi - flo < 1e-9:
        flo, fhi = flo - 0.5, fhi + 0.5
    pad = 0.05 * (fhi - flo)
    flo, fhi = flo - pad, fhi + pad
    xlo, xhi = xlim
    if xhi <= xlo:
        xhi = xlo + 1

    def to_px(x, y):
        u = px0 + (np.asarray(x, np.float64) - xlo) / (xhi - xlo) * (px1 - px0)
        v = py1 - (f(y) - flo) / (fhi - flo) * (py1 - py0)
        return u, v

    # y ticks (decades on a log axis)
    if log_y:  # decades, plus 2x and 5x when the axis spans less than two of them
        mult = (1.0,) if fhi - flo > 2 else (1.0, 2.0, 5.0)
        ticks = [m * 10.0**e for e in range(math.floor(flo), math.ceil(fhi) + 1) for m in mult]
    else:
        ticks = _nice_ticks(flo, fhi)
    for t in ticks:
        ft = f(t)
        if flo <= ft <= fhi:
            v = int(round(py1 - (ft - flo) / (fhi - flo) * (py1 - py0)))
            cv2.line(img, (px0, v), (px1, v), (225, 225, 225), 1)
            cv2.putText(img, f"{t:g}", (x0 + 5, v + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    for t in _nice_ticks(xlo, xhi):
        u = int(round(px0 + (t - xlo) / (xhi - xlo) * (px1 - px0)))
        cv2.line(img, (u, py1), (u, py1 + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{t:g}", (u - 12, py1 + 18), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, "step", ((px0 + px1) // 2 - 15, y0 + h - 6), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for k, (name, (x, y)) in enumerate(series.items()):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        ok = np.isfinite(y) & ((y > 0) if log_y else True)
        col = _COLOURS[k % len(_COLOURS)][::-1]  # RGB -> BGR
        if ok.sum():
            u, v = to_px(x[ok], y[ok])
            pts = np.stack([u, np.clip(v, py0, py1)], 1).round().astype(np.int32)
            if len(pts) > 1:
                cv2.polylines(img, [pts], False, col, 2 if k == 0 or len(pts) < 50 else 1, cv2.LINE_AA)
            if len(pts) <= 60:
                for q in pts:
                    cv2.circle(img, (int(q[0]), int(q[1])), 3, col, -1, cv2.LINE_AA)
        ly = py0 + 14 + 20 * k
        cv2.line(img, (px1 + 10, ly - 4), (px1 + 30, ly - 4), col, 2)
        cv2.putText(img, name, (px1 + 35, ly), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)


def draw_plot(path: str | os.PathLike, history: Sequence[dict[str, Any]], title: str = "") -> np.ndarray:
    """Loss (log axis: raw, EMA) and validation metrics (0..1) against step -> PNG; returns the RGB image."""
    import cv2

    train = [r for r in history if "loss" in r]
    val = [r for r in history if any(k.startswith("val/") for k in r)]
    W, H = 960, 640
    img = np.full((H, W, 3), 255, np.uint8)
    steps = [r["step"] for r in history] or [0, 1]
    xlim = (0.0, float(max(steps)))
    s = {}
    if train:
        x = np.array([r["step"] for r in train], np.float64)
        y = np.array([r["loss"] for r in train], np.float64)
        ema, acc = np.empty_like(y), None
        alpha = 2.0 / (max(1, len(y) // 10) + 1)  # span ~ a tenth of the points
        for i, v in enumerate(y):
            acc = v if acc is None or not np.isfinite(acc) else (1 - alpha) * acc + alpha * v
            ema[i] = acc
        s = {"loss": (x, y), "loss (EMA)": (x, ema)}
        for key in ("loss_t2i", "loss_i2t"):
            if all(key in r for r in train):
                s[key] = (x, np.array([r[key] for r in train]))
    _panel(img, 0, 0, W, H // 2, s, f"training loss {title}".strip(), True, None, xlim)
    vs = {}
    for key in ("val/match_acc", "val/ar", "val/ar_mssd", "val/ar_mspd", "acc_i2t"):
        src = val if key.startswith("val/") else train
        pts = [(r["step"], r[key]) for r in src if key in r]
        if pts:
            vs[key] = (np.array([p[0] for p in pts]), np.array([p[1] for p in pts]))
    _panel(img, 0, H // 2, W, H // 2, vs, "accuracy (train acc_i2t, validation on unseen objects)", False, (0.0, 1.0),
           xlim)  # fmt: skip
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent)
    os.close(fd)
    if not cv2.imwrite(tmp, img):
        Path(tmp).unlink(missing_ok=True)
        raise OSError(f"{path}: could not write the plot")
    os.replace(tmp, path)
    return img[..., ::-1]


# ==================================================================================================================
# validation
# ==================================================================================================================
class Validator:
    """Held-out scenes of unseen objects; see the module doc for the metrics."""

    def __init__(self, cfg: TrainConfig, size: int, run_dir: Path, device: torch.device, amp: bool) -> None:
        from opformer_mf.templates.cad import templates_from_mesh

        from opformer_mf.estimator.training.data import DataConfig, TemplateStore, generate, load_object_mesh, read_index, read_shard

        self.cfg, self.size, self.device, self.amp = cfg, size, device, amp
        root = Path(cfg.val_data) if cfg.val_data else run_dir / "val"
        if not (root / "index.json").is_file():
            if cfg.val_data:
                raise FileNotFoundError(f"--val-data {root}: no index.json")
            dcfg = DataConfig(size=size, template_level=cfg.val_level, crops_per_image=1, seed=cfg.seed + 777,
                              shard_images=max(1, cfg.val_images))  # fmt: skip
            generate(root, cfg.val_objects, cfg.val_images, dcfg, workers=1, progress=False,
                     object_seed=VAL_OBJECT_SEED)  # fmt: skip
        index = read_index(root)
        if index["config"].size != size:
            raise ValueError(f"{root}: validation data are {index['config'].size} px, the model trains at {size} px")
        self.root = root
        self.scene_width = int(index["config"].scene_width)
        arrays = [read_shard(root / s["file"]) for s in index["shards"] if s["samples"] > 0]
        self.samples = {k: np.concatenate([a[k] for a in arrays]) for k in arrays[0]} if arrays else {}
        self.store = TemplateStore(root)
        self.objects = {o.index: o for o in index["objects"] if not o.failed}
        self.templates = {}  # obj -> TemplateSet (RGB, depth, NOCS: what the PoseEstimator needs)
        self.models = {}  # obj -> opformer_mf.bop PreparedModel
        from opformer_mf.templates.renderer import Renderer

        with Renderer(size, size) as renderer:
            for i, e in self.objects.items():
                mesh = load_object_mesh(e)
                self.templates[i] = templates_from_mesh(mesh, obj_id=i + 1, level=index["config"].template_level,
                                                        size=size, renderer=renderer, progress=False)  # fmt: skip
                self._add_model(i, mesh)

    def _add_model(self, i: int, mesh) -> None:
        from opformer_mf.bop.errors import prepare_model
        from opformer_mf.bop.writers import compute_model_info

        # Every vertex (exact maxima; prepare_model bounds them with the convex hull, so this stays fast).
        self.models[i] = prepare_model(i + 1, mesh.vertices.astype(np.float64), compute_model_info(i + 1, mesh.vertices))

    def __len__(self) -> int:
        return len(self.samples.get("rgb", ()))

    def _amp(self):
        on = self.amp and self.device.type == "cuda"
        return torch.autocast("cuda", dtype=torch.bfloat16) if on else nullcontext()

    @torch.no_grad()
    def match_accuracy(self, model: OPFormer) -> dict[str, float]:
        from opformer_mf.estimator.matching import similarity
        from opformer_mf.estimator.training.supervision import patch_footprint_mm, patch_points

        dev = self.device
        correct = total = 0
        top_ok = top_n = 0
        for obj, ts in self.templates.items():
            sel = np.nonzero(self.samples["obj"] == obj)[0]
            if not len(sel):
                continue
            rgb = torch.from_numpy(ts.rgb).to(dev).permute(0, 3, 1, 2).float() / 255.0
            nocs = torch.from_numpy(ts.nocs).to(dev)
            mask = torch.from_numpy(ts.mask).to(dev)
            with self._amp():
                emb = model.encode_templates(rgb, nocs.permute(0, 3, 1, 2), mask)
            tp, tv, _ = patch_points(nocs, mask, ts.frame.center, ts.frame.radius)
            tp, tv = tp.reshape(-1, 3), tv.reshape(-1)
            fg = emb.fg.to(dev)
            fp_t = patch_footprint_mm(ts.K[0], ts.poses[0], ts.frame.center)
            n_views = len(ts)
            p_t = tp.shape[0] // n_views
            view_dirs = -np.einsum("nji,nj->ni", ts.poses[:, :3, :3], ts.poses[:, :3, 3]) - ts.frame.center
            for i in sel:
                img = torch.from_numpy(self.samples["rgb"][i]).to(dev).permute(2, 0, 1)[None].float() / 255.0
                with self._amp():
                    desc = model(img, emb)
                sim = similarity(desc.image, desc.templates)[0]  # [P, M_fg]: foreground template patches only
                best = fg.nonzero().squeeze(1)[sim.argmax(1)]  # [P] index into the M template patches
                ip, iv, _ = patch_points(torch.from_numpy(self.samples["nocs"][i].astype(np.float32)).to(dev),
                                         torch.from_numpy(self.samples["mask"][i]).to(dev), ts.frame.center,
                                         ts.frame.radius)  # fmt: skip
                ip, iv = ip[0], iv[0]
                tol = self.cfg.tol_factor * max(fp_t, patch_footprint_mm(self.samples["K"][i], self.samples["pose"][i],
                                                                         ts.frame.center))  # fmt: skip
                d = (ip - tp[best]).norm(dim=1)
                ok = iv & tv[best] & (d < tol)
                correct += int(ok.sum())
                total += int(iv.sum())
                # Template retrieval: is the top-voted view within 30 deg of the crop's viewpoint?
                if iv.any():
                    votes = torch.bincount(best[iv] // p_t, minlength=n_views)
                    top = int(votes.argmax())
                    T = self.samples["pose"][i]
                    v_true = -T[:3, :3].T @ T[:3, 3] - ts.frame.center
                    c = view_dirs[top] @ v_true / (np.linalg.norm(view_dirs[top]) * np.linalg.norm(v_true))
                    top_ok += int(c > math.cos(math.radians(30)))
                    top_n += 1
        return {"val/match_acc": correct / max(total, 1), "val/view_acc_30deg": top_ok / max(top_n, 1),
                "val/patches": float(total)}  # fmt: skip

    @torch.no_grad()
    def estimate_poses(self, model: OPFormer) -> dict[int, np.ndarray | None]:
        """PoseEstimator on every validation crop (its ground-truth visible box as the detection): sample index ->
        T_crop_from_obj [4, 4], or None when it failed."""
        from opformer_mf.estimator.pipeline import Detection, EstimatorConfig, PoseEstimator
        from opformer_mf.estimator.training.data import _mask_box

        # float32 backbone: the estimator would otherwise cast the model being trained to bf16 in place
        cfg = EstimatorConfig(crop_size=self.size, autocast=self.amp, backbone_dtype="float32")
        est = PoseEstimator(model, config=cfg, device=self.device)
        for ts in self.templates.values():
            est.add_templates(ts)
        out: dict[int, np.ndarray | None] = {}
        for i in range(len(self)):
            obj = int(self.samples["obj"][i])
            mask = self.samples["mask"][i]
            if obj not in self.templates or not mask.any():
                continue
            r = est.estimate(self.samples["rgb"][i], self.samples["K"][i], [Detection(obj + 1, _mask_box(mask))])[0]
            out[i] = r.T if r.success else None
        return out

    def score_poses(self, poses: dict[int, np.ndarray | None]) -> dict[str, float]:
        """BOP MSSD / MSPD recall of estimated crop-camera poses (None = failure, counted as a miss)."""
        from opformer_mf.bop.errors import mspd_batch, mssd_batch

        mssd_th = np.arange(0.05, 0.51, 0.05)
        mspd_th = np.arange(5, 51, 5).astype(np.float64)
        hits_mssd, hits_mspd, n_ok = np.zeros(len(mssd_th)), np.zeros(len(mspd_th)), 0
        for i, Te in poses.items():
            if Te is None:
                continue
            n_ok += 1
            obj = int(self.samples["obj"][i])
            Rc = self.samples["R_crop_from_cam"][i]
            Tg = self.samples["pose"][i]
            # Crop camera -> scene camera (same optical centre, rotated): T_scene = [Rc^T | 0] T_crop.
            Rg, tg = Rc.T @ Tg[:3, :3], Rc.T @ Tg[:3, 3]
            Re, te = Rc.T @ Te[:3, :3], Rc.T @ Te[:3, 3]
            pm = self.models[obj]
            e_mssd = mssd_batch(Re[None], te[None], Rg[None], tg[None], pm)[0]
            e_mspd = mspd_batch(Re[None], te[None], Rg[None], tg[None], self.samples["K_scene"][i], pm)[0]
            hits_mssd += e_mssd < mssd_th * pm.diameter
            hits_mspd += e_mspd * 640.0 / self.scene_width < mspd_th
        n = max(len(poses), 1)
        ar_mssd, ar_mspd = float(hits_mssd.mean() / n), float(hits_mspd.mean() / n)
        return {"val/ar_mssd": ar_mssd, "val/ar_mspd": ar_mspd, "val/ar": 0.5 * (ar_mssd + ar_mspd),
                "val/pose_success": n_ok / n}  # fmt: skip

    def pose_recall(self, model: OPFormer) -> dict[str, float]:
        return self.score_poses(self.estimate_poses(model))

    def __call__(self, model: OPFormer) -> dict[str, float]:
        was_training = model.training
        model.eval()
        try:
            t0 = time.perf_counter()
            out = self.match_accuracy(model)
            if self.cfg.val_pose:
                try:
                    out.update(self.pose_recall(model))
                except ImportError as e:  # pipeline / bop not importable: the match metric still stands
                    log.warning("validation: pose estimation skipped (%s)", e)
            out["val/seconds"] = time.perf_counter() - t0
            return out
        finally:
            model.train(was_training)


# ==================================================================================================================
# training
# ==================================================================================================================
def _amp_enabled(cfg: TrainConfig, device: torch.device) -> bool:
    if cfg.amp == "off":
        return False
    if cfg.amp == "bf16":
        return True
    return device.type == "cuda"


def _build_model(cfg: TrainConfig, size: int) -> OPFormer:
    mcfg = model_preset(cfg.model_preset, size)
    model = OPFormer(mcfg)
    if cfg.backbone_weights:
        model.backbone.load_pretrained(cfg.backbone_weights)
    train_bb = cfg.train_backbone if cfg.train_backbone is not None else not cfg.backbone_weights
    if train_bb:
        model.backbone.unfreeze()
    else:
        if not cfg.backbone_weights:
            log.warning("training with a frozen RANDOM backbone (--no-train-backbone without --backbone-weights)")
        model.backbone.freeze()
    return model


def _make_loader(cfg: TrainConfig, seed: int, device: torch.device):
    from torch.utils.data import DataLoader

    from opformer_mf.estimator.training.data import ItemConfig, OnlineTrainingSet, ShardedTrainingSet

    item = ItemConfig(templates_per_step=cfg.templates_per_step, near_templates=cfg.near_templates,
                      augment=cfg.augment, tol_factor=cfg.tol_factor)  # fmt: skip
    ds = OnlineTrainingSet(cfg.data, item, seed=seed) if cfg.online else ShardedTrainingSet(cfg.data, item, seed=seed)
    kw: dict[str, Any] = {"batch_size": cfg.batch, "num_workers": cfg.workers, "pin_memory": device.type == "cuda"}
    if cfg.workers > 0:
        kw.update(persistent_workers=True, prefetch_factor=4)
        if cfg.online:
            import multiprocessing as mp

            kw["multiprocessing_context"] = mp.get_context("spawn")  # fresh processes for their GL contexts
    return DataLoader(ds, **kw), ds


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run (or resume) a training; returns a summary dict. See the module doc."""
    info, device = setup_distributed(cfg.device)
    try:
        out = _train(cfg, info, device)
        if info.enabled:
            # Every rank's last collectives complete before any tears gloo down: a rank that exited while the other
            # still had work in flight aborted it at exit (SIGABRT, "terminate called without an active exception";
            # seen once in the two-process CPU test). Only on success: after an error the other rank may never come.
            dist.barrier()
        return out
    finally:
        if info.enabled and dist.is_initialized():
            dist.destroy_process_group()


def _load_init_weights(model: OPFormer, path: str | Path) -> None:
    """Copy the weights of a model file (estimator/checkpoint.py) into ``model``: a run that continues an earlier
    one whose optimizer state is not at hand (a model file is ~11 MB, the training state ~70 MB). The
    architectures must match exactly. A file saved without its backbone needs --backbone-weights as well."""
    from opformer_mf.estimator.checkpoint import load_model

    src = model.backbone.weights_source
    other, _ = load_model(path, backbone_weights=src["path"] if src else None)
    if other.config.to_dict() != model.config.to_dict():
        raise ValueError(f"{path}: another architecture ({other.config.backbone.name}, d={other.config.dim}) than "
                         f"--model-preset gives ({model.config.backbone.name}, d={model.config.dim})")
    with torch.no_grad():
        own = model.state_dict()
        for k, v in other.state_dict().items():
            own[k].copy_(v.to(own[k].dtype))


def _train(cfg: TrainConfig, info: DistInfo, device: torch.device) -> dict[str, Any]:
    from tqdm.auto import tqdm

    from opformer_mf.estimator.checkpoint import save_model, weights_fingerprint
    from opformer_mf.estimator.training.data import read_index

    t_start = time.perf_counter()
    run = Path(cfg.out)
    ckpt_path = run / "checkpoints" / "last.pt"
    index = read_index(cfg.data)
    size = int(index["config"].size)
    amp = _amp_enabled(cfg, device)
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank (DDP broadcasts rank 0's anyway)
    model = _build_model(cfg, size).to(device)
    torch.manual_seed(cfg.seed + info.rank)
    np.random.seed((cfg.seed + info.rank) % 2**32)
    random.seed(cfg.seed + info.rank)
    step_mod = TrainStep(model, cfg, batched=cfg.batched)
    if cfg.compile:
        step_mod.embed = torch.compile(step_mod.embed)  # type: ignore[method-assign]
    opt = make_optimizer(model, cfg)
    min_ratio = cfg.min_lr / cfg.lr if cfg.lr > 0 else 0.0
    clock = {"frac": 0.0}  # elapsed fraction of --max-minutes (the same on every rank: rank 0's, broadcast)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, cfg.warmup, cfg.steps, min_ratio, clock["frac"] if cfg.time_schedule else 0.0))
    prior_elapsed = 0.0

    start = 0
    history: list[dict[str, Any]] = []
    if cfg.init_weights and not (cfg.resume and ckpt_path.is_file()):
        _load_init_weights(model, cfg.init_weights)
        if info.main:
            log.info("initialised from %s", cfg.init_weights)
    if cfg.resume and ckpt_path.is_file():
        st = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        if st.get("format") != STATE_FORMAT or st.get("version") != STATE_VERSION:
            raise ValueError(f"{ckpt_path}: not a training state of this version (format {st.get('format')!r})")
        saved_model_cfg = json.loads(st["model_config"])
        if saved_model_cfg != model.config.to_dict():
            raise ValueError(f"{ckpt_path}: was trained with another architecture; use another --out or --no-resume")
        missing, unexpected = model.load_state_dict(st["model"], strict=False)
        bad = [k for k in missing if not (k.startswith("backbone.") and not st["includes_backbone"])]
        if bad or unexpected:
            raise ValueError(f"{ckpt_path}: model state does not match (missing {bad[:5]}, "
                             f"unexpected {unexpected[:5]})")  # fmt: skip
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        start = int(st["step"])
        prior_elapsed = float(st.get("elapsed_s", 0.0))
        rng = st["rng"]
        if len(rng) == info.world:
            _set_rng_state(rng[info.rank])
        else:
            torch.manual_seed(cfg.seed + info.rank + 1000 * start)
        if info.main:
            log.info("resumed %s at step %d", ckpt_path, start)
    metrics_path = run / "metrics.jsonl"
    if info.main:
        run.mkdir(parents=True, exist_ok=True)
        (run / "config.json").write_text(json.dumps({"train": cfg.to_dict(), "model": model.config.to_dict(),
                                                     "data": index["config"].to_dict()}, indent=1))  # fmt: skip
        if metrics_path.is_file():  # drop lines past the checkpoint (a crash after it would duplicate them)
            for line in metrics_path.read_text().splitlines():
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if r.get("step", 0) <= start:
                    history.append(r)
            metrics_path.write_text("".join(json.dumps(r) + "\n" for r in history))
    n_params = count_parameters(model)
    n_train = count_parameters(model, trainable_only=True)
    if info.main:
        log.info("model %s: %.2f M parameters (%.2f M trained), %d px, device %s x %d, amp %s", cfg.model_preset,
                 n_params / 1e6, n_train / 1e6, size, device, info.world, amp)  # fmt: skip

    ddp = step_mod
    if info.enabled and info.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ddp = DDP(step_mod, device_ids=[device.index] if device.type == "cuda" else None)

    validator = None
    if info.main and cfg.val_every > 0:
        validator = Validator(cfg, size, run, device, amp)
    if info.enabled and info.world > 1:
        dist.barrier()

    # A resumed run's data stream is re-seeded from the step so it does not replay the samples already seen.
    loader, _ = _make_loader(cfg, cfg.seed * 1_000_003 + start, device)
    it = iter(loader)
    amp_ctx = (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if amp else nullcontext
    bar = tqdm(total=cfg.steps, initial=start, desc="train", disable=not (cfg.progress and info.main), unit="step",
               dynamic_ncols=True)  # fmt: skip
    model.train()
    t_log, n_log = time.perf_counter(), 0
    acc: dict[str, Tensor] = {}  # sums on the device: no host sync per step
    step = start
    stopped_early = False
    last_val: dict[str, float] = {}
    samples_seen = 0

    def save(step_now: int) -> None:
        states = _all_gather_objects(info, _rng_state())
        if not info.main:
            return
        msd, with_bb = _model_state(model)
        _atomic_torch_save({"format": STATE_FORMAT, "version": STATE_VERSION, "step": step_now, "model": msd,
                            "includes_backbone": with_bb, "optimizer": opt.state_dict(),
                            "scheduler": sched.state_dict(), "rng": states, "world_size": info.world,
                            "train_config": json.dumps(cfg.to_dict()), "elapsed_s": elapsed(),
                            "model_config": json.dumps(model.config.to_dict())}, ckpt_path)  # fmt: skip
        meta = {"trained_on": str(cfg.data), "steps": step_now, "preset": cfg.model_preset, "image_size": size,
                "world_size": info.world, "batch_per_process": cfg.batch, "templates_per_step": cfg.templates_per_step,
                "lr": cfg.lr, "device": str(device), "last_val": last_val}  # fmt: skip
        save_model(run / "model.safetensors", model, meta, dtype=getattr(torch, cfg.export_dtype))

    def validate(step_now: int) -> dict[str, float]:
        res = validator(model)
        history.append({"step": step_now, **res})
        with open(metrics_path, "a") as f:
            f.write(json.dumps(history[-1]) + "\n")
        log.info("step %d: %s", step_now, ", ".join(f"{k} {v:.4g}" for k, v in res.items()))
        return res

    if validator is not None and start == 0:
        last_val = validate(0)  # the untrained baseline
    t_loop = time.perf_counter()

    def elapsed() -> float:  # training wall time over every run of this folder (start-up excluded)
        return prior_elapsed + time.perf_counter() - t_loop

    stop = False
    while step < cfg.steps:
        batch = next(it)
        check_template_masks(batch["tmpl_fg"])  # on the CPU copy: no sync
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        with amp_ctx():
            loss, parts = ddp(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else float("inf"))
        opt.step()
        if cfg.max_minutes is not None:
            frac_now = elapsed() / (60.0 * cfg.max_minutes)
            if info.enabled and info.world > 1:  # every rank must follow rank 0's clock (lr, stop): a sync per step
                frac = torch.tensor([frac_now], dtype=torch.float64, device=device)
                dist.broadcast(frac, 0)
                frac_now = float(frac)
            clock["frac"] = frac_now
            stop = clock["frac"] >= 1.0
        sched.step()
        step += 1
        samples_seen += cfg.batch * info.world
        n_log += 1
        parts["grad_norm"] = gnorm.detach()
        for k, v in parts.items():
            v = v.detach().to(device=device, dtype=torch.float64)
            acc[k] = acc[k] + v if k in acc else v
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            keys = sorted(acc)
            vec = torch.stack([acc[k] / n_log for k in keys])
            if info.enabled and info.world > 1:
                dist.all_reduce(vec)
                vec /= info.world
            dt = time.perf_counter() - t_log
            rec = {"step": step, **{k: float(v) for k, v in zip(keys, vec.tolist())}, "lr": sched.get_last_lr()[0],
                   "images_per_s": n_log * cfg.batch * info.world / max(dt, 1e-9), "time_s": time.perf_counter() - t_start}  # fmt: skip
            if info.main:
                history.append(rec)
                with open(metrics_path, "a") as f:
                    f.write(json.dumps(rec) + "\n")
                bar.set_postfix(loss=f"{rec['loss']:.3f}", acc=f"{rec.get('acc_i2t', 0):.2f}",
                                ips=f"{rec['images_per_s']:.1f}")  # fmt: skip
            acc, n_log, t_log = {}, 0, time.perf_counter()
        if validator is not None and (step % cfg.val_every == 0 or step == cfg.steps or stop):
            last_val = validate(step)  # also when --max-minutes stops the run: the shipped model's numbers
        redraw = step % (10 * cfg.log_every) == 0 or (validator is not None and step % cfg.val_every == 0)
        if info.main and redraw:
            draw_plot(run / "plot.png", history, f"({cfg.model_preset}, {size} px)")
        if step % cfg.ckpt_every == 0 or step == cfg.steps or stop:
            save(step)
        if info.enabled and info.world > 1 and cfg.val_every > 0 and step % cfg.val_every == 0:
            dist.barrier()  # the others wait for rank 0's validation
        if stop:
            stopped_early = step < cfg.steps
            break
    bar.close()
    del it, loader  # stops the DataLoader workers
    fp = weights_fingerprint(model)
    fps = _all_gather_objects(info, fp)
    in_sync = all(f == fps[0] for f in fps)
    if cfg.write_rank_hashes:
        run.mkdir(parents=True, exist_ok=True)
        (run / f"rank_hash_{info.rank}.txt").write_text(fp + "\n")
    summary = {"steps": step, "start_step": start, "stopped_early": stopped_early, "world_size": info.world,
               "ranks_in_sync": in_sync, "parameters": n_params, "trained_parameters": n_train,
               "seconds": time.perf_counter() - t_start, "samples": samples_seen, "last_val": last_val,
               "final_loss": next((r["loss"] for r in reversed(history) if "loss" in r), None)}  # fmt: skip
    if info.main:
        draw_plot(run / "plot.png", history, f"({cfg.model_preset}, {size} px)")
        (run / "summary.json").write_text(json.dumps(summary, indent=1))
        size_mb = (run / "model.safetensors").stat().st_size / 1e6 if (run / "model.safetensors").is_file() else 0
        print(f"train: {step} steps ({step - start} this run, {samples_seen} samples, world {info.world}) in "
              f"{summary['seconds']:.1f} s; final loss {summary['final_loss']}; ranks in sync: {in_sync}; "
              f"model {run / 'model.safetensors'} ({size_mb:.1f} MB); "
              + (", ".join(f"{k} {v:.3f}" for k, v in last_val.items()) if last_val else "no validation"))  # fmt: skip
    return summary


# ==================================================================================================================
# CLI
# ==================================================================================================================
def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(
        prog="python -m opformer_mf.estimator.training.loop",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train the OPFormer estimator on data made by `python -m opformer_mf.estimator.training.data`.\n\n"
        "Each sample is one synthetic crop, K templates of its object (the nearest views plus random others)\n"
        "and the patch correspondences between them (estimator/supervision.py); the loss is the paper's two\n"
        "focal contrastive terms (estimator/loss.py). AdamW, linear warm-up + cosine, bf16 autocast on CUDA,\n"
        "gradient clipping, resumable checkpoints, validation on unseen objects. The same command runs on the\n"
        "CPU, one GPU, or several under torchrun (DistributedDataParallel: NCCL on CUDA, gloo on CPU).",
        epilog="""examples:
  # data: 200 procedural objects x 162 templates, 4000 scenes at 224 px (GPU: EGL NVIDIA; CPU: llvmpipe)
  python -m opformer_mf.estimator.training.data --out data/train224 --objects 200 --images 4000 --size 224 --workers 16
  # train the small preset (ViT from scratch, < 15 MB as float16) on one GPU for 10 minutes at most
  python -m opformer_mf.estimator.training.loop --data data/train224 --out runs/small --model-preset small --batch 32 \\
      --lr 5e-4 --warmup 300 --steps 100000 --max-minutes 10 --time-schedule --workers 12
  # the same on 4 GPUs
  torchrun --nproc-per-node=4 -m opformer_mf.estimator.training.loop --data data/train224 --out runs/small4 --batch 16
  # CPU smoke run
  python -m opformer_mf.estimator.training.loop --data data/tiny --out runs/tiny --model-preset tiny --steps 50 --device cpu

run folder: checkpoints/last.pt (resumable state), model.safetensors (load with
opformer_mf.estimator.checkpoint.load_model), metrics.jsonl, plot.png, config.json, summary.json.
A rerun with the same --out continues from checkpoints/last.pt (--no-resume starts over).""",
    )  # fmt: skip
    g = p.add_argument_group("data and run folder")
    g.add_argument("--data", required=True, help="training-data folder (index.json, templates/, shards/)")
    g.add_argument("--out", default=d.out, help=f"run folder for checkpoints, logs and the model (default {d.out})")
    g.add_argument("--online", action="store_true", help="render samples on the fly in the DataLoader workers "
                   "(uses the data folder's objects and templates, not its shards)")  # fmt: skip
    g.add_argument("--workers", type=int, default=d.workers,
                   help=f"DataLoader workers per process (default {d.workers})")
    g.add_argument("--augment", type=float, default=d.augment, help="strength of the colour / blur / resolution / "
                   f"noise augmentation of the crops, 0 = off (default {d.augment})")  # fmt: skip
    g = p.add_argument_group("schedule")
    g.add_argument("--steps", type=int, default=d.steps, help=f"optimizer steps in total (default {d.steps})")
    g.add_argument("--batch", type=int, default=d.batch, help=f"samples per step and process (default {d.batch})")
    g.add_argument("--lr", type=float, default=d.lr, help=f"peak AdamW learning rate (default {d.lr})")
    g.add_argument("--min-lr", type=float, default=d.min_lr, help=f"learning rate at the end of the cosine "
                   f"(default {d.min_lr})")  # fmt: skip
    g.add_argument("--warmup", type=int, default=d.warmup, help=f"linear warm-up steps (default {d.warmup})")
    g.add_argument("--weight-decay", type=float, default=d.weight_decay, help=f"AdamW weight decay on matrices "
                   f"(default {d.weight_decay})")  # fmt: skip
    g.add_argument("--grad-clip", type=float, default=d.grad_clip, help=f"max gradient norm, 0 = off "
                   f"(default {d.grad_clip})")  # fmt: skip
    g.add_argument("--max-minutes", type=float, default=None, help="stop after this much training wall time, summed "
                   "over resumed runs (checkpoint and model are written)")  # fmt: skip
    g.add_argument("--time-schedule", action="store_true", help="with --max-minutes: the cosine follows the elapsed "
                   "fraction of that time when it is ahead of the step count, so a time-limited run still ends at "
                   "--min-lr (set --steps high)")  # fmt: skip
    g = p.add_argument_group("model and loss")
    g.add_argument("--model-preset", choices=("tiny", "small", "large"), default=d.model_preset,
                   help="tiny: tests (0.26 M params); small: ViT-192x6 from scratch + d=144 (5.8 M, 11 MiB fp16); "
                   f"large: the paper, frozen DINOv2 ViT-L + d=576 (needs --backbone-weights) (default {d.model_preset})")  # fmt: skip
    g.add_argument("--backbone-weights", default=None, help="local DINOv2 / timm ViT checkpoint (frozen by default)")
    g.add_argument("--init-weights", default=None, help="start from this model.safetensors (same --model-preset; "
                   "fresh optimizer and warm-up): continues a run whose training state is elsewhere")  # fmt: skip
    g.add_argument("--train-backbone", action=argparse.BooleanOptionalAction, default=None,
                   help="train the ViT too (default: yes unless --backbone-weights is given)")  # fmt: skip
    g.add_argument("--templates-per-step", type=int, default=d.templates_per_step, help="K templates per sample "
                   f"(default {d.templates_per_step})")  # fmt: skip
    g.add_argument("--near-templates", type=int, default=None, help="how many of the K are the views nearest the "
                   "crop's viewpoint (default ceil(K / 2)); the rest are random")  # fmt: skip
    g.add_argument("--tau", type=float, default=d.tau, help=f"loss temperature (default {d.tau})")
    g.add_argument("--gamma", type=float, default=d.gamma, help=f"focal exponent (default {d.gamma})")
    g.add_argument("--lambdas", type=float, nargs=2, default=d.lambdas, metavar=("L1", "L2"),
                   help="weights of the template->image and image->template terms (default 1 1)")  # fmt: skip
    g.add_argument("--loss-layers", choices=("each", "concat", "last"), default=d.loss_layers,
                   help="each: mean of the loss over the output decoder layers; concat: one loss on the layer-averaged "
                   "similarity that matching uses (3x fewer loss evaluations); last: last layer only (default each)")  # fmt: skip
    g.add_argument("--tol-factor", type=float, default=d.tol_factor, help="positive pairs: 3D distance < this x the "
                   f"larger patch footprint (mm) of crop and template (default {d.tol_factor})")  # fmt: skip
    g = p.add_argument_group("validation, checkpoints, logging")
    g.add_argument("--val-every", type=int, default=d.val_every, help=f"validate every N steps, 0 = never (default "
                   f"{d.val_every})")  # fmt: skip
    g.add_argument("--val-objects", type=int, default=d.val_objects, help="unseen procedural objects in the "
                   f"validation set made on the first run (default {d.val_objects})")  # fmt: skip
    g.add_argument("--val-images", type=int, default=d.val_images, help=f"validation scenes (default {d.val_images})")
    g.add_argument("--val-level", type=int, default=d.val_level, help="icosphere level of the validation templates "
                   f"(default {d.val_level} = 42 views)")  # fmt: skip
    g.add_argument("--val-pose", action=argparse.BooleanOptionalAction, default=d.val_pose,
                   help="also run the PoseEstimator and report MSSD / MSPD recall (default on)")  # fmt: skip
    g.add_argument("--val-data", default=None, help="a validation folder made by train_data (default <out>/val)")
    g.add_argument("--ckpt-every", type=int, default=d.ckpt_every, help=f"checkpoint every N steps (default "
                   f"{d.ckpt_every})")  # fmt: skip
    g.add_argument("--log-every", type=int, default=d.log_every, help=f"metrics line every N steps (default "
                   f"{d.log_every})")  # fmt: skip
    g.add_argument("--resume", action=argparse.BooleanOptionalAction, default=d.resume,
                   help="continue from <out>/checkpoints/last.pt when it exists (default on)")  # fmt: skip
    g.add_argument("--export-dtype", choices=("float16", "bfloat16", "float32"), default=d.export_dtype,
                   help=f"float type of model.safetensors (default {d.export_dtype})")  # fmt: skip
    g.add_argument("--write-rank-hashes", action="store_true", help="each rank writes rank_hash_<r>.txt, the "
                   "fingerprint of its weights at the end (checks DDP keeps ranks identical)")  # fmt: skip
    g.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    g = p.add_argument_group("device")
    g.add_argument("--device", default=d.device, help="auto, cpu, cuda or cuda:N; under torchrun each rank takes "
                   "cuda:LOCAL_RANK (default auto)")  # fmt: skip
    g.add_argument("--amp", choices=("auto", "bf16", "off"), default=d.amp, help="bf16 autocast: auto = on CUDA "
                   "only (default auto)")  # fmt: skip
    g.add_argument("--compile", action="store_true", help="torch.compile the backbone + adapter pass")
    g.add_argument("--batched", action=argparse.BooleanOptionalAction, default=d.batched, help="run the template "
                   "encoder and decoder of all samples of a batch in one pass (per-sample attention masks; checked "
                   "against the per-sample OPFormer.encode/decode path on the first batch) (default on)")  # fmt: skip
    g.add_argument("--seed", type=int, default=d.seed, help=f"seed (default {d.seed})")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        data=args.data, out=args.out, steps=args.steps, batch=args.batch, lr=args.lr, min_lr=args.min_lr,
        warmup=args.warmup, weight_decay=args.weight_decay, grad_clip=args.grad_clip, model_preset=args.model_preset,
        backbone_weights=args.backbone_weights, init_weights=args.init_weights, train_backbone=args.train_backbone,
        templates_per_step=args.templates_per_step, near_templates=args.near_templates, tau=args.tau,
        gamma=args.gamma, lambdas=tuple(args.lambdas), tol_factor=args.tol_factor, loss_layers=args.loss_layers,
        augment=args.augment, amp=args.amp, batched=args.batched,
        device=args.device, workers=args.workers, online=args.online, val_every=args.val_every,
        val_objects=args.val_objects, val_images=args.val_images, val_level=args.val_level, val_pose=args.val_pose,
        val_data=args.val_data, ckpt_every=args.ckpt_every, log_every=args.log_every, seed=args.seed,
        resume=args.resume, max_minutes=args.max_minutes, time_schedule=args.time_schedule, export_dtype=args.export_dtype, compile=args.compile,
        progress=not args.no_progress, write_rank_hashes=args.write_rank_hashes,
    )  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rank = int(os.environ.get("RANK", 0))
    logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING,
                        format=f"%(levelname)s [rank {rank}] %(name)s: %(message)s")  # fmt: skip
    train(config_from_args(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
