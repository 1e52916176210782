"""NeRF onboarding: ``train_nerf(views, config) -> NerfModel``.

``views`` is a ``PosedViews`` or any object with ``images`` (uint8 [N, H, W, 3], or a list of [H_i, W_i, 3]),
``masks`` (bool [N, H, W] or a list), ``K`` (float64 [N, 3, 3], or one [3, 3] when all images share a size),
``T_cam_from_obj`` (float64 [N, 4, 4], mm, OpenCV) and optionally ``names``. ``validate_views`` checks all of it
before any work starts (it is ``PosedViews.validate``; duck-typed views are wrapped into a PosedViews). An optional
``box`` ([2, 3] mm) replaces the visual hull as work frame and occupancy hull (see ``train_nerf``).

One training step: occupancy update (every ``occ_update_every`` steps), a batch of random rays over all views (about
``fg_fraction`` from mask pixels, the rest from a background band around the masks), marching with empty-space skipping
and early termination, the field on the packed samples, volume rendering, and the loss
    MSE(rgb + (1 - opacity) * bg, mask ? pixel : bg) + w * BCE(opacity, mask) [+ w_d * distortion]
with a random background colour bg per ray (so empty space must be transparent). Views with ``backgrounds`` (the scene
behind the object, e.g. a capture's layered mask field) change that within ``edge_band_px`` of each mask boundary: there
the target is the real pixel, bg that background, and no BCE, so a derived mask's uncertain edge is settled by the
images (except where an RGBA background's alpha is 0: nothing behind is known there, e.g. the table under the object,
and the mask is trusted). Adam (eps 1e-15), warm-up then exponential lr decay, fp16 autocast and grad scaling on
CUDA. The batch adapts its ray count to hold about ``target_samples`` samples (Instant-NGP). On CUDA, everything after marching
(field, rendering, losses, backward) replays as a CUDA graph per padded batch size (``step_graph.py``,
``config.cuda_graphs``): the same math as the eager step, which the CPU runs. The hot path has no ``.item()``: the loss/PSNR are read every
``log_every`` steps; the marching's ``nonzero`` calls are its only syncs (plus one per occupancy update, for the
occupied region's bounds, and one at each eval callback and at the time budget's end).

Checkpoints (``out_dir/checkpoints/step_XXXXXXX.pt``, every ``checkpoint_every`` steps and at the end, written
atomically, loaded with ``weights_only=True``) hold the model, optimiser, scheduler, scaler, RNG and batch-size
state, so a resumed run continues exactly. The final model is ``out_dir/nerf.pt`` (``NerfModel.load``).

Time budget: with ``config.max_seconds`` training stops after that much loop time (set-up, checkpoints and eval
callbacks excluded; summed over resumes through the checkpoint), writing the checkpoint of the step it reached; the
lr schedule (constant until ``lr_decay_start``, then exponential decay) then follows whichever of the step and time
fractions is further, so a stopped run still ends at ``lr * lr_final_factor``. ``eval_at`` / ``on_eval`` call back at given training times (the clock is paused, and
synchronised with the GPU, around each call). The returned model carries ``train_stats`` (steps, seconds, samples).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import logging
import math
import os
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from opformer_mf.files import atomic_write_bytes
from opformer_mf.nocs import ObjectFrame
from opformer_mf.posed_views import PosedViews, PosedViewsError
from opformer_mf.posed_views import _as_list as _posed_as_list

from .config import ARCH_FIELDS, PRESETS, NerfConfig
from .model import MODEL_FORMAT, NerfModel, resolve_device
from .rays import Cameras, PixelPool
from .rendering import distortion_loss
from .step_graph import StepBatch, StepGraphs
from .visual_hull import work_frame_and_hull

__all__ = ["NerfConfig", "PRESETS", "train_nerf", "validate_views", "ViewsError", "latest_checkpoint", "as_posed_views"]

log = logging.getLogger("opformer_mf.nerf")

CKPT_FORMAT = MODEL_FORMAT + "-ckpt"


# One implementation of the checks: PosedViews.validate (the core). The old name stays importable.
ViewsError = PosedViewsError


# --------------------------------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------------------------------
def _name(views, i: int) -> str:
    names = getattr(views, "names", None) or []
    return str(names[i]) if i < len(names) else f"view {i}"


def _as_list(arr, what: str) -> list[np.ndarray]:
    return _posed_as_list(arr, what)


def as_posed_views(views) -> PosedViews:
    """``views`` itself if it is a PosedViews, else a PosedViews around a duck-typed object's arrays (not copied)."""
    if isinstance(views, PosedViews):
        return views
    for attr in ("images", "masks", "K", "T_cam_from_obj"):
        if not hasattr(views, attr):
            raise ViewsError(f"views have no attribute {attr!r} (need images, masks, K, T_cam_from_obj)")
    return PosedViews(
        images=views.images, masks=views.masks, K=views.K, T_cam_from_obj=views.T_cam_from_obj,
        names=[str(n) for n in (getattr(views, "names", None) or [])], obj_id=int(getattr(views, "obj_id", 1)),
        source=str(getattr(views, "source", "") or ""),
    )  # fmt: skip


