"""Robust point-to-plane ICP of rendered model surface points to an observed depth image, batched over instances.

Source: surface points of the object as rendered at the current pose (object frame, mm) with their normals
(:func:`surface_points`, from the render's object coordinates). Target: the observed depth image (camera z, mm), one
for all instances, restricted per instance to its detection mask (or box).

* Association is projective (KinectFusion): a model point in the camera frame is projected, and its partner is the
  observed 3D point of that pixel. No search structure, one gather per step, the same on CPU and GPU.
* Residual: the signed distance of the observed point from the model point's tangent plane (the model's normals
  are clean, a sensor's are not). Linearised about the model points' centroid (better conditioned than about the
  camera centre), solved by damped Gauss-Newton on se(3), re-associating after every step.
* First the pose slides along the viewing ray of the object until the median depth difference of the associated
  pairs vanishes (``ray_init``): an RGB pose is least sure of its distance, often by more than the gate below, and
  along that ray the object's image hardly moves, so the association survives the move.
* Robustness (occluders, background, a loose mask): pairs further apart than a gate are dropped (``gate_mm``, then
  3 robust standard deviations of the current residuals, never below ``min_gate_mm``), and the rest are Huber-
  weighted at 1.345 robust standard deviations. Occluders lie in front of the model surface, the background behind
  it: both fall outside the gate once the fit is close.

Everything is float64 torch on the depth's device; instances are padded to the same number of points (weight 0).
The loop has no host synchronisation, so on CUDA it runs as one captured CUDA graph per shape (about 1,000 small
kernels replayed in one launch instead of launched one by one from Python): the batch is padded to a power of two
with empty instances so that the few graphs of a run are captured once and replayed for every image. The eager loop
is the same code, and what the CPU and the tests run.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from opformer_mf.cuda_graphs import end_failed_capture, first_capture_error, one_line

log = logging.getLogger(__name__)

__all__ = ["ICPConfig", "ICPResult", "depth_fit_score", "icp_point_to_plane", "surface_points"]


@dataclass(frozen=True)
class ICPConfig:
    steps: int = 12  # Gauss-Newton steps (each re-associates)
    gate_mm: float | None = None  # first-step gate on |observed - model|; None = 0.5 x the object radius
    min_gate_mm: float = 2.0  # the adaptive gate never drops below this (sensor noise)
    inlier_mm: float | None = None  # sigma of the fit score; None = 0.03 x the object radius
    min_points: int = 12  # fewer associated points: the instance keeps its pose
    damping: float = 1e-4  # Levenberg-Marquardt damping, relative to the normal matrix's diagonal
    max_points: int = 600  # model points per instance (subsampled from the render)
    ray_init: bool = True  # slide along the viewing ray to the median depth difference first (module notes)
    cuda_graph: bool = True  # on CUDA, replay the loop as a captured graph (module notes); False: launch eagerly

    def __post_init__(self) -> None:
        if self.steps < 1 or self.min_points < 6 or self.max_points < self.min_points:
            raise ValueError(f"ICPConfig: need steps >= 1 and 6 <= min_points <= max_points, got {self}")


@dataclass
class ICPResult:
    T: Tensor  # [B, 4, 4] float64 T_cam_from_obj
    inliers: Tensor  # [B] long, associated pairs inside the final gate
    rmse: Tensor  # [B] float64 mm, point-to-plane over those pairs (nan without any)


def surface_points(xyz: np.ndarray, depth: np.ndarray, T: np.ndarray, max_points: int, max_jump: float,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Model points and normals from B renders: xyz [B, H, W, 3] object mm, depth [B, H, W] mm, T [B, 4, 4] the
    render poses. A pixel is used when its 4-neighbours are on the surface within ``max_jump`` mm of depth (normals
    across an occluding edge are meaningless). Normals face the render's camera.

    Returns points [B, N, 3], normals [B, N, 3] (object frame) and valid [B, N] bool, N = max_points (padded). The
    subsample of a render depends on that render alone (one generator from ``seed`` each), not on its batch.
    """
    B = len(depth)
    pts = np.zeros((B, max_points, 3))
    nrm = np.zeros((B, max_points, 3))
    valid = np.zeros((B, max_points), bool)
    for b in range(B):
        rng = np.random.default_rng(seed)
        d = depth[b]
        ok = d > 0
        inner = np.zeros_like(ok)
        c = d[1:-1, 1:-1]
        near = [d[1:-1, :-2], d[1:-1, 2:], d[:-2, 1:-1], d[2:, 1:-1]]
        inner[1:-1, 1:-1] = ok[1:-1, 1:-1] & np.all([(n > 0) & (np.abs(n - c) <= max_jump) for n in near], axis=0)
        v, u = np.nonzero(inner)
        if len(v) == 0:
            continue
        if len(v) > max_points:
            sel = np.sort(rng.choice(len(v), max_points, replace=False))
            v, u = v[sel], u[sel]
        x = xyz[b].astype(np.float64)
        du = x[v, u + 1] - x[v, u - 1]
        dv = x[v + 1, u] - x[v - 1, u]
        n = np.cross(du, dv)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        good = norm[:, 0] > 1e-12
        n = n / np.maximum(norm, 1e-12)
        p = x[v, u]
        cam = -T[b, :3, :3].T @ T[b, :3, 3]  # camera centre in the object frame
        n *= np.where(((cam - p) * n).sum(1, keepdims=True) < 0, -1.0, 1.0)
        k = int(good.sum())
        pts[b, :k], nrm[b, :k], valid[b, :k] = p[good], n[good], True
    return pts, nrm, valid


