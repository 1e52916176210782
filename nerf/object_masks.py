"""Object masks without user masks: a layered radiance field of the whole capture, fitted to unmasked views.

A phone capture knows where the object is (its box, object frame with z up) and the table it stands on (the plane
z = ``table_z``), but not which pixels are object. Every pixel of every view is explained by three layers, front
to back::

    object       density + RGB voxel grids (trilinear) inside the box, whose bottom face lies just above the table;
                 volume rendered with a fixed step: (rgb_obj, opacity)
    table        an RGB texture on the table plane, a pyramid of textures whose logits are summed (coarse levels
                 fill in within a few steps, fine ones add detail)
    environment  an equirectangular RGB map over ray directions, for rays that miss the table (the room)

    C = rgb_obj + (1 - opacity) * (table(ray ∩ plane) if the ray meets the plane within the table extent, else env(d))

All colours are view independent, and each layer is one scene seen by every view, so what stands above the plane
inside the box can only be explained by the object voxels: a view's mask is its object opacity > 0.5 (cleaned by
the caller). Every training batch mixes rays through the box with rays from anywhere in the frame: the far table and
the room are pinned by the pixels around the object, and the object cannot be painted onto them.

Why explicit grids and not a hash-grid NeRF of the scene: on a CPU budget a hash-grid background fits a blurred
copy of every image within tens of steps and the object field's opacity collapses, while explicit grids (DVGO /
Plenoxels) converge per voxel in a few hundred steps at a fraction of the cost, and the table plane, which the
capture has already fitted, is one texture lookup a ray.

The knobs and what each guards against:

* the table texture must not be much finer than the rays can pin down: a texel few rays see can memorise each
  view's object as a backdrop;
* where the table seen *through* the object (a torus hole, a handle) is as well explained by voxels just above
  it, the voxels win: a lower initial density (``density_init``) or an opacity penalty (``opacity_penalty``, off by
  default) favour the table;
* the object box from sparse points can be short of the object: the capture grows it, and when the voxels fill the
  box up to a face and stop there, ``LayeredScene.cut_faces`` names such faces and the capture moves them out and
  fits again (``CaptureConfig.mask_box_grow`` / ``mask_box_rounds``);
* the table under the object, which no camera sees, is free to paint the object's lower sides: an L2 on the table's
  finer levels (``table_detail_penalty``, on in the tiny preset) keeps texels that few rays see near the coarse
  table colour.

Measurements behind these choices: BENCHMARKS.md, "Phone capture without masks".

Units: the public API is in millimetres with OpenCV cameras (``render(K, T_cam_from_obj, width, height)``); inside,
the work frame is the box's (centre, radius = half its longest side), as ``NerfModel``'s.
"""

from __future__ import annotations

import io
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from opformer_mf.devices import resolve_device
from opformer_mf.files import atomic_write_bytes
from opformer_mf.geometry import rescale_K
from opformer_mf.nocs import ObjectFrame
from opformer_mf.posed_views import PosedViews

from .adam import Adam
from .rays import Cameras
from .sampling import ray_aabb
from .trainer import check_box

__all__ = ["MASK_PRESETS", "MaskFieldConfig", "LayeredScene", "train_mask_field", "capture_mask_trainer"]

log = logging.getLogger("opformer_mf.nerf")

FORMAT = "opformer-mf-mask-field"


