"""Train OPFormer on synthetic crops: one object, K of its templates and one image per sample (paper, "Training").

``python -m opformer_mf.estimator.train`` (or ``opformer-mf train``; :func:`build_parser` / :func:`main`) runs
single-process (CPU or one GPU) or under ``torchrun --nproc-per-node=N`` (DistributedDataParallel: NCCL on CUDA,
gloo on CPU; each rank streams its own part of the shards; rank 0 logs, validates and saves). The step is
:mod:`.step`, the resumable state :mod:`.state`, validation :mod:`.validation`, the curves :mod:`.plots`.

Optimisation: AdamW (no weight decay on biases, norms, LayerScale, tokens, position embeddings), linear warm-up then
cosine annealing to ``min_lr``, gradient clipping, bf16 autocast on CUDA (float32 master weights; descriptors and loss
in float32). Host syncs: none per step outside the ``--log-every`` metric lines.

Time budgets: ``--max-minutes`` is the whole run's training time, summed over resumed jobs (with
``--time-schedule`` the cosine follows it); ``--job-minutes`` stops this job earlier with its state saved, so a run
longer than one GPU job continues in the next job from ``<out>/state`` or a carried ``--resume-from`` folder. With
the same data folder, batch, workers and world size the data stream continues where it stopped (the items already
used are skipped); with new data (a fresh machine generates its own) the stream starts afresh.

Run folder (``--out``): ``state/`` (:mod:`.state`; written every ``--ckpt-every`` steps and at the end),
``model.safetensors`` (``checkpoint.save_model``: weights + config + training metadata, float16 by default),
``metrics.jsonl`` (one JSON line per log / validation), ``plot.png``, ``config.json``, ``summary.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
import random
import sys
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor

from opformer_mf.files import atomic_write_json, atomic_write_text
from opformer_mf.estimator.model import OPFormer, count_parameters, model_preset
from opformer_mf.estimator.training.config import TrainConfig
from opformer_mf.distributed import Ranks, init_ranks, rank_device
from opformer_mf.estimator.training.plots import draw_plot
from opformer_mf.estimator.training.state import (get_rng_state, load_state, lr_factor, make_optimizer, save_state,
                                                  set_rng_state)  # fmt: skip
from opformer_mf.estimator.model import pack_template_patches
from opformer_mf.estimator.training.step import TrainStep, check_template_masks
from opformer_mf.estimator.training.validation import Validator, make_validators

__all__ = ["TrainConfig", "TrainStep", "Validator", "build_model", "build_parser",
           "check_template_masks", "config_from_args", "draw_plot", "main", "model_preset", "train"]

log = logging.getLogger(__name__)


def _amp_enabled(cfg: TrainConfig, device: torch.device) -> bool:
    if cfg.amp == "off":
        return False
    if cfg.amp == "bf16":
        return True
    return device.type == "cuda"


def build_model(cfg: TrainConfig, size: int) -> OPFormer:
    """The preset's OPFormer (``vit_depth`` overrides its ViT depth), backbone loaded / frozen as configured."""
    mcfg = model_preset(cfg.model_preset, size)
    if cfg.vit_depth is not None:
        mcfg = dataclasses.replace(mcfg, backbone=dataclasses.replace(mcfg.backbone, depth=int(cfg.vit_depth),
                                                                      name=f"{mcfg.backbone.name}_d{cfg.vit_depth}"))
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


def _make_loader(cfg: TrainConfig, seed: int, device: torch.device, resume_batches: int = 0):
    from torch.utils.data import DataLoader

    from opformer_mf.estimator.training.datasets import ItemConfig, OnlineTrainingSet, ShardedTrainingSet

    item = ItemConfig(templates_per_step=cfg.templates_per_step, near_templates=cfg.near_templates,
                      augment=cfg.augment, tol_factor=cfg.tol_factor)  # fmt: skip
    if cfg.online:
        ds = OnlineTrainingSet(cfg.data, item, seed=seed)
    else:
        ds = ShardedTrainingSet(cfg.data, item, seed=seed, resume_batches=resume_batches, batch_size=cfg.batch)
    kw: dict[str, Any] = {"batch_size": cfg.batch, "num_workers": cfg.workers, "pin_memory": device.type == "cuda"}
    if cfg.workers > 0:
        kw.update(persistent_workers=True, prefetch_factor=4)
        if cfg.online:
            import multiprocessing as mp

            kw["multiprocessing_context"] = mp.get_context("spawn")  # fresh processes for their GL contexts
    return DataLoader(ds, **kw), ds


