"""``opformer-mf demo``: the toolkit end to end on an embedded example, with no data and no GPU.

1. a procedurally textured object -> CAD templates + contact sheet;
2. a synthetic posed, masked capture of it -> hash-grid NeRF -> NeRF templates + quality report (model-free path);
3. a rendered test image of the object at a known pose -> OPFormer pose from the CAD templates -> error vs truth,
   and an overlay PNG (ground-truth outline, estimate, errors).

Output folder::

    templates_cad/          CAD TemplateSet (stage 1)      templates_cad.png   its contact sheet
    capture/                the synthetic capture: BOP onboarding views + held-out ground truth (stage 2)
    onboarding/             NeRF checkpoints, NeRF TemplateSet, contact sheet, heldout.png, quality.json (stage 2)
    test_image.png          the rendered test image (stage 3)
    estimate.json           the estimated pose, the truth and the errors (stage 3)
    estimate_overlay.png    the test image with the true outline, the estimate and the errors (stage 3)

The device is checked before the first stage, and a run that fails or is interrupted removes the folder it made.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opformer_mf.files import atomic_write_json, write_png
from opformer_mf.geometry import look_at, make_K, rotation_angle_deg

__all__ = ["DemoResult", "run_demo"]

log = logging.getLogger(__name__)

GT_COLOUR = (0, 230, 0)  # ground-truth outline in the overlay
EST_COLOUR = (255, 0, 255)  # estimate (draw_pose_overlay's default)


@dataclass
class DemoResult:
    summary: str  # one line per stage, then the verdict
    estimate_ok: bool  # the pose of stage 3 was found

    def __str__(self) -> str:
        return self.summary


def run_demo(out: Path, level: int = 1, size: int = 420, seed: int = 0, overwrite: bool = False,
             nerf: bool = True, device: str = "auto") -> DemoResult:
    """Run the three stages into ``out``; returns the summary and whether the pose estimate succeeded."""
    from opformer_mf.devices import resolve_device
    from opformer_mf.workflows.checks import check_template_size
    from opformer_mf.workflows.outputs import check_output_dir, output_dir

    dev = resolve_device(device)  # before any work: a bad or missing device fails here
    check_template_size(size)
    out = check_output_dir(out, overwrite)
    with output_dir(out):
        return _run_demo(out, level, size, seed, overwrite, nerf, dev)


def _run_demo(out: Path, level: int, size: int, seed: int, overwrite: bool, nerf: bool, dev) -> DemoResult:
    from opformer_mf.estimator.build import SHIPPED_WEIGHTS, build_estimator
    from opformer_mf.bop.results import mask_bbox
    from opformer_mf.estimator.pipeline import EstimatorConfig
    from opformer_mf.nerf.config import NerfConfig
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.templates.contact_sheet import save_contact_sheet
    from opformer_mf.workflows.onboard import onboard_views, synthetic_views
    from opformer_mf.synthetic.procedural import make_textured_object
    from opformer_mf.templates.renderer import Renderer

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    lines = []
    on_gpu = dev.type == "cuda"

    # 1. CAD templates
    mesh = make_textured_object(seed=seed)
    cad = templates_from_mesh(mesh, obj_id=1, level=level, size=size, source=f"procedural:seed={seed}")
    cad.save(out / "templates_cad", overwrite=overwrite)
    save_contact_sheet(cad, out / "templates_cad.png")
    lines.append(f"CAD: {len(cad)} templates at {size} px -> {out / 'templates_cad'} (contact sheet templates_cad.png)")

    # 2. model-free: synthetic capture -> NeRF -> templates
    if nerf:
        res_px = 256 if on_gpu else 80
        views, held, _ = synthetic_views(mesh, out / "capture", n_views=50 if on_gpu else 24, size_px=res_px,
                                         seed=seed, overwrite=overwrite)  # fmt: skip
        config = NerfConfig.preset("fast" if on_gpu else "tiny", device=str(dev))
        nerf_size = size if on_gpu else 112
        onb = onboard_views(views, out / "onboarding", config=config, level=level, size=nerf_size,
                            heldout=held, overwrite=overwrite)  # fmt: skip
        q = onb.quality
        lines.append(
            f"NeRF: {len(views)} views of {res_px} px, {config.steps} steps in {onb.seconds_train:.1f} s; "
            f"held-out PSNR {q['psnr']:.1f} dB, depth MAE {q['depth_mae_pct_diameter']:.2f}% of the diameter; "
            f"{len(onb.templates)} templates -> {out / 'onboarding' / 'templates'}"
        )

    # 3. pose estimation in a rendered test image
    W, H = 640, 480
    K = make_K(600.0, 600.0, (W - 1) / 2, (H - 1) / 2)
    T_gt = look_at(np.array([180.0, -420.0, 260.0]), np.array([15.0, -10.0, 0.0]))
    test = Renderer(W, H).render(mesh, K, T_gt[None])
    image = test.rgb[0]
    write_png(out / "test_image.png", image)
    box = [float(x) for x in mask_bbox(test.mask[0])]
    est, _ = build_estimator(device=dev, config=EstimatorConfig(matcher="both"))  # the commands' default matcher
    which = f"shipped model {SHIPPED_WEIGHTS.name}"
    est.add_templates(cad)
    pose = est.estimate(image, K, [{"obj_id": 1, "bbox": box}])[0]
    result = {"weights": which, "success": pose.success, "reason": pose.reason, "T_gt": T_gt.tolist()}
    if pose.success:
        rot = rotation_angle_deg(pose.R, T_gt[:3, :3])
        trans = float(np.linalg.norm(pose.t - T_gt[:3, 3]))
        result.update({"R": pose.R.tolist(), "t": pose.t.tolist(), "rotation_error_deg": rot,
                       "translation_error_mm": trans, "inliers": pose.inliers})  # fmt: skip
        lines.append(f"estimate ({which}): rotation error {rot:.1f} deg, translation error {trans:.1f} mm "
                     f"({pose.inliers} inliers); overlay estimate_overlay.png")  # fmt: skip
    else:
        lines.append(f"estimate ({which}): FAILED ({pose.reason}); overlay estimate_overlay.png shows the truth only")
    write_png(out / "estimate_overlay.png", demo_overlay(image, K, T_gt, pose, mesh, result))
    atomic_write_json(out / "estimate.json", result)
    took = f"{time.perf_counter() - t0:.1f} s; outputs in {out}"
    if pose.success:
        lines.append(f"demo finished in {took}")
    else:
        lines.append(f"demo finished in {took}, but the pose estimate FAILED (see above; a coarse --level or a small "
                     "--size gives the estimator few views to match)")
    return DemoResult(summary="\n".join(lines), estimate_ok=bool(pose.success))


def demo_overlay(image: np.ndarray, K: np.ndarray, T_gt: np.ndarray, pose, mesh, result: dict) -> np.ndarray:
    """The test image with the true outline (green), the estimate (magenta) and a caption band with the errors."""
    from opformer_mf.estimator.overlay import draw_pose_overlay
    from opformer_mf.templates.contact_sheet import caption_band

    img = draw_pose_overlay(image, K, [(1, T_gt)], {1: mesh}, colour=GT_COLOUR, axes=False)
    lines, colours = ["green: ground truth"], [GT_COLOUR]
    if pose.success:
        img = draw_pose_overlay(img, K, [pose], {1: mesh}, colour=EST_COLOUR)
        lines.append(f"magenta: estimate (score {pose.score:.2f}, {pose.inliers} inliers): rotation error "
                     f"{result['rotation_error_deg']:.1f} deg, translation error "
                     f"{result['translation_error_mm']:.1f} mm")
        colours.append(EST_COLOUR)
    else:
        lines.append(f"estimate failed: {pose.reason}")
        colours.append((255, 90, 90))
    lines.append(f"model: {result['weights']}")
    colours.append((200, 200, 200))
    return np.concatenate([img, caption_band(img.shape[1], lines, colours=colours)], axis=0)
