"""The differentiable half of a NeRF training step (field, compositing, loss, backward) replayed as CUDA graphs.

A step launches some 300 small kernels after marching: the hash grid, two MLPs, the SH encoding, per-ray
compositing, the losses and their backward. At a batch of ~2^18 samples the GPU finishes them in ~3 ms, but the
host needs 8-10 ms to launch them through Python and autograd, so the host sets the pace. Marching is data
dependent (its sample count decides every later size) and stays eager; everything after it has static shapes once
the sample and ray counts are rounded up (``padded_size``: 8 sizes per power of two), so it is captured once per
(samples, rays) size and replayed.

Padding changes nothing: a padded sample has t_start = t_end (zero length: zero weight, no transmittance change, no
gradient) and belongs to the last ray; a padded ray has zero target and background and zero BCE weight, and the
losses divide by the real ray count. With camera refinement the batch also holds each ray's view and pixel, from
which the loss recomputes the rays through the corrected cameras inside the graph (a padded ray: view 0, pixel (0, 0),
no samples, so no gradient). ``pad_batch`` is that rule on its own (tested on the CPU against the unpadded
batch); ``StepGraphs`` adds the capture (CUDA only).
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from opformer_mf.cuda_graphs import end_failed_capture, first_capture_error, first_line

from .field import padded_size
from .sampling import RaySamples

__all__ = ["StepBatch", "pad_batch", "StepGraphs", "capture_failure"]

log = logging.getLogger("opformer_mf.nerf")


@dataclass
class StepBatch:
    """One training batch after marching (rays R, samples S)."""

    origins: Tensor  # [R, 3] normalised frame
    dirs: Tensor  # [R, 3] unit
    samples: RaySamples  # S samples sorted by ray
    target: Tensor  # [R, 3] float32 in [0, 1]
    background: Tensor  # [R, 3] float32, composited behind the prediction
    fg: Tensor  # [R] float32 opacity target (1: mask pixel)
    bce_weight: Tensor  # [R] float32 per-ray weight of the opacity BCE (0: not trusted, or padding)
    inv_rays: Tensor  # [] float32, 1 / (real ray count): the losses' normaliser
    # camera refinement: the rays' view [R] int64 and pixel u, v [R] float32 (None without it)
    view: Tensor | None = None
    u: Tensor | None = None
    v: Tensor | None = None


LossFn = Callable[[StepBatch], tuple[Tensor, Tensor]]  # batch -> (loss, mse), both 0-d tensors


def pad_batch(b: StepBatch, rays: int, samples: int) -> StepBatch:
    """``b`` padded to ``rays`` rays and ``samples`` samples (>= its own) without changing the losses or gradients,
    in new tensors (the static buffers of a graph)."""
    R, S = b.origins.shape[0], b.samples.n_samples
    if rays < R or samples < S:
        raise ValueError(f"pad_batch: cannot pad {R} rays / {S} samples to {rays} / {samples}")
    s = b.samples

    def empty(x: Tensor | None, n: int) -> Tensor | None:
        return None if x is None else x.new_empty((n, *x.shape[1:]))

    out = StepBatch(
        origins=empty(b.origins, rays), dirs=empty(b.dirs, rays),
        samples=RaySamples(empty(s.ray_indices, samples), empty(s.t_starts, samples), empty(s.t_ends, samples), rays),
        target=empty(b.target, rays), background=empty(b.background, rays), fg=empty(b.fg, rays),
        bce_weight=empty(b.bce_weight, rays), inv_rays=torch.empty_like(b.inv_rays), view=empty(b.view, rays),
        u=empty(b.u, rays), v=empty(b.v, rays),
    )  # fmt: skip
    _copy_batch(out, b)
    return out


@dataclass
class _Graph:
    graph: torch.cuda.CUDAGraph
    inputs: StepBatch  # static buffers the graph reads
    loss: Tensor
    mse: Tensor
    grads: list[Tensor | None]  # the graph's gradient tensors, one per parameter


class StepGraphs:
    """``loss_fn`` + ``scaler.scale(loss).backward()`` as CUDA graphs, one per padded (rays, samples) size (LRU of
    ``max_graphs``, one shared memory pool). ``__call__`` leaves the gradients in the parameters' ``.grad`` for an
    eager optimizer step and returns (loss, mse). A size seen for the first time runs eagerly on the padded buffers
    (the warm-up capture needs; its gradients serve that step), then is captured. If a capture fails, every later
    call runs eagerly (logged once) and nothing captured is replayed or released before this object goes."""

    def __init__(self, loss_fn: LossFn, params: list[Tensor], scaler: torch.amp.GradScaler, max_graphs: int = 24,
                 autocast: Callable | None = None) -> None:  # fmt: skip
        self.loss_fn = loss_fn
        self.params = params
        self.scaler = scaler
        self.max_graphs = max_graphs
        self.autocast = autocast
        self.graphs: OrderedDict[tuple[int, int], _Graph] = OrderedDict()
        self.pool = None
        self.failed: str | None = None
        self._kept: torch.cuda.CUDAGraph | None = None  # a failed capture's graph (see __call__)
        self.captures = 0
        self.replays = 0
        self.capture_seconds = 0.0  # host time of the captures (not of the eager warm-up step before each)

    def _forward_backward(self, batch: StepBatch) -> tuple[Tensor, Tensor]:
        ctx = self.autocast() if self.autocast is not None else torch.autocast("cuda", enabled=False)
        with ctx:
            loss, mse = self.loss_fn(batch)
        self.scaler.scale(loss).backward()
        return loss.detach(), mse.detach()

    def __call__(self, batch: StepBatch) -> tuple[Tensor, Tensor]:
        R, S = batch.origins.shape[0], batch.samples.n_samples
        key = (padded_size(R, batch.origins.device), padded_size(S, batch.origins.device))
        if self.failed is not None:
            for p in self.params:
                p.grad = None
            return self._forward_backward(batch)
        g = self.graphs.get(key)
        if g is not None:
            self.graphs.move_to_end(key)
            _copy_batch(g.inputs, batch)
            g.graph.replay()
            self.replays += 1
            for p, gr in zip(self.params, g.grads):
                p.grad = gr
            return g.loss, g.mse
        static = pad_batch(batch, *key)
        # Warm-up (cuBLAS workspaces, Triton specialisations for these sizes), on the current stream so that its
        # gradients, this step's, need no cross-stream bookkeeping.
        for p in self.params:
            p.grad = None
        loss, mse = self._forward_backward(static)
        warm = [p.grad for p in self.params]
        t0 = time.perf_counter()
        graph = None
        try:
            for p in self.params:
                p.grad = None
            graph = torch.cuda.CUDAGraph()
            if self.pool is None:
                self.pool = torch.cuda.graph_pool_handle()
            with torch.cuda.graph(graph, pool=self.pool):
                g_loss, g_mse = self._forward_backward(static)
            self.graphs[key] = _Graph(graph, static, g_loss, g_mse, [p.grad for p in self.params])
            self.captures += 1
            while len(self.graphs) > self.max_graphs:
                self.graphs.popitem(last=False)
        except Exception as e:  # noqa: BLE001  (an op that cannot be captured: the eager step is the same math)
            self.failed = capture_failure(e, key, self.captures)
            log.warning("training step CUDA graph capture failed (%s); training eagerly", self.failed)
            # No replay and no release from here on: torch <= 2.12 can leave the allocator allocating into the
            # graphs' pool after a failed capture (pytorch#180395, #190308), so a replay could overwrite eager
            # tensors placed in the graphs' scratch memory, and releasing the pool could hand out memory they hold.
            # The graphs, the failed one included, and their pool are kept until this object goes.
            self._kept = graph
            end_failed_capture(static.origins.device)
        self.capture_seconds += time.perf_counter() - t0
        for p, gr in zip(self.params, warm):
            p.grad = gr
        return loss, mse


def capture_failure(e: BaseException, key: tuple[int, int], captures: int) -> str:
    """One line for a failed capture of the padded size ``key``, naming its first error
    (``cuda_graphs.first_capture_error``)."""
    first = first_capture_error(e)
    where = "inside the capture of" if first is not e else "capturing"
    return f"{type(first).__name__} {where} (rays, samples) {key} after {captures} captures: {first_line(first)}"


def _copy_batch(dst: StepBatch, src: StepBatch) -> None:
    """Write ``src`` into the (larger) buffers ``dst`` with the padding rule of the module notes: zeros after the
    real rays and samples, padded samples on the last ray."""
    R, S = src.origins.shape[0], src.samples.n_samples
    for name in ("origins", "dirs", "target", "background", "fg", "bce_weight", "view", "u", "v"):
        d, s = getattr(dst, name), getattr(src, name)
        if (d is None) != (s is None):
            raise ValueError(f"StepBatch.{name}: the graph's buffers and the batch disagree on camera refinement")
        if d is None:
            continue
        d[:R].copy_(s)
        d[R:].zero_()
    dst.inv_rays.copy_(src.inv_rays)
    ds, ss = dst.samples, src.samples
    ds.ray_indices[:S].copy_(ss.ray_indices)
    ds.ray_indices[S:].fill_(dst.origins.shape[0] - 1)
    ds.t_starts[:S].copy_(ss.t_starts)
    ds.t_ends[:S].copy_(ss.t_ends)
    ds.t_starts[S:].zero_()
    ds.t_ends[S:].zero_()
