"""The one place that turns a ``--device`` string ("auto", "cpu", "cuda", "cuda:N") into a torch device.

Every command and workflow resolves its device here first, so a bad or unavailable device is refused in one line
before any work starts (not after the first stage, and not as a traceback from deep inside torch).
"""

from __future__ import annotations

__all__ = ["DeviceError", "DEVICE_HELP", "resolve_device"]

DEVICE_HELP = "auto | cpu | cuda | cuda:N"


class DeviceError(ValueError):
    """A device string that names no device, or one this machine does not have."""


def resolve_device(spec, what: str = "--device"):
    """``spec`` -> torch.device. "auto" (or None): CUDA when available, else the CPU.

    ``spec`` may also be a torch.device. Raises DeviceError naming ``what`` for an unknown device ("banana"), CUDA
    on a machine without it, or a CUDA index this machine does not have.
    """
    import torch

    if isinstance(spec, torch.device):
        name = str(spec)
    else:
        name = "auto" if spec is None else str(spec).strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError, TypeError):
        raise DeviceError(f"{what} {spec!r}: not a device (expected {DEVICE_HELP})") from None
    if dev.type not in ("cpu", "cuda"):
        raise DeviceError(f"{what} {spec!r}: unsupported device type {dev.type!r} (expected {DEVICE_HELP})")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"{what} {spec!r}: CUDA is not available on this machine (use --device cpu or auto)")
        n = torch.cuda.device_count()
        if dev.index is not None and dev.index >= n:
            raise DeviceError(f"{what} {spec!r}: this machine has {n} CUDA device(s) (cuda:0 .. cuda:{n - 1})")
    return dev
