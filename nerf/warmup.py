"""Start-up work of NeRF training that can run while onboarding reads its views and sets up.

``Warmup(config)`` starts one background thread that, on CUDA, creates the context and runs a throw-away model of the
config's architecture through everything a training step and a render launch: the Triton hash-grid kernels (the
forward, the backward with or without position gradients), the marching kernels, the occupancy update and the
loss's kernels. Triton keeps what it compiled in its in-process cache, so when the trainer launches the same kernels
(``train_nerf(..., warmup=w)`` waits for the thread first) its compile stage holds only what is left: the CUDA graph
captures. The thread draws from its own generators only, so the training run is the one it would be without it.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
import time

import numpy as np
import torch
import torch.nn.functional as F

from opformer_mf.devices import resolve_device
from opformer_mf.nocs import ObjectFrame

from .config import NerfConfig

__all__ = ["Warmup", "short_switch_interval"]

log = logging.getLogger("opformer_mf.nerf")

SWITCH_INTERVAL_S = 5e-4  # the interpreter's GIL switch interval while the thread runs (Python's default: 5 ms)


@contextlib.contextmanager
def short_switch_interval(seconds: float = SWITCH_INTERVAL_S):
    """A shorter GIL switch interval inside the block: while threads share the GIL, one that gave it up (file I/O,
    OpenCV, CUDA syncs) waits up to an interval to get it back."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(min(old, seconds))
    try:
        yield
    finally:
        sys.setswitchinterval(old)


class Warmup:
    """A background warm-up for training with ``config`` (see the module docstring); ``wait()`` joins it.

    ``position_grads``: also compile the hash grid's backward to the positions (camera refinement). ``kernels``:
    run the throw-away model (default: on CUDA only; elsewhere nothing compiles). A failure in the thread is logged
    and changes nothing else: the trainer then compiles as it would without a warm-up."""

    def __init__(self, config: NerfConfig, position_grads: bool = False, kernels: bool | None = None) -> None:
        self.config = config
        self.device = resolve_device(config.device)
        self.position_grads = bool(position_grads)
        self.seconds: dict[str, float] = {}
        self.error: str | None = None
        self._model = None
        if kernels is None:
            kernels = self.device.type == "cuda"
        if kernels:  # the model is built here: its initialisation draws from the global generator
            from .model import NerfModel  # noqa: PLC0415

            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                self._model = NerfModel(config, ObjectFrame(center=np.zeros(3), radius=1.0))
        # a short GIL switch interval while the thread runs (see short_switch_interval; restored in ``wait``)
        self._interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._interval, SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._run, name="opformer-nerf-warmup", daemon=True)
        self._thread.start()

    def wait(self) -> float:
        """Join the thread; returns the seconds this call waited."""
        t0 = time.perf_counter()
        self._thread.join()
        if self._interval is not None:
            sys.setswitchinterval(self._interval)
            self._interval = None
        return time.perf_counter() - t0

    def _run(self) -> None:
        """The throw-away model through the kernels (see ``_kernels``)."""
        if self._model is None:
            return
        t1 = time.perf_counter()
        try:
            with torch.cuda.device(self.device) if self.device.type == "cuda" else contextlib.nullcontext():
                self._kernels()
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
        except Exception as e:  # noqa: BLE001  (the trainer compiles on first use instead, and reports errors)
            self.error = f"{type(e).__name__}: {e}"
            log.warning("NeRF warm-up thread failed (%s); kernels compile on first use", self.error)
        finally:
            self._model = None
        self.seconds["kernels"] = time.perf_counter() - t1
        log.info("NeRF warm-up thread: kernels %.1f s", self.seconds["kernels"])

    def _kernels(self) -> None:
        """One occupancy update, a training batch (marching, field, compositing, losses, backward) and a render's
        marching, under the config's autocast: the kernels and specialisations training and templates launch."""
        from .rendering import distortion_loss  # noqa: PLC0415
        from .sampling import _use_triton  # noqa: PLC0415

        c, dev = self.config, self.device
        model = self._model.to(dev)
        gen = torch.Generator(device=dev)
        gen.manual_seed(1)
        renderer = model.renderer()
        if _use_triton(renderer.march_kernel, dev):  # a failure here raises instead of turning the trainer's off
            renderer.march_kernel = "triton"
        n = 1024
        o = F.normalize(torch.randn(n, 3, device=dev, generator=gen), dim=-1) * 2.0
        d = F.normalize(torch.rand(n, 3, device=dev, generator=gen) * 0.5 - 0.25 - o, dim=-1)
        with model.autocast():
            model.grid.update(0, model.field.density, c.step_size, threshold=c.occ_threshold, decay=c.occ_decay,
                              warmup_steps=c.occ_warmup_steps, generator=gen)  # fmt: skip
            model.grid.binary.fill_(True)  # every ray has samples: each kernel launches
            samples = renderer.sample(o, d, stratified=True, generator=gen)
            r = renderer.render_samples(o.clone().requires_grad_(self.position_grads), d, samples)
            loss = r["rgb"].float().square().sum() + r["opacity"].float().sum()
            loss = loss + distortion_loss(r["samples"], r["weights"])
        loss.backward()
        with torch.no_grad(), model.autocast():
            renderer.sample(o, d, first_round=c.render_first_round)