def _load_init_weights(model: OPFormer, path: str | Path) -> dict[str, Any]:
    """Copy the weights of a model file (estimator/checkpoint.py) into ``model``: a run that continues an earlier
    one whose optimizer state is not at hand. The architectures must match exactly. A file saved without its
    backbone needs --backbone-weights as well. Returns the file's training metadata."""
    from opformer_mf.estimator.checkpoint import load_model

    src = model.backbone.weights_source
    other, header = load_model(path, backbone_weights=src["path"] if src else None)
    if other.config.to_dict() != model.config.to_dict():
        raise ValueError(f"{path}: another architecture ({other.config.backbone.name}, d={other.config.dim}) than "
                         f"--model-preset gives ({model.config.backbone.name}, d={model.config.dim})")
    with torch.no_grad():
        own = model.state_dict()
        for k, v in other.state_dict().items():
            own[k].copy_(v.to(own[k].dtype))
    return dict(header.get("meta") or {})


def _data_id(root: str | Path) -> str:
    """Fingerprint of a data folder (its index.json): the same id means the same shards."""
    return hashlib.sha256((Path(root) / "index.json").read_bytes()).hexdigest()[:16]


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run (or resume) a training; returns a summary dict. See the module doc."""
    info = init_ranks(cfg.device)
    device = torch.device(rank_device(cfg.device, info.local_rank, info.world))
    if device.type == "cuda":
        torch.cuda.set_device(device.index or 0)
    try:
        out = _Run(cfg, info, device).run()
        # Every rank's last collectives complete before any tears gloo down: a rank that exited while the other still
        # had work in flight aborted it at exit (SIGABRT). Only on success: after an error the other may never come.
        info.barrier()
        return out
    finally:
        info.close()


class _Run:
    """One process's part of a training run: set-up and resume, the step loop, saving, validation, the summary."""

    def __init__(self, cfg: TrainConfig, info: Ranks, device: torch.device) -> None:
        from opformer_mf.estimator.training.shards import read_index

        self.t_start = time.perf_counter()
        self.cfg, self.info, self.device = cfg, info, device
        self.run_dir = Path(cfg.out)
        self.state_dir = self.run_dir / "state"
        index = read_index(cfg.data)
        self.data_cfg = index["config"]
        self.size = int(self.data_cfg.size)
        self.data_id = _data_id(cfg.data)
        self.amp = _amp_enabled(cfg, device)
        torch.manual_seed(cfg.seed)  # the same initial weights on every rank (DDP broadcasts rank 0's anyway)
        self.model = build_model(cfg, self.size).to(device)
        torch.manual_seed(cfg.seed + info.rank)
        np.random.seed((cfg.seed + info.rank) % 2**32)
        random.seed(cfg.seed + info.rank)
        self.step_mod = TrainStep(self.model, cfg, batched=cfg.batched)
        if cfg.compile:
            self.step_mod.embed = torch.compile(self.step_mod.embed)  # type: ignore[method-assign]
        self.opt = make_optimizer(self.model, cfg.lr, cfg.weight_decay, cfg.betas)
        self.min_lr_ratio = cfg.min_lr / cfg.lr if cfg.lr > 0 else 0.0
        self.clock = {"frac": 0.0}  # elapsed fraction of --max-minutes (rank 0's, broadcast)
        # --continue-run: the cosine resumes at the file's step (``offset``), its warm-up starts again
        self.sched_offset = 0
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, self._lr_factor)
        self.start, self.prior_elapsed = 0, 0.0
        self.stream = {"id": self.data_id, "seed": cfg.seed * 1_000_003, "start_step": 0, "batch": cfg.batch,
                       "workers": cfg.workers, "world": info.world}  # fmt: skip
        self.history: list[dict[str, Any]] = []
        self.last_val: dict[str, float] = {}
        self.samples_seen = 0
        self.t_loop = time.perf_counter()

    def _lr_factor(self, s: int) -> float:
        """The schedule's multiplier after ``s`` steps of this scheduler (see ``lr_factor``)."""
        cfg, off = self.cfg, self.sched_offset
        frac = self.clock["frac"] if cfg.time_schedule else 0.0
        f = lr_factor(s + off, cfg.warmup, cfg.steps, self.min_lr_ratio, frac)
        return f * min(1.0, (s + 1) / cfg.warmup) if off and cfg.warmup > 0 else f

    # -- set-up --------------------------------------------------------------------------------------------------
    def resume(self) -> None:
        """Continue from <out>/state (or --resume-from), else start from --init-weights or from scratch."""
        cfg, info = self.cfg, self.info
        src = self.state_dir if (self.state_dir / "state.json").is_file() else None
        if src is None and cfg.resume_from:
            src = Path(cfg.resume_from)
            if not (src / "state.json").is_file():
                raise FileNotFoundError(f"--resume-from {src}: no state.json")
        if not cfg.resume or src is None:
            if cfg.init_weights:
                meta = _load_init_weights(self.model, cfg.init_weights)
                if cfg.continue_run:
                    self._continue_from(meta)
                elif info.is_main:
                    log.info("initialised from %s", cfg.init_weights)
            return
        doc, rng = load_state(src, self.model, self.opt, self.sched)
        if json.loads(doc["model_config"]) != self.model.config.to_dict():
            raise ValueError(f"{src}: was trained with another architecture; use another --out or --no-resume")
        self.start, self.prior_elapsed = int(doc["step"]), float(doc.get("elapsed_s", 0.0))
        if len(rng) == info.world:
            set_rng_state(rng[info.rank])
        else:
            torch.manual_seed(cfg.seed + info.rank + 1000 * self.start)
        old = doc.get("data_stream") or {}
        same = all(old.get(k) == self.stream[k] for k in ("id", "batch", "workers", "world"))
        if same and not cfg.online:
            self.stream = old  # the same stream, its used items skipped
        else:
            self.stream = dict(self.stream, seed=cfg.seed * 1_000_003 + self.start, start_step=self.start)
        if info.is_main:
            log.info("resumed %s at step %d (%s data stream)", src, self.start, "same" if same else "new")

    def _continue_from(self, meta: dict[str, Any]) -> None:
        """--continue-run: the step count and training time of the run that wrote --init-weights (its metadata), so
        the schedule, the time budget and the log carry on; a new data stream; the moments start from zero."""
        cfg = self.cfg
        if "steps" not in meta or "train_minutes" not in meta:
            raise ValueError(f"{cfg.init_weights}: no training metadata (steps, train_minutes) to continue from")
        self.start, self.prior_elapsed = int(meta["steps"]), 60.0 * float(meta["train_minutes"])
        self.sched_offset = self.start
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, self._lr_factor)  # its first lr with the offset
        torch.manual_seed(cfg.seed + self.info.rank + 1000 * self.start)
        self.stream = dict(self.stream, seed=cfg.seed * 1_000_003 + self.start, start_step=self.start)
        if self.info.is_main:
            log.info("continuing %s at step %d (%.1f training minutes), re-warm-up %d steps", cfg.init_weights,
                     self.start, self.prior_elapsed / 60.0, cfg.warmup)  # fmt: skip

    def open_log(self) -> None:
        """config.json; metrics.jsonl without lines past the resumed step (a crash after a save would repeat them)."""
        if not self.info.is_main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.metrics_path = self.run_dir / "metrics.jsonl"
        atomic_write_json(self.run_dir / "config.json", {"train": self.cfg.to_dict(),
                                                         "model": self.model.config.to_dict(),
                                                         "data": self.data_cfg.to_dict()}, indent=1)  # fmt: skip
        if self.metrics_path.is_file():
            for line in self.metrics_path.read_text().splitlines():
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if r.get("step", 0) <= self.start:
                    self.history.append(r)
            atomic_write_text(self.metrics_path, "".join(json.dumps(r) + "\n" for r in self.history))

    def record(self, row: dict[str, Any]) -> None:
        self.history.append(row)
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")

    def elapsed(self) -> float:
        """Training wall time over every job of this run (start-up excluded)."""
        return self.prior_elapsed + time.perf_counter() - self.t_loop

    # -- saving and validation ------------------------------------------------------------------------------------
    def save(self, step: int) -> None:
        from opformer_mf.estimator.checkpoint import save_model

        states = self.info.all_gather(get_rng_state())
        if not self.info.is_main:
            return
        cfg = self.cfg
        info = {"step": step, "elapsed_s": self.elapsed(), "world_size": self.info.world, "data_stream": self.stream,
                "train_config": json.dumps(cfg.to_dict()), "model_config": json.dumps(self.model.config.to_dict())}
        save_state(self.state_dir, self.model, self.opt, self.sched, states, info, precision=cfg.state_precision)
        meta = {"trained_on": str(cfg.data), "steps": step, "preset": cfg.model_preset, "image_size": self.size,
                "world_size": self.info.world, "batch_per_process": cfg.batch, "lr": cfg.lr, "device": str(self.device),
                "templates_per_step": cfg.templates_per_step, "last_val": self.last_val,
                "train_minutes": round(self.elapsed() / 60.0, 2)}  # fmt: skip
        save_model(self.run_dir / "model.safetensors", self.model, meta, dtype=getattr(torch, cfg.export_dtype))

    def validate(self, step: int) -> None:
        res: dict[str, float] = {}
        for v in self.validators:
            res.update(v(self.model))
        self.record({"step": step, "train_minutes": round(self.elapsed() / 60.0, 3), **res})
        log.info("step %d: %s", step, ", ".join(f"{k} {v:.4g}" for k, v in res.items()))
        self.last_val = res

    # -- the loop -------------------------------------------------------------------------------------------------
    def _should_stop(self, t_job: float) -> bool:
        """Time budgets, on rank 0's clock for every rank (a broadcast per step under DDP)."""
        cfg = self.cfg
        if cfg.max_minutes is None and cfg.job_minutes is None:
            return False
        frac = self.elapsed() / (60.0 * cfg.max_minutes) if cfg.max_minutes is not None else 0.0
        job = (time.perf_counter() - t_job) / (60.0 * cfg.job_minutes) if cfg.job_minutes is not None else 0.0
        if self.info.enabled and self.info.world > 1:
            v = torch.tensor([frac, job], dtype=torch.float64, device=self.device)
            dist.broadcast(v, 0)
            frac, job = (float(x) for x in v.tolist())
        self.clock["frac"] = frac
        return frac >= 1.0 or job >= 1.0

    def _log_line(self, step: int, acc: dict[str, Tensor], n_log: int, dt: float, bar) -> None:
        keys = sorted(acc)
        vec = torch.stack([acc[k] / n_log for k in keys])
        if self.info.enabled and self.info.world > 1:
            dist.all_reduce(vec)
            vec /= self.info.world
        rec = {"step": step, **{k: float(v) for k, v in zip(keys, vec.tolist())}, "lr": self.sched.get_last_lr()[0],
               "images_per_s": n_log * self.cfg.batch * self.info.world / max(dt, 1e-9),
               "time_s": time.perf_counter() - self.t_start, "train_minutes": round(self.elapsed() / 60.0, 3)}
        if self.info.is_main:
            self.record(rec)
            bar.set_postfix(loss=f"{rec['loss']:.3f}", acc=f"{rec.get('acc_i2t', 0):.2f}",
                            ips=f"{rec['images_per_s']:.1f}")  # fmt: skip

    def run(self) -> dict[str, Any]:
        from tqdm.auto import tqdm

        cfg, info, device = self.cfg, self.info, self.device
        self.resume()
        self.open_log()
        ddp = self.step_mod
        if info.enabled and info.world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ddp = DDP(self.step_mod, device_ids=[device.index] if device.type == "cuda" else None)
        fams = getattr(self.data_cfg, "families", None)
        held_out = None
        if fams:
            from opformer_mf.synthetic.objects import HELD_OUT_FAMILY

            held_out = HELD_OUT_FAMILY if HELD_OUT_FAMILY not in fams else None
        self.validators = (make_validators(cfg, self.size, self.run_dir, device, self.amp, fams, held_out)
                           if info.is_main and cfg.val_every > 0 else [])  # fmt: skip
        if info.enabled and info.world > 1:
            dist.barrier()
        loader, _ = _make_loader(cfg, self.stream["seed"], device, self.start - self.stream["start_step"])
        it = iter(loader)
        amp_ctx = (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if self.amp else nullcontext
        bar = tqdm(total=cfg.steps, initial=self.start, desc="train", disable=not (cfg.progress and info.is_main),
                   unit="step", dynamic_ncols=True)  # fmt: skip
        self.model.train()
        acc: dict[str, Tensor] = {}  # sums on the device: no host sync per step
        n_log, t_log = 0, time.perf_counter()
        step, stop = self.start, False
        if self.validators and step == 0:
            self.validate(0)  # the untrained baseline
        self.t_loop = t_job = time.perf_counter()
        while step < cfg.steps and not stop:
            batch = next(it)
            check_template_masks(batch["tmpl_fg"])  # on the CPU copy: no sync
            batch["tmpl_pack"] = pack_template_patches(batch["tmpl_fg"])  # the foreground patches the step works on
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            with amp_ctx():
                loss, parts = ddp(batch)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            clip = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
            parts["grad_norm"] = torch.nn.utils.clip_grad_norm_(self.model.parameters(), clip).detach()
            self.opt.step()
            stop = self._should_stop(t_job)
            self.sched.step()
            step += 1
            stop = stop or (cfg.job_steps is not None and step - self.start >= cfg.job_steps)
            self.samples_seen += cfg.batch * info.world
            n_log += 1
            for k, v in parts.items():
                v = v.detach().to(device=device, dtype=torch.float64)
                acc[k] = acc[k] + v if k in acc else v
            bar.update(1)
            if step % cfg.log_every == 0 or step == cfg.steps:
                self._log_line(step, acc, n_log, time.perf_counter() - t_log, bar)
                acc, n_log, t_log = {}, 0, time.perf_counter()
            if self.validators and (step % cfg.val_every == 0 or step == cfg.steps or stop):
                self.validate(step)  # also when a time budget stops the run: the exported model's numbers
            if info.is_main and (step % (10 * cfg.log_every) == 0 or (self.validators and step % cfg.val_every == 0)):
                draw_plot(self.run_dir / "plot.png", self.history, f"({cfg.model_preset}, {self.size} px)")
            if step % cfg.ckpt_every == 0 or step == cfg.steps or stop:
                self.save(step)
            if info.enabled and info.world > 1 and cfg.val_every > 0 and step % cfg.val_every == 0:
                dist.barrier()  # the others wait for rank 0's validation
        bar.close()
        del it, loader  # stops the DataLoader workers
        return self.finish(step, stopped_early=step < cfg.steps, job_s=time.perf_counter() - t_job)

    def finish(self, step: int, stopped_early: bool, job_s: float) -> dict[str, Any]:
        from opformer_mf.estimator.checkpoint import weights_fingerprint

        cfg, info = self.cfg, self.info
        fp = weights_fingerprint(self.model)
        fps = info.all_gather(fp)
        in_sync = all(f == fps[0] for f in fps)
        if cfg.write_rank_hashes:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.run_dir / f"rank_hash_{info.rank}.txt", fp + "\n")
        summary = {"steps": step, "start_step": self.start, "stopped_early": stopped_early, "world_size": info.world,
                   "ranks_in_sync": in_sync, "parameters": count_parameters(self.model),
                   "trained_parameters": count_parameters(self.model, trainable_only=True),
                   "seconds": time.perf_counter() - self.t_start, "job_train_seconds": job_s,
                   "train_minutes_total": self.elapsed() / 60.0, "samples": self.samples_seen,
                   "last_val": self.last_val, "data_stream": self.stream,
                   "final_loss": next((r["loss"] for r in reversed(self.history) if "loss" in r), None)}  # fmt: skip
        if info.is_main:
            draw_plot(self.run_dir / "plot.png", self.history, f"({cfg.model_preset}, {self.size} px)")
            atomic_write_json(self.run_dir / "summary.json", summary, indent=1)
            mf = self.run_dir / "model.safetensors"
            size_mb = mf.stat().st_size / 1e6 if mf.is_file() else 0
            print(f"train: {step} steps ({step - self.start} this job, {self.samples_seen} samples, world "
                  f"{info.world}) in {summary['seconds']:.1f} s; final loss {summary['final_loss']}; ranks in sync: "
                  f"{in_sync}; model {mf} ({size_mb:.1f} MB); "
                  + (", ".join(f"{k} {v:.3f}" for k, v in self.last_val.items())
                     if self.last_val else "no validation"))  # fmt: skip
        return summary


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(
        prog="opformer-mf train",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train the OPFormer estimator on data made by `opformer-mf train-data`.\n\n"
        "Each sample is one synthetic crop, K templates of its object (the nearest views plus random others)\n"
        "and the patch correspondences between them (estimator/training/supervision.py); the loss is the paper's two\n"
        "focal contrastive terms (estimator/training/loss.py). AdamW, linear warm-up + cosine, bf16 autocast on CUDA,\n"
        "gradient clipping, resumable checkpoints, validation on unseen objects. The same command runs on the\n"
        "CPU, one GPU, or several under torchrun (DistributedDataParallel: NCCL on CUDA, gloo on CPU).",
        epilog="""examples:
  # data: 200 procedural objects x 162 templates, 4000 scenes at 224 px (GPU: EGL NVIDIA; CPU: llvmpipe)
  opformer-mf train-data --out data/train224 --objects 200 --images 4000 --size 224 --workers 16
  # train the small preset (ViT from scratch, < 15 MB as float16) on one GPU for 10 minutes at most
  opformer-mf train --data data/train224 --out runs/small --model-preset small --batch 32 \\
      --lr 5e-4 --warmup 300 --steps 100000 --max-minutes 10 --time-schedule --workers 12
  # the same on 4 GPUs
  torchrun --nproc-per-node=4 -m opformer_mf.estimator.train --data data/train224 --out runs/small4 --batch 16
  # CPU smoke run
  opformer-mf train --data data/tiny --out runs/tiny --model-preset tiny --steps 50 --device cpu

  # a run longer than one GPU job: 4 minutes per job, 12 in all, compact state to carry to the next machine
  opformer-mf train --data d224 --out runs/c --max-minutes 12 --job-minutes 4 \\
      --time-schedule --state-precision compact --resume-from carried/state

run folder: state/ (resumable state), model.safetensors (load with
opformer_mf.estimator.checkpoint.load_model), metrics.jsonl, plot.png, config.json, summary.json.
A rerun with the same --out continues from state/ (--no-resume starts over).""",
    )  # fmt: skip
    _data_args(p, d)
    _schedule_args(p, d)
    _model_args(p, d)
    _validation_args(p, d)
    _device_args(p, d)
    return p