def validate_views(views, min_fg_fraction: float = 1e-4, max_fg_fraction: float = 0.98,
                   check_masks: bool = True) -> None:
    """Raise ``ViewsError`` (= ``PosedViewsError``, a ``ValueError``) on the first problem, naming the view.

    ``PosedViews.validate`` with onboarding's minimum of two views; duck-typed views are wrapped first."""
    as_posed_views(views).validate(min_fg_fraction, max_fg_fraction, min_views=2, check_masks=check_masks)


def _view_arrays(views) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray, list[str]]:
    images = _as_list(views.images, "images")
    masks = [np.asarray(m, dtype=bool) for m in _as_list(views.masks, "masks")]
    n = len(images)
    K = np.asarray(views.K, dtype=np.float64)
    K = np.broadcast_to(K, (n, 3, 3)).copy() if K.shape == (3, 3) else K.copy()
    T = np.asarray(views.T_cam_from_obj, dtype=np.float64).copy()
    return images, masks, K, T, [_name(views, i) for i in range(n)]


def views_fingerprint(images: list[np.ndarray], masks: list[np.ndarray], K: np.ndarray, T: np.ndarray,
                      box: np.ndarray | None = None, backgrounds: list[np.ndarray] | None = None) -> str:
    h = hashlib.blake2b(digest_size=16)
    if box is not None:
        h.update(b"box" + np.ascontiguousarray(box, dtype=np.float64).tobytes())
    for bg in backgrounds or ():
        h.update(b"bg" + np.ascontiguousarray(bg).tobytes())
    h.update(np.ascontiguousarray(K).tobytes())
    h.update(np.ascontiguousarray(T).tobytes())
    for img, m in zip(images, masks):
        h.update(str(img.shape).encode())
        h.update(np.ascontiguousarray(img).tobytes())
        h.update(np.packbits(m).tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------------------------------
_CKPT_RE = re.compile(r"^step_(\d+)\.pt$")


def latest_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    d = Path(out_dir) / "checkpoints"
    if not d.is_dir():
        return None
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _CKPT_RE.match(p.name))]
    return max(found)[1] if found else None


def _save_checkpoint(out_dir: Path, step: int, payload: dict, keep: int) -> Path:
    d = out_dir / "checkpoints"
    path = d / f"step_{step:07d}.pt"
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())
    old = sorted((int(m.group(1)), p) for p in d.iterdir() if (m := _CKPT_RE.match(p.name)))
    for _, p in old[: max(0, len(old) - max(keep, 1))]:
        p.unlink(missing_ok=True)
    return path


def _check_resumable(ckpt: dict, path: Path, config: NerfConfig, fingerprint: str) -> None:
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path}: not an opformer-mf NeRF checkpoint")
    if ckpt.get("views_fingerprint") != fingerprint:
        raise ValueError(
            f"{path}: this checkpoint was trained on different views; use another out_dir or resume=False"
        )
    old = ckpt["config"]
    diff = [k for k in ARCH_FIELDS if old.get(k) != getattr(config, k)]
    if diff:
        detail = ", ".join(f"{k}: {old.get(k)} -> {getattr(config, k)}" for k in diff)
        raise ValueError(f"{path}: config changed in fields that define the model ({detail}); use another out_dir")


# --------------------------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------------------------
_clock = time.perf_counter  # the trainer's clock (tests drive a fake one)


def _lr_lambda(config: NerfConfig, clock: dict | None = None):
    """Warm-up, then constant until ``lr_decay_start`` of the run's progress and exponential decay to
    ``lr_final_factor`` after it. Progress: the step fraction or, with a time budget, the elapsed fraction
    ``clock["frac"]`` when that is further."""
    warm = max(config.lr_warmup_steps, 0)
    steps = max(config.steps, 1)
    log_final = math.log(max(config.lr_final_factor, 1e-8))
    start = float(config.lr_decay_start)

    def f(step: int) -> float:
        w = min(1.0, (step + 1) / warm) if warm > 0 else 1.0
        frac = min(clock["frac"], 1.0) if clock is not None else 0.0
        progress = max(min(step, steps) / steps, frac)
        return w * math.exp(log_final * max(progress - start, 0.0) / (1.0 - start))

    return f


