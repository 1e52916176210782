"""Volume rendering of packed samples.

For samples i of a ray (sorted by t) with density sigma_i over [t_i, t_i + dt_i]:
    tau_i = sigma_i dt_i,  T_i = exp(-sum_{j<i} tau_j),  alpha_i = 1 - exp(-tau_i),  w_i = T_i alpha_i.
Outputs per ray:
    rgb          sum w_i c_i (premultiplied, i.e. over black); composite over a background b as rgb + (1 - opacity) b
    opacity      sum w_i (accumulated alpha)
    depth        expected termination depth normalised by opacity, sum w_i t_mid_i / opacity, and 0 where
                 opacity <= 0.5 ("gated": a depth only where the ray more likely than not hits something)
    depth_median the t where transmittance crosses 0.5, solved exactly inside the crossing sample for its constant
                 density (t_i + ln(2 T_i) / sigma_i); 0 where T never drops to 0.5 (opacity <= 0.5)
    weights      [S] w_i, for losses; with ``ray_indices`` [S]
The depths are ray parameters t in the normalised frame (unit directions). The median depth is the sharper surface
estimate (it ignores floaters behind a surface and does not average front and back surfaces); the expected depth is
smooth and differentiable, the one to supervise.
"""

from __future__ import annotations

import logging
from typing import Callable

import torch
from torch import Tensor

from .field import NerfField
from .occupancy import OccupancyGrid
from .sampling import NerfaccSampler, RaySamples, march_rays, nerfacc_status, segment_exclusive_cumsum

__all__ = ["render_weights", "composite", "distortion_loss", "RayRenderer"]

log = logging.getLogger("opformer_mf.nerf")


def render_weights(
    sigmas: Tensor, samples: RaySamples, backend: str = "torch"
) -> tuple[Tensor, Tensor, Tensor]:
    """sigmas [S] -> (weights [S], transmittance before each sample [S], alphas [S]), all float32."""
    dt = samples.t_ends - samples.t_starts
    if backend == "nerfacc":
        import nerfacc  # noqa: PLC0415  (only reached on CUDA when nerfacc_status() said yes)

        w, trans, alphas = nerfacc.render_weight_from_density(
            samples.t_starts, samples.t_ends, sigmas, ray_indices=samples.ray_indices, n_rays=samples.n_rays
        )
        return w, trans, alphas
    tau = sigmas.float() * dt
    trans = torch.exp(-segment_exclusive_cumsum(tau, samples.ray_indices, samples.n_rays))
    alphas = -torch.expm1(-tau)
    return trans * alphas, trans, alphas


def composite(
    samples: RaySamples, sigmas: Tensor, rgbs: Tensor | None, backend: str = "torch"
) -> dict[str, Tensor]:
    """Accumulate packed samples into per-ray outputs (see the module docstring)."""
    n = samples.n_rays
    ri = samples.ray_indices
    w, trans, alphas = render_weights(sigmas, samples, backend)
    dev = sigmas.device
    opacity = torch.zeros(n, device=dev).index_add(0, ri, w)
    t_mid = samples.t_mid
    depth_sum = torch.zeros(n, device=dev).index_add(0, ri, w * t_mid)
    hit = opacity > 0.5
    depth = torch.where(hit, depth_sum / opacity.clamp(min=1e-10), torch.zeros_like(depth_sum))
    with torch.no_grad():
        t_after = trans * (1.0 - alphas)
        cross = (trans > 0.5) & (t_after <= 0.5)
        dt = samples.t_ends - samples.t_starts
        s = sigmas.detach().float().clamp(min=1e-10)
        t_cross = samples.t_starts + torch.minimum(torch.log(2.0 * trans.clamp(min=1e-10)) / s, dt)
        median = torch.zeros(n, device=dev).index_add_(0, ri, torch.where(cross, t_cross, torch.zeros_like(t_cross)))
    out = {"opacity": opacity, "depth": depth, "depth_median": median, "weights": w, "ray_indices": ri}
    if rgbs is not None:
        out["rgb"] = torch.zeros(n, 3, device=dev, dtype=torch.float32).index_add(0, ri, w[:, None] * rgbs.float())
    return out


def distortion_loss(samples: RaySamples, weights: Tensor) -> Tensor:
    """Mip-NeRF 360's distortion loss, mean over rays: sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 dt_i, in O(S)
    with per-ray prefix sums (samples are sorted by t within a ray). Pulls each ray's weight into one compact
    surface: fewer floaters, a sharper and less biased depth."""
    ri, n = samples.ray_indices, samples.n_rays
    m = samples.t_mid
    dt = samples.t_ends - samples.t_starts
    w_before = segment_exclusive_cumsum(weights, ri, n)
    wm_before = segment_exclusive_cumsum(weights * m, ri, n)
    bi = 2.0 * weights * (m * w_before - wm_before)
    uni = weights * weights * dt / 3.0
    return (bi + uni).sum() / max(n, 1)


