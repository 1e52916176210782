"""Inference: detections -> perspective crops -> descriptors -> matching -> PnP -> poses in the original camera.

``PoseEstimator`` owns the per-object template data (embedding + patch 3D points), computed once per
(TemplateSet fingerprint, weights fingerprint) and cached in memory and optionally in a cache folder on disk
(:mod:`.embedding_cache`). ``estimate`` handles one image: instances are grouped by object, and the crops of one
object go through ONE network forward (in chunks of ``max_batch``), one batched matching (read back in one copy),
then the PnP problems of all instances x kept templates either in one batched RANSAC on the device
(:mod:`.pnp_batched`; ``PnPConfig.backend`` "torch", what the default "auto" picks on CUDA) or in a thread pool of
OpenCV RANSACs (OpenCV releases the GIL; "opencv", what "auto" picks on the CPU).

The network is behind a *descriptor provider* seam (:class:`DescriptorProvider`): ``ModelProvider`` wraps an
``OPFormer``; the test oracle (:mod:`.oracle`) replaces it with descriptors computed from ground truth, which makes
the geometric chain (crop camera, patch centres, template lifting, PnP, pose back to the original camera) testable
without a trained network.

Decisions:

* Test crops (``EstimatorConfig.crop_backend``): on CUDA ("auto") the image is uploaded once per call and the crops
  of a chunk are one bilinear ``grid_sample`` on the device (:mod:`.crops`, same crop camera and border as
  ``warp_to_crop``); on the CPU one ``cv2.warpPerspective`` per detection. Masks are warped with OpenCV either way
  (the foreground patches decide on the host which instances go on).
* Test patches that vote/match: every patch whose centre maps inside the original image (patches of the black border
  carry nothing), intersected, when a detection mask is given, with the patches whose fraction of mask pixels is at
  least ``mask_patch_fraction`` (0.5). The mask warps run on the host after the chunk's network work is queued, so
  on CUDA they overlap it (nothing before matching waits for the device: the template foreground index is cached
  per object, the test-patch flags go up from pinned memory).
* ``EstimatorConfig.compile`` (off by default): the backbone's blocks and the decoder's layers each run through one
  ``torch.compile``'d function (every block / layer shares its graph). The first images of a process pay the compile
  (seconds, and again for a new batch size); later batches are faster, a single crop slower (dynamic-shape kernels).
  For dataset runs (eval_bop.py --compile; BENCHMARKS.md has the timings).
* Per-instance problems never stop an image: unknown object, box that is not finite / has a side under
  ``min_box_px`` / lies entirely outside the image, templates without foreground, an empty mask, too few matches or a
  PnP failure each give ``PoseEstimate(success=False, reason=...)``. Whole-image input errors (image not uint8
  [H, W, 3], K not a finite pinhole matrix, e.g. NaN) raise ValueError naming the argument.
* PnP (``PnPConfig``): RANSAC per kept template, the hypothesis with most inliers wins (paper), then by default
  (``refit_all``) a Levenberg-Marquardt polish on the inliers among ALL kept templates' correspondences: with oracle
  descriptors this halves the quantisation-limited pose error (benchmarks/bench_estimator.py --oracle-accuracy).
  ``score`` = fraction of the foreground test patches that the pose explains (distinct inlier test patches).
* Matchers (``EstimatorConfig.matcher``): "learned" (above), "classic" (OpenCV local features between the crop and
  the templates, :mod:`.classic_matching`, lifted through template depth by the same rule, then the same PnP at a
  keypoint's tighter threshold; it runs without a network too) or "both": each gives its own pose; the one that
  explains the larger share of both match sets wins and is refitted on their union (``_choose``), so an instance
  gets a pose when either matcher finds one. ``PoseEstimate.matcher`` says which.
* Timings (seconds) of the last call are in ``last_timings``: crop, backbone, adapter, decoder (network parts, CUDA
  synchronised at each boundary when ``sync_timing``), matching and pnp (each ends with a device -> host copy, so
  they are synchronised anyway), classic (features and matching, inside pnp), total.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from opformer_mf.bop.results import Detection
from opformer_mf.geometry import CropCamera, check_K, crop_camera, pose_from_crop, pose_to_crop, warp_to_crop
from opformer_mf.templates.template_set import TemplateSet

from .classic_matching import ClassicConfig, ClassicTemplates, crop_features, describe_templates, match_views, retrieve
from .crops import image_to_tensor, resolve_crop_backend, warp_to_crops
from .embedding_cache import EmbeddingCache
from .matching import MatchConfig, match_descriptors_batched, neighbour_table
from .model import Descriptors
from .pnp import (
    PnPConfig,
    PnPResult,
    PoseEstimate,
    patch_centres,
    refine_on_inliers,
    solve_pnp_ransac,
    template_patch_points,
)
from .pnp_batched import refine_on_inliers_batched, resolve_backend, solve_pnp_ransac_batched

__all__ = [
    "Detection",
    "EstimatorConfig",
    "DescriptorProvider",
    "ModelProvider",
    "PoseEstimator",
    "mask_patch_fraction",
    "patches_in_image",
]

log = logging.getLogger(__name__)

MATCHERS = ("learned", "classic", "both")
_CLASSIC_PATCH = 14  # without a network: the patch grid of the foreground bookkeeping and the pose score


# --------------------------------------------------------------------------------------------------------------------
# inputs and config
# --------------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EstimatorConfig:
    crop_size: int = 420  # test crop side (px), a multiple of the patch size
    # Templates of another size are resampled to this one (TemplateSet.resized) when added: the network sees them at
    # the scale it was trained with. None = crop_size (the paper: 420 both; the shipped small model: 224 both).
    template_size: int | None = None
    crop_pad: float = 1.2  # crop = box's larger side x pad
    min_box_px: float = 4.0  # boxes with a smaller side are rejected (a 1 px box would be a 400x zoom of nothing)
    mask_patch_fraction: float = 0.5  # with a detection mask: a patch is foreground when >= this fraction is masked
    max_batch: int = 16  # crops per network forward
    template_chunk: int = 8  # templates per backbone pass when embedding
    max_depth_jump: float = 0.1  # template lifting: max depth spread (object radii) of a patch centre's 4 pixels
    autocast: bool = True  # bf16 autocast on CUDA
    # CUDA: the frozen backbone's weights are cast to this dtype ("bfloat16" or "float32") and it runs in it without
    # autocast (VisionTransformer.forward_layers), which is faster (BENCHMARKS.md). The cast is in place, on the
    # model given to the estimator. Ignored on the CPU.
    backbone_dtype: str = "bfloat16"
    # CUDA: the decoder likewise ("float32": float32 weights under autocast, as trained). Ignored on the CPU.
    decoder_dtype: str = "float32"
    # CUDA: run the backbone blocks and decoder layers through torch.compile (one graph each, shared by all layers),
    # which fuses the elementwise work around the GEMMs and attention. The first images of a process pay the
    # compile (tens of seconds, again for a new batch size until shapes go dynamic): for dataset runs, not one image.
    compile: bool = False
    sync_timing: bool = True  # cuda.synchronize between network stages so the timing split is real
    pnp_workers: int = field(default_factory=lambda: min(8, os.cpu_count() or 1))  # threads for the RANSACs
    # Test crops: "opencv" (cv2.warpPerspective per detection, then upload), "torch" (the image uploaded once, all
    # crops of a chunk in one grid_sample on the device, :mod:`.crops`), "auto" = torch on CUDA, opencv elsewhere.
    crop_backend: str = "auto"
    match: MatchConfig = field(default_factory=MatchConfig)
    pnp: PnPConfig = field(default_factory=PnPConfig)
    # Correspondences: "learned" (the network's descriptors), "classic" (OpenCV local features, .classic_matching;
    # the network, when there is one, still picks the templates by its votes) or "both" (each its own PnP; the pose
    # that explains more of both sets of matches wins and is refitted on their union, see PoseEstimator._choose).
    matcher: str = "learned"
    classic: ClassicConfig = field(default_factory=ClassicConfig)

    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise ValueError(f"EstimatorConfig.matcher must be one of {MATCHERS}, got {self.matcher!r}")


# --------------------------------------------------------------------------------------------------------------------
# descriptor providers
# --------------------------------------------------------------------------------------------------------------------
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class DescriptorProvider(Protocol):
    """What the estimator and refinement ask of descriptors. A provider may also have ``describe_own``
    (:meth:`ModelProvider.describe_own`: each crop against its own template), which refinement uses when present."""

    patch_size: int
    device: torch.device

    def fingerprint(self) -> str: ...  # identifies the weights (cache key)

    def encode_templates(self, ts: TemplateSet) -> Any: ...  # -> cacheable embedding

    def embedding_to_tensors(self, emb: Any) -> Mapping[str, Tensor]: ...

    def embedding_from_tensors(self, t: Mapping[str, Tensor]) -> Any: ...

    def template_fg(self, emb: Any) -> Tensor: ...  # [N * Pt] bool

    def describe(self, crops: Tensor, views: Sequence[tuple[Detection, CropCamera]], emb: Any,
                 timings: dict[str, float]) -> Descriptors:  # fmt: skip
        """crops [B, 3, S, S] float in [0, 1]; views: each crop's detection and crop camera (a provider that reads
        ground truth, like the test oracle, takes it from there). Adds its stage times to ``timings``."""
        ...


class ModelProvider:
    """OPFormer as the descriptor provider: backbone -> adapter -> decoder, timed per stage."""

    def __init__(self, model: torch.nn.Module, device: torch.device | str | None = None, autocast: bool = True,
                 sync_timing: bool = True, template_chunk: int = 8, compile: bool = False,
                 backbone_dtype: str = "bfloat16", decoder_dtype: str = "float32") -> None:  # fmt: skip
        dtypes = {"float32": torch.float32, "bfloat16": torch.bfloat16}
        for name, v in (("backbone_dtype", backbone_dtype), ("decoder_dtype", decoder_dtype)):
            if v not in dtypes:
                raise ValueError(f"{name} must be one of {sorted(dtypes)}, got {v!r}")
        self.model = model.eval()
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.model.to(self.device)
        if self.device.type == "cuda":
            self.model.backbone.to(dtypes[backbone_dtype])
            self.model.decoder.to(dtypes[decoder_dtype])
        self.patch_size = int(model.patch_size)
        self.autocast = bool(autocast) and self.device.type == "cuda"
        self.sync_timing = sync_timing
        self.template_chunk = int(template_chunk)
        self._fp: str | None = None
        # test crops only (templates are embedded once per object); None = the eager layers
        self.layer_fns: tuple[Any, Any] = (None, None)
        if compile and self.device.type == "cuda":
            from .backbone import vit_layer
            from .model import decoder_step

            self.layer_fns = (torch.compile(vit_layer), torch.compile(decoder_step))

    def fingerprint(self) -> str:
        # Hashing ViT-L's weights takes ~a second: done once; the estimator assumes frozen weights.
        if self._fp is None:
            from .checkpoint import weights_fingerprint

            self._fp = weights_fingerprint(self.model)
        return self._fp

    def _amp(self):
        return torch.autocast("cuda", dtype=torch.bfloat16) if self.autocast else nullcontext()

    def _template_tensors(self, ts: TemplateSet) -> tuple[Tensor, Tensor]:
        """NOCS [N, 3, H, W] float and masks [N, H, W] of a TemplateSet on the device."""
        nocs = torch.from_numpy(np.ascontiguousarray(ts.nocs, dtype=np.float32)).to(self.device).permute(0, 3, 1, 2)
        return nocs, torch.from_numpy(np.ascontiguousarray(ts.mask)).to(self.device)

    @torch.no_grad()
    def encode_templates(self, ts: TemplateSet) -> Any:
        rgb = torch.from_numpy(np.ascontiguousarray(ts.rgb)).to(self.device).permute(0, 3, 1, 2).float() / 255.0
        with self._amp():
            emb = self.model.encode_templates(rgb, *self._template_tensors(ts), chunk_size=self.template_chunk)
        return emb

    def embedding_to_tensors(self, emb: Any) -> Mapping[str, Tensor]:
        return emb.tensors()

    def embedding_from_tensors(self, t: Mapping[str, Tensor]) -> Any:
        from .model import TemplateEmbedding

        return TemplateEmbedding.from_tensors(t).to(self.device)

    def template_fg(self, emb: Any) -> Tensor:
        return emb.fg

    @torch.no_grad()
    def describe(self, crops: Tensor, views: Sequence[tuple[Detection, CropCamera]], emb: Any,
                 timings: dict[str, float]) -> Descriptors:  # fmt: skip
        tokens, grid = self._tokens(crops, timings)
        t0 = time.perf_counter()
        with self._amp():
            desc = self.model.decode(tokens, grid, emb, layer_fn=self.layer_fns[1])
        self._sync()
        timings["decoder"] = timings.get("decoder", 0.0) + time.perf_counter() - t0
        return desc

    @torch.no_grad()
    def describe_own(self, crops: Tensor, ts: TemplateSet, template_rows: Tensor, own: Tensor,
                     timings: dict[str, float]) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
        """Each crop row against ONE template of ``ts``, its own (render-and-compare: each crop, and each render
        described as an image, against its instance's render), in one backbone pass and one batched encoder +
        decoder (``model.per_sample_descriptors``): a row's descriptors do not depend on the other rows, so an
        instance refines alike whatever else is in the image.

        crops [R, 3, S, S]; template i's image is crop row ``template_rows[i]`` (its tokens come from the crops'
        pass); own [R] long: each row's template. Returns (image [R, L, P, d], its template's descriptors
        [R, L, P, d], zero at background patches, and their foreground [R, P])."""
        from .model import gather_patches, pack_template_patches, patchify_template_nocs, per_sample_descriptors

        tokens, grid = self._tokens(crops, timings)
        t0 = time.perf_counter()
        nocs, mask = self._template_tensors(ts)
        nocs, fg = patchify_template_nocs(nocs, mask != 0, self.patch_size)
        p, dev = grid[0] * grid[1], tokens.device
        own = own.to(dev)
        nocs, fg = nocs.reshape(len(ts), p, 3), fg.reshape(len(ts), p)
        # Only foreground template patches enter (as OPFormer.decode does): each template's, first and in patch
        # order, padded to the largest count with masked keys whose outputs are dropped. Each template is encoded
        # once; the rows that share it (a crop and its render) take its tokens.
        n_fg = fg.sum(1)
        order = pack_template_patches(fg, multiple=1)  # [T, m]
        valid = fg.gather(1, order)
        keys = valid | (n_fg == 0)[:, None]  # a template without foreground (never in refinement) attends to all
        tmpl = gather_patches(tokens.index_select(0, template_rows.to(dev)), order)
        nocs = gather_patches(nocs, order)
        with self._amp():
            image, t = per_sample_descriptors(self.model, tokens, grid, tmpl, nocs, keys, template_of=own)
        order, valid, fg = order[own], valid[own], fg[own]
        templates = t.new_zeros(*t.shape[:2], p, t.shape[-1])
        templates.scatter_(2, order[:, None, :, None].expand_as(t), t * valid[:, None, :, None])
        self._sync()
        timings["decoder"] = timings.get("decoder", 0.0) + time.perf_counter() - t0
        return image, templates, fg

    def _sync(self) -> None:
        if self.sync_timing:
            _sync(self.device)

    def _tokens(self, crops: Tensor, timings: dict[str, float]) -> tuple[Tensor, tuple[int, int]]:
        """Backbone + adapter of the crops: tokens [B, P, d] and the patch grid, timed per stage."""
        m = self.model
        with self._amp():
            self._sync()
            t0 = time.perf_counter()
            feats = m.backbone_features(crops, layer_fn=self.layer_fns[0])
            self._sync()
            t1 = time.perf_counter()
            grid = m.backbone.check_image_size(crops.shape[-2], crops.shape[-1])
            tokens = m.adapt(feats, grid)
            del feats
            self._sync()
            t2 = time.perf_counter()
        timings["backbone"] = timings.get("backbone", 0.0) + t1 - t0
        timings["adapter"] = timings.get("adapter", 0.0) + t2 - t1
        return tokens, grid


# --------------------------------------------------------------------------------------------------------------------
# estimator
# --------------------------------------------------------------------------------------------------------------------
@dataclass
class _ObjectEntry:
    obj_id: int
    embedding: Any
    points: np.ndarray  # [N, Pt, 3] float64 object mm of each template patch centre
    valid: np.ndarray  # [N, Pt] bool
    neighbours: Tensor  # [N, deg] long, -1 padded
    template_fg: Tensor  # [N * Pt] bool (provider's)
    n_templates: int
    grid: tuple[int, int]
    fingerprint: str
    error: str | None = None  # set when the templates cannot be used (no foreground): every instance fails with it
    fg_index: Tensor | None = None  # [M_fg] long = template_fg.nonzero(), kept so matching does not sync for it
    classic: ClassicTemplates | None = None  # OpenCV features of the templates (matcher "classic" / "both")


@dataclass
class _Instance:
    index: int
    det: Detection
    crop: CropCamera
    test_fg: np.ndarray  # [P] bool
    image_hw: tuple[int, int] = (0, 0)
    crop_mask: np.ndarray | None = None  # [S, S] bool, the detection mask in the crop (when there is one)


class PoseEstimator:
    """OPFormer inference: ``add_templates`` once per object, then ``estimate`` per image.

    Either ``model`` (an OPFormer) or ``provider`` (any DescriptorProvider, e.g. the test oracle's
    ``OracleProvider()``) must be given.
    """

    def __init__(self, model: torch.nn.Module | None = None, crop_size: int | None = None, *,
                 provider: DescriptorProvider | None = None, config: EstimatorConfig | None = None,
                 device: torch.device | str | None = None, cache: EmbeddingCache | None = None) -> None:  # fmt: skip
        cfg = config or EstimatorConfig()
        if crop_size is not None:
            cfg = dataclasses.replace(cfg, crop_size=int(crop_size))
        if (model is not None and provider is not None) or (model is None and provider is None
                                                             and cfg.matcher != "classic"):  # fmt: skip
            raise ValueError("PoseEstimator: pass exactly one of model= or provider= (neither only with "
                             "EstimatorConfig(matcher='classic'))")  # fmt: skip
        self._device = torch.device(device if device is not None else "cpu")
        if model is not None:
            provider = ModelProvider(model, device=device, autocast=cfg.autocast, sync_timing=cfg.sync_timing,
                                     template_chunk=cfg.template_chunk, compile=cfg.compile,
                                     backbone_dtype=cfg.backbone_dtype, decoder_dtype=cfg.decoder_dtype)  # fmt: skip
        self.provider = provider
        self.config = cfg
        self.patch = int(provider.patch_size) if provider is not None else _CLASSIC_PATCH
        if cfg.crop_size % self.patch or cfg.crop_size <= 0:
            raise ValueError(f"crop_size {cfg.crop_size} is not a positive multiple of the patch size {self.patch}")
        self.cache = cache if cache is not None else EmbeddingCache()
        self.objects: dict[int, _ObjectEntry] = {}
        self._pool = None  # ThreadPoolExecutor for PnP, created on first use
        self.pnp_backend = resolve_backend(cfg.pnp.backend, self.device)
        log.info("PnP backend: %s (config %r, device %s)", self.pnp_backend, cfg.pnp.backend, self.device)
        # without a network the crops are only read by OpenCV, on the host
        self.crop_backend = resolve_crop_backend(cfg.crop_backend, self.device) if provider is not None else "opencv"
        self.last_timings: dict[str, float] = {}
        self.debug = False  # when True, estimate() keeps each instance's crop camera and correspondences
        self.last_debug: dict[int, dict[str, Any]] = {}  # det_index -> {"crop", "points2d", "points3d", ...}
        self.last_template_time: float = 0.0  # seconds of the last add_templates (0 on a cache hit... almost)

    @property
    def device(self) -> torch.device:
        return self.provider.device if self.provider is not None else self._device

    # ---------------------------------------------------------------------------------------------- templates
    def add_templates(self, ts: TemplateSet) -> _ObjectEntry:
        """Register one object's templates; the embedding is computed once (the estimator's `EmbeddingCache`)."""
        t0 = time.perf_counter()
        n = len(ts)
        if n == 0:
            raise ValueError(f"add_templates: TemplateSet of object {ts.obj_id} has no views")
        want = self.config.template_size or self.config.crop_size
        if ts.size != (want, want):
            log.info("add_templates: object %d templates %dx%d resampled to %d px (the network's template size)",
                     ts.obj_id, *ts.size, want)  # fmt: skip
            ts = ts.resized(want)
        H, W = ts.size
        if H % self.patch or W % self.patch:
            raise ValueError(f"add_templates: template size {H}x{W} of object {ts.obj_id} is not a multiple of "
                             f"the patch size {self.patch}")  # fmt: skip
        grid = (H // self.patch, W // self.patch)
        nb = neighbour_table(ts.neighbours, device=self.device)
        ts_fp = ts.fingerprint()
        if not ts.mask.any():
            reason = f"templates of object {ts.obj_id} have no foreground (every template mask is empty)"
            log.warning("add_templates: %s", reason)
            entry = _ObjectEntry(ts.obj_id, None, np.zeros((n, grid[0] * grid[1], 3)),
                                 np.zeros((n, grid[0] * grid[1]), bool), nb,
                                 torch.zeros(n * grid[0] * grid[1], dtype=torch.bool, device=self.device), n, grid,
                                 ts_fp, error=reason)  # fmt: skip
            self.objects[int(ts.obj_id)] = entry
            return entry
        p = self.provider
        jump = self.config.max_depth_jump * ts.frame.radius
        pts, valid = template_patch_points(ts.depth, ts.K, ts.poses, self.patch, jump)
        if p is not None:
            emb = self.cache.get_or_compute(ts_fp, p.fingerprint(), lambda: p.encode_templates(ts),
                                            p.embedding_to_tensors, p.embedding_from_tensors)  # fmt: skip
            fg = p.template_fg(emb).to(self.device).bool()
        else:  # classic matching only: no embedding
            emb, fg = None, torch.from_numpy(valid.reshape(-1)).to(self.device)
        error = None
        if not bool(fg.any()) or not valid.any():
            error = f"templates of object {ts.obj_id} have no foreground patch"
        classic = describe_templates(ts, self.config.classic, jump) if self.config.matcher != "learned" else None
        entry = _ObjectEntry(int(ts.obj_id), emb, pts, valid, nb, fg, n, grid, ts_fp, error,
                             fg.nonzero().squeeze(1), classic)  # fmt: skip
        self.objects[int(ts.obj_id)] = entry
        self.last_template_time = time.perf_counter() - t0
        return entry

    # ---------------------------------------------------------------------------------------------- inference
    def _prepare(self, i: int, det: Detection, image_hw: tuple[int, int], K: np.ndarray) -> _Instance | str:
        """Crop camera + the test patches inside the image of one detection, or the reason it cannot be used.

        The detection mask is applied later (``_mask_patches``), while the device runs the network on the crops.
        """
        Himg, Wimg = image_hw
        box = np.asarray(det.bbox, dtype=np.float64).reshape(-1)
        if box.shape != (4,) or not np.isfinite(box).all():
            return f"invalid box {det.bbox!r} (need 4 finite numbers x, y, w, h)"
        x, y, w, h = box
        if min(w, h) < self.config.min_box_px:
            return f"box {w:g}x{h:g} px is smaller than min_box_px = {self.config.min_box_px:g}"
        if x >= Wimg or y >= Himg or x + w <= 0 or y + h <= 0:
            return f"box (x, y, w, h) = ({x:g}, {y:g}, {w:g}, {h:g}) lies outside the {Wimg}x{Himg} image"
        try:
            crop = crop_camera(K, box, size=self.config.crop_size, pad=self.config.crop_pad)
        except ValueError as e:
            return f"no crop camera for box {box.tolist()}: {e}"
        if det.mask is not None and np.shape(det.mask) != (Himg, Wimg):
            return f"detection mask has shape {np.shape(det.mask)}, image is {Himg}x{Wimg}"
        inside = patches_in_image(crop, (Himg, Wimg), self.patch)
        if not inside.any():
            return "no test patch inside the image"
        return _Instance(i, det, crop, inside, (Himg, Wimg))

    def _mask_patches(self, inst: _Instance) -> str | None:
        """Restrict ``inst.test_fg`` to the patches the detection mask covers (>= ``mask_patch_fraction``); the reason
        when none is left."""
        det = inst.det
        if det.mask is None:
            return None
        frac, inst.crop_mask = mask_patch_fraction(det.mask, inst.crop, self.patch)
        inst.test_fg = inst.test_fg & (frac >= self.config.mask_patch_fraction)
        if not inst.test_fg.any():
            return "detection mask covers no patch of the crop"
        return None

    def estimate(self, image: np.ndarray, K: np.ndarray, detections: Iterable[Any]) -> list[PoseEstimate]:
        """Poses (original camera, mm) of the detections of one image, in input order (one per detection)."""
        t_start = time.perf_counter()
        timings: dict[str, float] = {"crop": 0.0, "matching": 0.0, "pnp": 0.0}
        self.last_timings = timings
        self.last_debug = {}
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"estimate: image must be uint8 [H, W, 3], got {image.dtype} {image.shape}")
        K = check_K(K, "estimate: K")
        dets: list[Detection] = []
        results: list[PoseEstimate | None] = []
        for i, d in enumerate(detections):
            try:
                dets.append(Detection.coerce(d))
                results.append(None)
            except (TypeError, ValueError, KeyError, IndexError) as e:  # a malformed record fails alone
                dets.append(Detection(-1, np.full(4, np.nan)))
                results.append(PoseEstimate.failure(-1, f"malformed detection {d!r:.80}: {e}", det_index=i))
        if not dets:
            timings["total"] = time.perf_counter() - t_start
            return []
        Himg, Wimg = image.shape[:2]
        image_t: Tensor | None = None  # [1, 3, H, W] float on the device (torch crops), uploaded on first use
        by_obj: dict[int, list[int]] = {}
        for i, d in enumerate(dets):
            if results[i] is None:
                by_obj.setdefault(int(d.obj_id), []).append(i)
        for obj_id, idxs in by_obj.items():
            entry = self.objects.get(obj_id)
            kw = lambda i: {"det_index": i, "det_score": float(dets[i].score)}  # noqa: E731
            if entry is None:
                for i in idxs:
                    results[i] = PoseEstimate.failure(obj_id, f"no templates for object {obj_id} (add_templates)",
                                                      **kw(i))  # fmt: skip
                continue
            if entry.error is not None:
                for i in idxs:
                    results[i] = PoseEstimate.failure(obj_id, entry.error, **kw(i))
                continue
            t0 = time.perf_counter()
            insts: list[_Instance] = []
            for i in idxs:
                r = self._prepare(i, dets[i], (Himg, Wimg), K)
                if isinstance(r, str):
                    results[i] = PoseEstimate.failure(obj_id, r, **kw(i))
                else:
                    insts.append(r)
            if insts and self.crop_backend == "torch" and image_t is None:
                image_t = image_to_tensor(image, self.device)  # once per image, whatever the number of objects
            timings["crop"] += time.perf_counter() - t0
            for s in range(0, len(insts), max(1, self.config.max_batch)):
                chunk = insts[s : s + self.config.max_batch]
                for inst, est in zip(chunk, self._estimate_chunk(image, entry, chunk, timings, image_t)):
                    results[inst.index] = est
        timings["total"] = time.perf_counter() - t_start
        return [r for r in results if r is not None]

    def _estimate_chunk(self, image: np.ndarray, entry: _ObjectEntry, insts: list[_Instance],
                        timings: dict[str, float], image_t: Tensor | None = None) -> list[PoseEstimate]:  # fmt: skip
        """One network forward, one matching and one PnP batch for ``insts`` (instances of one object).

        image_t: the image on the device ([1, 3, H, W] float in [0, 1]) for torch crops; None = OpenCV crops.
        """
        out, matches_np, crops = self._describe_and_match(image, entry, insts, timings, image_t)
        matcher = self.config.matcher
        t0 = time.perf_counter()
        centres = patch_centres((self.config.crop_size // self.patch,) * 2, self.patch)
        states: list[dict[str, dict]] = [{} for _ in insts]  # per instance: matcher name -> its PnP state
        fails: list[dict[str, PoseEstimate]] = [{} for _ in insts]
        for k, inst in enumerate(insts):
            if out[k] is not None:  # failed on its mask
                continue
            steps = []
            if matcher in ("learned", "both"):
                steps.append(("learned", lambda: self._pnp_tasks(inst, entry, matches_np[k], centres)))
            if matcher in ("classic", "both"):
                crop = crops[k] if crops is not None else warp_to_crop(image, inst.crop)
                steps.append(("classic", lambda: self._classic_tasks(inst, entry, crop, matches_np[k], timings)))
            for name, step in steps:
                try:
                    r = step()
                except Exception as e:  # one instance must never stop the image
                    log.exception("%s pose of detection %d failed", name, inst.index)
                    r = PoseEstimate.failure(entry.obj_id, f"{name} PnP stage raised {type(e).__name__}: {e}",
                                             det_index=inst.index, det_score=float(inst.det.score))  # fmt: skip
                if isinstance(r, PoseEstimate):
                    fails[k][name] = r
                else:
                    states[k][name] = r
        timings["pnp"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        finished = self._solve_states(insts, entry, states)
        for k, inst in enumerate(insts):
            if out[k] is None:
                out[k] = self._choose(inst, states[k], {**fails[k], **finished.get(k, {})})
        timings["pnp"] += time.perf_counter() - t0
        return [e for e in out if e is not None]

    def _describe_and_match(self, image: np.ndarray, entry: _ObjectEntry, insts: list[_Instance],
                            timings: dict[str, float], image_t: Tensor | None
                            ) -> tuple[list[PoseEstimate | None], list[dict | None], np.ndarray | None]:  # fmt: skip
        """Crops -> descriptors -> learned matches of a chunk, and the detection masks -> test foreground patches.

        Returns (per instance: a failure or None, its learned matches (``BatchedMatches.to_numpy``, None without a
        descriptor provider), the host crops [B, S, S, 3] uint8 when they were made on the host).
        """
        dev = self.device
        t0 = time.perf_counter()
        crops = None
        desc = None
        if self.provider is not None:
            if image_t is not None:
                x = warp_to_crops(image_t, [inst.crop for inst in insts])  # [B, 3, S, S] float in [0, 1]
            else:
                crops = np.stack([warp_to_crop(image, inst.crop) for inst in insts])  # [B, S, S, 3] uint8
                x = torch.from_numpy(crops).to(dev).permute(0, 3, 1, 2).float().div_(255.0)
            if image_t is not None and getattr(self.provider, "sync_timing", False):
                _sync(dev)  # the grid_sample is asynchronous: without this its time would land in the backbone's
            timings["crop"] += time.perf_counter() - t0
            desc = self.provider.describe(x, [(inst.det, inst.crop) for inst in insts], entry.embedding, timings)

        # Detection masks -> test foreground patches on the host, while the device still runs the network (describe
        # only queues its work unless sync_timing). An instance whose mask covers no patch votes nothing and fails.
        t0 = time.perf_counter()
        out: list[PoseEstimate | None] = [None] * len(insts)
        for k, inst in enumerate(insts):
            reason = self._mask_patches(inst)
            if reason is not None:
                out[k] = PoseEstimate.failure(entry.obj_id, reason, det_index=inst.index,
                                              det_score=float(inst.det.score))  # fmt: skip
        if desc is None:
            timings["crop"] += time.perf_counter() - t0
            return out, [None] * len(insts), crops
        test_fg = torch.from_numpy(np.stack([inst.test_fg for inst in insts]))
        if dev.type == "cuda":  # a pageable copy may wait for the queued network; a pinned one does not
            test_fg = test_fg.pin_memory()
        test_fg = test_fg.to(dev, non_blocking=True)
        timings["crop"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        matches = match_descriptors_batched(desc.image, desc.templates, entry.template_fg, entry.n_templates,
                                            entry.neighbours, test_fg, self.config.match,
                                            template_fg_index=entry.fg_index)  # fmt: skip
        matches_np = matches.to_numpy()  # one device -> host copy for the chunk
        timings["matching"] += time.perf_counter() - t0
        return out, matches_np, crops

    def _solve_states(self, insts: list[_Instance], entry: _ObjectEntry, states: list[dict[str, dict]]
                      ) -> dict[int, dict[str, PoseEstimate]]:  # fmt: skip
        """Every RANSAC of the chunk (one thread pool, or one device batch per matcher), then each state's pose."""
        dev = self.device
        per: dict[tuple[int, str], list[tuple[int, PnPResult]]] = {}
        refits: dict[tuple[int, str], tuple] = {}
        for name in ("learned", "classic"):
            todo = [k for k in range(len(insts)) if name in states[k]]
            if not todo:
                continue
            cfg = states[todo[0]][name]["cfg"]
            tasks = [(k, view, states[k][name]["X"][sel], states[k][name]["x"][sel], insts[k].crop.K)
                     for k in todo for view, sel in states[k][name]["groups"]]  # fmt: skip
            if self.pnp_backend == "torch":
                rs = _safe_pnp_batched([(tk[2], tk[3], tk[4]) for tk in tasks], cfg, dev)
                results = [(tk[0], tk[1], r) for tk, r in zip(tasks, rs)]
            else:
                results = self._map(lambda tk: (tk[0], tk[1], _safe_pnp(tk[2], tk[3], tk[4], cfg)), tasks)
            for k, view, r in results:
                per.setdefault((k, name), []).append((view, r))
            if self.pnp_backend == "torch" and cfg.per_template and cfg.refit_all:
                # the final fit on all kept templates' matches, for every instance in one device call (not one
                # OpenCV LM per instance on the host after the batched RANSAC)
                st = {k: states[k][name] for k in todo}
                got = self._refit_batched(insts, st, {k: per.get((k, name), []) for k in todo}, todo, cfg, dev)
                refits.update({(k, name): r for k, r in got.items()})
        keys = [(k, name) for k in range(len(insts)) for name in states[k]]
        done = self._map(lambda kn: self._pnp_finish(insts[kn[0]], entry, states[kn[0]][kn[1]], per.get(kn, []),
                                                     refits.get(kn)), keys)  # fmt: skip
        finished: dict[int, dict[str, PoseEstimate]] = {}
        for (k, name), est in zip(keys, done):
            finished.setdefault(k, {})[name] = est
        return finished

    def _map(self, fn, items: list) -> list:
        """``fn`` over ``items`` in a thread pool (OpenCV releases the GIL), in order; serial for one worker/item."""
        workers = self.config.pnp_workers
        if workers <= 1 or len(items) <= 1:
            return [fn(it) for it in items]
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="pnp")
        return list(self._pool.map(fn, items))

    def _pnp_tasks(self, inst: _Instance, entry: _ObjectEntry, m: dict, centres: np.ndarray) -> PoseEstimate | dict:
        """2D-3D correspondences of one instance and its RANSAC problems, or a failure when there are too few."""
        info = {"det_index": inst.index, "det_score": float(inst.det.score), "num_fg_patches": m["num_fg"],
                "top_template": m["top"], "kept_templates": m["kept"], "matcher": "learned"}  # fmt: skip
        ok3d = entry.valid[m["template"], m["template_patch"]]
        tmpl = m["template"][ok3d]
        X = entry.points[tmpl, m["template_patch"][ok3d]]  # [k, 3] object mm
        x = centres[m["test_patch"][ok3d]]  # [k, 2] crop px
        info["num_correspondences"] = int(len(X))
        if self.debug:
            self.last_debug[inst.index] = {"crop": inst.crop, "points2d": x, "points3d": X, "template": tmpl,
                                           "votes": m["votes"], "test_fg": inst.test_fg}  # fmt: skip
        if m["num_fg"] == 0:
            return PoseEstimate.failure(entry.obj_id, "no foreground test patch", **info)
        if len(X) < 4:
            return PoseEstimate.failure(entry.obj_id, f"only {len(X)} correspondences with a 3D point (need 4; "
                                        f"{len(m['test_patch'])} matches before lifting)", **info)  # fmt: skip
        cfg = self.config.pnp
        need = max(4, cfg.min_correspondences)
        groups, reasons = [], []
        for view, sel in ([(v, tmpl == v) for v in m["kept"]] if cfg.per_template else [(-1, np.ones(len(X), bool))]):
            if sel.sum() < need:
                reasons.append(f"view {view}: {int(sel.sum())} correspondences (need {need})")
            else:
                groups.append((view, sel))
        return {"info": info, "X": X, "x": x, "tmpl": tmpl, "test_patch": m["test_patch"][ok3d], "groups": groups,
                "reasons": reasons, "num_fg": m["num_fg"], "kept": m["kept"], "cfg": cfg,
                "name": "learned"}  # fmt: skip

    def _classic_mask(self, inst: _Instance) -> np.ndarray:
        """[S, S] bool where the classic test keypoints may lie: the warped detection mask, else the part of the crop
        inside the image, eroded by ``ClassicConfig.border_px`` (the black border's edge is no object feature)."""
        if inst.crop_mask is not None:
            return inst.crop_mask
        import cv2

        S = self.config.crop_size
        H, W = inst.image_hw
        inside = warp_to_crop(np.ones((H, W), np.uint8), inst.crop, interpolation=cv2.INTER_NEAREST)
        b = int(self.config.classic.border_px)
        if b > 0:
            inside = cv2.erode(inside, np.ones((2 * b + 1, 2 * b + 1), np.uint8), borderValue=0)
        return inside.reshape(S, S).astype(bool)

    def _classic_tasks(self, inst: _Instance, entry: _ObjectEntry, crop: np.ndarray, m: dict | None,
                       timings: dict[str, float]) -> PoseEstimate | dict:  # fmt: skip
        """Classic (OpenCV feature) correspondences of one instance and its RANSAC problems, or a failure.

        crop [S, S, 3] uint8: the test crop; m: the instance's learned matches, whose kept templates are matched when
        the network voted, else classic retrieval picks them (:func:`.classic_matching.retrieve`).
        """
        t0 = time.perf_counter()
        cc = self.config.classic
        info = {"det_index": inst.index, "det_score": float(inst.det.score), "matcher": "classic",
                "num_fg_patches": int(inst.test_fg.sum())}  # fmt: skip
        tmpl = entry.classic
        if tmpl is None or len(tmpl.desc) == 0:
            return PoseEstimate.failure(entry.obj_id, f"templates of object {entry.obj_id} have no {cc.feature} "
                                        "keypoints with a 3D point (textureless?)", **info)  # fmt: skip
        feats = crop_features(crop, self._classic_mask(inst), cc)
        votes = list(m["kept"]) if m is not None else []
        mode = ("votes" if votes else "retrieval") if cc.views == "auto" else cc.views
        views = votes if mode in ("votes", "union") else []
        if mode in ("retrieval", "union") or not views:
            views = views + [v for v in retrieve(feats, tmpl, cc)[0] if v not in views]
        cm = match_views(feats, tmpl, views, cc)
        timings["classic"] = timings.get("classic", 0.0) + time.perf_counter() - t0
        info.update(top_template=views[0] if views else -1, kept_templates=views, num_correspondences=len(cm.X))
        if self.debug:
            self.last_debug.setdefault(inst.index, {})["classic"] = {
                "crop": inst.crop, "points2d": cm.x, "points3d": cm.X, "template": cm.template, "keypoints": feats.uv}
        if len(cm.X) < cc.min_matches:
            return PoseEstimate.failure(entry.obj_id, f"only {len(cm.X)} {cc.feature} matches (need {cc.min_matches}; "
                                        f"{len(feats)} keypoints in the crop)", **info)  # fmt: skip
        base = self.config.pnp
        cfg = dataclasses.replace(base, reprojection_error=cc.reprojection_error, per_template=not cc.pool_templates,
                                  min_inliers=max(base.min_inliers, cc.min_inliers))  # fmt: skip
        need = max(4, cfg.min_correspondences, cfg.min_inliers)
        groups, reasons = [], []
        for view, sel in ([(v, cm.template == v) for v in views] if cfg.per_template
                          else [(-1, np.ones(len(cm.X), bool))]):  # fmt: skip
            if sel.sum() < need:
                reasons.append(f"view {view}: {int(sel.sum())} {cc.feature} matches (need {need})")
            else:
                groups.append((view, sel))
        p, n = self.patch, self.config.crop_size // self.patch
        cells = np.clip(np.floor((cm.x + 0.5) / p).astype(np.int64), 0, n - 1)  # the patch holding each keypoint
        return {"info": info, "X": cm.X, "x": cm.x, "tmpl": cm.template, "test_patch": cells[:, 1] * n + cells[:, 0],
                "groups": groups, "reasons": reasons, "num_fg": info["num_fg_patches"], "kept": views, "cfg": cfg,
                "name": "classic"}  # fmt: skip

    def _choose(self, inst: _Instance, states: dict[str, dict], results: dict[str, PoseEstimate]) -> PoseEstimate:
        """One matcher's result; for "both", the union of the two match sets decides and fits the pose.

        Each successful pose is scored on ALL correspondences: the fraction of the learned matches it explains (at
        the learned threshold) plus the fraction of the classic ones (at the classic threshold), so each matcher's
        evidence counts the same however many matches it made (patch matches outnumber keypoints ten to one, and
        a lost network's many wrong matches must not outvote the keypoints). The best pose is then polished by
        Levenberg-Marquardt on its union inliers (``_refit_union``), where the precise keypoints and the dense
        patches both constrain it.
        """
        if len(results) == 1:
            return next(iter(results.values()))
        ok = [e for e in results.values() if e.success]
        if not ok:
            first = results.get("learned") or next(iter(results.values()))
            reason = "; ".join(f"{n}: {e.reason}" for n, e in results.items())
            return dataclasses.replace(first, reason=reason, matcher="both")
        if len(ok) == 1:  # the other matcher's matches gave no pose of their own: not trusted in a joint fit either
            return ok[0]
        sets = [(st["X"], st["x"], st["cfg"].reprojection_error, st["test_patch"]) for st in states.values()]
        K = inst.crop.K
        cands = []
        for e in ok:
            Tc = pose_to_crop(e.T, inst.crop)
            frac = sum(float(m.mean()) if len(m) else 0.0 for m in _union_inliers(sets, K, Tc[:3, :3], Tc[:3, 3]))
            cands.append((frac, e.inliers, e, Tc))
        _, _, best, Tc = max(cands, key=lambda c: c[:2])
        fit = _refit_union(sets, K, Tc[:3, :3], Tc[:3, 3], self.config.pnp.min_inliers)
        if fit is None:
            return best
        R, t, masks, err = fit
        T_crop = np.eye(4)
        T_crop[:3, :3], T_crop[:3, 3] = R, t
        T = pose_from_crop(T_crop, inst.crop)
        explained = len(np.unique(np.concatenate([st[3][m] for st, m in zip(sets, masks)])))
        return dataclasses.replace(best, R=T[:3, :3].copy(), t=T[:3, 3].copy(),
                                   score=explained / max(1, best.num_fg_patches),
                                   inliers=int(sum(int(m.sum()) for m in masks)), mean_error_px=err,
                                   num_correspondences=sum(len(st[0]) for st in sets), matcher="both")  # fmt: skip

    @staticmethod
    def _best_view(results: list[tuple[int, PnPResult]]) -> tuple[PnPResult, int] | None:
        """The template's RANSAC result with the most inliers (ties: the lower mean error), or None."""
        best: tuple[PnPResult, int] | None = None
        for view, r in results:
            if r.success and (best is None or (r.num_inliers, -r.mean_error_px)
                              > (best[0].num_inliers, -best[0].mean_error_px)):  # fmt: skip
                best = (r, view)
        return best

    def _refit_batched(self, insts: list[_Instance], states: list, per_inst: dict, todo: list[int], cfg: PnPConfig,
                       dev: torch.device) -> dict[int, tuple]:  # fmt: skip
        """Instance position -> refine_on_inliers' (R, t, inliers, mean error) of its best pose on all its matches."""
        ks, probs, Rs, ts = [], [], [], []
        for k in todo:
            best = self._best_view(per_inst.get(k, []))
            if best is not None and len(states[k]["kept"]) > 1:
                ks.append(k)
                probs.append((states[k]["X"], states[k]["x"], insts[k].crop.K))
                Rs.append(best[0].R)
                ts.append(best[0].t)
        if not ks:
            return {}
        try:
            out = refine_on_inliers_batched(probs, np.stack(Rs), np.stack(ts), cfg.reprojection_error,
                                            min_inliers=cfg.min_inliers, device=dev)  # fmt: skip
        except Exception:  # the per-instance host refit then runs instead
            log.exception("refine_on_inliers_batched raised")
            return {}
        return dict(zip(ks, out))

    def _pnp_finish(self, inst: _Instance, entry: _ObjectEntry, st: dict, results: list[tuple[int, PnPResult]],
                    refit: tuple | None = None) -> PoseEstimate:
        """Best hypothesis by inliers (ties: lower error), optional refit on all templates' inliers, original camera.

        refit: that refit already done (``_refit_batched``); None = done here when the config asks for it."""
        cfg = st["cfg"]
        info, X, x = st["info"], st["X"], st["x"]
        reasons = list(st["reasons"]) + [f"view {v}: {r.reason}" for v, r in results if not r.success]
        best = self._best_view(results)
        if best is None:
            return PoseEstimate.failure(entry.obj_id, "no template gave a pose: " + "; ".join(reasons), **info)
        r, view = best
        R, t = r.R, r.t
        sel = st["tmpl"] == view if cfg.per_template else np.ones(len(X), bool)
        inl = np.nonzero(sel)[0][r.inliers]
        err_px = r.mean_error_px
        if refit is not None:
            R, t, inl, err_px = refit
        elif cfg.per_template and cfg.refit_all and len(st["kept"]) > 1:
            R, t, inl, err_px = refine_on_inliers(X, x, inst.crop.K, R, t, cfg.reprojection_error,
                                                  min_inliers=cfg.min_inliers)  # fmt: skip
        T_crop = np.eye(4)
        T_crop[:3, :3], T_crop[:3, 3] = R, t
        T = pose_from_crop(T_crop, inst.crop)
        # Score: fraction of the foreground test patches the pose explains (distinct test patches among inliers).
        explained = len(np.unique(st["test_patch"][inl]))
        return PoseEstimate(
            obj_id=entry.obj_id, R=T[:3, :3].copy(), t=T[:3, 3].copy(), score=explained / max(1, st["num_fg"]),
            inliers=int(len(inl)), template_index=int(view), success=True, reason=None,
            mean_error_px=float(err_px), **info,
        )  # fmt: skip


