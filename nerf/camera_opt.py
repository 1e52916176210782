"""Camera refinement during NeRF training: a per-view SE(3) correction and a shared intrinsics correction.

As nerfstudio's camera optimizer and BARF do, the cameras are parameters of the training step: each view's pose is
corrected on the left, in its camera frame,

    T'_i = [Exp(w_i) R_i | Exp(w_i) t_i + tau_i],

and every view's K by one principal-point shift (dcx, dcy) px and one focal scale exp(s). Rays come from the corrected
cameras, so the photometric and mask losses pull the corrections; an L2 regulariser keeps them small, which fixes the
gauge (moving the whole scene and every camera together changes nothing).

Two choices make the corrections identifiable:

* Every parameter is in pixels of image motion near the object (a rotation by p / f rad, a translation by p Z / f,
  a focal scale by p Z / f for the unit object, Z the camera's distance from the work frame's centre), so one
  learning rate (``NerfConfig.camera_opt_lr``, px per Adam step) fits all of them.
* The per-view corrections are centred (their mean over the views is subtracted). A rotation or translation common to
  every view in its own camera frame moves every image alike, as a principal-point shift or a focal change does; the
  centring hands that common part to the shared intrinsics, whose one parameter explains all the views at once.

``CameraCorrection.rays`` is the corrected twin of ``Cameras.rays`` in pure torch (elementwise, float32 even under
autocast), differentiable w.r.t. the corrections; the trainer calls it without grad for marching and with grad inside
the loss, which the CUDA-graph step captures. ``CameraCorrection.refined`` gives the corrected cameras in mm / OpenCV
and a report of what was found.

Three things around it are the trainer's (``trainer.py``): the visual hull is carved from masks dilated by
``camera_opt_hull_dilate`` of the image size, since a pose a few px off would otherwise carve away the object's
rim before any correction is found, and carved again from the refined cameras at ``camera_opt_recarve`` of the run,
so that the loose first hull leaves no room for floaters; and the hash grid's fine levels fade in over the first
``camera_opt_c2f_end`` of the run (BARF's coarse-to-fine), so the cameras are first fitted to a field too smooth to
absorb their error.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from opformer_mf.nocs import ObjectFrame

from .rays import Cameras

__all__ = ["CameraCorrection", "CameraRefinement", "exp_so3", "apply_intrinsics"]

log = logging.getLogger("opformer_mf.nerf")

# Corrections above these are reported as warnings: the input cameras were probably wrong by that much.
WARN_PRINCIPAL_POINT_PX = 0.3
WARN_FOCAL_PCT = 1.0
WARN_ROTATION_DEG = 0.5
WARN_TRANSLATION_REL = 0.01  # of the work frame's radius


def exp_so3(w: Tensor) -> Tensor:
    """Rodrigues: axis-angle w [N, 3] (rad) -> rotations [N, 3, 3], smooth (and differentiable) at w = 0."""
    th2 = (w * w).sum(-1)
    small = th2 < 1e-6
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    a = torch.where(small, 1.0 - th2 / 6.0, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(th)) / (th * th))
    z = torch.zeros_like(w[:, 0])
    k = torch.stack([z, -w[:, 2], w[:, 1], w[:, 2], z, -w[:, 0], -w[:, 1], w[:, 0], z], -1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(k)
    return eye + a[:, None, None] * k + b[:, None, None] * (k @ k)


def apply_intrinsics(K: np.ndarray, shift_px: np.ndarray, focal_scale: float) -> np.ndarray:
    """K [..., 3, 3] with the shared correction: focal lengths (and skew) times ``focal_scale``, principal point
    plus ``shift_px`` [2]."""
    K = np.array(K, dtype=np.float64, copy=True)
    K[..., 0, :2] *= focal_scale
    K[..., 1, 1] *= focal_scale
    K[..., 0, 2] += shift_px[0]
    K[..., 1, 2] += shift_px[1]
    return K


@dataclass
class CameraRefinement:
    """What camera refinement found: the corrected cameras of the training views and the shared intrinsics."""

    K: np.ndarray  # [N, 3, 3] float64, corrected
    T_cam_from_obj: np.ndarray  # [N, 4, 4] float64, mm, corrected
    principal_point_shift_px: np.ndarray  # [2] (dcx, dcy) added to every K
    focal_scale: float  # every focal length multiplied by this
    report: dict = field(default_factory=dict)  # see CameraCorrection.refined

    def correct_K(self, K: np.ndarray) -> np.ndarray:
        """The shared intrinsics correction applied to other views of the same camera (e.g. held-out ones)."""
        return apply_intrinsics(K, self.principal_point_shift_px, self.focal_scale)

    def to_payload(self) -> dict:
        return {"K": torch.as_tensor(self.K), "T_cam_from_obj": torch.as_tensor(self.T_cam_from_obj),
                "principal_point_shift_px": [float(x) for x in self.principal_point_shift_px],
                "focal_scale": float(self.focal_scale), "report": self.report}  # fmt: skip

    @classmethod
    def from_payload(cls, d: dict) -> "CameraRefinement":
        return cls(K=d["K"].double().numpy(), T_cam_from_obj=d["T_cam_from_obj"].double().numpy(),
                   principal_point_shift_px=np.asarray(d["principal_point_shift_px"], np.float64),
                   focal_scale=float(d["focal_scale"]), report=dict(d.get("report", {})))  # fmt: skip


class CameraCorrection(nn.Module):
    """Corrections of ``cams`` (N views): ``pose`` [N, 6] (rotation, translation) and ``intrinsics`` [3]
    (dcx, dcy, focal), all in px of image motion and zero at the start (see the module notes)."""

    def __init__(self, cams: Cameras, K: np.ndarray, intrinsics: bool = True) -> None:
        super().__init__()
        K = np.asarray(K, dtype=np.float64).reshape(-1, 3, 3)
        n = K.shape[0]
        f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])  # [N] px
        z = torch.linalg.norm(cams.origin.double(), dim=-1).clamp(min=1.0).cpu().numpy()  # [N] normalised units
        dev = cams.origin.device
        self.pose = nn.Parameter(torch.zeros(n, 6, device=dev))
        self.intrinsics = nn.Parameter(torch.zeros(3, device=dev), requires_grad=intrinsics)
        self.register_buffer("rot_scale", torch.as_tensor(1.0 / f, dtype=torch.float32, device=dev))
        self.register_buffer("trans_scale", torch.as_tensor(z / f, dtype=torch.float32, device=dev))
        self.focal_unit = float(np.median(z) / np.median(f))  # log focal scale per px of motion at the object's edge
        self.use_intrinsics = bool(intrinsics)

    def trainable(self) -> list[nn.Parameter]:
        return [self.pose, self.intrinsics] if self.use_intrinsics else [self.pose]

    def deltas(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(rotations w [N, 3] rad, translations tau [N, 3] normalised units, principal-point shift [2] px, log focal
        scale [])."""
        p = self.pose - self.pose.mean(0, keepdim=True)
        w = p[:, :3] * self.rot_scale[:, None]
        tau = p[:, 3:] * self.trans_scale[:, None]
        intr = self.intrinsics if self.use_intrinsics else self.intrinsics.detach() * 0.0
        return w, tau, intr[:2], intr[2] * self.focal_unit

    def rays(self, cams: Cameras, view: Tensor, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``Cameras.rays`` through the corrected cameras: view [B] long, u, v [B] px -> (origins [B, 3], unit dirs
        [B, 3], |K'^-1 [u, v, 1]| [B]), in float32 (autocast off: fp16 rays would be off by ~0.2 px)."""
        with torch.autocast(view.device.type, enabled=False):
            w, tau, dc, log_s = self.deltas()
            R_c = exp_so3(w)  # [N, 3, 3] camera-frame correction
            # d_obj = R_obj_from_cam R_c^T d_cam ; origin' = origin - R_obj_from_cam R_c^T tau
            M = cams.R_obj_from_cam @ R_c.transpose(1, 2)  # [N, 3, 3]
            origin = cams.origin - (M * tau[:, None, :]).sum(-1)
            uv1 = torch.stack([u - dc[0], v - dc[1], torch.ones_like(u)], dim=-1)
            Ki = cams.Kinv.index_select(0, view)  # index_select throughout: see ``render_samples``
            d_cam = (Ki * uv1[:, None, :]).sum(-1)  # K^-1 [u - dcx, v - dcy, 1]
            inv_s = torch.exp(-log_s)
            d_cam = torch.cat([d_cam[:, :2] * inv_s, d_cam[:, 2:]], dim=-1)
            norm = torch.linalg.norm(d_cam, dim=-1)
            d = (M.index_select(0, view) * d_cam[:, None, :]).sum(-1) / norm[:, None]
            return origin.index_select(0, view), d, norm

    def regulariser(self, weight: float, focal_hold: float = 1.0) -> Tensor:
        """weight * (mean over views of the centred per-view corrections' squared norm, px^2, plus 1/N of that of
        the shared principal point, plus ``focal_hold`` times the focal correction's): the principal point is one
        for all views, so it is held as loosely as one view. Around an object the focal length trades against the
        object's size, which the images hardly tell apart, so it is held firmly: a drift of it is a scale error of
        every template."""
        p = self.pose - self.pose.mean(0, keepdim=True)
        n = self.pose.shape[0]
        pp, f = self.intrinsics[:2], self.intrinsics[2]
        return weight * ((p * p).sum(-1).mean() + (pp * pp).sum() / n + focal_hold * f * f)

    @torch.no_grad()
    def refined(self, K: np.ndarray, T: np.ndarray, frame: ObjectFrame) -> CameraRefinement:
        """The corrected cameras (mm, OpenCV) of the views ``K`` [N, 3, 3] / ``T`` [N, 4, 4] and a report: principal-
        point shift px, focal change %, per-view rotation (deg) and translation (mm) corrections' median and max,
        and warnings for large ones."""
        w, tau, dc, log_s = (x.double().cpu() for x in self.deltas())
        R_c = exp_so3(w).numpy()
        tau_mm = tau.numpy() * frame.radius
        T2 = np.array(T, dtype=np.float64, copy=True)
        T2[:, :3, :3] = R_c @ T2[:, :3, :3]
        T2[:, :3, 3] = np.einsum("nij,nj->ni", R_c, T2[:, :3, 3]) + tau_mm
        shift, scale = dc.numpy().astype(np.float64), float(math.exp(float(log_s)))
        K2 = apply_intrinsics(K, shift, scale)
        rot_deg = np.rad2deg(np.linalg.norm(w.numpy(), axis=-1))
        trans_mm = np.linalg.norm(tau_mm, axis=-1)
        report = {
            "principal_point_shift_px": [float(shift[0]), float(shift[1])], "focal_change_pct": 100.0 * (scale - 1.0),
            "rotation_deg": {"median": float(np.median(rot_deg)), "max": float(rot_deg.max())},
            "translation_mm": {"median": float(np.median(trans_mm)), "max": float(trans_mm.max())},
            "views": int(len(T2)), "warnings": _warnings(shift, scale, rot_deg, trans_mm, frame.radius),
        }  # fmt: skip
        return CameraRefinement(K=K2, T_cam_from_obj=T2, principal_point_shift_px=shift, focal_scale=scale,
                                report=report)  # fmt: skip


def _warnings(shift: np.ndarray, scale: float, rot_deg: np.ndarray, trans_mm: np.ndarray, radius: float) -> list[str]:
    out = []
    if np.abs(shift).max() > WARN_PRINCIPAL_POINT_PX:
        msg = f"the principal point moved by ({shift[0]:+.2f}, {shift[1]:+.2f}) px"
        if np.all(np.abs(np.abs(shift) - 0.5) < 0.15) and abs(shift[0] - shift[1]) < 0.2:
            msg += ("; about half a pixel on both axes: the capture's K probably uses the other pixel-centre "
                    "convention (pixel centres at u + 0.5: read it with pixel_center='corner')")  # fmt: skip
        out.append(msg)
    if abs(scale - 1.0) * 100.0 > WARN_FOCAL_PCT:
        out.append(f"the focal length changed by {100.0 * (scale - 1.0):+.2f}%")
    if rot_deg.max() > WARN_ROTATION_DEG:
        out.append(f"view rotations were corrected by up to {rot_deg.max():.2f} deg (median {np.median(rot_deg):.2f})")
    if trans_mm.max() > WARN_TRANSLATION_REL * radius:
        out.append(f"view positions were corrected by up to {trans_mm.max():.2f} mm (median {np.median(trans_mm):.2f}; "
                   f"object radius ~{radius:.0f} mm)")  # fmt: skip
    return out
