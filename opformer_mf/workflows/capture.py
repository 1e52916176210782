"""``opformer-mf capture``: a phone video (or image folder) -> SfM poses -> the object -> masks -> NeRF -> templates.

The capture layer (``opformer_mf.capture``) finds the posed views and never imports the NeRF; this recipe passes it
the mask trainer (the layered radiance field of ``opformer_mf.nerf.object_masks``, when the user gives no masks) and
then onboards the masked views as ``opformer-mf onboard`` does, into ``OUT/onboarding_result``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from opformer_mf.workflows.checks import check_obj_id, check_template_size
from opformer_mf.workflows.onboard import OnboardResult, nerf_config, onboard_views

__all__ = ["CaptureRun", "mask_preset_for", "capture_and_onboard"]


@dataclass
class CaptureRun:
    capture: object  # opformer_mf.capture.CaptureResult
    onboarding: OnboardResult | None = None
    out_dir: Path | None = None

    def summary(self) -> str:
        lines = [self.capture.summary()]
        if self.onboarding is not None:
            lines.append(f"templates: {len(self.onboarding.templates)} views in "
                         f"{self.onboarding.out_dir / 'templates'}")  # fmt: skip
        return "\n".join(lines)


def mask_preset_for(nerf_preset: str, device: str = "cuda") -> str:
    """The mask field's preset that goes with a NeRF preset: the one of the same name if the mask field has it,
    else its CPU one (``tiny``) on a CPU and its ``default`` on a GPU."""
    from opformer_mf.nerf.object_masks import MASK_PRESETS

    if nerf_preset in MASK_PRESETS:
        return nerf_preset
    return "tiny" if str(device).startswith("cpu") else "default"


def capture_and_onboard(input: str | Path, out_dir: str | Path, scale_mm: float | None = None,
                        object_size_mm: float | None = None, masks_dir: str | Path | None = None, obj_id: int = 1,
                        poses_only: bool = False, preset: str | None = None, steps: int | None = None, level: int = 1,
                        size: int = 420, device: str = "auto", overwrite: bool = False) -> CaptureRun:
    """Run the capture into ``out_dir`` and, when it has masks and metric units, onboard it into
    ``out_dir/onboarding_result``. Arguments (device, preset, sizes, the output folder) are checked first."""
    from opformer_mf.capture.pipeline import run_capture
    from opformer_mf.workflows.outputs import check_output_dir

    check_output_dir(out_dir, overwrite)
    check_template_size(size)
    check_obj_id(obj_id)
    config = nerf_config(preset, steps, device=device)  # resolves the device and checks the preset
    train = None
    if masks_dir is None and not poses_only:
        # No masks: they come from the object opacity of a layered radiance field fitted to the unmasked frames.
        from opformer_mf.nerf.object_masks import MaskFieldConfig, capture_mask_trainer

        mask_preset = mask_preset_for(config.preset_name, config.device)
        train = capture_mask_trainer(MaskFieldConfig.preset(mask_preset, device=config.device))
    res = run_capture(input, out_dir, scale_mm=scale_mm, object_size_mm=object_size_mm, masks_dir=masks_dir,
                      obj_id=obj_id, poses_only=poses_only, train_nerf=train, overwrite=overwrite)  # fmt: skip
    run = CaptureRun(capture=res, out_dir=Path(out_dir))
    if res.masks is not None and res.units == "mm" and not poses_only:
        run.onboarding = onboard_views(res.posed_views(obj_id), Path(out_dir) / "onboarding_result", config=config,
                                       level=level, size=size)  # fmt: skip
    return run