class RayRenderer:
    """Sampler + field + compositing for rays in the normalised frame.

    sampler: "auto" (nerfacc for CUDA tensors when usable, else ours; logged), "torch" (ours) or "nerfacc"
    (raises if unusable). ``first_round``: our sampler's first early-termination round (occupied samples per ray);
    ``march_kernel``: its kernels ("auto": Triton for CUDA tensors when installed, "torch", "triton")."""

    def __init__(
        self,
        field: NerfField,
        grid: OccupancyGrid,
        step_size: float,
        *,
        sampler: str = "auto",
        cone_angle: float = 0.0,
        early_stop_eps: float = 1e-4,
        alpha_thre: float = 0.0,
        near: float = 0.0,
        first_round: int = 32,
        march_kernel: str = "auto",
    ) -> None:
        if sampler not in ("auto", "torch", "nerfacc"):
            raise ValueError(f"RayRenderer: sampler must be 'auto', 'torch' or 'nerfacc', got {sampler!r}")
        self.field = field
        self.grid = grid
        self.step_size = step_size
        self.sampler = sampler
        self.cone_angle = cone_angle
        self.early_stop_eps = early_stop_eps
        self.alpha_thre = alpha_thre
        self.near = near
        self.first_round = first_round
        self.march_kernel = march_kernel
        self._nerfacc: NerfaccSampler | None = None
        self._resolved: str | None = None

    def resolved_sampler(self) -> str:
        if self._resolved is None:
            dev = self.grid.values.device
            if self.sampler == "torch":
                self._resolved = "torch"
            else:
                ok, why = nerfacc_status(dev)
                if ok:
                    self._nerfacc = NerfaccSampler(self.grid)
                    self._resolved = "nerfacc"
                elif self.sampler == "nerfacc":
                    raise RuntimeError(f"sampler 'nerfacc' requested but {why}")
                else:
                    self._resolved = "torch"
                    if dev.type == "cuda":
                        log.warning("ray sampler: ours (pure torch); %s", why)
            log.info("ray sampler on %s: %s", dev, self._resolved)
        return self._resolved

    def sample(
        self, origins: Tensor, dirs: Tensor, *, stratified: bool = False, generator: torch.Generator | None = None,
        first_round: int | None = None,
    ) -> RaySamples:
        """Samples of rays ``origins``/``dirs`` [N, 3]; ``first_round`` overrides the renderer's for this call."""
        backend = self.resolved_sampler()
        field = self.field

        def sigma_fn(ts: Tensor, te: Tensor, ri: Tensor) -> Tensor:
            x = origins[ri] + (0.5 * (ts + te))[:, None] * dirs[ri]
            return field.density(x)

        kw = dict(
            near=self.near, cone_angle=self.cone_angle, sigma_fn=sigma_fn, early_stop_eps=self.early_stop_eps,
            alpha_thre=self.alpha_thre, stratified=stratified,
        )  # fmt: skip
        if backend == "nerfacc":
            assert self._nerfacc is not None
            return self._nerfacc(origins, dirs, self.step_size, **kw)
        return march_rays(origins, dirs, self.grid, self.step_size, generator=generator,
                          first_round=first_round or self.first_round, kernel=self.march_kernel, **kw)  # fmt: skip

    def render(
        self,
        origins: Tensor,
        dirs: Tensor,
        *,
        stratified: bool = False,
        generator: torch.Generator | None = None,
        field_fn: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]] | None = None,
        first_round: int | None = None,
    ) -> dict[str, Tensor]:
        """origins, dirs: [N, 3] (unit dirs). Differentiable w.r.t. the field. Adds "n_samples" (host int)."""
        samples = self.sample(origins, dirs, stratified=stratified, generator=generator, first_round=first_round)
        return self.render_samples(origins, dirs, samples, field_fn=field_fn)

    def render_samples(
        self,
        origins: Tensor,
        dirs: Tensor,
        samples: RaySamples,
        field_fn: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]] | None = None,
    ) -> dict[str, Tensor]:
        """The field and compositing over given samples of rays ``origins``/``dirs`` [N, 3]: ``render`` after its
        sampling (no host syncs, so a CUDA graph can hold it)."""
        # index_select, not origins[ri]: with camera refinement the rays carry gradients, and advanced indexing's
        # backward (index_put_ with accumulate: a sort) cannot be captured in a CUDA graph; index_add_'s can.
        ri = samples.ray_indices
        d = dirs.index_select(0, ri)
        x = origins.index_select(0, ri) + samples.t_mid[:, None] * d
        sigmas, rgbs = (field_fn or self.field)(x, d)
        out = composite(samples, sigmas, rgbs, backend=self.resolved_sampler())
        out["n_samples"] = samples.n_samples  # type: ignore[assignment]
        out["samples"] = samples  # type: ignore[assignment]
        return out