def check_box(box, where: str = "train_nerf") -> np.ndarray:
    """[2, 3] float64 min/max corners (mm), or ValueError."""
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (2, 3) or not np.isfinite(b).all() or not (b[1] > b[0]).all():
        raise ValueError(f"{where}: box must be finite [[xmin, ymin, zmin], [xmax, ymax, zmax]] (mm) with "
                         f"min < max, got {np.asarray(box).tolist()}")  # fmt: skip
    return b


def box_frame_and_hull(box: np.ndarray, resolution: int, device: torch.device) -> tuple[ObjectFrame, Tensor]:
    """Work frame of a box (centre; radius = its largest half side, so the box fills [-1, 1] along that side) and the
    occupancy hull: every cell overlapping the box (the field itself is zero outside the box exactly)."""
    c = 0.5 * (box[0] + box[1])
    r = float(0.5 * (box[1] - box[0]).max())
    lo, hi = (box[0] - c) / r, (box[1] - c) / r
    edges = np.linspace(-1.0, 1.0, resolution + 1)
    axes = [(edges[1:] > lo[a]) & (edges[:-1] < hi[a]) for a in range(3)]  # cell overlaps the box along axis a
    hull = axes[0][:, None, None] & axes[1][None, :, None] & axes[2][None, None, :]
    return ObjectFrame(center=c, radius=r), torch.from_numpy(hull).to(device)


def _all_true_masks(views) -> bool:
    try:
        return all(np.asarray(m).dtype == np.bool_ and np.asarray(m).all() for m in _as_list(views.masks, "masks"))
    except (AttributeError, ValueError):
        return False  # validate_views names the problem