def patches_in_image(crop: CropCamera, image_hw: tuple[int, int], patch: int) -> np.ndarray:
    """[P] bool: the crop's patches (row-major grid of ``crop.size // patch``) whose centre lies in the image."""
    n = crop.size // patch
    orig = crop.crop_to_orig(patch_centres((n, n), patch))
    H, W = image_hw
    return (orig[:, 0] >= -0.5) & (orig[:, 0] <= W - 0.5) & (orig[:, 1] >= -0.5) & (orig[:, 1] <= H - 0.5)


def mask_patch_fraction(mask: np.ndarray, crop: CropCamera, patch: int) -> tuple[np.ndarray, np.ndarray]:
    """A detection mask [H, W] (bool or 0/1) in the crop (nearest): the fraction [P] of each patch it covers, and the
    crop mask [S, S] bool itself."""
    import cv2

    S = crop.size
    m = np.asarray(mask)
    m8 = m.view(np.uint8) if m.dtype == np.bool_ and m.flags.c_contiguous else (m != 0).astype(np.uint8)  # no copy
    mc = warp_to_crop(m8, crop, interpolation=cv2.INTER_NEAREST)  # [S, S] uint8 in {0, 1}
    n = S // patch  # foreground pixels per patch, summed one axis at a time (4x faster than a float mean)
    counts = mc.reshape(n, patch, S).sum(axis=1, dtype=np.int32).reshape(n, n, patch).sum(axis=2)
    return (counts / float(patch * patch)).reshape(-1), mc.astype(bool)