@dataclass
class MaskFieldConfig:
    preset_name: str = "default"
    steps: int = 2000
    rays: int = 16384  # per batch
    box_fraction: float = 0.6  # share of rays from pixels whose ray crosses the box; the rest from anywhere
    train_scale: float = 1.0  # images are resized by this before training (the model itself has no resolution)
    # object voxels: `resolution` cells along the box's longest side; `levels` grids at resolution / 2^k summed
    resolution: int = 160
    levels: int = 3
    samples_per_cell: float = 1.0  # marching step = cell / this
    density_init: float = -5.0  # raw value; sigma = density_scale * softplus(raw) per work-frame unit
    density_scale: float = 30.0
    # table texture: a pyramid of `table_levels` textures, the finest `table_resolution` texels a side, over a square
    # of half side `table_extent` times the largest camera distance from the box centre. Not too fine: texels that
    # few rays see can memorise each view's object as a backdrop (2048 texels / 6 levels: IoU 0.70; 512 / 4: 0.94;
    # 320x240 orbit, 300 steps of 4096 rays)
    table_resolution: int = 512
    table_levels: int = 4
    table_extent: float = 1.5
    env_resolution: int = 64  # equirectangular environment: this many rows, twice as many columns
    # L1 on the object opacity of rays through the box: where the table or the environment explains a pixel as
    # well as object voxels would (the table seen through a mug handle or a torus hole, just under the box's
    # bottom face), the object loses
    opacity_penalty: float = 0.0
    opacity_penalty_from: float = 0.0  # ... from this fraction of the steps on (the object takes shape first)
    # L2 on the table's finer texture levels (all but the coarsest): a texel few rays see cannot paint the object's
    # sides from behind carved voxels (the blobs at an object's base) unless those rays insist
    table_detail_penalty: float = 0.0
    lr: float = 0.1
    lr_final_factor: float = 0.1  # exponential decay from lr to lr * factor over the run
    betas: tuple[float, float] = (0.9, 0.99)
    render_chunk_rays: int = 2**15
    log_every: int = 100
    seed: int = 0
    device: str = "auto"

    def __post_init__(self) -> None:
        self.betas = tuple(self.betas)  # type: ignore[assignment]
        for name in ("steps", "rays", "resolution", "levels", "table_resolution", "table_levels", "env_resolution"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"MaskFieldConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.box_fraction <= 1.0:
            raise ValueError(f"MaskFieldConfig.box_fraction must be in (0, 1], got {self.box_fraction}")
        if not 0.0 < self.train_scale <= 1.0:
            raise ValueError(f"MaskFieldConfig.train_scale must be in (0, 1], got {self.train_scale}")

    @classmethod
    def preset(cls, name: str = "default", **overrides) -> "MaskFieldConfig":
        if name not in MASK_PRESETS:
            raise ValueError(f"MaskFieldConfig: unknown preset {name!r}; choose from {sorted(MASK_PRESETS)}")
        return cls(**{"preset_name": name, **MASK_PRESETS[name], **overrides})

    def to_dict(self) -> dict:
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MaskFieldConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


MASK_PRESETS: dict[str, dict] = {
    # GPU: 640x480 captures; ~1.3 mm voxels for a 15 cm object (2000 steps of 16384 rays: ~30x the tiny run's rays)
    "default": dict(),
    # CPU (tests, laptops): half-size images, 64 cells, 300 steps of 2048 rays
    "tiny": dict(steps=300, rays=2048, train_scale=0.5, resolution=64, table_resolution=128, table_levels=3,
                 env_resolution=32, lr_final_factor=0.3, render_chunk_rays=2**13, log_every=50,
                 table_detail_penalty=0.01),
}  # fmt: skip


class LayeredScene(nn.Module):
    """Object voxels in a box + textured table plane + environment map (see the module doc)."""

    def __init__(self, config: MaskFieldConfig, box: np.ndarray, table_z: float, extent_mm: float) -> None:
        super().__init__()
        box = check_box(box, "LayeredScene")
        if not table_z < box[0, 2]:
            raise ValueError(f"LayeredScene: the table plane z = {table_z} must lie below the box (bottom at "
                             f"z = {box[0, 2]})")  # fmt: skip
        self.config = config
        self.box = box.copy()
        self.table_z = float(table_z)
        self.extent_mm = float(extent_mm)
        c = 0.5 * (box[0] + box[1])
        self.frame = ObjectFrame(center=c, radius=float(0.5 * (box[1] - box[0]).max()))
        r = self.frame.radius
        self.register_buffer("lo", torch.tensor((box[0] - c) / r, dtype=torch.float32), persistent=False)
        self.register_buffer("hi", torch.tensor((box[1] - c) / r, dtype=torch.float32), persistent=False)
        self.z_plane = (self.table_z - c[2]) / r  # work frame
        self.extent = self.extent_mm / r
        ext = (box[1] - box[0]) / (box[1] - box[0]).max()
        self.grids = nn.ParameterList()
        for k in range(config.levels):
            res = max(config.resolution >> k, 4)
            rx, ry, rz = (max(4, int(round(res * e))) for e in ext)
            g = torch.zeros(1, 4, rz, ry, rx)  # channels: raw density, RGB logits; layout [1, C, z, y, x]
            if k == config.levels - 1:
                g[:, 0] = config.density_init
            self.grids.append(nn.Parameter(g))
        self.step = 2.0 / config.resolution / config.samples_per_cell  # work-frame units (the box's long side is 2)
        self.table = nn.ParameterList(
            nn.Parameter(torch.zeros(1, 3, max(config.table_resolution >> k, 2), max(config.table_resolution >> k, 2)))
            for k in range(config.table_levels)
        )
        e = config.env_resolution
        self.env = nn.Parameter(torch.zeros(1, 3, e, 2 * e))
        self._occ: tuple[Tensor, Tensor, Tensor] | None = None  # render-time empty-space skipping (see _occupancy)

    def train(self, mode: bool = True) -> "LayeredScene":
        self._occ = None  # the voxels change while training
        return super().train(mode)

    @torch.no_grad()
    def _occupancy(self, alpha_min: float = 1e-3) -> tuple[Tensor, Tensor, Tensor]:
        """(occupied [Rz, Ry, Rx] bool, lo [3], hi [3]): voxels of the finest grid whose own alpha over one step, or
        a neighbour's, exceeds ``alpha_min``, and their bounds (work frame); renders skip everything else."""
        if self._occ is None:
            g = self.grids[0]
            rz, ry, rx = g.shape[2:]
            axes = [torch.linspace(float(self.lo[a]), float(self.hi[a]), r, device=g.device)
                    for a, r in zip(range(3), (rx, ry, rz))]  # fmt: skip
            zz, yy, xx = torch.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
            x = torch.stack([xx, yy, zz], -1).view(-1, 3)
            sig = torch.cat([self.object_field(x[i : i + 2**16])[0] for i in range(0, x.shape[0], 2**16)])
            occ = (-torch.expm1(-sig * self.step) > alpha_min).view(1, 1, rz, ry, rx).float()
            occ = F.max_pool3d(occ, 3, stride=1, padding=1)[0, 0] > 0
            if occ.any():
                pts = x[occ.view(-1)]
                cell = (self.hi - self.lo) / torch.tensor([rx - 1, ry - 1, rz - 1], device=g.device)
                lo, hi = torch.maximum(pts.amin(0) - cell, self.lo), torch.minimum(pts.amax(0) + cell, self.hi)
            else:
                lo = hi = torch.zeros(3, device=g.device)
            self._occ = (occ, lo, hi)
        return self._occ

    @torch.no_grad()
    def cut_faces(self, min_fraction: float = 0.02, alpha: float = 0.5) -> list[tuple[int, int]]:
        """Box faces the object runs into: (axis 0 / 1 / 2 = x / y / z, side 0 = low / 1 = high) whose outermost layer
        of finest-grid cells is solid (alpha over one cell > ``alpha``) on at least ``min_fraction`` of its cells.

        An object box from sparse points can miss a part of the object; the voxels then fill the box up to its face
        there and stop. The bottom face (cut just above the table on purpose) is never reported.
        """
        g = self.grids[0]
        res = [g.shape[4], g.shape[3], g.shape[2]]  # cells along x, y, z
        cell_step = 2.0 / self.config.resolution  # one cell of the finest grid, work-frame units
        out = []
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            ua = torch.linspace(float(self.lo[a]), float(self.hi[a]), res[a], device=g.device)
            ub = torch.linspace(float(self.lo[b]), float(self.hi[b]), res[b], device=g.device)
            ga, gb = torch.meshgrid(ua, ub, indexing="ij")
            for side in (0, 1):
                if axis == 2 and side == 0:
                    continue
                x = torch.empty(ga.numel(), 3, device=g.device)
                x[:, a], x[:, b] = ga.reshape(-1), gb.reshape(-1)
                inset = 0.5 * (float(self.hi[axis]) - float(self.lo[axis])) / max(res[axis] - 1, 1)
                x[:, axis] = float(self.hi[axis]) - inset if side else float(self.lo[axis]) + inset
                sig = self.object_field(x)[0]
                if float((-torch.expm1(-sig * cell_step) > alpha).float().mean()) >= min_fraction:
                    out.append((axis, side))
        return out

    @property
    def device(self) -> torch.device:
        return self.env.device

    # ----------------------------------------------------------------------------------------------------------------
    def object_field(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x [M, 3] work frame (inside the box) -> (sigma [M] per work-frame unit, rgb [M, 3])."""
        g = ((x - self.lo) / (self.hi - self.lo) * 2.0 - 1.0).view(1, 1, 1, -1, 3)
        h = sum(F.grid_sample(p, g, mode="bilinear", align_corners=True) for p in self.grids)
        h = h.view(4, -1)
        return self.config.density_scale * F.softplus(h[0]), torch.sigmoid(h[1:].t())

    def background(self, o: Tensor, d: Tensor) -> Tensor:
        """rgb [N, 3] behind the object: the table where the ray meets it within the extent, else the environment."""
        dz = torch.where(d[:, 2].abs() < 1e-9, torch.full_like(d[:, 2], -1e-9), d[:, 2])
        t = (self.z_plane - o[:, 2]) / dz
        p = o[:, :2] + t[:, None] * d[:, :2]
        on = (t > 0) & (p.abs() < self.extent).all(-1)
        uv = (p / self.extent).clamp(-1.0, 1.0).view(1, 1, -1, 2)
        tab = sum(F.grid_sample(tx, uv, mode="bilinear", align_corners=False) for tx in self.table).view(3, -1).t()
        az = torch.atan2(d[:, 1], d[:, 0]) / math.pi
        el = torch.asin(d[:, 2].clamp(-1.0, 1.0)) / (0.5 * math.pi)
        env = F.grid_sample(self.env, torch.stack([az, -el], -1).view(1, 1, -1, 2), mode="bilinear",
                            padding_mode="border", align_corners=False).view(3, -1).t()  # fmt: skip
        return torch.sigmoid(torch.where(on[:, None], tab, env))

    def object_layer(self, o: Tensor, d: Tensor, stratified: bool = False,
                     generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """(rgb [N, 3] premultiplied, opacity [N]) of the object voxels along rays o + t d (unit d, work frame).

        Fixed steps through the box; in eval mode only through the occupied voxels' bounds, evaluating occupied
        voxels only (the rest hold alpha < 1e-3 a step)."""
        n = o.shape[0]
        rgb = torch.zeros(n, 3, device=o.device)
        op = torch.zeros(n, device=o.device)
        skip = not self.training and not torch.is_grad_enabled()
        occ, lo, hi = self._occupancy() if skip else (None, self.lo, self.hi)
        t_in, t_out = ray_aabb(o, d, lo, hi)
        t_in = t_in.clamp(min=0.0)
        idx = torch.nonzero(t_out > t_in)[:, 0]
        if idx.numel() == 0:
            return rgb, op
        a, b = t_in[idx], t_out[idx]
        S = max(1, int(math.ceil(float((b - a).max()) / self.step)))
        k = torch.arange(S, device=o.device, dtype=torch.float32)
        if stratified:
            jit = torch.rand(idx.numel(), 1, device=o.device, generator=generator)
        else:
            jit = torch.full((idx.numel(), 1), 0.5, device=o.device)
        t = a[:, None] + (k[None] + jit) * self.step  # [R, S]
        valid = t < b[:, None]
        x = o[idx, None, :] + t[..., None] * d[idx, None, :]
        if occ is not None:
            rz, ry, rx = occ.shape
            res = torch.tensor([rx - 1, ry - 1, rz - 1], device=o.device, dtype=torch.float32)
            ijk = ((x - self.lo) / (self.hi - self.lo) * res).round().long()
            ijk = torch.minimum(ijk.clamp(min=0), res.long())
            valid &= occ[ijk[..., 2], ijk[..., 1], ijk[..., 0]]
        sig, col = self.object_field(x[valid])
        tau = torch.zeros(valid.shape, device=o.device, dtype=sig.dtype).masked_scatter(valid, sig * self.step)
        c = torch.zeros(*valid.shape, 3, device=o.device, dtype=col.dtype)
        c[valid] = col
        trans = torch.exp(-(torch.cumsum(tau, 1) - tau))
        w = trans * -torch.expm1(-tau)  # [R, S]
        rgb = rgb.index_put((idx,), (w[..., None] * c).sum(1))
        op = op.index_put((idx,), w.sum(1))
        return rgb, op

    def forward(self, o: Tensor, d: Tensor, stratified: bool = False,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Composited rgb [N, 3] and object opacity [N] of rays (work frame)."""
        rgb, op = self.object_layer(o, d, stratified, generator)
        return rgb + (1.0 - op)[:, None] * self.background(o, d), op

    # ----------------------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def _render_pixels(self, cams: Cameras, u: Tensor, v: Tensor, chunk: int) -> tuple[Tensor, Tensor]:
        rgbs, ops = [], []
        for s in range(0, u.numel(), chunk):
            e = min(u.numel(), s + chunk)
            o, d, _ = cams.rays(torch.zeros(e - s, dtype=torch.int64, device=u.device), u[s:e], v[s:e])
            rgb, op = self(o, d)
            rgbs.append(rgb)
            ops.append(op)
        if not ops:
            return torch.zeros(0, 3, device=u.device), torch.zeros(0, device=u.device)
        return torch.cat(rgbs).clamp(0, 1), torch.cat(ops).clamp(0, 1)

    @torch.no_grad()
    def render(self, K: np.ndarray, T_cam_from_obj: np.ndarray, width: int, height: int,
               chunk_rays: int | None = None, refine: bool = True) -> dict[str, np.ndarray]:
        """One OpenCV camera (K [3, 3], T_cam_from_obj [4, 4], mm): ``opacity`` float32 [H, W] of the object layer,
        ``mask`` (opacity > 0.5), ``rgb`` uint8 [H, W, 3] of the whole layered scene and ``background`` uint8
        [H, W, 3] of the table and room alone.

        ``refine``: render every other pixel first and then, exactly, only the 2 x 2 blocks whose opacity is not
        saturated (< 0.02 or > 0.98) throughout their 3 x 3 neighbourhood; the others take their block's value. The
        mask is then the exact one except for structures thinner than about two pixels, at ~1/3 of the cost."""
        from opformer_mf.geometry import check_K, check_pose  # noqa: PLC0415

        K = check_K(K, "LayeredScene.render: K")
        T = check_pose(T_cam_from_obj, "LayeredScene.render: T_cam_from_obj")
        if width <= 0 or height <= 0:
            raise ValueError(f"LayeredScene.render: bad image size {width}x{height}")
        dev = self.device
        cams = Cameras.create(K[None], T[None], self.frame, dev)
        chunk = chunk_rays or self.config.render_chunk_rays
        H, W = height, width

        def grid(h: int, w: int, step: int, offset: float) -> tuple[Tensor, Tensor]:
            vv, uu = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32) * step + offset,
                                    torch.arange(w, device=dev, dtype=torch.float32) * step + offset, indexing="ij")
            return uu.reshape(-1), vv.reshape(-1)  # fmt: skip

        if not refine or min(H, W) < 16:
            rgb, op = self._render_pixels(cams, *grid(H, W, 1, 0.0), chunk)
            rgb, op = rgb.view(H, W, 3), op.view(H, W)
        else:
            hc, wc = (H + 1) // 2, (W + 1) // 2
            rgb_c, op_c = self._render_pixels(cams, *grid(hc, wc, 2, 0.5), chunk)  # block centres
            rgb_c, op_c = rgb_c.view(hc, wc, 3), op_c.view(hc, wc)
            mixed = ((op_c >= 0.02) & (op_c <= 0.98)).float()[None, None]
            lo = (op_c < 0.02).float()[None, None]
            near_mixed = F.max_pool2d(mixed, 3, 1, 1)[0, 0] > 0
            both = (F.max_pool2d(lo, 3, 1, 1)[0, 0] > 0) & (F.max_pool2d(1 - lo, 3, 1, 1)[0, 0] > 0)
            redo = (near_mixed | both).repeat_interleave(2, 0).repeat_interleave(2, 1)[:H, :W]
            op = op_c.repeat_interleave(2, 0).repeat_interleave(2, 1)[:H, :W].contiguous()
            rgb = rgb_c.repeat_interleave(2, 0).repeat_interleave(2, 1)[:H, :W].contiguous()
            vv, uu = torch.nonzero(redo, as_tuple=True)
            rgb_r, op_r = self._render_pixels(cams, uu.float(), vv.float(), chunk)
            op[vv, uu] = op_r
            rgb[vv, uu] = rgb_r
        # The table and room alone at every pixel (no marching: cheap): what the object NeRF composites over near
        # the derived masks' edges (NerfConfig.edge_band_px).
        uu, vv = grid(H, W, 1, 0.0)
        bg = []
        for s in range(0, uu.numel(), chunk):
            o, d, _ = cams.rays(torch.zeros(min(chunk, uu.numel() - s), dtype=torch.int64, device=dev),
                                uu[s : s + chunk], vv[s : s + chunk])  # fmt: skip
            bg.append(self.background(o, d))
        bg_np = (torch.cat(bg).clamp(0, 1).view(H, W, 3) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        op_np = op.cpu().numpy()
        rgb_np = (rgb * 255 + 0.5).to(torch.uint8).cpu().numpy()
        return {"opacity": op_np, "mask": op_np > 0.5, "rgb": rgb_np, "background": bg_np}

    # ----------------------------------------------------------------------------------------------------------------
    def payload(self) -> dict:
        return {"format": FORMAT, "version": 1, "config": self.config.to_dict(), "box": self.box.tolist(),
                "table_z": self.table_z, "extent_mm": self.extent_mm,
                "state": {k: v.detach().cpu() for k, v in self.state_dict().items()}}  # fmt: skip

    def save(self, path: str | os.PathLike) -> None:
        buf = io.BytesIO()
        torch.save(self.payload(), buf)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike, device: str = "auto") -> "LayeredScene":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: mask field not found")
        d = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ValueError(f"{path}: not an opformer-mf mask field")
        model = cls(MaskFieldConfig.from_dict(d["config"]), np.asarray(d["box"]), d["table_z"], d["extent_mm"])
        model.load_state_dict(d["state"])
        return model.to(resolve_device(str(device)))


