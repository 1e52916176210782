"""NeRF onboarding: ``train_nerf(views, config) -> NerfModel``.

``views`` is a ``PosedViews`` or any object with ``images`` (uint8 [N, H, W, 3], or a list of [H_i, W_i, 3]),
``masks`` (bool [N, H, W] or a list), ``K`` (float64 [N, 3, 3], or one [3, 3] when all images share a size),
``T_cam_from_obj`` (float64 [N, 4, 4], mm, OpenCV) and optionally ``names``. ``validate_views`` checks all of it
before any work starts (it is ``PosedViews.validate``; duck-typed views are wrapped into a PosedViews). An optional
``box`` ([2, 3] mm) replaces the visual hull as work frame and occupancy hull (see ``train_nerf``).

One training step: occupancy update (every ``occ_update_every`` steps), a batch of random rays over all views (about
``fg_fraction`` from mask pixels, the rest from a background band around the masks), marching with empty-space
skipping and early termination, the field on the packed samples, volume rendering, and the loss
    MSE(rgb + (1 - opacity) * bg, mask ? pixel : bg) + w * BCE(opacity, mask) [+ w_d * distortion]
with a random background colour bg per ray (so empty space must be transparent). Views with ``backgrounds`` (the
scene behind the object, e.g. a capture's layered mask field) change that within ``edge_band_px`` of each mask
boundary: there the target is the real pixel, bg that background, and no BCE, so a derived mask's uncertain edge is
settled by the images (except where an RGBA background's alpha is 0: nothing behind is known there, e.g. the table
under the object, and the mask is trusted). Adam (eps 1e-15), warm-up then exponential lr decay, fp16 autocast and
grad scaling on CUDA. The batch adapts its ray count to hold about ``target_samples`` samples (Instant-NGP). With
camera refinement (``camera_opt.py``) the rays come from the corrected cameras and the corrections train with the
field (their own lr, an L2 regulariser); the visual hull is carved from masks dilated for the cameras' error, and the
hash grid's fine levels fade in over the first part of the run (BARF's coarse-to-fine). On CUDA, everything after
marching (field, rendering, losses, the corrected rays, backward) replays as a CUDA graph per padded batch size
(``step_graph.py``, ``config.cuda_graphs``): the same math as the eager step, which the CPU runs. The hot path has no
``.item()``: the loss/PSNR are read every ``log_every`` steps; the marching's ``nonzero`` calls are its only syncs
(plus one per occupancy update, for the occupied region's bounds, and one at each eval callback and at the time
budget's end).

Checkpoints (``out_dir/checkpoints/step_XXXXXXX.pt``, every ``checkpoint_every`` steps and at the end, written
atomically, loaded with ``weights_only=True``) hold the model, optimiser, scaler, RNG, batch-size and camera-correction
state, so a resumed run continues exactly. The final model is ``out_dir/nerf.pt``
(``NerfModel.load``).

Time budget: with ``config.max_seconds`` training stops after that much loop time (set-up, compilation, checkpoints,
CUDA-graph captures and eval callbacks excluded; summed over resumes through the checkpoint), but never before
``config.min_steps``, writing the checkpoint of the step it reached. Compilation happens before the clock starts: on
CUDA a warm-up batch (forward and backward, no optimiser step, its own random stream) compiles the Triton kernels and
captures the first graph, and its timed repeat estimates the seconds per step, so a budget that cannot hold
``min_steps`` fails with ``BudgetError`` before training. The lr schedule (constant until ``lr_decay_start``, then
exponential decay) follows whichever of the step and time fractions is further, so a stopped run still ends at
``lr * lr_final_factor``. ``eval_at`` / ``on_eval`` call back at given training times (the clock is paused, and
synchronised with the GPU, around each call). The returned model carries ``train_stats`` (steps, seconds, samples,
``stage_seconds``, the camera report) and ``camera_refinement``.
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

from opformer_mf.devices import resolve_device
from opformer_mf.files import atomic_write_bytes
from opformer_mf.nocs import ObjectFrame
from opformer_mf.posed_views import PosedViews, PosedViewsError
from opformer_mf.posed_views import _as_list as _posed_as_list

from .adam import Adam
from .camera_opt import CameraCorrection
from .config import ARCH_FIELDS, PRESETS, NerfConfig
from .model import MODEL_FORMAT, NerfModel
from .rays import Cameras, PixelPool
from .rendering import distortion_loss
from .step_graph import StepBatch, StepGraphs
from .visual_hull import HullViews, carve, work_frame_and_hull
from .warmup import Warmup

__all__ = ["NerfConfig", "PRESETS", "train_nerf", "validate_views", "ViewsError", "BudgetError", "latest_checkpoint",
           "as_posed_views", "camera_opt_enabled"]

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
        source=str(getattr(views, "source", "") or ""), poses_estimated=bool(getattr(views, "poses_estimated", False)),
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


def _progress(step: int, steps: int, clock: dict | None) -> float:
    """The run's progress in [0, 1] at ``step`` of ``steps``: the step fraction or, with a time budget, the elapsed
    fraction ``clock["frac"]`` when that is further. The lr schedule, coarse-to-fine and the hull's second carving
    follow it."""
    frac = min(clock["frac"], 1.0) if clock is not None else 0.0
    return max(min(step, steps) / max(steps, 1), frac)


def _lr_lambda(config: NerfConfig, clock: dict | None = None):
    """Warm-up, then constant until ``lr_decay_start`` of the run's progress (:func:`_progress`) and exponential
    decay to ``lr_final_factor`` after it."""
    warm = max(config.lr_warmup_steps, 0)
    log_final = math.log(max(config.lr_final_factor, 1e-8))
    start = float(config.lr_decay_start)

    def f(step: int) -> float:
        w = min(1.0, (step + 1) / warm) if warm > 0 else 1.0
        return w * math.exp(log_final * max(_progress(step, config.steps, clock) - start, 0.0) / (1.0 - start))

    return f


C2F_STEPS = 256  # points of the coarse-to-fine schedule
RECARVE_MIN_KEPT = 0.5  # a second hull that keeps less of the first than this is a sign of cameras gone wrong


def coarse_to_fine_weights(n_levels: int, first: int, t: float) -> Tensor:
    """BARF's coarse-to-fine weights [n_levels] of hash-grid levels at t (0: start, >= 1: all levels): the
    ``first`` levels at 1, the others fading in one after another with a cosine ramp. Early on the cameras are
    fitted to a smooth field, which a pose error of a few pixels does not blur away as the fine levels would."""
    k = min(max(first, 1), n_levels)
    alpha = (n_levels - k) * min(max(t, 0.0), 1.0)
    lvl = torch.arange(n_levels, dtype=torch.float32)
    ramp = (alpha - (lvl - k)).clamp(0.0, 1.0)
    return torch.where(lvl < k, torch.ones(n_levels), 0.5 * (1.0 - torch.cos(math.pi * ramp)))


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


class BudgetError(ValueError):
    """The time budget (``max_seconds``) cannot hold the config's ``min_steps``; raised before training starts."""


