"""Model-free onboarding: an Instant-NGP NeRF trained on posed masked views (``train_nerf``), rendered into
templates (``NerfModel.render``) in millimetres and OpenCV cameras.

Accelerated paths (tinycudann / Triton hash grid, nerfacc marching) are used on CUDA when they work and are logged;
every one has a pure-torch twin that runs on the CPU and is the reference in tests.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# Names resolve on first use (PEP 562), so ``import opformer_mf.nerf.config`` (the CLI's preset choices) does not
# import torch and the field.
_WHERE = {
    "NerfConfig": "config", "PRESETS": "config", "NerfField": "field", "HashGridEncoding": "hashgrid",
    "BackendUnavailableError": "hashgrid", "NerfModel": "model", "OccupancyGrid": "occupancy",
    "train_nerf": "trainer", "validate_views": "trainer", "ViewsError": "trainer",
}  # fmt: skip

__all__ = list(_WHERE)

if TYPE_CHECKING:
    from .config import PRESETS, NerfConfig
    from .field import NerfField
    from .hashgrid import BackendUnavailableError, HashGridEncoding
    from .model import NerfModel
    from .occupancy import OccupancyGrid
    from .trainer import ViewsError, train_nerf, validate_views


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
