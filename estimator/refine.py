"""Pose refinement after PnP: render the object at the current pose and compare (RGB), or fit it to depth (RGB-D).

One entry point, :func:`refine`, for every caller (the ``estimate`` workflow, BOP runs, the Python API). The object
is a :class:`opformer_mf.templates.renderable.Renderable` (the CAD mesh, or the NeRF of onboarding).

RGB render-and-compare (``mode="rgb"``), per iteration, for every instance of the image at once (renders and
descriptors in one call per object, PnP in one call for all):

1. A virtual crop camera looks at the object's bounding sphere projected at the current pose (``crop_camera`` of the
   sphere's box); the image is cropped with it and the object rendered with it, so the render is a template at
   exactly the estimated view (no viewpoint or in-plane gap left for the descriptors to bridge).
2. The crop is matched to its own render with the estimator's descriptors (the pipeline's ``DescriptorProvider``;
   with the network, ``ModelProvider.describe_own`` decodes each crop against its own render alone, so an instance
   refines alike whatever else is in its image) by the pipeline's dual-softmax mutual nearest neighbours.
3. Patch matches are quantised to the patch grid, which leaves a dead zone: an error under half a patch matches every
   patch to its own place and PnP returns the pose it started from. So each match is moved to the sub-patch peak of
   its similarity over the 3 x 3 render patches around it (a quadratic fitted to the log similarity, ``_peak``),
   and the same peak of the render's own patch (the render described as an image) is subtracted: the fit's bias,
   e.g. from foreshortening at the rim, cancels, and a crop equal to the render gives exactly zero shift. A match
   whose shift cannot be measured is dropped (``subpatch``).
4. The matched render pixels are lifted to 3D through the render's depth (bilinear in inverse depth, exact on a
   plane), and the project's PnP (RANSAC + LM polish) solves the pose from the test patch centres.

Depth (``mode="depth"``): point-to-plane ICP (:mod:`.icp`) of the surface the render shows at the current pose to
the observed depth inside the detection mask (or box), robust to occluders and background; one ICP call for every
instance of the image.

Every update is kept only when a score that uses no ground truth rises (``min_gain``): RGB, the similarity of each
crop patch to the render patch at the same place over the render's foreground (relative to the render's similarity
to itself), averaged with the silhouette IoU of the render and the detection mask when there is one; depth, the
fraction of the rendered surface the depth image confirms. The score of a pose comes from the render made at that
pose, i.e. from the next iteration's first step, so refinement never makes a pose worse by its own measure. It
stops after ``iterations`` updates, at the first rejected update, when an update is below ``min_rotation_deg`` and
``min_translation_mm``, or when a candidate lies further from the coarse pose than ``max_rotation_deg`` /
``max_translation_radii`` (refinement is local; a wrong object can raise a score far away).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from opformer_mf.bop.results import Detection
from opformer_mf.devices import resolve_device
from opformer_mf.files import DataError, read_depth_mm
from opformer_mf.geometry import (CropCamera, check_K, crop_camera, pose_from_crop, pose_to_crop, rotation_angle_deg,
                                  warp_to_crop)
from opformer_mf.templates.renderable import RenderBatch
from opformer_mf.templates.template_set import TemplateSet

from .classic_matching import lift_pixels
from .icp import ICPConfig, depth_fit_score, icp_point_to_plane, surface_points
from .matching import MatchConfig, match_descriptors_batched
from .oracle import crop_nocs
from .pipeline import mask_patch_fraction, patches_in_image
from .pnp import PnPConfig, PnPResult, PoseEstimate, patch_centres, solve_pnp_ransac

__all__ = ["MODES", "RefineConfig", "RefineInputError", "RefineResult", "Refinement", "check_depth", "load_depth",
           "refine", "resolve_mode", "sphere_box"]  # fmt: skip

log = logging.getLogger(__name__)

MODES = ("none", "rgb", "depth", "auto")


class RefineInputError(DataError):
    """Refinement input that cannot be used (depth of another size, NaN depth, a depth PNG without its scale...)."""


@dataclass(frozen=True)
class RefineConfig:
    mode: str = "auto"  # none | rgb | depth | auto (depth when given, else rgb when the object renders, else none)
    iterations: int = 3  # pose updates at most
    crop_size: int = 224  # rgb: test crop px, a multiple of the patch size (use the estimator's crop size)
    crop_pad: float = 1.0  # crop side = the projected bounding sphere's box x pad
    subpatch: bool = True  # rgb: sub-patch peak of each match's similarity (module notes)
    min_gain: float = 1e-4  # an update is kept when the score rises by more than this
    min_rotation_deg: float = 0.02  # smaller updates (and translations under min_translation_mm) end the iterations
    min_translation_mm: float = 0.05
    # refinement is local: a pose further than this from the coarse one is not kept, whatever its score (a wrong
    # object or a wrong match can raise a score far away)
    max_rotation_deg: float = 60.0
    max_translation_radii: float = 1.0  # object radii
    max_depth_jump: float = 0.1  # lifting / surface points: max depth spread of neighbouring pixels, object radii
    depth_render_size: int = 128  # depth: px of the render whose surface points ICP fits
    device: str = "auto"  # depth: where ICP runs ("auto": CUDA when available); rgb runs on the provider's device
    match: MatchConfig = field(default_factory=MatchConfig)
    pnp: PnPConfig = field(default_factory=lambda: PnPConfig(reprojection_error=7.0))  # crop px (half a patch)
    icp: ICPConfig = field(default_factory=ICPConfig)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"RefineConfig.mode must be one of {MODES}, got {self.mode!r}")
        if self.iterations < 0:
            raise ValueError(f"RefineConfig.iterations must be >= 0, got {self.iterations}")


@dataclass
class Refinement:
    """One instance: the coarse and the refined pose (the same array when no update was kept) and how it went."""

    det_index: int
    obj_id: int
    T_coarse: np.ndarray  # [4, 4] T_cam_from_obj mm
    T: np.ndarray  # [4, 4] refined
    mode: str = "none"  # what ran on this instance: none | rgb | depth
    score_coarse: float = float("nan")  # ground-truth-free score of the coarse pose
    score: float = float("nan")  # ... of the returned pose (>= score_coarse)
    iterations: int = 0  # updates kept
    steps: int = 0  # renders made (one per update tried, plus the coarse pose's)
    reason: str | None = None  # why it stopped, or why it did not run

    @property
    def changed(self) -> bool:
        return not np.array_equal(self.T, self.T_coarse)

    def record(self) -> dict:
        """JSON-ready fields for the poses file (the coarse pose too when the refined one differs)."""
        f = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
        out = {"mode": self.mode, "changed": self.changed, "score_coarse": f(self.score_coarse),
               "score": f(self.score), "iterations": int(self.iterations), "steps": int(self.steps),
               "reason": self.reason}  # fmt: skip
        if self.changed:
            out.update({"R_coarse": self.T_coarse[:3, :3].tolist(), "t_coarse": self.T_coarse[:3, 3].tolist()})
        return out


@dataclass
class RefineResult:
    mode: str  # the mode that ran (auto resolved)
    requested: str
    iterations: int
    instances: list[Refinement]  # one per coarse pose, in order
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)  # render, describe, match, pnp, icp (s)

    def apply(self, estimates: Sequence[PoseEstimate]) -> list[PoseEstimate]:
        """``estimates`` (the coarse ones given to :func:`refine`, same order) with the refined R and t."""
        if len(estimates) != len(self.instances):
            raise ValueError(f"apply: {len(estimates)} estimates for {len(self.instances)} refinements")
        return [replace(e, R=r.T[:3, :3].copy(), t=r.T[:3, 3].copy()) if r.changed and e.success else e
                for e, r in zip(estimates, self.instances)]  # fmt: skip

    def summary(self) -> dict:
        """Run-level record (poses JSON, BOP run summary): mode, counts, time per instance per iteration."""
        steps = sum(r.steps for r in self.instances)
        return {"mode": self.mode, "requested": self.requested, "iterations": self.iterations,
                "instances": sum(r.mode != "none" for r in self.instances),
                "changed": sum(r.changed for r in self.instances), "seconds": self.seconds,
                "seconds_per_instance_step": self.seconds / steps if steps else None,
                "timings": dict(self.timings)}  # fmt: skip


# --------------------------------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------------------------------
def check_depth(depth: np.ndarray, image_hw: tuple[int, int], depth_scale: float | None = None,
                where: str = "depth") -> np.ndarray:  # fmt: skip
    """Depth in mm as float32 [H, W] (0 = none), checked against the image size.

    Integer depth (a sensor's raw units) needs ``depth_scale`` (mm per unit); float depth is taken as mm.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise RefineInputError(f"{where}: must be a single-channel [H, W] image, got shape {d.shape}")
    if d.shape != tuple(image_hw):
        raise RefineInputError(f"{where}: is {d.shape[1]}x{d.shape[0]} but the image is {image_hw[1]}x{image_hw[0]}")
    if np.issubdtype(d.dtype, np.integer):
        if depth_scale is None:
            raise RefineInputError(f"{where}: integer depth needs its depth scale (mm per unit: --depth-scale; "
                                   f"BOP: depth_scale in scene_camera.json)")  # fmt: skip
    elif not np.issubdtype(d.dtype, np.floating):
        raise RefineInputError(f"{where}: unsupported dtype {d.dtype}")
    if depth_scale is not None and not (np.isfinite(depth_scale) and depth_scale > 0):
        raise RefineInputError(f"{where}: depth scale must be a positive number, got {depth_scale}")
    d = d.astype(np.float32) * np.float32(1.0 if depth_scale is None else depth_scale)
    bad = ~np.isfinite(d)
    if bad.any():
        raise RefineInputError(f"{where}: {int(bad.sum())} pixels are NaN or infinite (mark missing depth with 0)")
    if (d < 0).any():
        raise RefineInputError(f"{where}: {int((d < 0).sum())} pixels are negative")
    return d


def load_depth(path: str | Path, depth_scale: float | None, image_hw: tuple[int, int] | None = None) -> np.ndarray:
    """A depth image file (16-bit PNG, float TIFF) -> float32 [H, W] mm, read as BOP depth is
    (``files.read_depth_mm``: value x ``depth_scale``) and checked like :func:`check_depth`."""
    if depth_scale is None:
        raise RefineInputError(f"{path}: a depth image needs its depth scale (mm per unit: --depth-scale S)")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise RefineInputError(f"{path}: depth scale must be a positive number, got {depth_scale}")
    d = read_depth_mm(path, depth_scale)
    return check_depth(d, d.shape if image_hw is None else image_hw, where=str(path))


def resolve_mode(mode: str, has_depth: bool, can_render: bool, has_provider: bool) -> str:
    """The mode that runs: ``auto`` -> depth when there is depth, else rgb when the object renders, else none.

    An explicit mode whose inputs are missing raises RefineInputError saying which."""
    if mode not in MODES:
        raise ValueError(f"refine mode must be one of {MODES}, got {mode!r}")
    if mode == "auto":
        return "depth" if has_depth and can_render else "rgb" if can_render and has_provider else "none"
    if mode != "none" and not can_render:
        raise RefineInputError(f"--refine {mode} needs the object to render (--object FILE, or templates that "
                               f"record it)")  # fmt: skip
    if mode == "depth" and not has_depth:
        raise RefineInputError("--refine depth needs a depth image (--depth PNG --depth-scale S)")
    if mode == "rgb" and not has_provider:
        raise RefineInputError("--refine rgb needs the estimator's descriptor provider (provider=)")
    return mode


def sphere_box(T: np.ndarray, frame, K: np.ndarray) -> np.ndarray:
    """[4] x, y, w, h (BOP pixels) of the object's bounding sphere projected at pose T: the crop region of a pose."""
    c = T[:3, :3] @ frame.center + T[:3, 3]
    z, r = float(c[2]), float(frame.radius)
    if z <= r * 1.01:
        raise ValueError(f"object centre at z = {z:.1f} mm is within its radius {r:.1f} mm of the camera")
    u = K[0, 0] * c[0] / z + K[0, 1] * c[1] / z + K[0, 2]
    v = K[1, 1] * c[1] / z + K[1, 2]
    half = r / np.sqrt(z * z - r * r)
    hu, hv = K[0, 0] * half, K[1, 1] * half
    return np.array([u - hu + 0.5, v - hv + 0.5, 2 * hu, 2 * hv])


def _pose_of(p: Any) -> np.ndarray | None:
    if p is None:
        return None
    if isinstance(p, PoseEstimate):
        return p.T if p.success else None
    T = np.asarray(p, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"refine: a coarse pose must be a PoseEstimate or a finite [4, 4] array, got {T.shape}")
    return T


# --------------------------------------------------------------------------------------------------------------------
# the accept-or-stop loop shared by both modes
# --------------------------------------------------------------------------------------------------------------------
@dataclass
class _Obs:
    """What one render at the current poses of k instances gives: their scores and the next poses (None: stop)."""

    score: np.ndarray  # [k]
    candidate: list[np.ndarray | None]
    reason: list[str | None]


def _iterate(observe: Callable[[np.ndarray, np.ndarray], _Obs], T0: np.ndarray, cfg: RefineConfig,
             radius: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str | None]]:
    """Observe, keep the pose when its score beat the best so far, move to the candidate, repeat. Candidates more
    than ``max_rotation_deg`` / ``max_translation_radii`` x radius [B] (each instance's object) from T0 end the
    iterations.

    Returns (T [B, 4, 4], score of T0 [B], score of T [B], updates kept [B], renders [B], reasons)."""
    B = len(T0)
    cur, best = T0.copy(), T0.copy()
    s0, sb = np.full(B, np.nan), np.full(B, -np.inf)
    kept, steps = np.zeros(B, np.int64), np.zeros(B, np.int64)
    reason: list[str | None] = [None] * B
    active = np.ones(B, bool)
    for step in range(cfg.iterations + 1):
        idx = np.nonzero(active)[0]
        if not len(idx):
            break
        obs = observe(idx, cur[idx])
        for j, i in enumerate(idx):
            steps[i] += 1
            s = float(obs.score[j])
            if step == 0:
                s0[i] = sb[i] = s
            elif s > sb[i] + cfg.min_gain:
                best[i], sb[i], kept[i] = cur[i], s, kept[i] + 1
            else:
                active[i], reason[i] = False, f"update {step} not kept: score {s:.4f} <= {sb[i]:.4f}"
                continue
            c = obs.candidate[j]
            if step == cfg.iterations:
                active[i], reason[i] = False, f"{cfg.iterations} iterations"
            elif c is None:
                active[i], reason[i] = False, obs.reason[j] or "no update"
            elif (rotation_angle_deg(c[:3, :3], T0[i][:3, :3]) > cfg.max_rotation_deg
                  or np.linalg.norm(c[:3, 3] - T0[i][:3, 3]) > cfg.max_translation_radii * radius[i]):  # fmt: skip
                active[i], reason[i] = False, f"update {step + 1} too far from the coarse pose"
            elif (rotation_angle_deg(c[:3, :3], cur[i][:3, :3]) < cfg.min_rotation_deg
                  and np.linalg.norm(c[:3, 3] - cur[i][:3, 3]) < cfg.min_translation_mm):  # fmt: skip
                active[i], reason[i] = False, f"converged after {kept[i]} updates"
            else:
                cur[i] = c
    sb[~np.isfinite(sb)] = np.nan
    return best, s0, sb, kept, steps, reason


