"""Training configuration: one dataclass whose defaults make a small working run (see ``loop.build_parser``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from opformer_mf.estimator.training.supervision import DEFAULT_TOL_FACTOR

__all__ = ["TrainConfig"]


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
    vit_depth: int | None = None  # override the preset's ViT depth (architecture variants of the small preset)
    backbone_weights: str | None = None  # local DINOv2 / timm checkpoint (large preset)
    init_weights: str | None = None  # model.safetensors to start from (fresh optimizer); ignored when resuming
    # with init_weights: continue the run that wrote that file (its step count and training minutes, from the file's
    # metadata), the optimizer's moments rebuilt over a re-warm-up of `warmup` steps
    continue_run: bool = False
    train_backbone: bool | None = None  # None: train it iff it is not loaded from --backbone-weights
    templates_per_step: int = 8  # K
    near_templates: int | None = None  # among K: views nearest the crop's viewpoint (default ceil(K / 2))
    tau: float = 0.01
    gamma: float = 1.0
    lambdas: tuple[float, float] = (1.0, 1.0)
    tol_factor: float = DEFAULT_TOL_FACTOR
    loss_layers: str = "each"  # each | concat | last (see TrainStep)
    batched: bool = True  # encoder + decoder of the whole batch in one pass (estimator.model.per_sample_descriptors)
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
    val_heldout_objects: int = 0  # objects of the held-out shape family in a second validation set (0 = none)
    val_workers: int = 1  # render processes making the validation sets (first run only)
    ckpt_every: int = 500
    log_every: int = 10
    seed: int = 0
    resume: bool = True
    resume_from: str | None = None  # a state folder elsewhere (carried from another machine) when <out>/state is absent
    state_precision: str = "full"  # full (float32, exact resume) | compact (float16 weights, bfloat16 moments)
    job_minutes: float | None = None  # stop THIS process after this much training time (state saved); see max_minutes
    job_steps: int | None = None  # stop THIS process after this many steps (state saved; the schedule keeps --steps)
    max_minutes: float | None = None  # stop (state + export) after this much training wall time, summed over resumes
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
        if self.state_precision not in ("full", "compact"):
            raise ValueError(f"state_precision must be full or compact, got {self.state_precision!r}")
        if self.steps < 1 or self.batch < 1 or self.templates_per_step < 1:
            raise ValueError("steps, batch and templates_per_step must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