def _associate(P: Tensor, N: Tensor, w: Tensor, T: Tensor, depth: Tensor, K: Tensor, mask: Tensor
               ) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """Model points in the camera (pc [B, n, 3]), normals (nc), observed partners (q) and ok [B, n] (partner exists:
    in the image, in the instance's mask, depth > 0, model point in front of the camera)."""
    Rt = T[:, :3, :3].transpose(1, 2)
    pc = torch.baddbmm(T[:, None, :3, 3], P, Rt)  # R p + t
    nc = torch.bmm(N, Rt)
    H, W = depth.shape
    z = pc[..., 2]
    zs = torch.where(z > 1e-6, z, torch.ones_like(z))
    u = torch.round(K[0, 0] * pc[..., 0] / zs + K[0, 1] * pc[..., 1] / zs + K[0, 2])
    v = torch.round(K[1, 1] * pc[..., 1] / zs + K[1, 2])
    inside = (z > 1e-6) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1) & w
    iu, iv = u.clamp(0, W - 1).long(), v.clamp(0, H - 1).long()
    flat = iv * W + iu  # one flat gather each: cheaper than indexing with two or three index tensors
    d = depth.reshape(-1)[flat]
    ok = inside & (d > 0) & mask.reshape(mask.shape[0], -1).gather(1, flat)
    # the observed point on the ray of pixel (iu, iv) (K^-1 [u, v, 1] scaled to its depth)
    y = (iv.to(d.dtype) - K[1, 2]) / K[1, 1]
    x = (iu.to(d.dtype) - K[0, 2] - K[0, 1] * y) / K[0, 0]
    q = torch.stack([x * d, y * d, d], dim=-1)
    return pc, nc, q, ok


