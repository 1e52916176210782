"""Camera refinement on captures whose cameras are off (issue 24's checks): which settings recover the clean
capture's held-out quality, and how much of what is left is the evaluation's alignment rather than the NeRF.

    python benchmarks/bench_camera_opt.py --out OUT --work WORK --captures opencv corner noise \
        --variants "" camera_opt_c2f_end=0 camera_opt_focal_hold=0.01                   # GPU, 512 px, `fast`
    python benchmarks/bench_camera_opt.py --smoke --out OUT --work WORK --captures noise   # CPU, 64 px, `tiny`
    python benchmarks/bench_camera_opt.py --smoke --size 128 --views 120 --variants steps=2000 ...  # CPU, 128 px

Per capture kind (``bench_nerf.py``'s outside capture: ``opencv`` K stated right, ``corner`` half a pixel off,
``noise`` K right and every pose off by --noise DEG MM, ``small`` half a pixel off with a small object) and per
variant (NerfConfig overrides, camera refinement on unless the variant says ``camera_opt=off``), the preset trains at
its own budget and the held-out views are scored as ``quality.json`` scores them: ``psnr`` (held-out K with the shared
intrinsics correction that refinement found) and ``psnr_aligned`` (each view after the 2D motion that an error of its
pose explains: the shared principal-point shift also takes up the common part of the training poses' noise, which
exact held-out poses do not have), the depth MAE, and ``size_error_pct``: the object's size as its templates will
have it (they are rendered with their own K, not the refined one), from the held-out silhouettes rendered with the
K as given against the true ones. The cameras training ended with are scored against the exact ones
(``pose_residuals``), and the held-out views again in the frame those cameras define (``psnr_gauge``: BARF's
Procrustes alignment before novel-view scoring). A variant's ``passes=N`` trains N times, each afresh from the cameras
the pass before ended with.

Writes OUT/bench_camera_opt.json after each run and prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_nerf as bn  # noqa: E402  (the capture and the training runs are bench_nerf's)

KINDS = {
    "opencv": dict(k_convention="opencv"),
    "corner": dict(k_convention="corner"),
    "noise": dict(k_convention="opencv", pose_noise=True),
    "small": dict(k_convention="corner", span=[0.25, 0.35]),
}


def score(model, held) -> dict:
    """quality.json's held-out figures (``workflows.onboard.quality_report``: psnr, psnr_aligned, depth MAE) and the
    object's size error (%) as its templates will have it."""
    from opformer_mf.templates.from_nerf import render_views
    from opformer_mf.workflows.onboard import quality_report

    q = quality_report(model, held)
    out = {k: q[k] for k in ("psnr", "psnr_aligned", "aligned_shift_px", "ssim", "depth_mae_pct_diameter")}
    # The object's size as templates see it: they are rendered with their own K, not with the refined one, so the
    # held-out silhouettes rendered with the K as given against the true ones (linear scale from the area ratio).
    v = held.views
    r = render_views(model, v.K, v.T_cam_from_obj, v.images.shape[2], v.images.shape[1])
    ratio = (r["depth"] > 0).sum() / max((held.depth > 0).sum(), 1)
    out["size_error_pct"] = float(100.0 * (np.sqrt(ratio) - 1.0))
    return out