def train_nerf(
    views,
    config: NerfConfig | None = None,
    out_dir: str | os.PathLike | None = None,
    resume: bool = True,
    progress: bool = True,
    box: np.ndarray | None = None,
    eval_at: Sequence[float] = (),
    on_eval: Callable[[NerfModel, dict], object] | None = None,
) -> NerfModel:
    """Train a NeRF on posed masked views; returns the model (and writes checkpoints + nerf.pt under out_dir).

    ``eval_at`` (seconds of training time) with ``on_eval(model, info)``: called once per time, after the first step
    that reaches it (times passed within one step share a call), the model in eval mode; ``info`` holds ``step``,
    ``seconds`` (training time), ``target_s`` (the times due) and ``samples`` (field samples trained so far). Time
    spent in the callback does not count as training time.

    ``box``: [2, 3] min/max corners (object frame, mm): the work frame and occupancy hull come from the box instead
    of the masks' visual hull, and the field is empty outside it exactly (not just up to grid cells). With real
    masks, training is otherwise the usual one.

    Views *without* masks (every mask all True) are refused with NotImplementedError: derive masks first with
    ``opformer_mf.nerf.object_masks`` (the layered mask field; ``opformer-mf capture`` does), then train on them.
    """
    config = config or NerfConfig()
    box = None if box is None else check_box(box)
    if box is not None and _all_true_masks(views):
        raise NotImplementedError(
            "train_nerf: the views have no masks (all True). Derive them first with "
            "opformer_mf.nerf.object_masks.train_mask_field (as opformer-mf capture does without --masks) or give "
            "real masks"
        )
    validate_views(views)
    images, masks, K, T, names = _view_arrays(views)
    backgrounds = getattr(views, "backgrounds", None)
    if backgrounds is not None:
        backgrounds = _as_list(backgrounds, "backgrounds")
        if len(backgrounds) != len(images) or any(b.shape[:2] != im.shape[:2] or b.shape[2:] not in ((3,), (4,))
                                                  for b, im in zip(backgrounds, images)):  # fmt: skip
            raise ViewsError(f"{getattr(views, 'source', '') or 'views'}: backgrounds must match the images "
                             f"({len(images)} of {images[0].shape}, RGB or RGBA), got {len(backgrounds)} of "
                             f"{backgrounds[0].shape if backgrounds else None}")  # fmt: skip
    dev = resolve_device(config.device)
    t0 = time.perf_counter()
    fp = views_fingerprint(images, masks, K, T, box, backgrounds)
    out = Path(out_dir) if out_dir is not None else None

    ckpt, ckpt_path = None, latest_checkpoint(out) if (out is not None and resume) else None
    if ckpt_path is not None:
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        _check_resumable(ckpt, ckpt_path, config, fp)
        model = NerfModel.from_payload(ckpt, str(ckpt_path))
        if (model.box is None) != (box is None):
            raise ValueError(f"{ckpt_path}: checkpoint was trained {'with' if model.box is not None else 'without'} "
                             "a box; use another out_dir or resume=False")  # fmt: skip
        model.config = config
        model = model.to(dev)
        log.info("resuming from %s (step %d)", ckpt_path, ckpt["step"])
    else:
        if box is not None:
            frame, hull = box_frame_and_hull(box, config.occ_resolution, dev)
        else:
            frame, hull = work_frame_and_hull(
                masks, K, T, names, config.occ_resolution, dev, dilate_px=config.hull_dilate_px,
                tolerance=config.hull_tolerance, pad=config.hull_pad,
            )  # fmt: skip
        with torch.random.fork_rng(devices=[]):  # seeded init without touching the caller's global RNG
            torch.manual_seed(config.seed)
            model = NerfModel(config, frame, hull.cpu(), box=box)
        model = model.to(dev)
    start = int(ckpt["step"]) if ckpt is not None else 0

    use_amp = dev.type == "cuda" and config.amp
    field = model.field
    enc_params = [field.encoding.params]
    groups = [
        {"params": enc_params, "weight_decay": 0.0},
        {"params": field.mlp_parameters(), "weight_decay": config.mlp_weight_decay},
    ]
    opt = torch.optim.Adam(
        groups,
        lr=config.lr, betas=config.betas, eps=config.eps, fused=dev.type == "cuda",
    )  # fmt: skip
    clock = {"frac": 0.0}  # elapsed fraction of config.max_seconds (0 without a budget)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(config, clock))
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp, init_scale=2.0**10)
    gen = torch.Generator(device=dev)
    gen.manual_seed(config.seed)
    n_rays = config.init_rays
    spr: float | None = None  # EMA of samples per ray
    prior_elapsed = 0.0  # training seconds of earlier runs of this out_dir
    budget = config.max_seconds
    if ckpt is not None:
        prior_elapsed = float(ckpt["trainer"].get("elapsed_s", 0.0))
        clock["frac"] = prior_elapsed / budget if budget else 0.0
        opt.load_state_dict(ckpt["optimizer"])
        for g in opt.param_groups:
            g["fused"] = dev.type == "cuda"
            g["lr"] = config.lr * _lr_lambda(config, clock)(start)
        sched.load_state_dict(ckpt["scheduler"])
        sched.lr_lambdas = [_lr_lambda(config, clock)] * len(opt.param_groups)
        sched.base_lrs = [config.lr] * len(opt.param_groups)
        if use_amp and ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        if ckpt["trainer"].get("device", dev.type) == dev.type:
            gen.set_state(ckpt["rng"])
        else:  # generator states are per device type: the continuation is then not bit-exact
            log.warning("checkpoint RNG is from a %s run; reseeding the %s generator", ckpt["trainer"]["device"], dev.type)
            gen.manual_seed(config.seed + start)
        n_rays = int(ckpt["trainer"]["n_rays"])
        spr = ckpt["trainer"]["samples_per_ray"]
        spr = None if spr is None or spr < 0 else float(spr)

    def checkpoint(step: int) -> None:
        if out is None:
            return
        t_ck, seconds = _clock(), elapsed()
        payload = model.payload()
        payload.update(
            format=CKPT_FORMAT, step=step, optimizer=opt.state_dict(), scheduler=sched.state_dict(),
            scaler=scaler.state_dict(), rng=gen.get_state(), views_fingerprint=fp,
            trainer={"n_rays": n_rays, "samples_per_ray": -1.0 if spr is None else spr, "device": dev.type,
                     "elapsed_s": seconds},
        )  # fmt: skip
        path = _save_checkpoint(out, step, payload, config.keep_checkpoints)
        paused[0] += _clock() - t_ck  # checkpoints are not training time
        log.debug("checkpoint %s", path)

    paused = [0.0]  # seconds of checkpoints and callbacks inside the loop
    t_loop = _clock()  # reset when the loop starts

    def elapsed() -> float:  # training seconds over every run of this out_dir
        return prior_elapsed + (_clock() - t_loop) - paused[0]

    model.train_stats = {"steps": start, "seconds": prior_elapsed, "samples": 0, "stopped_by": "steps"}
    if start >= config.steps or (budget is not None and prior_elapsed >= budget):
        log.info("checkpoint is at step %d (%.1f s): nothing to train (%d steps, budget %s s)", start, prior_elapsed,
                 config.steps, budget)  # fmt: skip
        model.train_stats["stopped_by"] = "steps" if start >= config.steps else "time"
        model.eval()
        return model

    cams = Cameras.create(K, T, model.frame, dev)
    pool = PixelPool.build(images, masks, dev, band_rel=config.band_rel, band_min_px=config.band_min_px,
                           backgrounds=backgrounds, edge_px=config.edge_band_px)
    renderer = model.renderer()
    renderer.resolved_sampler()
    field.encoding.resolved_backend(dev)
    loss_cfg = config
    if pool.edge is not None and config.distortion_loss_weight > 0:
        # Derived masks with known backgrounds (a capture): the distortion loss works against the edge band's
        # colour-over-background targets. CPU orbit (bench_capture.py, tiny, 400 steps), held-out PSNR with the 6 px
        # band, distortion 0.1 -> 0: box 18.1 -> 19.4, box seed 1 19.1 -> 21.1, cylinder 18.1 -> 19.2 dB (without
        # the band, distortion was neutral: 19.0 vs 18.7 dB).
        log.info("NeRF: distortion loss off (edge band of %.3g px on derived masks)", config.edge_band_px)
        loss_cfg = dataclasses.replace(config, distortion_loss_weight=0.0)
    # The field + loss + backward half of a step as CUDA graphs (step_graph.py), where it is the plain step: our
    # sampler's compositing.
    graphs = None
    if config.cuda_graphs and dev.type == "cuda" and renderer.resolved_sampler() == "torch":
        graphs = StepGraphs(lambda b: _batch_loss(renderer, loss_cfg, b)[:2], [p for g in groups for p in g["params"]],
                            scaler, autocast=model.autocast)  # fmt: skip
    log.info(
        "NeRF onboarding: %d views, %d fg + %d band pixels, %s, preset %s, %d steps, setup %.2f s",
        len(images), pool.n_fg, pool.n_bg, dev, config.preset_name, config.steps, time.perf_counter() - t0,
    )  # fmt: skip

    model.train()
    step_size = config.step_size
    sum_mse = torch.zeros((), device=dev)
    n_log = 0
    pending = sorted(float(t) for t in eval_at if float(t) > prior_elapsed) if on_eval is not None else []
    n_samples_total = 0
    stopped_by = "steps"
    done = start
    bar = tqdm(total=config.steps, initial=start, disable=not progress, desc="nerf", dynamic_ncols=True, leave=False)
    t_loop = _clock()  # set-up above is not training time
    for step in range(start, config.steps):
        if step % config.occ_update_every == 0:
            with model.autocast():
                model.grid.update(
                    step, field.density, step_size, threshold=config.occ_threshold, decay=config.occ_decay,
                    warmup_steps=config.occ_warmup_steps, generator=gen,
                )  # fmt: skip
        idx, is_fg = pool.sample(n_rays, config.fg_fraction, gen)
        u, v = pool.u[idx], pool.v[idx]
        if config.pixel_jitter:
            jit = torch.rand(2, n_rays, device=dev, generator=gen) - 0.5
            u, v = u + jit[0], v + jit[1]
        o, d, _ = cams.rays(pool.view[idx], u, v)
        bg = torch.rand(n_rays, 3, device=dev, generator=gen)
        supervised = is_fg  # pixels whose target is their real colour
        bce_w = torch.ones(n_rays, device=dev)
        if pool.edge is not None:  # near a mask edge: the real colour over the known background
            edge = pool.edge[idx]
            bg = torch.where(edge[:, None], pool.bg_rgb[idx].float() * (1.0 / 255.0), bg)
            supervised = is_fg | edge
            bce_w = (~edge).float()  # the mask is not trusted near its edges
        target = torch.where(supervised[:, None], pool.rgb[idx].float() * (1.0 / 255.0), bg)
        with model.autocast():
            samples = renderer.sample(o, d, stratified=True, generator=gen)
        batch = StepBatch(o, d, samples, target, bg, is_fg.float(), bce_w,
                          torch.full((), 1.0 / n_rays, device=dev))  # fmt: skip
        opt.zero_grad(set_to_none=True)
        if graphs is not None:
            loss, mse = graphs(batch)
        else:
            with model.autocast():
                loss, mse, _ = _batch_loss(renderer, loss_cfg, batch)
            scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        if budget is not None:  # host clock, no sync: the step's nonzero calls keep the host within a step of the GPU
            clock["frac"] = elapsed() / budget
        sched.step()

        # Batch size for ~target_samples samples; n_samples is a host int (the packed tensor's length).
        n_samples_total += samples.n_samples
        s = max(samples.n_samples, 1) / n_rays
        spr = s if spr is None else 0.8 * spr + 0.2 * s
        n_rays = int(min(config.max_rays, max(config.min_rays, config.target_samples / spr)) // 64 * 64)
        n_rays = max(n_rays, 64)

        sum_mse += mse.detach()
        n_log += 1
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            m = float(sum_mse) / n_log
            psnr = -10.0 * math.log10(max(m, 1e-10))
            occ = float(model.grid.occupied_fraction())
            bar.set_postfix(loss=f"{m:.4f}", psnr=f"{psnr:.2f}", rays=n_rays, spr=f"{spr:.1f}", occ=f"{occ:.3f}")
            log.debug("step %d mse %.5f psnr %.2f rays %d spr %.1f occ %.3f", done, m, psnr, n_rays, spr, occ)
            sum_mse.zero_()
            n_log = 0
        bar.update(1)
        if budget is not None or pending:
            now = elapsed()
            if (budget is not None and now >= budget) or (pending and now >= pending[0]):
                _sync(dev)  # the host runs ahead of the GPU: count the queued work before deciding
                now = elapsed()
            if pending and now >= pending[0]:
                due = [t for t in pending if t <= now]
                pending = pending[len(due):]
                t_cb = _clock()
                model.eval()
                on_eval(model, {"step": done, "seconds": now, "target_s": due, "samples": n_samples_total})
                model.train()
                _sync(dev)
                paused[0] += _clock() - t_cb
            if budget is not None and now >= budget:
                stopped_by = "time"
                break
        if out is not None and config.checkpoint_every > 0 and done % config.checkpoint_every == 0 and done < config.steps:
            checkpoint(done)
    bar.close()
    _sync(dev)
    model.train_stats = {"steps": done, "seconds": elapsed(), "samples": n_samples_total, "stopped_by": stopped_by}
    if graphs is not None:
        model.train_stats.update(graph_captures=graphs.captures, graph_replays=graphs.replays,
                                 graph_failed=graphs.failed)  # fmt: skip
    model.eval()
    t_save = time.perf_counter()
    if out is not None:
        checkpoint(done)
        model.save(out / "nerf.pt")
    log.info("NeRF onboarding done in %.1f s (%d steps, %.1f s training, stopped by %s; final checkpoint + nerf.pt "
             "%.2f s)", time.perf_counter() - t0, done, model.train_stats["seconds"], stopped_by,
             time.perf_counter() - t_save)  # fmt: skip
    return model


def _batch_loss(renderer, config: NerfConfig, b: StepBatch) -> tuple[Tensor, Tensor, dict]:
    """(loss, mse, render outputs) of one batch: colour MSE over the composited background plus the weighted opacity
    BCE, both normalised by the real ray count (``b.inv_rays``), so padded rays and samples change nothing."""
    r = renderer.render_samples(b.origins, b.dirs, b.samples)
    opacity = r["opacity"]
    pred = r["rgb"] + (1.0 - opacity)[:, None] * b.background
    mse = (pred - b.target).square().sum() * (b.inv_rays / 3.0)
    loss = mse
    if config.opacity_loss_weight > 0:
        # BCE written out: F.binary_cross_entropy refuses to run under autocast, and the loss sits inside it (one
        # region for the CUDA graph); opacity is float32 from compositing, so this is the same float32 math.
        op = opacity.float().clamp(1e-5, 1.0 - 1e-5)
        bce = -(b.fg * torch.log(op) + (1.0 - b.fg) * torch.log1p(-op))
        loss = loss + config.opacity_loss_weight * (bce * b.bce_weight).sum() * b.inv_rays
    if config.distortion_loss_weight > 0:  # its mean over the batch's rays, padded ones (zero weights) not counted
        dist = distortion_loss(r["samples"], r["weights"]) * b.samples.n_rays
        loss = loss + config.distortion_loss_weight * dist * b.inv_rays
    return loss, mse, r


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