def _data_args(p: argparse.ArgumentParser, d: TrainConfig) -> None:
    g = p.add_argument_group("data and run folder")
    g.add_argument("--data", required=True, help="training-data folder (index.json, templates/, shards/)")
    g.add_argument("--out", default=d.out, help=f"run folder for checkpoints, logs and the model (default {d.out})")
    g.add_argument("--online", action="store_true", help="render samples on the fly in the DataLoader workers "
                   "(uses the data folder's objects and templates, not its shards)")  # fmt: skip
    g.add_argument("--workers", type=int, default=d.workers,
                   help=f"DataLoader workers per process (default {d.workers})")
    g.add_argument("--augment", type=float, default=d.augment, help="strength of the colour / blur / resolution / "
                   f"noise augmentation of the crops, 0 = off (default {d.augment})")  # fmt: skip


def _schedule_args(p: argparse.ArgumentParser, d: TrainConfig) -> None:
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
    g.add_argument("--job-minutes", type=float, default=None, help="stop THIS job after this much training time "
                   "(state and model written); the next job resumes (--max-minutes is the whole run's "
                   "budget)")  # fmt: skip
    g.add_argument("--job-steps", type=int, default=None, help="stop THIS job after this many steps (the schedule "
                   "still spans --steps)")  # fmt: skip


