"""``opformer-mf demo``: the toolkit end to end on an embedded example, with no data and no GPU.

1. a procedurally textured object -> CAD templates + contact sheet;
2. a synthetic posed, masked capture of it -> hash-grid NeRF -> NeRF templates + quality report (model-free path);
3. a rendered test image of the object at a known pose -> OPFormer pose from the CAD templates -> error vs truth,
   and an overlay PNG.

Part of the CLI layer (like ``cli.py``), so it may import every subpackage.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from opformer_mf.files import atomic_write_json, write_png
from opformer_mf.geometry import look_at, make_K, rotation_angle_deg

__all__ = ["run_demo"]

log = logging.getLogger(__name__)


def run_demo(out: Path, level: int = 1, size: int = 420, seed: int = 0, overwrite: bool = False,
             nerf: bool = True, device: str = "auto") -> str:
    """Run the three stages into ``out``; returns a one-paragraph summary."""
    import torch

    from opformer_mf.estimator.overlay import draw_pose_overlay
    from opformer_mf.estimator.build import SHIPPED_WEIGHTS, build_estimator
    from opformer_mf.nerf.config import NerfConfig
    from opformer_mf.readers import read_bop_onboarding
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.templates.contact_sheet import save_contact_sheet
    from opformer_mf.workflows.onboard import HeldOut, onboard_views
    from opformer_mf.synthetic.procedural import make_textured_object
    from opformer_mf.templates.renderer import Renderer
    from opformer_mf.synthetic.capture import make_synthetic_capture

    t0 = time.perf_counter()
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output folder exists (pass --overwrite to replace it)")
    out.mkdir(parents=True, exist_ok=True)
    lines = []
    on_gpu = torch.cuda.is_available() and device != "cpu"

    # 1. CAD templates
    mesh = make_textured_object(seed=seed)
    cad = templates_from_mesh(mesh, obj_id=1, level=level, size=size, source=f"procedural:seed={seed}")
    cad.save(out / "templates_cad", overwrite=overwrite)
    save_contact_sheet(cad, out / "templates_cad.png")
    lines.append(f"CAD: {len(cad)} templates at {size} px -> {out / 'templates_cad'} (contact sheet templates_cad.png)")

    # 2. model-free: synthetic capture -> NeRF -> templates
    if nerf:
        res_px = 256 if on_gpu else 80
        cap = make_synthetic_capture(mesh, out / "capture", n_up=24 if not on_gpu else 50,
                                     n_down=24 if not on_gpu else 50, width=res_px, height=res_px, n_heldout=4,
                                     seed=seed, overwrite=overwrite)  # fmt: skip
        views = read_bop_onboarding(cap.root, 1)
        config = NerfConfig.preset("fast" if on_gpu else "tiny", device="cuda" if on_gpu else "cpu")
        nerf_size = size if on_gpu else 112
        onb = onboard_views(views, out / "onboarding", config=config, level=level, size=nerf_size,
                            heldout=HeldOut.from_synthetic_capture(cap.root), overwrite=overwrite)  # fmt: skip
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
    v, u = np.nonzero(test.mask[0])
    box = [float(u.min()), float(v.min()), float(u.max() - u.min() + 1), float(v.max() - v.min() + 1)]
    est, _ = build_estimator(device=device)
    which = f"shipped model {SHIPPED_WEIGHTS.name}"
    est.add_templates(cad)
    pose = est.estimate(image, K, [{"obj_id": 1, "bbox": box}])[0]
    result = {"weights": which, "success": pose.success, "reason": pose.reason, "T_gt": T_gt.tolist()}
    if pose.success:
        rot = rotation_angle_deg(pose.R, T_gt[:3, :3])
        trans = float(np.linalg.norm(pose.t - T_gt[:3, 3]))
        result.update({"R": pose.R.tolist(), "t": pose.t.tolist(), "rotation_error_deg": rot,
                       "translation_error_mm": trans, "inliers": pose.inliers})  # fmt: skip
        write_png(out / "estimate_overlay.png", draw_pose_overlay(image, K, [pose], {1: mesh}))
        lines.append(f"estimate ({which}): rotation error {rot:.1f} deg, translation error {trans:.1f} mm "
                     f"({pose.inliers} inliers); overlay estimate_overlay.png")  # fmt: skip
    else:
        lines.append(f"estimate ({which}): failed ({pose.reason})")
    atomic_write_json(out / "estimate.json", result)
    lines.append(f"demo finished in {time.perf_counter() - t0:.1f} s; outputs in {out}")
    return "\n".join(lines)