def pose_residuals(T_est: np.ndarray, K_est: np.ndarray, T_true: np.ndarray, K_true: np.ndarray,
                   radius: float) -> dict:
    """How far cameras ``T_est`` [N, 4, 4] mm (with ``K_est`` [N, 3, 3]) are from the truth, after the one rigid
    change of object frame that best maps all of them onto it: images alone cannot tell a common motion of every
    camera from a motion of the object (the gauge BARF removes by Procrustes before it scores poses). Per view:
    rotation (deg), camera-centre distance (mm) and the RMS image distance (px) of points on the object's bounding
    sphere (``radius`` mm) projected both ways, and the translation error along the view's optical axis (mm: a
    scale error of that view); median and max of each."""
    from opformer_mf.geometry import camera_centers, fibonacci_sphere, project, rotation_angle_deg, transform_points

    G = np.linalg.inv(T_true) @ T_est  # per view: true object frame <- estimated one, if that view alone decided
    U, _, Vt = np.linalg.svd(G[:, :3, :3].sum(0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    gauge = np.eye(4)
    gauge[:3, :3], gauge[:3, 3] = R, G[:, :3, 3].mean(0)
    T = T_est @ np.linalg.inv(gauge)  # the estimated cameras in the true object frame
    rot = np.array([rotation_angle_deg(a[:3, :3], b[:3, :3]) for a, b in zip(T, T_true)])
    dist = np.linalg.norm(camera_centers(T) - camera_centers(T_true), axis=-1)
    D = T @ np.linalg.inv(T_true)  # per view: the error in the true camera's frame (x right, y down, z forward)
    along = np.abs(D[:, 2, 3])  # the part along each camera's optical axis (a scale error)
    # The rotation error split into roll (about the optical axis) and pan / tilt: a pan is told from a sideways move
    # only by the object's depth extent, a roll moves the object's rim by only (its radius in px) x angle.
    from scipy.spatial.transform import Rotation

    w = np.rad2deg(Rotation.from_matrix(D[:, :3, :3]).as_rotvec())  # [N, 3] deg
    pts = radius * fibonacci_sphere(64)
    px = np.array([np.sqrt(((project(transform_points(a, pts), ka) - project(transform_points(b, pts), kb)) ** 2)
                           .sum(-1).mean()) for a, ka, b, kb in zip(T, K_est, T_true, K_true)])  # fmt: skip
    stat = lambda x: {"median": float(np.median(x)), "max": float(x.max())}  # noqa: E731
    return {"rotation_deg": stat(rot), "roll_deg": stat(np.abs(w[:, 2])),
            "pan_tilt_deg": stat(np.linalg.norm(w[:, :2], axis=-1)), "centre_mm": stat(dist),
            "along_axis_mm": stat(along), "reprojection_px": stat(px), "gauge": gauge}


def gauge_score(model, held, gauge: np.ndarray) -> dict:
    """The held-out views scored in the frame the NeRF was trained in: their exact poses moved by ``gauge`` [4, 4]
    (``pose_residuals``' common change of frame; T_est = T_true @ gauge), as BARF aligns the trajectory by Procrustes
    before it scores novel views. ``psnr_gauge`` and ``psnr_gauge_aligned`` (with the 2D motion on top) then hold
    what the NeRF learnt, without the common motion that exact held-out poses cannot share."""
    from opformer_mf.workflows.onboard import quality_report

    views = dataclasses.replace(held.views, T_cam_from_obj=held.views.T_cam_from_obj @ gauge)
    q = quality_report(model, dataclasses.replace(held, views=views))
    return {"psnr_gauge": q["psnr"], "psnr_gauge_aligned": q["psnr_aligned"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True, help="scratch: the captures")
    ap.add_argument("--captures", nargs="+", choices=sorted(KINDS), default=["opencv", "noise"])
    ap.add_argument("--variants", nargs="+", default=[""], metavar="K=V,K=V",
                    help="NerfConfig overrides per run (\"\" = the preset as is, camera refinement on)")
    ap.add_argument("--preset", default=None, help="default: fast (GPU), tiny (--smoke)")
    ap.add_argument("--noise", type=float, nargs=2, default=(0.3, 2.0), metavar=("DEG", "MM"))
    ap.add_argument("--views", type=int, default=None, help="onboarding views (default 120; smoke 32)")
    ap.add_argument("--smoke", action="store_true", help="CPU sizes (64 px)")
    ap.add_argument("--size", type=int, default=None, help="image side, px (default 512; smoke 64)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--seconds", type=float, default=600.0,
                    help="cap on each run's training seconds (default 600: the preset's own steps decide)")
    ap.add_argument("--deadline-s", type=float, default=560.0, help="start no run after this many seconds")
    args = ap.parse_args()

    from opformer_mf.devices import resolve_device
    from opformer_mf.files import atomic_write_text
    from opformer_mf.nerf.config import NerfConfig

    dev = resolve_device(args.device)
    preset = args.preset or ("tiny" if args.smoke else "fast")
    steps = NerfConfig.preset(preset).steps
    t0 = time.perf_counter()
    results: dict = {"env": bn.env_info(dev), "preset": preset, "noise_deg_mm": list(args.noise), "runs": []}
    args.out.mkdir(parents=True, exist_ok=True)
    for kind in args.captures:
        ns = argparse.Namespace(smoke=args.smoke, views=args.views or (32 if args.smoke else 120), outside=True,
                                k_convention=KINDS[kind]["k_convention"],
                                pose_noise=list(args.noise) if KINDS[kind].get("pose_noise") else None,
                                object_span=KINDS[kind].get("span"))  # fmt: skip
        s = bn.settings(ns)
        if args.size:
            s["size"] = args.size
        views, held, info = bn.make_capture(args.work / kind, s, keep_exact=True)
        exact = info.pop("exact_T_cam_from_obj", None)  # the training views' poses before the noise (noise only)
        if exact is None:  # the given poses are exact: the trained cameras' drift from them is scored all the same
            exact = views.T_cam_from_obj.copy()
        else:
            info["pose_error_given"] = pose_residuals(views.T_cam_from_obj, views.K, exact, views.K,
                                                      0.5 * info["diameter_mm"])  # fmt: skip
            info["pose_error_given"].pop("gauge")
        for text in args.variants:
            if time.perf_counter() - t0 > args.deadline_s:
                bn.say(f"deadline: skipped {kind} {text!r}")
                continue
            over = {"camera_opt": "on", **bn.parse_variant(text)}
            passes = int(over.pop("passes", 1))
            res, model = bn.run_curve(views, held, preset, dev, args.seconds, [], **{"steps": steps, **over})
            # train afresh from the cameras the last pass ended with (``psnr`` then applies only the last pass's
            # intrinsics correction to the held-out K; ``psnr_aligned`` does not depend on it)
            for _ in range(passes - 1):
                ref = model.camera_refinement
                again = dataclasses.replace(views, T_cam_from_obj=ref.T_cam_from_obj, K=ref.K)
                res, model = bn.run_curve(again, held, preset, dev, args.seconds, [], **{"steps": steps, **over})
            q = score(model, held)
            cams = model.train_stats.get("cameras") or {}
            st = res["train_stats"]
            ref = model.camera_refinement
            # the cameras training ended with (the given ones without refinement)
            T_end, K_end = (views.T_cam_from_obj, views.K) if ref is None else (ref.T_cam_from_obj, ref.K)
            err = pose_residuals(T_end, K_end, exact, views.K, 0.5 * info["diameter_mm"])
            q.update(gauge_score(model, held, err.pop("gauge")))
            row = {"capture": kind, "variant": text, "overrides": over, **q, "train_s": st["seconds"],
                   "steps": st["steps"], "principal_point_shift_px": cams.get("principal_point_shift_px"),
                   "focal_change_pct": cams.get("focal_change_pct"),
                   "rotation_deg": cams.get("rotation_deg"), "translation_mm": cams.get("translation_mm"),
                   **{k: st.get(k) for k in ("graph_captures", "graph_replays", "graph_failed")},
                   "pose_error": err,
                   "capture_info": info}  # fmt: skip
            results["runs"].append(row)
            atomic_write_text(args.out / "bench_camera_opt.json", json.dumps(results, indent=1, default=bn._jsonable))
            pp = row["principal_point_shift_px"]
            bn.say(f"{kind:7s} {text or '(preset)':40s} psnr {q['psnr']:.2f}  aligned {q['psnr_aligned']:.2f} "
                   f"(shift {q['aligned_shift_px']:.2f} px)  depth MAE {q['depth_mae_pct_diameter']:.2f}%  size "
                   f"{q['size_error_pct']:+.2f}%  pp "
                   f"{pp and [round(x, 2) for x in pp]}  focal {cams.get('focal_change_pct')}  rot "
                   f"{cams.get('rotation_deg')}  trans {cams.get('translation_mm')}")  # fmt: skip
            bn.say(f"  held-out in the trained frame: psnr {q['psnr_gauge']:.2f}  aligned "
                   f"{q['psnr_gauge_aligned']:.2f}")
            g = info.get("pose_error_given")
            if g is not None:
                bn.say(f"  pose error, given -> trained (median / max): rotation {g['rotation_deg']['median']:.3f} "
                       f"-> {err['rotation_deg']['median']:.3f} / {err['rotation_deg']['max']:.3f} deg, centre "
                       f"{g['centre_mm']['median']:.2f} -> {err['centre_mm']['median']:.2f} mm, reprojection "
                       f"{g['reprojection_px']['median']:.2f} -> {err['reprojection_px']['median']:.2f} / "
                       f"{err['reprojection_px']['max']:.2f} px; along the optical axis "
                       f"{g['along_axis_mm']['median']:.2f} -> {err['along_axis_mm']['median']:.2f} mm; roll "
                       f"{g['roll_deg']['median']:.3f} -> {err['roll_deg']['median']:.3f} deg, pan / tilt "
                       f"{g['pan_tilt_deg']['median']:.3f} -> {err['pan_tilt_deg']['median']:.3f} deg")  # fmt: skip
            if st.get("graph_failed"):
                bn.say(f"  CUDA graphs: {st['graph_failed'][:300]}")
            del model
            if dev.type == "cuda":
                torch.cuda.empty_cache()
    print(json.dumps({"runs": [{k: r[k] for k in ("capture", "variant", "psnr", "psnr_aligned")}
                               for r in results["runs"]]}))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