def _model_args(p: argparse.ArgumentParser, d: TrainConfig) -> None:
    g = p.add_argument_group("model and loss")
    g.add_argument("--model-preset", choices=("tiny", "small", "large"), default=d.model_preset,
                   help="tiny: tests (0.26 M params); small: ViT-192x6 from scratch + d=144 (5.8 M, 11 MiB fp16); "
                   "large: the paper, frozen DINOv2 ViT-L + d=576 (needs --backbone-weights) "
                   f"(default {d.model_preset})")  # fmt: skip
    g.add_argument("--vit-depth", type=int, default=None, help="override the preset's ViT depth (a deeper variant "
                   "of the small preset)")  # fmt: skip
    g.add_argument("--backbone-weights", default=None, help="local DINOv2 / timm ViT checkpoint (frozen by default)")
    g.add_argument("--init-weights", default=None, help="start from this model.safetensors (same --model-preset; "
                   "fresh optimizer and warm-up): continues a run whose training state is elsewhere")  # fmt: skip
    g.add_argument("--continue-run", action="store_true", help="with --init-weights: carry on the run that wrote "
                   "it (step count, training minutes and schedule from the file's metadata; the optimizer's "
                   "moments rebuilt over a re-warm-up of --warmup steps): a fresh machine continues from committed "
                   "weights")  # fmt: skip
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
                   "similarity that matching uses (3x fewer loss evaluations); last: last layer only "
                   "(default each)")  # fmt: skip
    g.add_argument("--tol-factor", type=float, default=d.tol_factor, help="positive pairs: 3D distance < this x the "
                   f"larger patch footprint (mm) of crop and template (default {d.tol_factor})")  # fmt: skip


