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

if TYPE_CHECKING:  # for type checkers and editors; at run time __getattr__ imports
    from .config import PRESETS, NerfConfig  # noqa: F401
    from .field import NerfField  # noqa: F401
    from .hashgrid import BackendUnavailableError, HashGridEncoding  # noqa: F401
    from .model import NerfModel  # noqa: F401
    from .occupancy import OccupancyGrid  # noqa: F401
    from .trainer import ViewsError, train_nerf, validate_views  # noqa: F401


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