def _median(x: Tensor, ok: Tensor) -> tuple[Tensor, Tensor]:
    """[B] median of x [B, n] over ok, and the count of ok."""
    n = ok.sum(1)
    srt = torch.where(ok, x, torch.full_like(x, float("inf"))).sort(dim=1).values
    return srt.gather(1, ((n - 1).clamp_min(0) // 2)[:, None])[:, 0], n


def _robust_sigma(e: Tensor, ok: Tensor) -> Tensor:
    """[B] 1.4826 x median |e| over ok (inf where nothing is ok)."""
    med, n = _median(e.abs(), ok)
    return torch.where(n > 0, 1.4826 * med, torch.full_like(med, float("inf")))


def icp_point_to_plane(points: Tensor, normals: Tensor, valid: Tensor, T0: Tensor, depth: Tensor, K: Tensor,
                       masks: Tensor, radius: Tensor, config: ICPConfig | None = None) -> ICPResult:  # fmt: skip
    """Align model points to the observed depth for B instances at once.

    points, normals [B, n, 3] object frame (mm), valid [B, n] bool, T0 [B, 4, 4], depth [H, W] mm (0 = none),
    K [3, 3], masks [B, H, W] bool (where each instance may find partners), radius [B] object radii (mm) for the
    defaults of the config. All float64 except the bool tensors, on one device.
    """
    cfg = config or ICPConfig()
    args = (points, normals, valid, T0, depth, K, masks, radius)
    if T0.device.type == "cuda" and cfg.cuda_graph:
        out = _graphed(args, cfg)
        if out is not None:
            return out
    return _icp(*args, cfg)


def _icp(points: Tensor, normals: Tensor, valid: Tensor, T0: Tensor, depth: Tensor, K: Tensor, masks: Tensor,
         radius: Tensor, cfg: ICPConfig) -> ICPResult:  # fmt: skip
    """The eager loop (:func:`icp_point_to_plane`'s arguments); also what a CUDA graph captures."""
    T = T0.clone()
    B = T.shape[0]
    dev, dt = T.device, T.dtype
    gate = radius * 0.5 if cfg.gate_mm is None else torch.full((B,), float(cfg.gate_mm), device=dev, dtype=dt)
    eye = torch.eye(6, device=dev, dtype=dt)
    inl = torch.zeros(B, dtype=torch.long, device=dev)
    rmse = torch.full((B,), float("nan"), device=dev, dtype=dt)
    if cfg.ray_init:
        T = _slide_along_ray(points, normals, valid, T, depth, K, masks, cfg.min_points)
    for _ in range(cfg.steps):
        pc, nc, q, ok = _associate(points, normals, valid, T, depth, K, masks)
        dist = (q - pc).norm(dim=-1)
        e = ((q - pc) * nc).sum(-1)  # observed point's signed distance from the model's tangent plane
        ok = ok & (dist < gate[:, None])
        sigma = _robust_sigma(e, ok).clamp_min(cfg.min_gate_mm / 3.0)
        ok = ok & (e.abs() < 3.0 * sigma[:, None])
        gate = torch.minimum(gate, torch.maximum(3.0 * sigma, torch.full_like(sigma, cfg.min_gate_mm)))
        k = 1.345 * sigma[:, None]
        wt = ok.to(dt) * torch.where(e.abs() <= k, torch.ones_like(e), k / e.abs().clamp_min(1e-12))
        inl = ok.sum(1)
        rmse = torch.sqrt((ok * e * e).sum(1) / inl.clamp_min(1)).where(inl > 0, torch.full_like(rmse, float("nan")))
        # p' = c + exp(w) (pc - c) + dt about the centroid c of the used points: J = [(pc - c) x n, n]
        c = (wt[..., None] * pc).sum(1) / wt.sum(1).clamp_min(1e-12)[:, None]
        J = torch.cat([torch.cross(pc - c[:, None], nc, dim=-1), nc], dim=-1)  # [B, n, 6]
        H = torch.einsum("bni,bnj->bij", J * wt[..., None], J)
        g = torch.einsum("bni,bn->bi", J * wt[..., None], e)
        H = H + cfg.damping * torch.diag_embed(torch.diagonal(H, dim1=1, dim2=2)) + 1e-9 * eye
        delta = torch.linalg.solve_ex(H, g[..., None])[0][..., 0]  # no error check: no host sync on CUDA
        delta = torch.where((inl >= cfg.min_points)[:, None], delta, torch.zeros_like(delta))
        T = _apply(T, delta, c)
    return ICPResult(T, inl, rmse)


# --------------------------------------------------------------------------------------------------------------------
# CUDA graphs
# --------------------------------------------------------------------------------------------------------------------
_GRAPH_LOCK = threading.Lock()
_GRAPHS: OrderedDict[tuple, _Graph | None] = OrderedDict()  # None: capture failed for that key, run eagerly
_MAX_GRAPHS = 16


def _pad_batch(args: tuple[Tensor, ...], B: int) -> tuple[Tensor, ...]:
    """ICP arguments with the batch padded to B by empty instances (no valid points, identity pose, radius 1, empty
    mask): they associate nothing, so their update is 0 and they leave the real instances as they were."""
    points, normals, valid, T0, depth, K, masks, radius = args
    n = B - T0.shape[0]
    if n == 0:
        return args

    def pad(x: Tensor, fill: float | bool = 0) -> Tensor:
        return torch.cat([x, torch.full((n, *x.shape[1:]), fill, dtype=x.dtype, device=x.device)])

    eye = torch.eye(4, dtype=T0.dtype, device=T0.device).expand(n, 4, 4)
    return (pad(points), pad(normals), pad(valid, False), torch.cat([T0, eye]), depth, K, pad(masks, False),
            pad(radius, 1.0))  # fmt: skip


class _Graph:
    """One captured ICP loop: static input buffers, the graph, and its outputs (copied out on every replay)."""

    def __init__(self, args: tuple[Tensor, ...], cfg: ICPConfig) -> None:
        self.inputs = tuple(a.clone() for a in args)
        side = torch.cuda.Stream(device=args[0].device)
        side.wait_stream(torch.cuda.current_stream(args[0].device))
        with torch.cuda.stream(side):  # warm-up outside the capture (library handles, workspaces)
            for _ in range(2):
                _icp(*self.inputs, cfg)
        torch.cuda.current_stream(args[0].device).wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.out = _icp(*self.inputs, cfg)

    def __call__(self, args: tuple[Tensor, ...]) -> ICPResult:
        for dst, src in zip(self.inputs, args):
            dst.copy_(src)
        self.graph.replay()
        return ICPResult(self.out.T.clone(), self.out.inliers.clone(), self.out.rmse.clone())


def _graphed(args: tuple[Tensor, ...], cfg: ICPConfig) -> ICPResult | None:
    """The loop through a cached CUDA graph for the batch padded to a power of two; None when capture fails (the
    caller then runs it eagerly, and this key is not tried again)."""
    B = args[3].shape[0]
    Bp = 1 << max(0, (B - 1).bit_length())
    padded = _pad_batch(args, Bp)
    key = (str(args[0].device), cfg) + tuple((tuple(a.shape), a.dtype) for a in padded)
    with _GRAPH_LOCK:
        if key not in _GRAPHS:
            try:
                _GRAPHS[key] = _Graph(padded, cfg)
            except RuntimeError as e:  # an op that cannot be captured on this build: eager from now on
                log.warning("ICP: CUDA graph capture failed (%s); running eagerly", one_line(first_capture_error(e)))
                end_failed_capture(args[0].device)
                _GRAPHS[key] = None
            while len(_GRAPHS) > _MAX_GRAPHS:
                _GRAPHS.popitem(last=False)
        _GRAPHS.move_to_end(key)
        g = _GRAPHS[key]
        if g is None:
            return None
        out = g(padded)
    return ICPResult(out.T[:B], out.inliers[:B], out.rmse[:B])


def _slide_along_ray(P: Tensor, N: Tensor, w: Tensor, T: Tensor, depth: Tensor, K: Tensor, masks: Tensor,
                     min_points: int) -> Tensor:  # fmt: skip
    """T moved along the ray through its translation (t scaled) so that the median (observed - model) depth of the
    associated pairs becomes 0. Unchanged with fewer than ``min_points`` pairs."""
    pc, _, q, ok = _associate(P, N, w, T, depth, K, masks)
    dz, n = _median(q[..., 2] - pc[..., 2], ok)
    zc, _ = _median(pc[..., 2], ok)
    s = torch.where(n >= min_points, (zc + dz) / zc.clamp_min(1e-6), torch.ones_like(zc))
    out = T.clone()
    out[:, :3, 3] = T[:, :3, 3] * s[:, None]
    return out


def _apply(T: Tensor, delta: Tensor, c: Tensor) -> Tensor:
    """T' = [exp(w) R, c + exp(w) (t - c) + dt] for delta = (w, dt) [B, 6] (camera frame, about the points c)."""
    w, dtr = delta[:, :3], delta[:, 3:]
    theta = w.norm(dim=1).clamp_min(1e-15)
    k = w / theta[:, None]
    Kx = torch.zeros(len(w), 3, 3, dtype=w.dtype, device=w.device)
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - Kx.transpose(1, 2)
    s, co = torch.sin(theta)[:, None, None], torch.cos(theta)[:, None, None]
    Rd = torch.eye(3, dtype=w.dtype, device=w.device) + s * Kx + (1 - co) * (Kx @ Kx)
    out = T.clone()
    out[:, :3, :3] = Rd @ T[:, :3, :3]
    out[:, :3, 3] = c + torch.einsum("bij,bj->bi", Rd, T[:, :3, 3] - c) + dtr
    return out


def depth_fit_score(points: Tensor, normals: Tensor, valid: Tensor, T: Tensor, depth: Tensor, K: Tensor,
                    masks: Tensor, sigma: Tensor) -> Tensor:  # fmt: skip
    """[B] in [0, 1]: mean over each instance's model points of exp(-e^2 / 2 sigma^2), e the distance to its observed
    partner on the same pixel (the depth disagreement there; 0 for a point without one). Ground-truth free: how much
    of the rendered surface the depth image confirms at pose T."""
    pc, _, q, ok = _associate(points, normals, valid, T, depth, K, masks)
    e = (q - pc).norm(dim=-1)
    s = torch.where(ok, torch.exp(-0.5 * (e / sigma[:, None]) ** 2), torch.zeros_like(e))
    return s.sum(1) / valid.sum(1).clamp_min(1)