# --------------------------------------------------------------------------------------------------------------------
def _resized(views: PosedViews, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Images [N, h, w, 3] and K [N, 3, 3] at ``scale`` (OpenCV pixel centres: u' = (u + 0.5) s - 0.5)."""
    import cv2  # noqa: PLC0415

    K = np.asarray(views.K, np.float64).copy()
    if scale == 1.0:
        return np.asarray(views.images), K
    H, W = views.images.shape[1:3]
    w, h = max(8, int(round(W * scale))), max(8, int(round(H * scale)))
    imgs = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in views.images])
    return imgs, rescale_K(K, w / W, h / H)


@torch.no_grad()
def _box_pixels(model: LayeredScene, cams: Cameras, n: int, H: int, W: int) -> Tensor:
    """Flat pixel indices (view * H * W + v * W + u) whose ray crosses the box [P] int64."""
    dev = model.device
    vv, uu = torch.meshgrid(torch.arange(H, device=dev, dtype=torch.float32),
                            torch.arange(W, device=dev, dtype=torch.float32), indexing="ij")  # fmt: skip
    out = []
    for i in range(n):
        o, d, _ = cams.rays(torch.full((H * W,), i, dtype=torch.int64, device=dev), uu.reshape(-1), vv.reshape(-1))
        t_in, t_out = ray_aabb(o, d, model.lo, model.hi)
        out.append(torch.nonzero(t_out > t_in.clamp(min=0.0))[:, 0] + i * H * W)
    return torch.cat(out)


