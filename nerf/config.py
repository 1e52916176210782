"""``NerfConfig``: every knob of NeRF onboarding, with presets, and ``resolve_preset`` for the machine at hand.

Presets (``NerfConfig.preset(name, **overrides)``). The GPU presets share one recipe (the dataclass defaults): 512
marching steps across the box diagonal, the lr held for the first half of the run (steps or ``max_seconds``), then
decayed, distortion loss 0.1, our sampler (Triton kernels, CUDA-graph steps), 2^18-ray render chunks; they differ in
their budget only, so a longer preset is never worse than a shorter one at its own budget (BENCHMARKS.md has a curve
per preset):
    fast     - 2000 steps (seconds on a GPU).
    default  - 5000 steps.
    quality  - 20000 steps of 2^19 samples.
CPU presets (small grid and batches: a GPU preset's step takes seconds on a CPU):
    cpu      - what onboarding picks on a machine without CUDA: tiny's network, 1000 steps.
    tiny     - tests and debugging (64 px views): 400 steps, 6 levels, 2^14 table, N_max 128, 64^3 occupancy, 128
               marching steps, 4096 samples per batch.
Geometry is in the normalised frame (object inside the unit sphere, grid over [-1, 1]^3), so no knob depends on
the object's size in mm.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

__all__ = ["NerfConfig", "PRESETS", "ARCH_FIELDS", "CPU_PRESET", "GPU_PRESETS", "resolve_preset",
           "seconds_per_step"]

CPU_PRESET = "cpu"  # the preset a machine without CUDA gets when none is named
GPU_PRESET = "fast"  # and one with CUDA
GPU_PRESETS = ("fast", "default", "quality")


@dataclass
class NerfConfig:
    preset_name: str = "default"  # which preset this config started from (informational)
    steps: int = 5000
    max_seconds: float | None = None  # training wall-clock budget (loop time over resumes; None: off), see train_nerf
    # a budget never stops a run before this many steps (train_nerf fails before training when it cannot hold them):
    # fewer leave the occupancy grid and the object frame unsettled
    min_steps: int = 500
    seed: int = 0
    device: str = "auto"  # "auto" (cuda if available), "cpu", "cuda", "cuda:1", ...

    # hash grid + MLPs (Instant-NGP)
    n_levels: int = 16
    n_features_per_level: int = 2
    log2_hashmap_size: int = 19
    base_resolution: int = 16
    max_resolution: float = 2048.0  # finest grid resolution over [-1, 1]^3 (Instant-NGP: 2048 * bound, bound = 1)
    hidden_dim: int = 64
    geo_feat_dim: int = 16
    sh_degree: int = 4
    hashgrid_backend: str = "auto"  # auto | torch | triton | tcnn

    # marching / rendering
    render_steps: int = 512  # steps across the box diagonal: step size = 2 sqrt(3) / render_steps
    cone_angle: float = 0.0
    early_stop_eps: float = 1e-4
    alpha_thre: float = 0.0
    sampler: str = "torch"  # torch (ours: Triton kernels and CUDA-graph steps on CUDA) | nerfacc | auto (nerfacc
    # on CUDA when usable); ours is the default, nerfacc's marching runs eagerly and converged lower (BENCHMARKS.md)
    # Our sampler's early termination: occupied samples per ray in its first round, when training and when rendering.
    # A round costs host time (a sync and its launches) more than density evaluations on a GPU, so a training batch
    # (~40k rays) is best done in one round, while a 420 px render (more points per round) is fastest with a small
    # first round (BENCHMARKS.md). The kept samples do not depend on either.
    march_first_round: int = 128
    render_first_round: int = 32
    march_kernel: str = "auto"  # our sampler's kernels: auto (Triton for CUDA tensors when installed) | torch | triton

    # occupancy grid + visual hull
    occ_resolution: int = 128
    occ_update_every: int = 16
    occ_warmup_steps: int = 256
    occ_threshold: float = 0.01
    occ_decay: float = 0.95
    hull_dilate_px: float = 2.0
    hull_tolerance: float = 0.05  # a cell survives if outside the (dilated) mask in at most this fraction of views
    hull_pad: float = 1.1  # work-frame radius = hull bounding-sphere radius * pad

    # rays per batch: adapted so that a batch holds about target_samples samples (Instant-NGP)
    target_samples: int = 2**18
    init_rays: int = 4096
    min_rays: int = 256
    max_rays: int = 2**16
    fg_fraction: float = 0.6  # share of rays from mask pixels; the rest from a background band around the mask
    band_rel: float = 0.3  # band width = max(band_min_px, band_rel * sqrt(mask area in px))
    band_min_px: float = 4.0
    # Views with known backgrounds (a capture's derived masks come with the layered scene's table and room): within
    # this many px of a mask's boundary, either side, the target is the pixel's real colour over that background
    # instead of "object" or "empty", so the silhouette comes from the images where a derived mask is least sure.
    edge_band_px: float = 1.0  # best of 0-3 px on snapped derived masks (BENCHMARKS.md, phone capture)
    pixel_jitter: bool = True

    # loss + optimiser
    opacity_loss_weight: float = 0.1  # BCE(opacity, mask)
    distortion_loss_weight: float = 0.1  # mip-NeRF 360 distortion (t in the normalised frame): no fog or floaters
    lr: float = 1e-2
    lr_warmup_steps: int = 100
    lr_final_factor: float = 0.05  # exponential decay from lr to lr * factor over the run ...
    # ... starting at this fraction of it (steps or time budget): a hash grid under-fits at a low lr, so a short
    # budget must not spend its first half decaying (BENCHMARKS.md, NeRF onboarding)
    lr_decay_start: float = 0.5
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-15
    mlp_weight_decay: float = 1e-6
    amp: bool = True  # fp16 autocast + grad scaling on CUDA (ignored on CPU)
    cuda_graphs: bool = True  # CUDA: replay the field + loss + backward half of a step as CUDA graphs (step_graph.py)

    # camera refinement (camera_opt.py): per-view SE(3) + shared principal point / focal corrections, trained with
    # the field. "auto": on when the views' poses are estimated (PosedViews.poses_estimated: phone capture, COLMAP,
    # transforms.json), off for given poses (BOP onboarding); "on" / "off" force it.
    camera_opt: str = "auto"
    camera_opt_lr: float = 2e-2  # Adam step, px of image motion (every correction is parametrised in px)
    camera_opt_reg: float = 1e-4  # L2 on the corrections (px^2), next to the per-ray colour MSE
    camera_opt_intrinsics: bool = True  # also the shared principal point and focal length
    # L2 weight of the focal correction (px^2), times camera_opt_reg: firm, since a focal drift is a scale error of
    # every template (held as loosely as the principal point, it made objects too large: BENCHMARKS.md)
    camera_opt_focal_hold: float = 100.0
    # The visual hull is carved before the cameras are corrected: while refining them, each mask is dilated by this
    # fraction of the image's larger side (at least hull_dilate_px), so a pose that is a few px off carves nothing
    # of the object (BENCHMARKS.md, pose noise at 512 px)
    camera_opt_hull_dilate: float = 0.012
    # ... and at this fraction of the run, once the cameras have settled, the hull is carved again from the refined
    # cameras with hull_dilate_px, so the loose first hull leaves no floaters (0: never)
    camera_opt_recarve: float = 0.5
    # BARF's coarse-to-fine while refining cameras: the hash grid's levels above the first camera_opt_c2f_levels
    # fade in one after another until this fraction of the run (0: all levels from the start); with pose noise it
    # gave the best geometry, at some training time (BENCHMARKS.md)
    camera_opt_c2f_levels: int = 4
    camera_opt_c2f_end: float = 0.5

    # logging / checkpoints
    log_every: int = 100
    checkpoint_every: int = 2000  # 0: only the final one (only with out_dir)
    keep_checkpoints: int = 2

    # inference
    render_chunk_rays: int = 3 * 2**18  # rays marched per render call; small views are stacked up to it
    frame_resolution: int = 128  # density grid of estimate_object_frame

    extra: dict = field(default_factory=dict)  # free-form notes carried into checkpoints

    def __post_init__(self) -> None:
        self.betas = tuple(self.betas)  # type: ignore[assignment]
        for name in ("steps", "render_steps", "occ_resolution", "target_samples", "init_rays", "min_rays", "max_rays",
                     "march_first_round", "render_first_round"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"NerfConfig.{name} must be positive, got {getattr(self, name)}")
        if self.min_steps < 0:
            raise ValueError(f"NerfConfig.min_steps must be >= 0, got {self.min_steps}")
        if self.max_seconds is not None and not (math.isfinite(self.max_seconds) and self.max_seconds > 0):
            raise ValueError(f"NerfConfig.max_seconds must be positive (or None), got {self.max_seconds}")
        if not 0.0 <= self.lr_decay_start < 1.0:
            raise ValueError(f"NerfConfig.lr_decay_start must be in [0, 1), got {self.lr_decay_start}")
        if not 0.0 < self.fg_fraction <= 1.0:
            raise ValueError(f"NerfConfig.fg_fraction must be in (0, 1], got {self.fg_fraction}")
        if self.sampler not in ("auto", "torch", "nerfacc"):
            raise ValueError(f"NerfConfig.sampler must be auto|torch|nerfacc, got {self.sampler!r}")
        if self.march_kernel not in ("auto", "torch", "triton"):
            raise ValueError(f"NerfConfig.march_kernel must be auto|torch|triton, got {self.march_kernel!r}")
        if not 0.0 <= self.camera_opt_recarve < 1.0:
            raise ValueError(f"NerfConfig.camera_opt_recarve must be in [0, 1), got {self.camera_opt_recarve}")
        if not 0.0 <= self.camera_opt_c2f_end <= 1.0:
            raise ValueError(f"NerfConfig.camera_opt_c2f_end must be in [0, 1], got {self.camera_opt_c2f_end}")
        if self.camera_opt not in ("auto", "on", "off"):
            raise ValueError(f"NerfConfig.camera_opt must be auto|on|off, got {self.camera_opt!r}")
        if self.hashgrid_backend not in ("auto", "torch", "triton", "tcnn"):
            raise ValueError(
                f"NerfConfig.hashgrid_backend must be auto|torch|triton|tcnn, got {self.hashgrid_backend!r}"
            )

    @property
    def step_size(self) -> float:
        return 2.0 * math.sqrt(3.0) / self.render_steps

    @classmethod
    def preset(cls, name: str = "default", **overrides) -> "NerfConfig":
        if name not in PRESETS:
            raise ValueError(f"NerfConfig: unknown preset {name!r}; choose from {sorted(PRESETS)}")
        return cls(**{"preset_name": name, **PRESETS[name], **overrides})

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NerfConfig":
        """The config of a checkpoint or nerf.pt; fields of removed features (``RETIRED_FIELDS``) are dropped."""
        known = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k not in RETIRED_FIELDS}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"NerfConfig: unknown fields {sorted(unknown)}")
        return cls(**d)


_TINY = dict(
    steps=400, march_first_round=16, render_first_round=16, n_levels=6, log2_hashmap_size=14, max_resolution=128.0,
    occ_resolution=64, render_steps=128, target_samples=4096, init_rays=1024, min_rays=128, max_rays=4096,
    occ_warmup_steps=64, lr=2e-2, lr_warmup_steps=20, lr_final_factor=0.3, lr_decay_start=0.0, log_every=25,
    checkpoint_every=0, camera_opt_lr=3e-2, camera_opt_c2f_levels=2, min_steps=100, render_chunk_rays=2**13,
    frame_resolution=64,
)  # fmt: skip

PRESETS: dict[str, dict] = {
    "fast": dict(steps=2000),
    "default": dict(),
    "quality": dict(steps=20000, target_samples=2**19, max_rays=2**17, min_steps=1000),
    "cpu": dict(_TINY, steps=1000, min_steps=200, checkpoint_every=250),
    "tiny": _TINY,
}

# Fields of removed features that older checkpoints and nerf.pt files still carry (the unmasked prototype's
# background field): ignored when loading.
RETIRED_FIELDS = frozenset({"bg_n_levels", "bg_log2_hashmap_size", "bg_max_resolution", "bg_hidden_dim", "bg_inner",
                            "bg_samples", "bg_far_rel"})

# Fields that define the network and frame: a checkpoint can only be resumed with the same values.
ARCH_FIELDS = (
    "n_levels", "n_features_per_level", "log2_hashmap_size", "base_resolution", "max_resolution", "hidden_dim",
    "geo_feat_dim", "sh_degree", "occ_resolution", "hull_dilate_px", "hull_tolerance", "hull_pad",
    "camera_opt_hull_dilate",
)  # fmt: skip


def seconds_per_step(config: NerfConfig, device: str | torch.device = "cpu", points: int = 4096) -> float:
    """Measured estimate of one training step of ``config`` on ``device``: the field's forward + backward on
    ``points`` random points, timed once after a warm-up and scaled to ``target_samples``; the step's other work
    (marching, compositing, the optimiser) is about as much again on a CPU, hence the factor 2. Costs well under a
    second for the GPU presets on a CPU."""
    import time  # noqa: PLC0415

    import torch  # noqa: PLC0415

    from .field import NerfField  # noqa: PLC0415  (config is imported by the field's users; no cycle at import)

    dev = torch.device(device)
    c = config
    backend = "torch" if dev.type == "cpu" else c.hashgrid_backend
    f = NerfField(c.n_levels, c.n_features_per_level, c.log2_hashmap_size, c.base_resolution, c.max_resolution,
                  c.hidden_dim, c.geo_feat_dim, c.sh_degree, backend=backend).to(dev)  # fmt: skip
    n = min(points, c.target_samples)
    g = torch.Generator(device=dev).manual_seed(0)
    x = torch.rand(n, 3, device=dev, generator=g) * 2.0 - 1.0
    d = torch.nn.functional.normalize(torch.randn(n, 3, device=dev, generator=g), dim=-1)
    took = 0.0
    for _ in range(2):  # the first call allocates (and on CUDA compiles)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t = time.perf_counter()
        sigma, rgb = f(x, d)
        (sigma.sum() + rgb.sum()).backward()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        took = time.perf_counter() - t
    return 2.0 * took * c.target_samples / n


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def resolve_preset(name: str | None, device: str | torch.device = "auto", **overrides) -> tuple[NerfConfig, str]:
    """The preset to train with on ``device`` ("auto": CUDA when available) and a one-line message for the user.

    ``name=None``: ``CPU_PRESET`` without CUDA, ``GPU_PRESET`` with it; the message says which and, on a CPU, what
    it expects to take (steps x a measured seconds-per-step estimate). A GPU preset named on a CPU is returned as
    asked, with a message that starts "GPU preset" and gives the expected time, so that a caller can refuse unless
    the user insists (e.g. "use --preset fast explicitly"). ``overrides`` go to ``NerfConfig.preset``."""
    from opformer_mf.devices import resolve_device

    dev = resolve_device(device)
    chosen = name if name is not None else (GPU_PRESET if dev.type == "cuda" else CPU_PRESET)
    config = NerfConfig.preset(chosen, **{"device": str(dev), **overrides})
    if dev.type == "cuda":
        return config, f"NeRF preset {chosen!r} on {dev}" + (" (none given)" if name is None else "")
    s = seconds_per_step(config, dev)
    eta = f"{config.steps} steps x ~{s:.2g} s a step = ~{_duration(config.steps * s)}"
    if chosen in GPU_PRESETS:
        cpu = NerfConfig.preset(CPU_PRESET)
        cpu_eta = _duration(cpu.steps * seconds_per_step(cpu, dev))
        return config, f"GPU preset {chosen!r} on a CPU: expected {eta} (preset {CPU_PRESET!r}: ~{cpu_eta})"
    how = "no CUDA on this machine" if name is None else "as asked"
    return config, f"NeRF preset {chosen!r} on the CPU ({how}): expected {eta}"
