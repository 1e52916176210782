"""Argument checks shared by the workflows, run before any work so that a bad value costs nothing."""

from __future__ import annotations

__all__ = ["check_template_size", "check_obj_id"]


def check_template_size(size: int, what: str = "--size") -> int:
    """Refuse a template size the estimator cannot cut into whole ViT patches (a positive multiple of 14)."""
    from opformer_mf.estimator.backbone import ViTConfig

    patch = ViTConfig().patch_size
    if size < patch or size % patch:
        raise ValueError(f"{what} {size}: template size must be a positive multiple of {patch} (the estimator's "
                         f"patch size), e.g. {16 * patch} or {30 * patch}")  # fmt: skip
    return size


def check_obj_id(obj_id: int, what: str = "--obj-id") -> int:
    """Refuse an object id BOP cannot hold (ids are positive: obj_000001 ...)."""
    if int(obj_id) < 1:
        raise ValueError(f"{what} {obj_id}: object ids are positive integers (BOP's obj_000001 is 1)")
    return int(obj_id)
