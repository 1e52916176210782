"""What a failed CUDA-graph capture leaves behind, for every place that captures (the NeRF's training step, the
estimator's batched PnP and ICP) and falls back to eager code when a capture fails.

* Its cause: when an op inside the capture raises, ending the capture raises too ("operation failed due to a previous
  error during capture"); the first error is the one that names what could not be captured.
* The default CUDA generator: the failed capture skips the generator's capture epilogue, so it stays in capture mode
  and every later draw from it outside a graph raises ("Offset increment outside graph capture encountered
  unexpectedly"), the eager fallback's draws included. A one-op capture that succeeds ends that mode.
"""

from __future__ import annotations

import logging

__all__ = ["first_capture_error", "first_line", "one_line", "end_failed_capture"]

log = logging.getLogger(__name__)


def first_capture_error(e: BaseException) -> BaseException:
    """The error that made a capture fail: the op's own when ending the capture failed because of it, else ``e``."""
    return e.__context__ if e.__context__ is not None else e


def first_line(e: BaseException) -> str:
    """The first line of ``e``'s message (CUDA errors run to several lines of advice)."""
    text = str(e).strip()
    return text.splitlines()[0] if text else ""


def one_line(e: BaseException) -> str:
    """"Type: first line of the message"."""
    return f"{type(e).__name__}: {first_line(e)}"


def end_failed_capture(device) -> bool:
    """After a failed capture on ``device``: a one-op capture that succeeds, which takes the default CUDA generator
    out of capture mode. False (logged) if that capture fails too."""
    import torch

    try:
        x = torch.zeros(1, device=device)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            x.add_(1.0)
        return True
    except Exception as e:  # noqa: BLE001
        log.warning("after a failed CUDA-graph capture the CUDA generator could not be reset (%s); random draws on "
                    "the default CUDA generator may fail", one_line(first_capture_error(e)))  # fmt: skip
        return False