# --------------------------------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------------------------------
def refine(image: np.ndarray, K: np.ndarray, detections: Sequence[Any], coarse_poses: Sequence[Any], obj: Any,
           depth: np.ndarray | None = None, config: RefineConfig | None = None, *, provider: Any = None,
           depth_scale: float | None = None) -> RefineResult:  # fmt: skip
    """Refine the coarse poses of one image's detections against the object.

    image uint8 [H, W, 3]; K [3, 3]; detections: what ``PoseEstimator.estimate`` takes (Detection, dict, tuple);
    coarse_poses: one per detection (PoseEstimate, [4, 4] T_cam_from_obj, or None; failures are passed through);
    obj: a Renderable, or {obj_id: Renderable}; depth [H, W] mm (float; integer needs ``depth_scale``) or None;
    provider: the estimator's DescriptorProvider (``PoseEstimator.provider``), needed by the rgb mode.
    """
    t_start = time.perf_counter()
    cfg = config or RefineConfig()
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"refine: image must be uint8 [H, W, 3], got {image.dtype} {image.shape}")
    K = check_K(K, "refine: K")
    depth_mm = None if depth is None else check_depth(depth, image.shape[:2], depth_scale)
    dets = [Detection.coerce(d) for d in detections]
    if len(coarse_poses) != len(dets):
        raise ValueError(f"refine: {len(coarse_poses)} coarse poses for {len(dets)} detections")
    objs = obj if isinstance(obj, Mapping) else None
    can_render = obj is not None and (objs is None or len(objs) > 0)
    mode = resolve_mode(cfg.mode, depth_mm is not None, can_render, provider is not None)
    out: list[Refinement] = []
    for i, p in enumerate(coarse_poses):
        T = _pose_of(p)
        j = p.det_index if isinstance(p, PoseEstimate) and 0 <= p.det_index < len(dets) else i
        oid = int(p.obj_id) if isinstance(p, PoseEstimate) else int(dets[j].obj_id)
        Tc = np.eye(4) if T is None else T
        r = Refinement(j, oid, Tc, Tc, reason="no coarse pose" if T is None else None)
        if T is not None and mode != "none" and objs is not None and oid not in objs:
            r.reason = f"no object to render for obj_id {oid}"
        elif T is not None and dets[j].mask is not None and np.shape(dets[j].mask) != image.shape[:2]:
            r.reason = f"detection mask has shape {np.shape(dets[j].mask)}, image is {image.shape[0]}x{image.shape[1]}"
        out.append(r)
    timings = {"render": 0.0, "describe": 0.0, "match": 0.0, "pnp": 0.0, "icp": 0.0}
    # Every instance of the image in one loop, whatever its object: renders and descriptors per object, the crops,
    # matching, PnP and ICP of all of them together.
    ks = [k for k, r in enumerate(out) if mode != "none" and r.reason is None]
    if ks:
        rends = [objs[out[k].obj_id] if objs is not None else obj for k in ks]
        sub = [dets[out[k].det_index] for k in ks]
        if mode == "rgb":
            observe = _RgbObserver(image, K, sub, rends, provider, cfg, timings)
        else:
            observe = _DepthObserver(depth_mm, K, sub, rends, cfg, timings, resolve_device(cfg.device))
        radius = np.array([float(r.frame.radius) for r in rends])
        T, s0, sb, kept, steps, reasons = _iterate(observe, np.stack([out[k].T_coarse for k in ks]), cfg, radius)
        for n, k in enumerate(ks):
            out[k] = replace(out[k], T=T[n] if kept[n] else out[k].T_coarse, mode=mode, score_coarse=float(s0[n]),
                             score=float(sb[n]), iterations=int(kept[n]), steps=int(steps[n]), reason=reasons[n])
    res = RefineResult(mode, cfg.mode, cfg.iterations, out, time.perf_counter() - t_start, timings)
    log.info("refine (%s): %d of %d instances changed in %.3f s", mode, res.summary()["changed"], len(out),
             res.seconds)  # fmt: skip
    return res


