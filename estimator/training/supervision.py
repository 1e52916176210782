"""Correspondence targets for the OPFormer loss: which template patches see the same surface point as an image patch.

Every patch (image crop or template, 14 x 14 px) gets ONE 3D point in its object's frame (mm) and a validity flag
(:func:`patch_points`):

* point = the object coordinate (NOCS -> mm through the object frame) of the foreground pixel NEAREST THE PATCH
  CENTRE ``(p - 1) / 2`` (ties: first in raster order). That is the surface point PnP pairs with the patch centre at
  inference (``pnp.patch_centres`` / ``pnp.template_patch_points``), within < 1 px for interior patches, and it is
  always a real surface point (a mean over a patch that straddles a depth edge would float in the air).
* valid = at least ``min_fraction`` (default 0.3) of the patch's pixels are foreground. Foreground is the visibility
  check: for the image crop it is the VISIBLE part of the target (``instance == target`` in the renderer's instance
  map: occluded pixels and other objects are not foreground), for a template its mask.

:func:`correspondence_targets` then pairs image patch i with template patch j when both are valid and
``|X_i - X_j| < tol`` (mm):

* ``i2t_pos [P, Q]`` bool: the SET of template patches within the tolerance of image patch i (several templates, and
  neighbouring patches of one template, can see the same surface point);
* ``t2i_pos [Q]`` long: for template patch j the ONE nearest valid image patch within the tolerance, -1 if none.

Tolerance (decision, the paper is silent): ``tol = tol_factor * max(f_img, f_tmpl)`` with the patch footprints
``f = patch_px * z / focal`` (mm covered by one patch at the object-centre depth z of the crop / template camera;
:func:`patch_footprint_mm`) and ``tol_factor = 0.75``. Adjacent patch points are about one footprint apart on a
fronto-parallel surface, so any point is within ~0.71 footprints of the nearest patch point of a view that sees it:
0.75 gives every visible point at least one positive per template seeing it and at most a small ring of them.
The footprint follows the zoom of each view, unlike a fixed fraction of the object diameter.

Not checked: surface normals. A thin object's front and back (closer than ``tol``) can pair up; at tol ~ 0.1 object
radius that is rare for the training objects.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["DEFAULT_TOL_FACTOR", "correspondence_targets", "patch_footprint_mm", "patch_points"]

DEFAULT_TOL_FACTOR = 0.75
DEFAULT_MIN_FRACTION = 0.3


def _centre_distance2(patch: int, device: torch.device | str | None = None) -> Tensor:
    """Squared pixel distance of each pixel of a patch (row-major) to the patch centre.  # [p * p]"""
    c = (patch - 1) / 2.0
    r = torch.arange(patch, dtype=torch.float32, device=device) - c
    return (r[:, None] ** 2 + r[None, :] ** 2).reshape(-1)


def patch_points(
    nocs: Tensor,  # [N, H, W, 3] float in [0, 1] (any float dtype; 0 / anything off the mask)
    mask: Tensor,  # [N, H, W] bool, foreground = visible target / template mask
    center: Tensor | np.ndarray,  # [N, 3] or [3] mm, object frame centre
    radius: Tensor | np.ndarray | float,  # [N] or scalar mm, object frame radius
    patch: int = 14,
    min_fraction: float = DEFAULT_MIN_FRACTION,
) -> tuple[Tensor, Tensor, Tensor]:
    """Per-patch 3D point (object mm) at the foreground pixel nearest the patch centre.

    Returns (points [N, Hp * Wp, 3] float32 mm (0 where invalid), valid [N, Hp * Wp] bool,
    fraction [N, Hp * Wp] float32 foreground fraction). Patches are row-major (i * Wp + j), as the model's tokens.
    """
    if nocs.dim() == 3:
        nocs, mask = nocs[None], mask[None]
    if nocs.dim() != 4 or nocs.shape[-1] != 3 or mask.shape != nocs.shape[:3]:
        raise ValueError(f"patch_points: need nocs [N, H, W, 3] and mask [N, H, W], got {tuple(nocs.shape)}, "
                         f"{tuple(mask.shape)}")  # fmt: skip
    n, h, w, _ = nocs.shape
    if h % patch or w % patch:
        raise ValueError(f"patch_points: image {h}x{w} is not a multiple of the patch size {patch}")
    hp, wp = h // patch, w // patch
    dev = nocs.device
    # [N, Hp, p, Wp, p, C] -> [N, Hp, Wp, p * p, C]: pixels of each patch in raster order.
    x = nocs.float().reshape(n, hp, patch, wp, patch, 3).permute(0, 1, 3, 2, 4, 5).reshape(n, hp * wp, patch * patch, 3)
    m = mask.bool().reshape(n, hp, patch, wp, patch).permute(0, 1, 3, 2, 4).reshape(n, hp * wp, patch * patch)
    d2 = _centre_distance2(patch, dev)
    key = torch.where(m, d2.expand_as(m), torch.full_like(d2, float("inf")).expand_as(m))
    idx = key.argmin(dim=-1)  # first minimum: deterministic tie-break
    pt = torch.gather(x, 2, idx[..., None, None].expand(n, hp * wp, 1, 3)).squeeze(2)  # [N, P, 3] NOCS
    frac = m.float().mean(-1)
    valid = (frac >= min_fraction) & m.any(-1)
    c = torch.as_tensor(center, dtype=torch.float32, device=dev).reshape(-1, 3)
    r = torch.as_tensor(radius, dtype=torch.float32, device=dev).reshape(-1)
    c = c.expand(n, 3) if c.shape[0] == 1 else c
    r = r.expand(n) if r.shape[0] == 1 else r
    pts = (pt - 0.5) * (2.0 * r)[:, None, None] + c[:, None, :]
    pts = torch.where(valid[..., None], pts, torch.zeros_like(pts))
    return pts, valid, frac