def train_nerf(
    views,
    config: NerfConfig | None = None,
    out_dir: str | os.PathLike | None = None,
    resume: bool = True,
    progress: bool = True,
    box: np.ndarray | None = None,
    eval_at: Sequence[float] = (),
    on_eval: Callable[[NerfModel, dict], object] | None = None,
    warmup: Warmup | None = None,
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

    With camera refinement (``config.camera_opt``; "auto" follows ``views.poses_estimated``) the cameras are trained
    too (``camera_opt.py``): the model's ``camera_refinement`` holds the corrected cameras and the report (also in
    ``train_stats["cameras"]``); the field, and so the object frame and templates rendered from it, lives in the
    frame of the corrected cameras. ``train_stats["stage_seconds"]`` splits the call's wall time into set-up,
    compile (kernel warm-up and CUDA-graph captures, outside ``max_seconds``), train and checkpoints.
    Raises ``BudgetError`` before training when ``max_seconds`` cannot hold ``min_steps``.

    ``warmup``: a ``nerf.warmup.Warmup`` the caller started earlier (e.g. before reading the views), joined before
    the first kernel launch; what it did not finish by then counts as compile time. ``train_stats["setup_parts"]``
    splits the set-up (views, visual hull and model, optimiser, pixel pool).
    """
    t_call = time.perf_counter()
    run = _Run(views, config or NerfConfig(), out_dir, resume, box, warmup)
    if run.nothing_to_train():
        if warmup is not None:
            warmup.wait()
        return run.model
    run.prepare()
    run.stages["setup"] = time.perf_counter() - t_call
    s_per_step = run.warm_up()
    run.check_budget(s_per_step)
    run.loop(progress, eval_at, on_eval)
    return run.finish(t_call)


def camera_opt_enabled(config: NerfConfig, views) -> bool:
    """Whether ``train_nerf`` refines the cameras: ``config.camera_opt`` "on" / "off", or "auto": when the views say
    their poses were estimated (``PosedViews.poses_estimated``)."""
    if config.camera_opt == "auto":
        return bool(getattr(views, "poses_estimated", False))
    return config.camera_opt == "on"


class _Run:
    """One ``train_nerf`` call: its inputs, model, optimiser and loop state, set up in the order the call needs."""

    def __init__(self, views, config: NerfConfig, out_dir, resume: bool, box, warmup: Warmup | None = None) -> None:
        self.t_lap, self.setup_parts = time.perf_counter(), {}
        self.warmup = warmup
        box = None if box is None else check_box(box)
        if box is not None and _all_true_masks(views):
            raise NotImplementedError(
                "train_nerf: the views have no masks (all True). Derive them first with "
                "opformer_mf.nerf.object_masks.train_mask_field (as opformer-mf capture does without --masks) or give "
                "real masks"
            )
        validate_views(views)
        self.config, c = config, config
        self.images, self.masks, self.K, self.T, self.names = _view_arrays(views)
        self.backgrounds = _checked_backgrounds(views, self.images)
        self.dev = dev = resolve_device(c.device)
        self.fp = views_fingerprint(self.images, self.masks, self.K, self.T, box, self.backgrounds)
        self.out = Path(out_dir) if out_dir is not None else None
        self.stages: dict[str, float] = {}
        self.hull_views: HullViews | None = None
        self.lap("views")
        ckpt = self._model(views, resume, box)
        self.lap("hull_and_model")
        self.start = int(ckpt["step"]) if ckpt is not None else 0
        self.cams = Cameras.create(self.K, self.T, self.model.frame, dev)
        self.corr = self._camera_correction(views, ckpt)
        self.use_amp = dev.type == "cuda" and c.amp
        field = self.model.field
        groups = [
            {"params": [field.encoding.params], "weight_decay": 0.0, "lr": c.lr},
            {"params": field.mlp_parameters(), "weight_decay": c.mlp_weight_decay, "lr": c.lr},
        ]
        if self.corr is not None:
            groups.append({"params": self.corr.trainable(), "weight_decay": 0.0, "lr": c.camera_opt_lr})
        self.params = [p for g in groups for p in g["params"]]
        self.opt = Adam(groups, betas=c.betas, eps=c.eps)  # not torch.optim's: that imports torch._dynamo (seconds)
        self.clock = {"frac": 0.0}  # elapsed fraction of config.max_seconds (0 without a budget)
        self.lr_at = _lr_lambda(c, self.clock)  # step -> lr factor, set after each step for the next one
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp, init_scale=2.0**10)
        self.gen = torch.Generator(device=dev)
        self.gen.manual_seed(c.seed)
        self.n_rays = c.init_rays
        self.spr: float | None = None  # EMA of samples per ray
        self.prior_elapsed = 0.0  # training seconds of earlier runs of this out_dir
        self.paused = 0.0  # seconds of checkpoints, callbacks and graph captures inside the loop
        self.t_loop = _clock()
        self.done, self.n_samples, self.stopped_by = self.start, 0, "steps"
        self.compile_s, self.capture_s, self.checkpoint_s, self.warmup_waited = 0.0, 0.0, 0.0, 0.0
        self.hull_recarved = False  # camera_opt_recarve done (or given up), carried by the checkpoints
        if ckpt is not None:
            self._restore(ckpt)
        self.opt.set_lr_factor(self.lr_at(self.start))
        self.lap("optimiser")

    def lap(self, name: str) -> None:
        """Record the seconds since the last lap as set-up part ``name``."""
        t = time.perf_counter()
        self.setup_parts[name] = self.setup_parts.get(name, 0.0) + t - self.t_lap
        self.t_lap = t

    # ---------------------------------------------------------------------------------------------------------------
    def _model(self, views, resume: bool, box) -> dict | None:
        """Load the latest checkpoint of out_dir into ``self.model`` (returned), or build a new model (None)."""
        c, dev, out = self.config, self.dev, self.out
        ckpt, ckpt_path = None, latest_checkpoint(out) if (out is not None and resume) else None
        if ckpt_path is not None:
            ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
            _check_resumable(ckpt, ckpt_path, c, self.fp)
            model = NerfModel.from_payload(ckpt, str(ckpt_path))
            if (model.box is None) != (box is None):
                had = "with" if model.box is not None else "without"
                raise ValueError(f"{ckpt_path}: checkpoint was trained {had} a box; use another out_dir or "
                                 "resume=False")
            model.config = c
            self.model = model.to(dev)
            self.ckpt_path = ckpt_path
            log.info("resuming from %s (step %d)", ckpt_path, ckpt["step"])
            return ckpt
        if box is not None:
            frame, hull = box_frame_and_hull(box, c.occ_resolution, dev)
        else:
            self.hull_views = HullViews.from_masks(self.masks, self.K, self.T, dev)  # the pixel pool's distances too
            dilate = c.hull_dilate_px
            if camera_opt_enabled(c, views):  # the cameras may be off by a few px: carve none of the object
                dilate = max(dilate, c.camera_opt_hull_dilate * max(max(m.shape) for m in self.masks))
            frame, hull = work_frame_and_hull(
                self.masks, self.K, self.T, self.names, c.occ_resolution, dev, dilate_px=dilate,
                tolerance=c.hull_tolerance, pad=c.hull_pad, hull_views=self.hull_views,
            )  # fmt: skip
        with torch.random.fork_rng(devices=[]):  # seeded init without touching the caller's global RNG
            torch.manual_seed(c.seed)
            self.model = NerfModel(c, frame, hull.cpu(), box=box).to(dev)
        return None

    def _camera_correction(self, views, ckpt: dict | None) -> CameraCorrection | None:
        on = camera_opt_enabled(self.config, views)
        if ckpt is not None and ("camera_opt" in ckpt) != on:
            raise ValueError(f"{self.ckpt_path}: checkpoint was trained {'with' if not on else 'without'} camera "
                             "refinement; use another out_dir, resume=False, or the same camera_opt")  # fmt: skip
        if not on:
            return None
        corr = CameraCorrection(self.cams, self.K, intrinsics=self.config.camera_opt_intrinsics)
        if ckpt is not None:
            corr.load_state_dict(ckpt["camera_opt"])
        return corr.to(self.dev)

    def _restore(self, ckpt: dict) -> None:
        """Optimiser, schedule clock, scaler, RNG and batch-size state of a checkpoint (an exact continuation; the
        lr follows from the step and the clock). The optimiser state may be a torch.optim.Adam's (older
        checkpoints): the layout and the numerics are the same."""
        c, dev, budget = self.config, self.dev, self.config.max_seconds
        tr = ckpt["trainer"]
        self.prior_elapsed = float(tr.get("elapsed_s", 0.0))
        self.clock["frac"] = self.prior_elapsed / budget if budget else 0.0
        try:
            self.opt.load_state_dict(ckpt["optimizer"])
        except ValueError as e:
            raise ValueError(f"{self.ckpt_path}: {e}; use another out_dir or resume=False") from e
        if self.use_amp and ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        if tr.get("device", dev.type) == dev.type:
            self.gen.set_state(ckpt["rng"])
        else:  # generator states are per device type: the continuation is then not bit-exact
            log.warning("checkpoint RNG is from a %s run; reseeding the %s generator", tr["device"], dev.type)
            self.gen.manual_seed(c.seed + self.start)
        self.n_rays = int(tr["n_rays"])
        self.hull_recarved = bool(tr.get("hull_recarved", False))
        spr = tr["samples_per_ray"]
        self.spr = None if spr is None or spr < 0 else float(spr)

    def elapsed(self) -> float:
        """Training seconds over every run of this out_dir."""
        return self.prior_elapsed + (_clock() - self.t_loop) - self.paused

    def checkpoint(self, step: int) -> None:
        if self.out is None:
            return
        t_ck, t_wall, seconds = _clock(), time.perf_counter(), self.elapsed()
        payload = self.model.payload()
        payload.update(
            format=CKPT_FORMAT, step=step, optimizer=self.opt.state_dict(), scaler=self.scaler.state_dict(),
            rng=self.gen.get_state(), views_fingerprint=self.fp,
            trainer={"n_rays": self.n_rays, "samples_per_ray": -1.0 if self.spr is None else self.spr,
                     "device": self.dev.type, "elapsed_s": seconds, "hull_recarved": self.hull_recarved},
        )  # fmt: skip
        if self.corr is not None:
            payload["camera_opt"] = self.corr.state_dict()
        path = _save_checkpoint(self.out, step, payload, self.config.keep_checkpoints)
        self.paused += _clock() - t_ck  # checkpoints are not training time
        self.checkpoint_s += time.perf_counter() - t_wall
        log.debug("checkpoint %s", path)

    def nothing_to_train(self) -> bool:
        """True (and the model finished as it is) when the checkpoint already holds the steps or the time."""
        c, budget = self.config, self.config.max_seconds
        self.model.train_stats = {"steps": self.start, "seconds": self.prior_elapsed, "samples": 0,
                                  "stopped_by": "steps"}  # fmt: skip
        time_spent = budget is not None and self.prior_elapsed >= budget and self.start >= min(c.min_steps, c.steps)
        if not (self.start >= c.steps or time_spent):
            return False
        log.info("checkpoint is at step %d (%.1f s): nothing to train (%d steps, budget %s s)", self.start,
                 self.prior_elapsed, c.steps, budget)  # fmt: skip
        self.model.train_stats["stopped_by"] = "steps" if self.start >= c.steps else "time"
        self._refined_cameras()
        self.model.eval()
        return True

    # ---------------------------------------------------------------------------------------------------------------
    def prepare(self) -> None:
        """Training pixels, renderer, the loss's config and (CUDA) the step's graphs."""
        c, dev = self.config, self.dev
        hv, self.hull_views = self.hull_views, None
        self.pool = PixelPool.build(self.images, self.masks, dev, band_rel=c.band_rel, band_min_px=c.band_min_px,
                                    backgrounds=self.backgrounds, edge_px=c.edge_band_px,
                                    outside=None if hv is None else hv.dist)  # fmt: skip
        # Carving the hull again from the refined cameras (camera_opt_recarve): not with a box, and not when a
        # resumed run did it already (the checkpoint's grid holds the second hull).
        self.recarve_at, self.recarve_hv = None, None
        if self.corr is not None and c.camera_opt_recarve > 0.0 and self.model.box is None \
                and not self.hull_recarved:  # fmt: skip
            self.recarve_at = c.camera_opt_recarve
            self.recarve_hv = hv if hv is not None else HullViews.from_masks(self.masks, self.K, self.T, dev)
        del hv
        self.lap("pixels")
        self.renderer = self.model.renderer()
        self.renderer.resolved_sampler()
        self.model.field.encoding.resolved_backend(dev)
        self.loss_cfg = c
        if self.pool.edge is not None and c.distortion_loss_weight > 0:
            # Derived masks with known backgrounds (a capture): the distortion loss works against the edge band's
            # colour-over-background targets (BENCHMARKS.md: 1-2 dB held-out on the CPU orbit).
            log.info("NeRF: distortion loss off (edge band of %.3g px on derived masks)", c.edge_band_px)
            self.loss_cfg = dataclasses.replace(c, distortion_loss_weight=0.0)
        self.cameras = None if self.corr is None else (self.corr, self.cams)
        # Coarse-to-fine: the weights of C2F_STEPS + 1 points of the schedule, on the device, so that a step's update
        # is a device copy (a host tensor would be a sync per step); set before the graphs capture their multiply.
        self.c2f_table, self.c2f_at = None, -1
        if self.corr is not None and c.camera_opt_c2f_end > 0.0:
            t = torch.linspace(0.0, 1.0, C2F_STEPS + 1).tolist()
            self.c2f_table = torch.stack([coarse_to_fine_weights(c.n_levels, c.camera_opt_c2f_levels, x)
                                          for x in t]).to(dev)  # fmt: skip
            self.set_level_weights(self.start)
        # The field + loss + backward half of a step as CUDA graphs (step_graph.py), where it is the plain step: our
        # sampler's compositing.
        self.graphs = None
        if c.cuda_graphs and dev.type == "cuda" and self.renderer.resolved_sampler() == "torch":
            self.graphs = StepGraphs(lambda b: _batch_loss(self.renderer, self.loss_cfg, b, self.cameras)[:2],
                                     self.params, self.scaler, autocast=self.model.autocast)  # fmt: skip
        self.lap("renderer")
        log.info(
            "NeRF onboarding: %d views, %d fg + %d band pixels, %s, preset %s, %d steps, camera refinement %s",
            len(self.images), self.pool.n_fg, self.pool.n_bg, dev, c.preset_name, c.steps,
            "on" if self.corr is not None else "off",
        )  # fmt: skip

    def batch(self, n_rays: int, gen: torch.Generator) -> StepBatch:
        """A batch of ``n_rays`` random training rays, their targets and marched samples."""
        c, dev, pool = self.config, self.dev, self.pool
        idx, is_fg = pool.sample(n_rays, c.fg_fraction, gen)
        u, v, view = pool.u[idx], pool.v[idx], pool.view[idx]
        if c.pixel_jitter:
            jit = torch.rand(2, n_rays, device=dev, generator=gen) - 0.5
            u, v = u + jit[0], v + jit[1]
        if self.corr is None:
            o, d, _ = self.cams.rays(view, u, v)
        else:
            with torch.no_grad():
                o, d, _ = self.corr.rays(self.cams, view, u, v)
        bg = torch.rand(n_rays, 3, device=dev, generator=gen)
        supervised = is_fg  # pixels whose target is their real colour
        bce_w = torch.ones(n_rays, device=dev)
        if pool.edge is not None:  # near a mask edge: the real colour over the known background
            edge = pool.edge[idx]
            bg = torch.where(edge[:, None], pool.bg_rgb[idx].float() * (1.0 / 255.0), bg)
            supervised = is_fg | edge
            bce_w = (~edge).float()  # the mask is not trusted near its edges
        target = torch.where(supervised[:, None], pool.rgb[idx].float() * (1.0 / 255.0), bg)
        with self.model.autocast():
            samples = self.renderer.sample(o, d, stratified=True, generator=gen)
        extra = {} if self.corr is None else {"view": view, "u": u, "v": v}
        return StepBatch(o, d, samples, target, bg, is_fg.float(), bce_w, torch.full((), 1.0 / n_rays, device=dev),
                         **extra)  # fmt: skip

    def forward_backward(self, b: StepBatch) -> tuple[Tensor, Tensor]:
        """(loss, mse) of a batch, its (scaled) gradients left in the parameters: the CUDA graphs or eager."""
        if self.graphs is not None:
            t_cap = self.graphs.capture_seconds
            loss, mse = self.graphs(b)
            dt = self.graphs.capture_seconds - t_cap  # captures are compilation, not training
            self.paused += dt
            self.capture_s += dt
            return loss, mse
        with self.model.autocast():
            loss, mse, _ = _batch_loss(self.renderer, self.loss_cfg, b, self.cameras)
        self.scaler.scale(loss).backward()
        return loss, mse

    def warm_up(self) -> float | None:
        """Compile before the clock starts; returns an estimate of seconds per step (None when not measured).

        On CUDA: the field's no-grad density (occupancy updates, rendering) and one batch's marching, forward and
        backward (Triton's JIT, the first CUDA-graph capture), then the same batch again, timed. On the CPU only when
        a budget must be checked against ``min_steps``: one timed batch. Nothing trains: the gradients are dropped,
        and the batch comes from its own generator, so the training run is the one it would be without."""
        c, dev = self.config, self.dev
        t0 = time.perf_counter()
        if self.warmup is not None:
            self.warmup_waited = self.warmup.wait()
            self.compile_s += self.warmup_waited
        probe = c.max_seconds is not None and min(c.min_steps, c.steps) > self.start
        if dev.type != "cuda" and not probe:
            return None
        gen = torch.Generator(device=dev)
        gen.manual_seed(c.seed + 104729)
        if dev.type == "cuda":
            with torch.no_grad(), self.model.autocast():
                self.model.field.density(torch.rand(4096, 3, device=dev, generator=gen) * 2.0 - 1.0)
        b = self.batch(self.n_rays, gen)
        if dev.type == "cuda":  # compile the marching, field and loss kernels and capture the first graph
            self.forward_backward(b)
            _sync(dev)
        t = _clock()  # the budget's clock
        b2 = self.batch(self.n_rays, gen)  # marching, timed
        _sync(dev)
        t_march = _clock() - t
        t = _clock()
        self.forward_backward(b)  # the same sizes again: a graph replay on CUDA
        _sync(dev)
        took = t_march + _clock() - t
        self.opt.zero_grad(set_to_none=True)
        self.capture_s = 0.0  # the warm-up's capture is in compile_s already
        self.compile_s += time.perf_counter() - t0 - self.warmup_waited
        # a step's batch holds about target_samples samples once the batch size has adapted
        s = took * c.target_samples / max(0.5 * (b.samples.n_samples + b2.samples.n_samples), 1.0)
        log.info("NeRF warm-up %.2f s (kernel compilation on CUDA, a timed batch); ~%.1f ms a step",
                 time.perf_counter() - t0, 1e3 * s)  # fmt: skip
        return s

    def check_budget(self, s_per_step: float | None) -> None:
        c = self.config
        need = min(c.min_steps, c.steps) - self.start
        if c.max_seconds is None or need <= 0 or s_per_step is None:
            return
        left = c.max_seconds - self.prior_elapsed
        if need * s_per_step > left:
            total = self.prior_elapsed + 1.25 * need * s_per_step
            raise BudgetError(f"train_nerf: max_seconds={c.max_seconds:g} cannot hold the preset's min_steps="
                              f"{c.min_steps} at ~{1e3 * s_per_step:.0f} ms a step on {self.dev}: give at least "
                              f"{math.ceil(total)} s (or fewer min_steps)")  # fmt: skip

    # ---------------------------------------------------------------------------------------------------------------
    def step(self, step: int) -> tuple[Tensor, int]:
        """One optimisation step: (mse [] tensor, samples in the batch)."""
        c, model = self.config, self.model
        if self.c2f_table is not None:  # before the occupancy update, which reads the field too
            self.set_level_weights(step)
        if self.recarve_at is not None and _progress(step, c.steps, self.clock) >= self.recarve_at:
            self.recarve_hull(step)
        if step % c.occ_update_every == 0:
            with model.autocast():
                model.grid.update(
                    step, model.field.density, c.step_size, threshold=c.occ_threshold, decay=c.occ_decay,
                    warmup_steps=c.occ_warmup_steps, generator=self.gen,
                )  # fmt: skip
        b = self.batch(self.n_rays, self.gen)
        self.opt.zero_grad(set_to_none=True)
        _, mse = self.forward_backward(b)
        self.scaler.step(self.opt)
        self.scaler.update()
        if c.max_seconds is not None:  # host clock, no sync: the step's nonzero calls keep the host near the GPU
            self.clock["frac"] = self.elapsed() / c.max_seconds
        self.opt.set_lr_factor(self.lr_at(step + 1))
        # Batch size for ~target_samples samples; n_samples is a host int (the packed tensor's length).
        n = b.samples.n_samples
        s = max(n, 1) / self.n_rays
        self.spr = s if self.spr is None else 0.8 * self.spr + 0.2 * s
        self.n_rays = max(int(min(c.max_rays, max(c.min_rays, c.target_samples / self.spr)) // 64 * 64), 64)
        return mse, n

    def recarve_hull(self, step: int) -> None:
        """The visual hull carved again from the refined cameras with the plain dilation (``hull_dilate_px``), in
        the work frame, and intersected with the loose first one: the first was dilated for cameras a few px off,
        which leaves room for floaters once they are corrected."""
        c, grid, f = self.config, self.model.grid, self.model.frame
        ref = self.corr.refined(self.K, self.T, f)
        hv = self.recarve_hv
        f64 = dict(dtype=torch.float64, device=hv.dist.device)
        hv = dataclasses.replace(hv, K=torch.as_tensor(ref.K, **f64), T=torch.as_tensor(ref.T_cam_from_obj, **f64))
        new = carve(hv, f.center - f.radius, f.center + f.radius, c.occ_resolution, c.hull_dilate_px,
                    c.hull_tolerance).to(grid.hull.device)  # fmt: skip
        both = grid.hull & new
        before, kept = int(grid.hull.sum()), int(both.sum())
        self.recarve_at, self.recarve_hv, self.hull_recarved = None, None, True
        if kept < RECARVE_MIN_KEPT * before:  # the refined cameras disagree with the masks: keep the first hull
            log.warning("camera refinement: carving the hull again from the refined cameras would keep %d of its %d "
                        "cells; the first hull is kept", kept, before)  # fmt: skip
            return
        grid.set_hull(both)
        log.info("camera refinement: hull carved again from the refined cameras at step %d: %d of %d cells kept",
                 step, kept, before)  # fmt: skip

    def set_level_weights(self, step: int) -> None:
        """The hash grid's coarse-to-fine weights at ``step`` (:func:`coarse_to_fine_weights`, the schedule's point
        nearest to the run's progress, :func:`_progress`)."""
        c = self.config
        i = min(round(C2F_STEPS * _progress(step, c.steps, self.clock) / c.camera_opt_c2f_end), C2F_STEPS)
        if i != self.c2f_at:
            self.model.field.set_level_weights(self.c2f_table[i])
            self.c2f_at = i

    def loop(self, progress: bool, eval_at: Sequence[float], on_eval) -> None:
        """Steps until ``steps``, or until the budget is spent once ``min_steps`` are done."""
        c, dev, model = self.config, self.dev, self.model
        budget, min_steps = c.max_seconds, min(c.min_steps, c.steps)
        model.train()
        sum_mse, n_log = torch.zeros((), device=dev), 0
        pending = sorted(float(t) for t in eval_at if float(t) > self.prior_elapsed) if on_eval is not None else []
        bar = tqdm(total=c.steps, initial=self.start, disable=not progress, desc="nerf", dynamic_ncols=True,
                   leave=False)  # fmt: skip
        self.paused, self.t_loop = 0.0, _clock()  # set-up and warm-up are not training time
        t_wall = time.perf_counter()
        for step in range(self.start, c.steps):
            mse, n = self.step(step)
            self.n_samples += n
            sum_mse += mse.detach()
            n_log += 1
            self.done = done = step + 1
            if done % c.log_every == 0 or done == c.steps:
                m = float(sum_mse) / n_log
                psnr = -10.0 * math.log10(max(m, 1e-10))
                occ = float(model.grid.occupied_fraction())
                bar.set_postfix(loss=f"{m:.4f}", psnr=f"{psnr:.2f}", rays=self.n_rays, spr=f"{self.spr:.1f}",
                                occ=f"{occ:.3f}")  # fmt: skip
                log.debug("step %d mse %.5f psnr %.2f rays %d spr %.1f occ %.3f", done, m, psnr, self.n_rays,
                          self.spr, occ)  # fmt: skip
                sum_mse.zero_()
                n_log = 0
            bar.update(1)
            if budget is not None or pending:
                now = self.elapsed()
                if (budget is not None and now >= budget) or (pending and now >= pending[0]):
                    _sync(dev)  # the host runs ahead of the GPU: count the queued work before deciding
                    now = self.elapsed()
                if pending and now >= pending[0]:
                    due = [t for t in pending if t <= now]
                    pending = pending[len(due):]
                    t_cb = _clock()
                    self._refined_cameras(quiet=True)  # the callback sees the cameras as refined so far
                    model.eval()
                    on_eval(model, {"step": done, "seconds": now, "target_s": due, "samples": self.n_samples})
                    model.train()
                    _sync(dev)
                    self.paused += _clock() - t_cb
                if budget is not None and now >= budget and done >= min_steps:
                    self.stopped_by = "time"
                    break
            if self.out is not None and c.checkpoint_every > 0 and done % c.checkpoint_every == 0 and done < c.steps:
                self.checkpoint(done)
        bar.close()
        _sync(dev)
        self.train_wall_s = time.perf_counter() - t_wall

    def _refined_cameras(self, quiet: bool = False) -> None:
        """``model.camera_refinement`` from the corrections (None without refinement), logged with warnings unless
        ``quiet``."""
        if self.corr is None:
            self.model.camera_refinement = None
            return
        ref = self.corr.refined(self.K, self.T, self.model.frame)
        self.model.camera_refinement = ref
        if quiet:
            return
        self.model.train_stats["cameras"] = ref.report
        r = ref.report
        log.info("camera refinement: principal point %+.2f, %+.2f px, focal %+.3f%%, rotation median %.3f / max %.3f "
                 "deg, translation median %.2f / max %.2f mm", *r["principal_point_shift_px"], r["focal_change_pct"],
                 r["rotation_deg"]["median"], r["rotation_deg"]["max"], r["translation_mm"]["median"],
                 r["translation_mm"]["max"])  # fmt: skip
        for w in r["warnings"]:
            log.warning("camera refinement: %s", w)

    def finish(self, t_call: float) -> NerfModel:
        model = self.model
        model.train_stats = {"steps": self.done, "seconds": self.elapsed(), "samples": self.n_samples,
                             "stopped_by": self.stopped_by}  # fmt: skip
        model.field.set_level_weights(None)
        if self.graphs is not None:
            model.train_stats.update(graph_captures=self.graphs.captures, graph_replays=self.graphs.replays,
                                     graph_failed=self.graphs.failed)  # fmt: skip
        self._refined_cameras()
        model.eval()
        if self.out is not None:
            self.checkpoint(self.done)
            t = time.perf_counter()
            model.save(self.out / "nerf.pt")
            self.checkpoint_s += time.perf_counter() - t
        loop_other = self.capture_s + self.checkpoint_s
        self.stages.update(compile=self.compile_s + self.capture_s, checkpoints=self.checkpoint_s,
                           train=max(self.train_wall_s - loop_other, 0.0))  # fmt: skip
        self.stages["total"] = time.perf_counter() - t_call
        model.train_stats["stage_seconds"] = dict(self.stages)
        model.train_stats["setup_parts"] = dict(self.setup_parts)
        if self.warmup is not None:
            model.train_stats["warmup"] = {"waited_s": self.warmup_waited, **self.warmup.seconds,
                                           "error": self.warmup.error}  # fmt: skip
        log.info("NeRF onboarding done in %.1f s (%d steps, %.1f s training, stopped by %s; set-up %.1f s, compile "
                 "%.1f s, checkpoints + nerf.pt %.2f s)", self.stages["total"], self.done, model.train_stats["seconds"],
                 self.stopped_by, self.stages["setup"], self.stages["compile"], self.checkpoint_s)  # fmt: skip
        return model


def _checked_backgrounds(views, images: list[np.ndarray]) -> list[np.ndarray] | None:
    backgrounds = getattr(views, "backgrounds", None)
    if backgrounds is None:
        return None
    backgrounds = _as_list(backgrounds, "backgrounds")
    if len(backgrounds) != len(images) or any(b.shape[:2] != im.shape[:2] or b.shape[2:] not in ((3,), (4,))
                                              for b, im in zip(backgrounds, images)):  # fmt: skip
        raise ViewsError(f"{getattr(views, 'source', '') or 'views'}: backgrounds must match the images "
                         f"({len(images)} of {images[0].shape}, RGB or RGBA), got {len(backgrounds)} of "
                         f"{backgrounds[0].shape if backgrounds else None}")  # fmt: skip
    return backgrounds


def _batch_loss(renderer, config: NerfConfig, b: StepBatch,
                cameras: tuple[CameraCorrection, Cameras] | None = None) -> tuple[Tensor, Tensor, dict]:
    """(loss, mse, render outputs) of one batch: colour MSE over the composited background plus the weighted opacity
    BCE, both normalised by the real ray count (``b.inv_rays``), so padded rays and samples change nothing. With
    ``cameras`` (camera refinement) the rays are recomputed from the batch's pixels through the corrected cameras, so
    the loss reaches the corrections, and their regulariser is added."""
    o, d = b.origins, b.dirs
    if cameras is not None:
        o, d, _ = cameras[0].rays(cameras[1], b.view, b.u, b.v)
    r = renderer.render_samples(o, d, b.samples)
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
    if cameras is not None:
        loss = loss + cameras[0].regulariser(config.camera_opt_reg, config.camera_opt_focal_hold)
    return loss, mse, r


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
