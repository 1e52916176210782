"""``NerfModel``: a trained field + occupancy grid + its work frame, with mm/OpenCV rendering for templates."""

from __future__ import annotations

import io
import logging
import math
import os
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from opformer_mf.devices import resolve_device
from opformer_mf.files import atomic_write_bytes
from opformer_mf.nocs import ObjectFrame

from .camera_opt import CameraRefinement
from .config import NerfConfig
from .field import NerfField
from .occupancy import OccupancyGrid
from .rays import Cameras
from .rendering import RayRenderer

__all__ = ["NerfModel", "MODEL_FORMAT"]

log = logging.getLogger("opformer_mf.nerf")

MODEL_FORMAT = "opformer-mf-nerf"
MODEL_VERSION = 1


class NerfModel(nn.Module):
    """Field and occupancy grid in the normalised work frame x_n = (p - frame.center) / frame.radius (mm)."""

    def __init__(
        self, config: NerfConfig, frame: ObjectFrame, hull: Tensor | None = None, box: np.ndarray | None = None
    ) -> None:
        """``box``: [2, 3] min/max corner (object frame, mm) outside which the field is empty (box-mode training)."""
        super().__init__()
        self.config = config
        self.frame = frame
        self.box = None if box is None else np.asarray(box, dtype=np.float64).reshape(2, 3).copy()
        self.field = NerfField(
            n_levels=config.n_levels, n_features_per_level=config.n_features_per_level,
            log2_hashmap_size=config.log2_hashmap_size, base_resolution=config.base_resolution,
            max_resolution=config.max_resolution, hidden_dim=config.hidden_dim, geo_feat_dim=config.geo_feat_dim,
            sh_degree=config.sh_degree, backend=config.hashgrid_backend,
        )  # fmt: skip
        self.grid = OccupancyGrid(config.occ_resolution, hull)
        if self.box is not None:
            c, r = np.asarray(frame.center, dtype=np.float64), float(frame.radius)
            self.field.set_bounds((self.box[0] - c) / r, (self.box[1] - c) / r)
        self._renderer: RayRenderer | None = None
        # what camera refinement found during training (camera_opt.CameraRefinement), None without it
        self.camera_refinement: CameraRefinement | None = None
        self.train_stats: dict = {}

    @property
    def device(self) -> torch.device:
        return self.grid.values.device

    def renderer(self) -> RayRenderer:
        if self._renderer is None or self._renderer.grid.values.device != self.device:
            c = self.config
            self._renderer = RayRenderer(
                self.field, self.grid, c.step_size, sampler=c.sampler, cone_angle=c.cone_angle,
                early_stop_eps=c.early_stop_eps, alpha_thre=c.alpha_thre, first_round=c.march_first_round,
                march_kernel=c.march_kernel,
            )  # fmt: skip
        return self._renderer

    def autocast(self):
        if self.device.type == "cuda" and self.config.amp:
            return torch.autocast("cuda", dtype=torch.float16)
        return nullcontext()

    # ----------------------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def render(
        self,
        K: np.ndarray,
        T_cam_from_obj: np.ndarray,
        width: int,
        height: int,
        background: tuple[float, float, float] = (0.0, 0.0, 0.0),
        chunk_rays: int | None = None,
        surface: str = "expected",
    ) -> dict[str, np.ndarray]:
        """Render one OpenCV camera (K [3, 3], T_cam_from_obj [4, 4] in mm) at width x height.

        Returns numpy arrays: ``rgb`` uint8 [H, W, 3] composited over ``background`` (RGB in [0, 1]); ``rgb_float``
        float32 [H, W, 3] premultiplied (over black); ``opacity`` float32 [H, W]; ``mask`` bool (opacity > 0.5);
        ``depth`` float32 [H, W] camera z in mm of the surface, 0 where opacity <= 0.5; ``depth_median`` the camera
        z where transmittance crosses 0.5 (0 where it does not); ``xyz`` float32 [H, W, 3] object coordinates in mm
        of the surface point, 0 where there is none. ``surface``: "expected" (the opacity-normalised expected
        termination depth) or "median" (where transmittance crosses 0.5: sharper, what templates use).
        """
        t = self.render_tensors(K, T_cam_from_obj, width, height, background, chunk_rays, surface)
        return {k: v.cpu().numpy() for k, v in t.items()}

    @torch.no_grad()
    def render_tensors(
        self,
        K: np.ndarray,
        T_cam_from_obj: np.ndarray,
        width: int,
        height: int,
        background: tuple[float, float, float] = (0.0, 0.0, 0.0),
        chunk_rays: int | None = None,
        surface: str = "expected",
    ) -> dict[str, Tensor]:
        """``render`` without the copies to the host: the same keys as tensors on the model's device (callers that
        post-process many views, like the template writer, stay on the GPU).

        K [3, 3] and T_cam_from_obj [4, 4] give [H, W, ...] outputs; stacks K [N, 3, 3] (or one K for all) and
        T [N, 4, 4] give [N, H, W, ...]: the views' rays are marched together in chunks of ``chunk_rays``, so a
        stack of small views costs fewer marching rounds (each a host sync) than one call per view."""
        from opformer_mf.geometry import check_K, check_pose  # noqa: PLC0415

        if surface not in ("expected", "median"):
            raise ValueError(f"NerfModel.render: surface must be 'expected' or 'median', got {surface!r}")
        single = np.ndim(T_cam_from_obj) == 2
        Ts = np.asarray(T_cam_from_obj, dtype=np.float64).reshape(-1, 4, 4)
        Ks = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(Ts), 3, 3)) if np.ndim(K) == 2 or len(K) == 1 \
            else np.asarray(K, dtype=np.float64)  # fmt: skip
        if Ks.shape != (len(Ts), 3, 3):
            raise ValueError(f"NerfModel.render: {len(Ts)} poses but K of shape {np.shape(K)}")
        Ks = np.stack([check_K(k, f"NerfModel.render: K[{i}]") for i, k in enumerate(Ks.reshape(-1, 3, 3))])
        Ts = np.stack([check_pose(t, f"NerfModel.render: T_cam_from_obj[{i}]") for i, t in enumerate(Ts)])
        if width <= 0 or height <= 0:
            raise ValueError(f"NerfModel.render: bad image size {width}x{height}")
        was_training = self.training
        self.eval()
        dev = self.device
        cams = Cameras.create(Ks, Ts, self.frame, dev)
        N, H, W = len(Ts), height, width
        n = N * H * W
        chunk = chunk_rays or self.config.render_chunk_rays
        keys = ("rgb", "opacity", "depth", "depth_median")
        acc: dict[str, list[Tensor]] = {k: [] for k in keys + ("origin", "dir", "norm")}
        rnd = self.renderer()
        for s in range(0, n, chunk):
            i = torch.arange(s, min(n, s + chunk), device=dev)  # (view, row, column) order
            u, v = (i % W).float(), ((i // W) % H).float()
            o, d, norm = cams.rays(i // (H * W), u, v)
            with self.autocast():
                out = rnd.render(o, d, first_round=self.config.render_first_round)
            for k in keys:
                acc[k].append(out[k].float())
            acc["origin"].append(o)
            acc["dir"].append(d)
            acc["norm"].append(norm)
        cat = {k: torch.cat(v) for k, v in acc.items()}
        r = self.frame.radius
        rgb_f = cat["rgb"].clamp(0, 1)
        op = cat["opacity"].clamp(0, 1)
        bg = torch.tensor(background, dtype=torch.float32, device=dev)
        rgb_c = rgb_f + (1.0 - op)[:, None] * bg
        t_surf = cat["depth"] if surface == "expected" else cat["depth_median"]
        z = r * t_surf / cat["norm"]
        z_med = r * cat["depth_median"] / cat["norm"]
        hit = t_surf > 0
        p_n = cat["origin"] + t_surf[:, None] * cat["dir"]
        xyz = torch.as_tensor(self.frame.center, dtype=torch.float32, device=dev) + r * p_n
        xyz = torch.where(hit[:, None], xyz, torch.zeros_like(xyz))
        if was_training:
            self.train()
        shape = (H, W) if single else (N, H, W)
        return {
            "rgb": (rgb_c * 255.0 + 0.5).clamp(0, 255).to(torch.uint8).view(*shape, 3),
            "rgb_float": rgb_f.view(*shape, 3),
            "opacity": op.view(shape),
            "mask": (op > 0.5).view(shape),
            "depth": torch.where(hit, z, torch.zeros_like(z)).view(shape),
            "depth_median": z_med.view(shape),
            "xyz": xyz.view(*shape, 3),
        }

    # ----------------------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def density_grid(self, resolution: int | None = None, chunk: int = 2**18) -> np.ndarray:
        """sigma at the centres of a resolution^3 grid over the work box (x, y, z indexing), 0 outside the hull."""
        R = resolution or self.config.frame_resolution
        dev = self.device
        idx = torch.arange(R**3, device=dev)
        ijk = torch.stack([idx // (R * R), (idx // R) % R, idx % R], dim=-1)
        x = (ijk.float() + 0.5) * (2.0 / R) - 1.0
        in_hull = self.grid.hull.reshape(-1)[self.grid.cell_index(x)[0]]
        sigma = torch.zeros(R**3, device=dev)
        sel = torch.nonzero(in_hull)[:, 0]
        for s in range(0, sel.numel(), chunk):
            i = sel[s : s + chunk]
            with self.autocast():
                sigma[i] = self.field.density(x[i]).float()
        return sigma.view(R, R, R).cpu().numpy()

    @torch.no_grad()
    def estimate_object_frame(
        self,
        resolution: int | None = None,
        alpha_threshold: float = 0.5,
        percentiles: tuple[float, float] = (0.5, 99.5),
    ) -> ObjectFrame:
        """Object frame (bbox centre, bounding-sphere radius, mm) of the trained geometry, for NOCS without CAD.

        A cell of the density grid is solid when one cell length of its density absorbs more than
        ``alpha_threshold`` (1 - exp(-sigma h) > a). Only the largest 26-connected solid component counts (floaters
        go); the box spans the given per-axis percentiles of its cell centres, grown by half a cell; the radius is
        the largest distance from the box centre of those centres clipped to the box, plus half a cell diagonal."""
        from scipy import ndimage  # noqa: PLC0415

        R = resolution or self.config.frame_resolution
        sigma = self.density_grid(R)
        h_n = 2.0 / R
        solid = (1.0 - np.exp(-sigma * h_n)) > alpha_threshold
        if not solid.any():
            steps = self.train_stats.get("steps")
            raise RuntimeError("estimate_object_frame: no solid cell in the density grid (is the NeRF trained? "
                               f"{'trained ' + str(steps) + ' steps' if steps is not None else 'no training stats'})")
        labels, n = ndimage.label(solid, structure=np.ones((3, 3, 3), dtype=bool))
        if n > 1:
            sizes = np.bincount(labels.ravel())[1:]
            solid = labels == (int(np.argmax(sizes)) + 1)
        ijk = np.argwhere(solid).astype(np.float64)
        r = self.frame.radius
        pts = self.frame.center + r * ((ijk + 0.5) * h_n - 1.0)  # mm
        h = h_n * r
        lo = np.percentile(pts, percentiles[0], axis=0) - h / 2
        hi = np.percentile(pts, percentiles[1], axis=0) + h / 2
        center = (lo + hi) / 2
        radius = float(np.linalg.norm(np.clip(pts, lo, hi) - center, axis=1).max() + h * math.sqrt(3) / 2)
        return ObjectFrame(center=center, radius=radius)

    def check_object_frame(self, frame: ObjectFrame, min_steps: int = 200,
                           radius_range: tuple[float, float] = (0.6, 1.15)) -> list[str]:
        """Warnings when an object frame estimated from this NeRF looks wrong: it trained fewer than ``min_steps``
        steps, or the frame's radius is outside ``radius_range`` times the visual hull's (the work frame's radius
        over ``hull_pad``; the hull is carved from the masks alone and holds the object, so it is a little larger).
        Not checked against a given box (box mode)."""
        out = []
        steps = self.train_stats.get("steps")
        if steps is not None and steps < min_steps:
            out.append(f"the NeRF trained only {steps} steps: its object frame (and so the templates' NOCS) may be off")
        if self.box is None:
            hull = self.frame.radius / self.config.hull_pad
            ratio = frame.radius / hull
            if not radius_range[0] <= ratio <= radius_range[1]:
                out.append(f"object frame radius {frame.radius:.1f} mm is {ratio:.2f} x the visual hull's ({hull:.1f} "
                           "mm): the density may hold floaters or miss parts of the object")  # fmt: skip
        return out

    # ----------------------------------------------------------------------------------------------------------------
    def payload(self) -> dict:
        return {
            "format": MODEL_FORMAT, "version": MODEL_VERSION, "config": self.config.to_dict(),
            "frame": self.frame.to_dict(), "field": self.field.state_dict(), "grid": self.grid.state_dict(),
            "box": None if self.box is None else self.box.tolist(),
            "camera_refinement": None if self.camera_refinement is None else self.camera_refinement.to_payload(),
        }  # fmt: skip

    def save(self, path: str | os.PathLike) -> None:
        """Atomic ``torch.save`` of config, frame and weights (load with ``NerfModel.load``)."""
        buf = io.BytesIO()
        torch.save(self.payload(), buf)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def from_payload(cls, d: dict, where: str = "NeRF model") -> "NerfModel":
        if not isinstance(d, dict) or d.get("format") not in (MODEL_FORMAT, MODEL_FORMAT + "-ckpt"):
            raise ValueError(f"{where}: not an opformer-mf NeRF file")
        if int(d.get("version", -1)) > MODEL_VERSION:
            raise ValueError(f"{where}: format version {d.get('version')} is newer than supported ({MODEL_VERSION})")
        cfg = NerfConfig.from_dict(d["config"])
        box = d.get("box")
        model = cls(cfg, ObjectFrame.from_dict(d["frame"]), box=None if box is None else np.asarray(box, np.float64))
        model.field.load_state_dict(d["field"])
        model.grid.load_state_dict(d["grid"])
        if d.get("camera_refinement") is not None:
            model.camera_refinement = CameraRefinement.from_payload(d["camera_refinement"])
        return model

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "auto") -> "NerfModel":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: NeRF model not found")
        dev = resolve_device(str(device))
        d = torch.load(path, map_location=dev, weights_only=True)
        return cls.from_payload(d, str(path)).to(dev)
