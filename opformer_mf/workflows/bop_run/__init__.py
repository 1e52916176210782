"""``opformer-mf bop run``: one resumable command from a BOP dataset to a scored submission (see :mod:`.run`)."""

from .config import BopRunConfig, BopRunError
from .run import run_bop

__all__ = ["BopRunConfig", "BopRunError", "run_bop"]