def patch_footprint_mm(K: np.ndarray, T_cam_from_obj: np.ndarray, center: np.ndarray, patch: int = 14) -> float:
    """Size (mm) of one patch at the depth of the object centre: ``patch * z / fx``."""
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_cam_from_obj, dtype=np.float64)
    z = float(T[2, :3] @ np.asarray(center, dtype=np.float64) + T[2, 3])
    if not z > 0 or not K[0, 0] > 0:
        raise ValueError(f"patch_footprint_mm: object centre depth {z} or focal {K[0, 0]} is not positive")
    return patch * z / float(K[0, 0])


def correspondence_targets(
    img_points: Tensor,  # [B, P, 3] or [P, 3] mm
    img_valid: Tensor,  # [B, P] or [P] bool
    tmpl_points: Tensor,  # [B, Q, 3] or [Q, 3] mm (K templates' patches flattened, template-major)
    tmpl_valid: Tensor,  # [B, Q] or [Q] bool
    tol_mm: Tensor | float,  # [B] or scalar
) -> tuple[Tensor, Tensor]:
    """(t2i_pos [B, Q] long (-1 = none), i2t_pos [B, P, Q] bool); unbatched in -> unbatched out (see module doc)."""
    unbatched = img_points.dim() == 2
    if unbatched:
        img_points, img_valid = img_points[None], img_valid[None]
        tmpl_points, tmpl_valid = tmpl_points[None], tmpl_valid[None]
    b, p, _ = img_points.shape
    q = tmpl_points.shape[1]
    if img_valid.shape != (b, p) or tmpl_points.shape != (b, q, 3) or tmpl_valid.shape != (b, q):
        raise ValueError(f"correspondence_targets: inconsistent shapes img {tuple(img_points.shape)}/"
                         f"{tuple(img_valid.shape)}, tmpl {tuple(tmpl_points.shape)}/"
                         f"{tuple(tmpl_valid.shape)}")  # fmt: skip
    tol = torch.as_tensor(tol_mm, dtype=torch.float32, device=img_points.device).reshape(-1)
    tol = tol.expand(b) if tol.numel() == 1 else tol
    if tol.shape != (b,):
        raise ValueError(f"correspondence_targets: tol_mm must be one value per batch element; got {tuple(tol.shape)}")
    # The value check is a host sync on a GPU tensor, so only CPU tolerances are checked (the training's come from
    # patch_footprint_mm, which raises on a non-positive depth or focal, and a non-positive tol only gives no pairs).
    if tol.device.type == "cpu" and not bool((tol > 0).all()):
        raise ValueError(f"correspondence_targets: tol_mm must be > 0, one per batch element; got {tol.tolist()}")
    # Distances about each sample's centre (the mean of its valid template points), so that the matmul form
    # |a|^2 - 2ab + |b|^2 (one batched matmul, much cheaper on a GPU than the direct-difference kernel) loses no
    # precision to points far from 0: float32 keeps ~0.05 mm for points within 400 mm of the centre.
    tv = tmpl_valid.bool()[:, :, None]
    c = torch.where(tv, tmpl_points.float(), 0.0).sum(1, keepdim=True) / tv.sum(1, keepdim=True).clamp(min=1)  # [B,1,3]
    d = torch.cdist(img_points.float() - c, tmpl_points.float() - c, compute_mode="use_mm_for_euclid_dist")
    ok = img_valid.bool()[:, :, None] & tmpl_valid.bool()[:, None, :]
    i2t = ok & (d < tol[:, None, None])
    d_masked = torch.where(i2t, d, torch.full_like(d, float("inf")))
    best_d, best_i = d_masked.min(dim=1)  # [B, Q]
    t2i = torch.where(torch.isfinite(best_d), best_i, torch.full_like(best_i, -1))
    if unbatched:
        return t2i[0], i2t[0]
    return t2i, i2t