# --------------------------------------------------------------------------------------------------------------------
# rgb: render and compare
# --------------------------------------------------------------------------------------------------------------------
def _own_render(desc, views: Tensor, n_views: int) -> tuple[Tensor, Tensor]:
    """Each descriptor row's own render's template descriptors at every render patch ([R, L, Pt, D], zero at
    background) and their foreground [R, Pt]: row r belongs to render ``views[r]`` of the ``n_views`` in the
    embedding (in order)."""
    fg = desc.template_fg.to(desc.templates.device).bool()
    Pt = fg.numel() // n_views
    slot = (torch.cumsum(fg.long(), 0) - 1).clamp_min(0).reshape(n_views, Pt)[views]  # [R, Pt]
    vr = fg.reshape(n_views, Pt)[views]
    tt = desc.templates.float()  # [1 or R, L, M_fg, D]
    if tt.shape[0] == 1:
        own = tt[0][:, slot].permute(1, 0, 2, 3)
    else:
        own = tt[torch.arange(len(views), device=tt.device)[:, None], :, slot].permute(0, 2, 1, 3)
    return own * vr[:, None, :, None], vr


def _peak(ap: Tensor, t: Tensor, vr: Tensor, rows: Tensor, q: Tensor, grid: int, floor: float = 0.02,
          min_samples: int = 7) -> tuple[Tensor, Tensor]:  # fmt: skip
    """Sub-patch peak of the similarity of descriptors ap [k, D] to the render patches around q [k] of render rows
    ``rows`` (t [R, Pt, D] layer-averaged, vr [R, Pt] foreground): the vertex of a quadratic fitted (least squares)
    to the log similarity of the 3 x 3 patches around q, which is exact for a Gaussian fall-off in any (anisotropic)
    metric. Returns offsets [k, 2] (x, y) in patches and good [k]: at least ``min_samples`` of the 9 are foreground
    with a similarity above ``floor`` x the largest of the 9, the fit has a maximum, within 0.75 patch."""
    b = rows
    col, row = q % grid, q // grid
    dxy = [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    logs, oks = [], []
    for dx, dy in dxy:
        inside = (col + dx >= 0) & (col + dx < grid) & (row + dy >= 0) & (row + dy < grid)
        qq = torch.where(inside, q + dx + dy * grid, q)
        s = (ap * t[b, qq]).sum(-1)
        oks.append(inside & vr[b, qq])
        logs.append(s)
    sim = torch.stack(logs, 1).double()
    ok9 = torch.stack(oks, 1) & (sim > floor * sim.max(1, keepdim=True).values.clamp_min(1e-6))
    l, w = torch.log(sim.clamp_min(1e-12)), ok9.double()  # [k, 9]
    x = torch.tensor([d[0] for d in dxy], dtype=torch.float64, device=l.device)
    y = torch.tensor([d[1] for d in dxy], dtype=torch.float64, device=l.device)
    A = torch.stack([torch.ones_like(x), x, y, x * x, x * y, y * y], 1)  # [9, 6]
    M = torch.einsum("ki,ij,il->kjl", w, A, A) + 1e-9 * torch.eye(6, dtype=l.dtype, device=l.device)
    th = torch.linalg.solve(M, torch.einsum("ki,ij,ki->kj", w, A, l)[..., None])[..., 0]
    Hs = torch.stack([torch.stack([2 * th[:, 3], th[:, 4]], -1), torch.stack([th[:, 4], 2 * th[:, 5]], -1)], -2)
    det = Hs[:, 0, 0] * Hs[:, 1, 1] - Hs[:, 0, 1] ** 2
    good = (w.sum(1) >= min_samples) & (Hs[:, 0, 0] < 0) & (det > 1e-9)
    Hs = torch.where(good[:, None, None], Hs, -torch.eye(2, dtype=l.dtype, device=l.device).expand_as(Hs))
    o = -torch.linalg.solve(Hs, th[:, 1:3, None])[..., 0]
    good &= (o.abs() <= 0.75).all(1)
    return torch.where(good[:, None], o, torch.zeros_like(o)).to(ap.dtype), good


def _soft_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of a bool mask and a soft one in [0, 1] (sum of minima over sum of maxima)."""
    a = a.astype(np.float32)
    u = np.maximum(a, b).sum()
    return float(np.minimum(a, b).sum() / u) if u > 0 else 0.0


@dataclass
class _View:
    """One instance's crop at the current pose and what it holds."""

    j: int  # position in the observed batch
    crop: CropCamera
    pixels: np.ndarray | None  # [S, S, 3] uint8 the image in the crop (CPU; on CUDA all crops are cut there)
    inside: np.ndarray  # [P] bool patch centres inside the image
    test_fg: np.ndarray  # [P] bool ... and on the detection mask (when there is one)
    mask: np.ndarray | None  # [S, S] float32 detection mask in the crop (bilinear), None without one
    nocs: np.ndarray | None  # [S, S, 3] ground-truth NOCS in the crop (oracle descriptors), None without


def _clock(device: torch.device) -> float:
    """perf_counter once the device's queued work is done (CUDA stage timings then measure the work)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def _by_object(objs: Sequence[Any], idx: np.ndarray) -> list[list[int]]:
    """Positions 0..len(idx)-1 grouped by the object (the same Renderable) of instance idx[n], first seen first."""
    by: dict[int, list[int]] = {}
    for n, i in enumerate(idx):
        by.setdefault(id(objs[int(i)]), []).append(n)
    return list(by.values())


class _RgbObserver:
    """Render at the given poses, compare each crop with its render: the poses' scores and the next poses.

    The crop follows the pose (centred on its projected bounding sphere), so a pose's score is a function of the pose
    alone, and the patch grid meets the object at a new phase every iteration. Renders and descriptors are made per
    object (one call for all its instances), the PnP of every instance in one call."""

    def __init__(self, image, K, dets, objs, provider, cfg: RefineConfig, timings: dict[str, float]) -> None:
        self.image, self.K, self.dets, self.objs, self.provider, self.cfg = image, K, dets, objs, provider, cfg
        self.timings = timings
        self.dev = provider.device
        self.patch = int(provider.patch_size)
        self._image_t: Tensor | None = None  # the image on the device (CUDA crops), uploaded once
        if cfg.crop_size % self.patch:
            raise ValueError(f"RefineConfig.crop_size {cfg.crop_size} is not a multiple of the patch size {self.patch}")

    def _view(self, i: int, j: int, T: np.ndarray) -> _View | str:
        """Instance i's crop at pose T (batch position j), or why there is none."""
        import cv2

        d, p, S, hw = self.dets[i], self.patch, self.cfg.crop_size, self.image.shape[:2]
        try:
            crop = crop_camera(self.K, sphere_box(T, self.objs[i].frame, self.K), S, self.cfg.crop_pad)
        except ValueError as e:
            return str(e)
        mask = None if d.mask is None else warp_to_crop(np.asarray(d.mask, np.float32), crop, cv2.INTER_LINEAR)
        pixels = None if self.dev.type == "cuda" else warp_to_crop(self.image, crop)
        inside = patches_in_image(crop, hw, p)
        test_fg = inside if d.mask is None else inside & (mask_patch_fraction(d.mask, crop, p)[0] >= 0.5)
        return _View(j, crop, pixels, inside, test_fg, mask, None if d.nocs is None else crop_nocs(d.nocs, crop))

    def __call__(self, idx: np.ndarray, Ts: np.ndarray) -> _Obs:
        k = len(idx)
        score, cand, why = np.zeros(k), [None] * k, [None] * k
        views: dict[int, _View] = {}
        for j, (i, T) in enumerate(zip(idx, Ts)):
            v = self._view(int(i), j, T)
            if isinstance(v, str):
                why[j] = v
            else:
                views[j] = v
        problems: list[tuple] = []
        for group in _by_object(self.objs, idx):
            vs = [views[j] for j in group if j in views]
            if vs:
                problems += self._observe_object(int(idx[vs[0].j]), vs, Ts, score, why)
        self._solve(problems, cand, why)
        return _Obs(score, cand, why)

    def _observe_object(self, i0: int, vs: list[_View], Ts: np.ndarray, score: np.ndarray, why: list) -> list[tuple]:
        """Render the instances ``vs`` of one object (that of instance i0) and compare: their scores (into score) and
        PnP inputs."""
        S, obj = self.cfg.crop_size, self.objs[i0]
        Tc = np.stack([pose_to_crop(Ts[v.j], v.crop) for v in vs])
        t0 = _clock(self.dev)
        rb = obj.render(np.stack([v.crop.K for v in vs]), Tc, S, S)
        self.timings["render"] += _clock(self.dev) - t0
        full = rb.mask.reshape(len(rb), -1).any(1)
        for n in np.nonzero(~full)[0]:
            why[vs[n].j] = "the render at this pose is empty"
        sel = np.nonzero(full)[0]
        if not len(sel):
            return []
        if len(sel) < len(rb):
            rb, vs, Tc = RenderBatch(rb.rgb[sel], rb.depth[sel], rb.xyz[sel]), [vs[n] for n in sel], Tc[sel]
        return self._compare(vs, Tc, rb, obj, int(self.dets[i0].obj_id), score)

    def _describe(self, views: list[_View], Tc: np.ndarray, rb: RenderBatch, frame, obj_id: int
                  ) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
        """Descriptors of the B test crops (rows 0..B-1) and, for the sub-patch step, of the renders as images (rows
        B..2B-1), with the renders as a B-view template set (view n = instance n): (image [R, L, P, D], each row's
        own render's template descriptors [R, L, Pt, D] (zero at background), that render's foreground [R, Pt]).
        A provider with ``describe_own`` describes each row against its own render only (rows independent of the
        batch); otherwise the rows are decoded against all B renders and each keeps its own render's part."""
        cfg, dev = self.cfg, self.dev
        B = len(views)
        # level 0 / vertex 0: the views have no icosphere meaning (nothing here asks for neighbours)
        ts = TemplateSet(obj_id=obj_id, rgb=rb.rgb, depth=rb.depth, mask=rb.mask, nocs=rb.nocs(frame),
                         K=np.stack([v.crop.K for v in views]), poses=Tc, frame=frame, level=0,
                         view_vertex=np.zeros(B, np.int64))  # fmt: skip
        if dev.type == "cuda":  # every crop in one grid_sample of the image uploaded once (the pipeline's crops)
            from .crops import image_to_tensor, warp_to_crops

            if self._image_t is None:
                self._image_t = image_to_tensor(self.image, dev)
            x = warp_to_crops(self._image_t, [v.crop for v in views])
        else:
            x = torch.from_numpy(np.stack([v.pixels for v in views])).to(dev).permute(0, 3, 1, 2).float().div_(255.0)
        if cfg.subpatch:
            x = torch.cat([x, torch.from_numpy(rb.rgb).to(dev).permute(0, 3, 1, 2).float().div_(255.0)])
        # What a provider may read besides the pixels: each row's detection and crop camera. The rows are crops
        # already, so each gets the identity crop of itself, and its ground-truth NOCS (oracle descriptors, tests)
        # in crop pixels where known.
        S = cfg.crop_size
        nocs: list = [v.nocs for v in views]
        crops = [CropCamera(v.crop.K, np.eye(3), v.crop.K, S) for v in views]
        if cfg.subpatch:
            nocs += list(np.where(rb.mask[..., None], ts.nocs, np.nan))
            crops += crops
        if any(n is None for n in nocs):
            nocs = [None] * len(nocs)
        rows = [(Detection(obj_id, np.zeros(4), nocs=n), c) for n, c in zip(nocs, crops)]
        rows_of = torch.arange(B, device=dev).repeat(2 if cfg.subpatch else 1)  # each row's render
        own_fn = getattr(self.provider, "describe_own", None)
        if cfg.subpatch and own_fn is not None:  # the renders are rows B..2B-1: one backbone pass for both
            return own_fn(x, ts, torch.arange(B, 2 * B, device=dev), rows_of, {})
        desc = self.provider.describe(x, rows, self.provider.encode_templates(ts), {})
        return (desc.image, *_own_render(desc, rows_of, B))

    def _compare(self, views: list[_View], Tc: np.ndarray, rb: RenderBatch, obj, obj_id: int, score: np.ndarray
                 ) -> list[tuple]:  # fmt: skip
        """Scores (written into score) and PnP inputs (batch position, crop, render pose, render depth, matches
        [m, 4] test patch, render patch, sub-patch offset x, y, max depth jump) of one object's instances."""
        cfg, p, dev = self.cfg, self.patch, self.dev
        B, S = len(views), cfg.crop_size
        t0 = _clock(dev)
        image, own, vr = self._describe(views, Tc, rb, obj.frame, obj_id)
        t1 = _clock(dev)
        self.timings["describe"] += t1 - t0
        inside = np.stack([v.inside for v in views])
        test_fg = np.stack([v.test_fg for v in views])
        R, Pt = vr.shape
        L = list(cfg.match.layers) if cfg.match.layers is not None else list(range(image.shape[1]))
        a = image.float()[:, L].transpose(1, 2).reshape(R, image.shape[2], -1) / len(L)
        t = own.float()[:, L].transpose(1, 2).reshape(R, Pt, -1)
        # Score: similarity of each crop patch to the render patch at the same place, over the render's foreground
        # (relative to the render's own, with the sub-patch rows), and the silhouette IoU with the detection mask.
        w = vr[:B] & torch.from_numpy(inside).to(dev)
        num = ((a[:B] * t[:B]).sum(-1).clamp_min(0) * w).sum(1)
        den = ((a[B:] * t[B:]).sum(-1).clamp_min(0) * w).sum(1) if cfg.subpatch else w.sum(1).float()
        aligned = (num / den.clamp_min(1e-9)).clamp(0, 1).cpu().numpy()
        m = match_descriptors_batched(image[:B], own[:B], torch.ones(Pt, dtype=torch.bool, device=dev), 1,
                                      torch.zeros((1, 0), dtype=torch.long), torch.from_numpy(test_fg).to(dev),
                                      cfg.match)  # fmt: skip
        b, tp, q = m.instance, m.test_patch, m.template_patch
        fg = vr[b, q]
        b, tp, q = b[fg], tp[fg], q[fg]
        off = torch.zeros(len(q), 2, device=dev)
        if cfg.subpatch:
            # test patch tp against the render around q, minus the render's own patch q against the same: the
            # difference is the sub-patch shift, free of the fit's bias (0 where the crop equals the render)
            o_t, g_t = _peak(a[b, tp], t, vr, b, q, S // p)
            o_r, g_r = _peak(a[b + B, q], t, vr, b + B, q, S // p)
            # A match whose shift cannot be measured is dropped (its node would pull the pose to the grid), unless
            # that leaves an instance few (similarities falling off within a patch): it then keeps all its nodes.
            ok = g_t & g_r
            n_all = torch.bincount(b, minlength=B)
            few = torch.bincount(b[ok], minlength=B) < torch.clamp(n_all // 4, min=max(4, cfg.pnp.min_correspondences))
            off = torch.where(ok[:, None], (o_t - o_r).clamp(-0.5, 0.5), off)
            keep = ok | few[b]
            b, tp, q, off = b[keep], tp[keep], q[keep], off[keep]
        host = torch.cat([b[:, None].float(), tp[:, None].float(), q[:, None].float(), off.float()], 1).cpu().numpy()
        self.timings["match"] += time.perf_counter() - t1
        jump = cfg.max_depth_jump * obj.frame.radius
        out = []
        for n, v in enumerate(views):
            score[v.j] = aligned[n] if v.mask is None else 0.5 * (aligned[n] + _soft_iou(rb.mask[n], v.mask))
            out.append((v.j, v.crop, Tc[n], rb.depth[n], host[host[:, 0] == n, 1:], jump))
        return out

    def _solve(self, problems: list[tuple], cand: list, why: list) -> None:
        """Lift the matched render pixels of every instance (``_compare``'s PnP inputs) and solve them together."""
        cfg, p, S = self.cfg, self.patch, self.cfg.crop_size
        centres = patch_centres((S // p, S // p), p)
        t0 = time.perf_counter()
        pnp, owners = [], []
        for j, crop, Tc, depth, h, jump in problems:
            tp, q = h[:, 0].astype(np.int64), h[:, 1].astype(np.int64)
            X, ok = lift_pixels(depth, crop.K, Tc, centres[q] + p * h[:, 2:4], jump)
            if ok.sum() >= max(4, cfg.pnp.min_correspondences):
                pnp.append((X[ok], centres[tp[ok]], crop.K))
                owners.append((j, crop))
            else:
                why[j] = f"{int(ok.sum())} matches with a 3D point"
        for (j, crop), r in zip(owners, _solve_pnp(pnp, cfg.pnp, self.dev)):
            if r.success:
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = r.R, r.t
                cand[j] = pose_from_crop(T, crop)
            else:
                why[j] = f"PnP: {r.reason}"
        self.timings["pnp"] += time.perf_counter() - t0


def _solve_pnp(problems: list, cfg: PnPConfig, device: torch.device) -> list[PnPResult]:
    """The project's PnP on every problem: one batched RANSAC on CUDA ("auto"), OpenCV per problem elsewhere."""
    if not problems:
        return []
    from .pnp_batched import resolve_backend, solve_pnp_ransac_batched

    if resolve_backend(cfg.backend, device) == "torch":
        return solve_pnp_ransac_batched(problems, cfg, device)
    return [solve_pnp_ransac(X, x, Kc, cfg) for X, x, Kc in problems]


# --------------------------------------------------------------------------------------------------------------------
# depth: ICP
# --------------------------------------------------------------------------------------------------------------------
class _DepthObserver:
    """Render the surface at the given poses (per object), score them against the depth image and run ICP from them
    (all instances in one call)."""

    def __init__(self, depth: np.ndarray, K: np.ndarray, dets, objs, cfg: RefineConfig, timings: dict[str, float],
                 device: torch.device) -> None:  # fmt: skip
        self.dev = device
        self.K, self.objs, self.cfg, self.timings = K, objs, cfg, timings
        H, W = depth.shape
        self.depth = torch.from_numpy(depth).to(self.dev, torch.float64)
        masks = []
        for d in dets:
            if d.mask is not None:
                m = np.asarray(d.mask, bool)
            else:  # the box, rounded outwards
                x, y, w, h = (float(v) for v in d.bbox)
                m = np.zeros((H, W), bool)
                r0, r1 = max(0, int(np.floor(y))), max(0, int(np.ceil(y + h)))
                m[r0:r1, max(0, int(np.floor(x))) : max(0, int(np.ceil(x + w)))] = True
            masks.append(m)
        self.masks = torch.from_numpy(np.stack(masks)).to(self.dev)
        self.Kt = torch.from_numpy(K).to(self.dev, torch.float64)
        self.radius = np.array([float(o.frame.radius) for o in objs])
        inlier = cfg.icp.inlier_mm
        self.sigma = 0.03 * self.radius if inlier is None else np.full(len(objs), inlier, float)

    def _surface(self, idx: np.ndarray, Ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model points, normals [k, n, 3] and valid [k, n] of the surface each instance's render shows at Ts (no
        points where the pose has no crop camera)."""
        cfg, S, n = self.cfg, self.cfg.depth_render_size, self.cfg.icp.max_points
        P, N, V = np.zeros((len(idx), n, 3)), np.zeros((len(idx), n, 3)), np.zeros((len(idx), n), bool)
        for group in _by_object(self.objs, idx):
            obj = self.objs[int(idx[group[0]])]
            crops, js = [], []
            for j in group:
                try:
                    crops.append(crop_camera(self.K, sphere_box(Ts[j], obj.frame, self.K), S, cfg.crop_pad))
                    js.append(j)
                except ValueError:  # the object reaches the camera: nothing to fit
                    pass
            if not js:
                continue
            Tc = np.stack([pose_to_crop(Ts[j], c) for j, c in zip(js, crops)])
            rb = obj.render(np.stack([c.K for c in crops]), Tc, S, S)
            P[js], N[js], V[js] = surface_points(rb.xyz, rb.depth, Tc, n, cfg.max_depth_jump * obj.frame.radius)
        return P, N, V

    def __call__(self, idx: np.ndarray, Ts: np.ndarray) -> _Obs:
        cfg, k = self.cfg, len(idx)
        t0 = _clock(self.dev)
        P, N, V = self._surface(idx, Ts)
        t1 = _clock(self.dev)
        self.timings["render"] += t1 - t0
        f = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(self.dev)  # noqa: E731
        P, N, V, T = f(P), f(N), f(V), f(Ts.astype(np.float64))
        masks = self.masks[torch.from_numpy(idx).to(self.dev)]
        score = depth_fit_score(P, N, V, T, self.depth, self.Kt, masks, f(self.sigma[idx])).cpu().numpy()
        res = icp_point_to_plane(P, N, V, T, self.depth, self.Kt, masks, f(self.radius[idx]), cfg.icp)
        Tn, inl = res.T.cpu().numpy(), res.inliers.cpu().numpy()
        self.timings["icp"] += time.perf_counter() - t1
        ok = (inl >= cfg.icp.min_points) & np.isfinite(Tn).all(axis=(1, 2))
        cand = [Tn[j] if ok[j] else None for j in range(k)]
        why = [None if ok[j] else f"ICP: {int(inl[j])} associated points (need {cfg.icp.min_points})" for j in range(k)]
        return _Obs(score, cand, why)