def train_mask_field(views: PosedViews, box: np.ndarray, table_z: float, config: MaskFieldConfig | None = None,
                     out_dir: str | os.PathLike | None = None, progress: bool = True) -> LayeredScene:
    """Fit the layered scene to unmasked views (mm, OpenCV; masks are ignored) -> the model (``render`` gives opacity).

    ``box`` [2, 3]: the object's box in the object frame (mm), its bottom face just above the table plane
    z = ``table_z`` (mm). With ``out_dir``, the model is saved there as ``mask_field.pt``.
    """
    from tqdm import tqdm  # noqa: PLC0415

    cfg = config or MaskFieldConfig()
    views.validate(min_views=2, check_masks=False)
    dev = resolve_device(cfg.device)
    t0 = time.perf_counter()
    imgs, K = _resized(views, cfg.train_scale)
    n, H, W = imgs.shape[:3]
    T = np.asarray(views.T_cam_from_obj, np.float64)
    centres = views.camera_centers
    c = 0.5 * (np.asarray(box, np.float64)[0] + np.asarray(box, np.float64)[1])
    below = centres[:, 2] <= table_z
    if below.any():
        raise ValueError(f"train_mask_field: {int(below.sum())} cameras are at or below the table plane "
                         f"z = {table_z:.1f} mm (e.g. {views.name(int(np.argmax(below)))})")  # fmt: skip
    extent = cfg.table_extent * float(np.linalg.norm(centres - c, axis=1).max())
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = LayeredScene(cfg, box, table_z, extent).to(dev)
    cams = Cameras.create(K, T, model.frame, dev)
    pix = torch.from_numpy(np.ascontiguousarray(imgs)).to(dev).view(-1, 3)  # [N * H * W, 3] uint8
    in_box = _box_pixels(model, cams, n, H, W)
    if in_box.numel() == 0:
        raise ValueError("train_mask_field: the box is in no view")
    opt = Adam(model.parameters(), lr=cfg.lr, betas=cfg.betas, eps=1e-15)  # not torch.optim's (see adam.py)
    decay = math.log(max(cfg.lr_final_factor, 1e-8)) / cfg.steps
    gen = torch.Generator(device=dev)
    gen.manual_seed(cfg.seed)
    n_box = int(round(cfg.rays * cfg.box_fraction))
    log.info("mask field: %d views of %dx%d, %d box pixels, %s, preset %s, %d steps, setup %.2f s", n, W, H,
             in_box.numel(), dev, cfg.preset_name, cfg.steps, time.perf_counter() - t0)  # fmt: skip
    sum_mse, n_log = torch.zeros((), device=dev), 0
    bar = tqdm(total=cfg.steps, disable=not progress, desc="mask field", dynamic_ncols=True, leave=False)
    for step in range(cfg.steps):
        flat = torch.cat([in_box[torch.randint(in_box.numel(), (n_box,), device=dev, generator=gen)],
                          torch.randint(n * H * W, (cfg.rays - n_box,), device=dev, generator=gen)])  # fmt: skip
        view = flat // (H * W)
        rem = flat % (H * W)
        jit = torch.rand(2, flat.numel(), device=dev, generator=gen) - 0.5
        o, d, _ = cams.rays(view, (rem % W).float() + jit[0], (rem // W).float() + jit[1])
        pred, op = model(o, d, stratified=True, generator=gen)
        mse = F.mse_loss(pred, pix[flat].float() * (1.0 / 255.0))
        loss = mse
        if cfg.opacity_penalty > 0 and step >= cfg.opacity_penalty_from * cfg.steps:
            loss = loss + cfg.opacity_penalty * op[:n_box].mean()
        if cfg.table_detail_penalty > 0:
            loss = loss + cfg.table_detail_penalty * sum(t.square().mean() for t in model.table[:-1])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        opt.set_lr_factor(math.exp(decay * min(step + 1, cfg.steps)))
        sum_mse += mse.detach()
        n_log += 1
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            psnr = -10.0 * math.log10(max(float(sum_mse) / n_log, 1e-10))
            bar.set_postfix(psnr=f"{psnr:.2f}")
            log.debug("mask field step %d psnr %.2f", step + 1, psnr)
            sum_mse.zero_()
            n_log = 0
        bar.update(1)
    bar.close()
    model.eval()
    log.info("mask field trained in %.1f s", time.perf_counter() - t0)
    if out_dir is not None:
        model.save(Path(out_dir) / "mask_field.pt")
    return model


def capture_mask_trainer(config: MaskFieldConfig | None = None, progress: bool = True):
    """The ``train_nerf`` callable of ``opformer_mf.capture.run_capture``: (views, box, table_z, out_dir) -> model."""

    def train(views: PosedViews, box: np.ndarray, table_z: float, out_dir: Path | None) -> LayeredScene:
        return train_mask_field(views, box, table_z, config, out_dir=out_dir, progress=progress)

    return train