def _validation_args(p: argparse.ArgumentParser, d: TrainConfig) -> None:
    g = p.add_argument_group("validation, state, logging")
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
    g.add_argument("--val-heldout-objects", type=int, default=d.val_heldout_objects, help="objects of the held-out "
                   "shape family in a second validation set (heldout/ metrics; 0 = none)")  # fmt: skip
    g.add_argument("--val-workers", type=int, default=d.val_workers, help="render processes for the validation sets")
    g.add_argument("--ckpt-every", type=int, default=d.ckpt_every, help=f"save the state every N steps (default "
                   f"{d.ckpt_every})")  # fmt: skip
    g.add_argument("--log-every", type=int, default=d.log_every, help=f"metrics line every N steps (default "
                   f"{d.log_every})")  # fmt: skip
    g.add_argument("--resume", action=argparse.BooleanOptionalAction, default=d.resume,
                   help="continue from <out>/state when it exists, else from --resume-from (default on)")  # fmt: skip
    g.add_argument("--resume-from", default=None, help="a state folder from another job / machine, used when "
                   "<out>/state does not exist yet")  # fmt: skip
    g.add_argument("--state-precision", choices=("full", "compact"), default=d.state_precision,
                   help="full: float32 (exact resume); compact: float16 weight matrices + bfloat16 moments, half the "
                   "size, to carry between machines; files <= 15 MiB either way (default full)")  # fmt: skip
    g.add_argument("--export-dtype", choices=("float16", "bfloat16", "float32"), default=d.export_dtype,
                   help=f"float type of model.safetensors (default {d.export_dtype})")  # fmt: skip
    g.add_argument("--write-rank-hashes", action="store_true", help="each rank writes rank_hash_<r>.txt, the "
                   "fingerprint of its weights at the end (checks DDP keeps ranks identical)")  # fmt: skip
    g.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def _device_args(p: argparse.ArgumentParser, d: TrainConfig) -> None:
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


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """TrainConfig from :func:`build_parser`'s namespace (every option is named after its field)."""
    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if hasattr(args, f.name)}
    kw["lambdas"] = tuple(args.lambdas)
    kw["progress"] = not args.no_progress
    return TrainConfig(**kw)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rank = int(os.environ.get("RANK", 0))
    logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING,
                        format=f"%(levelname)s [rank {rank}] %(name)s: %(message)s")  # fmt: skip
    train(config_from_args(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
