"""Background field for box-mode training (NeRF inside a given box, on views without masks): the superseded
prototype behind ``train_nerf(..., experimental_unmasked=True)``. Masks without user masks now come from
``object_masks.py`` (explicit object voxels + textured table plane + environment map).

Why this prototype's opacity masks reached only IoU 0.10-0.14 (measured on the synthetic orbit, 36 views of
160x120, tiny preset; the same with ground-truth poses in the box's own frame, so not a frame or units error):

* the background is sampled only *after* the box exit, so the shell just behind the box is seen only through the
  box, each part of it from a narrow range of views: it works as a per-view backdrop that can paint the object;
* training rays come only from the box's silhouette and a band around it, so floaters elsewhere are unconstrained;
* the object field has view-dependent colour (SH degree 4), free enough to paint the table seen through it;
* the hash-grid background's coarse levels fit a blurred copy of each image within tens of steps, and the object's
  opacity then collapses (0.31 -> 0.006 in 20 steps, even with the background pre-trained on pixels outside the
  box and frozen) and the occupancy grid culls it;
* the padded box reaches 10% of its height below the table top, so some table is "object";
* a hash grid + MLP costs ~5-7 us a sample (forward + backward) on two CPU cores: 24 background samples a ray made
  400 tiny steps take ~160 s, and even then the field is far from converged.

Without masks every pixel is supervised with its real colour, and rays through the object box see the table and
the room behind it. The object field (``NerfField``, empty outside the box) cannot explain that, so each ray's
colour is
    C = rgb_box + (1 - opacity_box) * C_bg,
where C_bg is rendered from a second, small radiance field sampled only on the ray segment *after* the box exit
(rays that miss the box: from their closest approach to the box centre), out to ``far_rel`` times the camera's
distance. Because that field is one 3D scene seen by every view (not a per-view image, which could explain the object
too), it must be consistent across the moving camera, and the object, which lives only inside the box, can only be
explained by the object field: its opacity is then the object's silhouette.

The field is an Instant-NGP hash grid + tiny MLP over mip-NeRF 360's contraction of space,
    c(x) = x / s if |x| <= s, else (2 - s / |x|) x / |x|,  s = ``inner`` (normalised-frame units),
so the near surroundings (the table under the object) get fine cells and the far room coarse ones. Colour is view
independent (diffuse surroundings; view-dependent colour would let it fit anything). Samples are uniform in
disparity; the last interval reaches infinity, so every ray is fully explained (opacity 1).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .encodings import trunc_exp
from .hashgrid import HashGridEncoding
from .sampling import ray_aabb

__all__ = ["BackgroundField", "segment_start"]


class BackgroundField(nn.Module):
    def __init__(
        self,
        n_levels: int = 8,
        log2_hashmap_size: int = 17,
        base_resolution: int = 16,
        max_resolution: float = 1024.0,
        hidden_dim: int = 32,
        inner: float = 4.0,
        n_samples: int = 32,
        far_rel: float = 50.0,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        self.encoding = HashGridEncoding(
            n_levels=n_levels, n_features_per_level=2, log2_hashmap_size=log2_hashmap_size,
            base_resolution=base_resolution, max_resolution=max_resolution, backend=backend,
        )  # fmt: skip
        self.mlp = nn.Sequential(
            nn.Linear(self.encoding.n_output_dims, hidden_dim), nn.ReLU(inplace=True), nn.Linear(hidden_dim, 4)
        )
        self.inner = float(inner)
        self.n_samples = int(n_samples)
        self.far_rel = float(far_rel)

    def mlp_parameters(self) -> list[nn.Parameter]:
        return list(self.mlp.parameters())

    def contract(self, x: Tensor) -> Tensor:
        """x [M, 3] normalised frame -> [M, 3] in [0, 1] (the hash grid's domain)."""
        y = x / self.inner
        n = torch.linalg.norm(y, dim=-1, keepdim=True).clamp(min=1e-9)
        y = torch.where(n <= 1.0, y, (2.0 - 1.0 / n) * y / n)
        return (y + 2.0) * 0.25

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x [M, 3] -> (sigma [M] per unit length, rgb [M, 3])."""
        h = self.mlp(self.encoding(self.contract(x)).float())
        return trunc_exp(h[:, 0]), torch.sigmoid(h[:, 1:])

    def render(
        self, origins: Tensor, dirs: Tensor, t0: Tensor, *, stratified: bool = False,
        generator: torch.Generator | None = None,
    ) -> Tensor:  # fmt: skip
        """rgb [N, 3] of the rays o + t d for t in [t0, far) (unit dirs, normalised frame)."""
        n, S = origins.shape[0], self.n_samples
        dev = origins.device
        far = self.far_rel * torch.linalg.norm(origins, dim=-1).clamp(min=1.0)  # [N]
        t0 = torch.minimum(t0, 0.5 * far)
        s = torch.linspace(0.0, 1.0, S + 1, device=dev)  # interval edges, uniform in disparity
        inv0, inv1 = 1.0 / t0, 1.0 / far
        edges = 1.0 / (inv0[:, None] - s[None, :] * (inv0 - inv1)[:, None])  # [N, S + 1]
        u = torch.rand(n, S, device=dev, generator=generator) if stratified else torch.full((n, S), 0.5, device=dev)
        t = edges[:, :-1] + u * (edges[:, 1:] - edges[:, :-1])  # [N, S] one sample per interval
        dt = torch.cat([t[:, 1:] - t[:, :-1], torch.full((n, 1), 1e10, device=dev)], dim=1)
        x = origins[:, None, :] + t[..., None] * dirs[:, None, :]
        sigma, rgb = self(x.reshape(-1, 3))
        alpha = -torch.expm1(-sigma.view(n, S) * dt)
        trans = torch.cumprod(torch.cat([torch.ones(n, 1, device=dev), 1.0 - alpha[:, :-1] + 1e-10], dim=1), dim=1)
        w = trans * alpha  # [N, S]
        return (w[..., None] * rgb.view(n, S, 3)).sum(1)


def segment_start(origins: Tensor, dirs: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Where the background segment starts: (t0 [N], hits_box [N] bool). The box exit for rays through the box
    [lo, hi] (normalised frame), else the closest approach to its centre (at least a tenth of the camera distance)."""
    t_near, t_far = ray_aabb(origins, dirs, lo, hi)
    hit = t_far > t_near.clamp(min=0.0)
    c = 0.5 * (lo + hi)
    t_close = ((c - origins) * dirs).sum(-1)
    floor = 0.1 * torch.linalg.norm(origins - c, dim=-1).clamp(min=1e-3)
    t0 = torch.where(hit, t_far, t_close).clamp(min=0.0)
    return torch.maximum(t0, floor), hit