def _union_inliers(sets: list[tuple], K: np.ndarray, R: np.ndarray, t: np.ndarray) -> list[np.ndarray]:
    """Per correspondence set (X [n, 3], x [n, 2], threshold px, ...): the matches the crop pose (R, t) reprojects
    within that set's threshold (and in front of the camera), as bool masks."""
    out = []
    for X, x, thr, *_ in sets:
        cam = X @ R.T + t
        z = cam[:, 2]
        uv = (cam @ K.T)[:, :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[:, None]
        out.append((z > 0) & (np.linalg.norm(uv - x, axis=1) < thr))
    return out


def _refit_union(sets: list[tuple], K: np.ndarray, R: np.ndarray, t: np.ndarray, min_inliers: int = 4,
                 rounds: int = 2) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], float] | None:
    """Levenberg-Marquardt on the union of the sets' inliers (each at its own threshold), inliers recomputed
    between rounds. Returns (R, t, inlier masks per set, mean inlier error px), or None when too few agree or LM
    fails (the caller keeps its pose).

    The sets are weighted by inverse variance, taking each set's noise to scale with its threshold: a match of a set
    with a threshold k times tighter counts round(k^2) times (OpenCV's LM has no weights, so it is repeated).
    """
    import cv2

    top = max(s[2] for s in sets)
    reps = [max(1, int(round((top / s[2]) ** 2))) for s in sets]
    masks = _union_inliers(sets, K, R, t)
    for _ in range(rounds):
        if sum(int(m.sum()) for m in masks) < max(4, min_inliers):
            return None
        X = np.concatenate([np.repeat(s[0][m], n, axis=0) for s, m, n in zip(sets, masks, reps)])
        x = np.concatenate([np.repeat(s[1][m], n, axis=0) for s, m, n in zip(sets, masks, reps)])
        try:
            rv, tv = cv2.solvePnPRefineLM(X, x, K, None, cv2.Rodrigues(R)[0], t.reshape(3, 1).copy())
        except cv2.error:
            return None
        R2, t2 = cv2.Rodrigues(rv)[0], tv.reshape(3)
        if not (np.isfinite(R2).all() and np.isfinite(t2).all()) or t2[2] <= 0:
            return None
        R, t = R2, t2
        new = _union_inliers(sets, K, R, t)
        if all(np.array_equal(a, b) for a, b in zip(new, masks)):
            break
        masks = new
    if sum(int(m.sum()) for m in masks) < max(4, min_inliers):
        return None
    errs = []
    for (X, x, *_), m in zip(sets, masks):
        cam = X[m] @ R.T + t
        errs.append(np.linalg.norm((cam @ K.T)[:, :2] / cam[:, 2:3] - x[m], axis=1))
    return R, t, masks, float(np.concatenate(errs).mean())


def _safe_pnp(X: np.ndarray, x: np.ndarray, K: np.ndarray, cfg: PnPConfig) -> PnPResult:
    try:
        return solve_pnp_ransac(X, x, K, cfg)
    except Exception as e:  # never let one RANSAC problem stop the image
        log.exception("solve_pnp_ransac raised")
        return PnPResult(False, np.eye(3), np.zeros(3), np.zeros(0, np.int64), f"{type(e).__name__}: {e}")


def _safe_pnp_batched(problems: list, cfg: PnPConfig, device: torch.device) -> list[PnPResult]:
    if not problems:
        return []
    try:
        return solve_pnp_ransac_batched(problems, cfg, device)
    except Exception as e:  # a failure of the batch fails its problems, never the image
        log.exception("solve_pnp_ransac_batched raised")
        return [PnPResult(False, np.eye(3), np.zeros(3), np.zeros(0, np.int64), f"{type(e).__name__}: {e}")
                for _ in problems]
