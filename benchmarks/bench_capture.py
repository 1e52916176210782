"""Phone capture without masks, end to end on a generated orbit: frames -> SfM -> object box -> masks derived from
the layered mask field (``opformer_mf.nerf.object_masks``) -> object NeRF on those masks -> held-out PSNR.

    source benchmarks/device_setup.sh                 # bare GPU machine (carry .gl and .whl)
    python benchmarks/bench_capture.py --out /tmp/bench_capture            # 80 frames, 640x480, GPU presets
    python benchmarks/bench_capture.py --frames 36 --width 320 --height 240 --radius 300 --mask-preset tiny \
        --nerf-preset tiny --device cpu --out /tmp/bench_capture_cpu       # CPU smoke run (minutes)

Imports the installed package (``opformer_mf``), so it runs from any directory. What is measured:

* SfM: registered frames, reprojection error, camera rotation / centre errors after a Sim(3) fit to the truth.
* Masks: IoU of every derived mask against the true (visible-object) mask of its frame; mean, median, min; and of
  the mask field's masks before the plane refinement and edge snap, and of each ``--plane-variant`` of those two
  (``--plane-nerf``: with an object NeRF on each, to judge a mask change by what it does to the PSNR). ``--dump``
  saves the masks, so that ``replay_capture_masks.py`` can try more variants on them later, on the CPU.
* Object NeRF: ``train_nerf`` (preset ``--nerf-preset``) on the derived-mask views minus every ``--holdout``-th
  one; held-out PSNR (``masked_psnr``: rendered vs captured frame over the union of the rendered and the *true*
  mask, each composited over black). ``--reference`` also trains one on the true masks, for comparison;
  ``--true-poses`` one on the generator's own frames, K and cameras (brought into the capture's object frame by the
  Sim(3) fit) with the true masks: the NeRF's quality without any SfM or mask error.
* Object alignment: the image offset (px) of the object mesh's vertices between each SfM camera (after the Sim(3))
  and the true one, and the IoU of the true mask with the mesh rendered at the SfM camera (vs. at the true camera):
  whether the SfM poses and K put the object where the frames show it (what the NeRF's sharpness depends on).
* Wall-clock seconds of each stage (orbit rendering, SfM with frame selection, mask field training, mask rendering,
  object NeRF training, evaluation), device synchronised.

Issue 8's bars on the GPU: registered >= 90%, rotations <= 1 deg, centres <= 1% of the radius, mask IoU >= 0.9,
held-out PSNR >= 28 dB. Prints a table and a final JSON line, also written to OUT/bench_capture.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def mask_stats(masks: np.ndarray, true: np.ndarray) -> dict:
    """IoU mean / min of masks [N, H, W] against the true ones, and the extra / missing area (fractions of the true
    area, mean over views)."""
    from opformer_mf.image_metrics import mask_iou

    area = true.reshape(len(true), -1).sum(1).clip(min=1)
    iou = np.array([mask_iou(m, g) for m, g in zip(masks, true)])
    return {"iou_mean": round(float(iou.mean()), 4), "iou_min": round(float(iou.min()), 4),
            "extra": round(float(((masks & ~true).reshape(len(true), -1).sum(1) / area).mean()), 4),
            "missing": round(float(((~masks & true).reshape(len(true), -1).sum(1) / area).mean()), 4)}  # fmt: skip


def parse_spec(spec: str) -> dict:
    """'KEY=JSON;KEY=JSON' (a --*-variant) -> {KEY: value}."""
    return {k: json.loads(v) for k, _, v in (kv.partition("=") for kv in spec.split(";") if kv)}


def refine_variant(spec: str, images: np.ndarray, field: np.ndarray, K: np.ndarray, T: np.ndarray,
                   table_z: float) -> np.ndarray:  # fmt: skip
    """The mask field's masks refined on the plane and snapped, as add_masks does, with a --plane-variant's
    overrides: PlaneMaskConfig keys, 'snap=null' (no snap), 'snap_KEY=JSON' (EdgeSnapConfig.KEY)."""
    from opformer_mf.capture.edge_masks import EdgeSnapConfig, snap_masks_to_edges
    from opformer_mf.capture.plane_masks import PlaneMaskConfig, refine_masks_on_plane

    kw = parse_spec(spec)
    snap = kw.pop("snap", True) is not None
    snap_cfg = EdgeSnapConfig(**{k[5:]: kw.pop(k) for k in list(kw) if k.startswith("snap_")})
    refined = refine_masks_on_plane(images, field, K, T, table_z, PlaneMaskConfig(**kw))
    return snap_masks_to_edges(images, refined, snap_cfg) if snap else refined


def object_alignment(orbit, K_est: np.ndarray, T_est: np.ndarray, T_true: np.ndarray, true_masks: np.ndarray,
                     W: int, H: int) -> dict:
    """How well the SfM cameras (K_est, T_est: T_cam_from_obj of the true object, true world after the Sim(3)) see the
    object where it is: IoU of the true mask with the mesh rendered at the SfM camera and at the true camera (the
    latter only differs by the generator's supersampling), and the image offset (px) of the mesh's vertices."""
    from opformer_mf.image_metrics import mask_iou
    from opformer_mf.templates.renderer import Renderer

    def project(K, T, X):
        Xc = np.einsum("nij,pj->npi", T[:, :3, :3], X) + T[:, None, :3, 3]
        uv = Xc[..., :2] / Xc[..., 2:3]
        return uv * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])

    X = np.asarray(orbit.mesh.vertices, np.float64)
    off = np.linalg.norm(project(K_est, T_est, X) - project(orbit.K, T_true, X), axis=-1)  # [N, P]
    r = Renderer(W, H)
    try:
        m_est = np.concatenate([r.render(orbit.mesh, K_est, T_est[i : i + 8]).mask for i in range(0, len(T_est), 8)])
        m_true = np.concatenate([r.render(orbit.mesh, orbit.K, T_true[i : i + 8]).mask
                                 for i in range(0, len(T_true), 8)])  # fmt: skip
    finally:
        r.close()
    iou_est = np.array([mask_iou(a, b) for a, b in zip(m_est, true_masks)])
    iou_true = np.array([mask_iou(a, b) for a, b in zip(m_true, true_masks)])
    return {"object_offset_px_mean": float(off.mean()), "object_offset_px_max": float(off.max()),
            "object_offset_px_view_max": off.mean(1).round(3).tolist(),
            "iou_true_mask_vs_mesh_at_sfm_camera_mean": float(iou_est.mean()),
            "iou_true_mask_vs_mesh_at_sfm_camera_min": float(iou_est.min()),
            "iou_true_mask_vs_mesh_at_true_camera_mean": float(iou_true.mean()),
            "K_sfm": np.asarray(K_est).round(3).tolist(), "K_true": np.asarray(orbit.K).round(3).tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one, removed)")
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--loops", type=int, default=2)
    ap.add_argument("--radius", type=float, default=400.0, help="orbit radius, mm")
    ap.add_argument("--object", default="box", help="procedural object kind (box, cylinder, blob, torus, composite)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mask-preset", default="default", help="MaskFieldConfig preset (default: GPU, tiny: CPU)")
    ap.add_argument("--mask-steps", type=int, default=None)
    ap.add_argument("--mask-set", nargs="+", metavar="KEY=JSON", help="MaskFieldConfig overrides, e.g. "
                    "opacity_penalty=0.002 density_init=-6")
    ap.add_argument("--nerf-preset", default="fast", help="NerfConfig preset of the object NeRF")
    ap.add_argument("--sampler", default="auto", choices=["auto", "torch", "nerfacc"],
                    help="the object NeRF's ray sampler (auto: nerfacc on CUDA, whose first use JIT-builds ~1 min)")
    ap.add_argument("--nerf-steps", type=int, default=1500)
    ap.add_argument("--holdout", type=int, default=8, help="every k-th registered view is held out of the NeRF")
    ap.add_argument("--reference", action="store_true", help="also train the object NeRF on the true masks")
    ap.add_argument("--edge-band-px", type=float, nargs="+", default=None,
                    help="NerfConfig.edge_band_px of the derived-mask NeRF (default: the preset's); more values train "
                         "one more NeRF each (0 = trust the derived masks up to their edges)")
    ap.add_argument("--nerf-variant", action="append", default=[], metavar="KEY=JSON[;KEY=JSON...]",
                    help="one more derived-mask object NeRF with these NerfConfig overrides (repeatable), e.g. "
                         "'distortion_loss_weight=0' or 'cuda_graphs=false;steps=3000'")
    ap.add_argument("--plane-variant", action="append", default=[], metavar="KEY=JSON[;KEY=JSON...]",
                    help="also refine the mask field's masks with these PlaneMaskConfig overrides (repeatable) and "
                         "report their IoU, e.g. 'band_px=6' or 'threshold=0.06;rounds=5'; 'snap=null' skips the "
                         "edge snap after it, 'snap_KEY=JSON' sets its EdgeSnapConfig.KEY; the NeRFs use the default")
    ap.add_argument("--plane-nerf", action="store_true",
                    help="also train a derived-mask object NeRF on each --plane-variant's masks")
    ap.add_argument("--alpha-variant", action="append", default=[], metavar="none|KEY=JSON[;KEY=JSON...]",
                    help="one more derived-mask object NeRF with the backgrounds' alpha (the table no view sees, "
                         "capture/backgrounds.py) made again with these mark_unseen_table arguments, e.g. "
                         "'dilate_px=0', or 'none': no alpha (repeatable)")
    ap.add_argument("--true-poses", action="store_true",
                    help="also train the object NeRF on the generator's frames, K, cameras (in the capture's object "
                         "frame via the Sim(3) fit) and true masks: NeRF quality without any SfM or mask error")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--dump", type=Path, default=None,
                    help="also write DUMP/masks.npz (field, refined and true masks, K, poses, table z, the orbit) "
                         "and DUMP/renders_TAG.npz (held-out renders of the derived- and true-mask NeRFs), to study "
                         "the masks and the NeRF's errors offline (replay_capture_masks.py)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    from opformer_mf.capture.align import Sim3
    from opformer_mf.posed_views import PosedViews
    from opformer_mf.capture import CaptureConfig, SfmConfig, add_masks, align_cameras, camera_errors, reconstruct
    from opformer_mf.capture.pipeline import mask_box, write_capture
    from opformer_mf.capture.backgrounds import mark_unseen_table
    from opformer_mf.image_metrics import mask_iou, masked_psnr
    from opformer_mf.nerf import NerfConfig, train_nerf
    from opformer_mf.nerf.object_masks import MaskFieldConfig, capture_mask_trainer
    from opformer_mf.synthetic.orbit import make_phone_orbit

    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_capture-")
        args.out = Path(tmp.name)
    args.out.mkdir(parents=True, exist_ok=True)
    t: dict[str, float] = {}
    t0 = time.perf_counter()
    orbit = make_phone_orbit(args.out / "orbit", n_frames=args.frames, loops=args.loops, width=args.width,
                             height=args.height, seed=args.seed, radius_mm=args.radius, object_kind=args.object,
                             write_video=False, overwrite=True)  # fmt: skip
    t["orbit"] = time.perf_counter() - t0

    # Small frames find fewer features: COLMAP's peak threshold is for full-size photos (as in tests/capture).
    sfm_cfg = SfmConfig(max_num_features=1536, sift_peak_threshold=0.004) if args.width <= 400 else SfmConfig()
    cfg = CaptureConfig(sfm=sfm_cfg)
    t0 = time.perf_counter()
    res = reconstruct(orbit.out_dir / "images", object_size_mm=float(orbit.object_size.max()), config=cfg)
    t["sfm"] = time.perf_counter() - t0
    frames = res.frames.source_index[res.sfm.image_index[res.view_index]]
    _, T_est = align_cameras(res.sfm.T_cam_from_world[res.view_index], orbit.T_cam_from_world[frames])
    rot, centre = camera_errors(T_est, orbit.T_cam_from_world[frames])

    overrides = {} if args.mask_steps is None else {"steps": args.mask_steps}
    for kv in args.mask_set or ():
        k, _, v = kv.partition("=")
        overrides[k] = json.loads(v)
    mcfg = MaskFieldConfig.preset(args.mask_preset, device=args.device, **overrides)
    trainer = capture_mask_trainer(mcfg, progress=False)
    timing = {}

    def timed(views, box, table_z, out_dir):
        _sync()
        s = time.perf_counter()
        model = trainer(views, box, table_z, out_dir)
        _sync()
        timing["train"] = time.perf_counter() - s
        return model

    t0 = time.perf_counter()
    add_masks(res, train_nerf=timed, nerf_dir=args.out / "mask_field", config=cfg)
    _sync()
    t["mask_field_train"] = timing["train"]
    t["mask_render"] = time.perf_counter() - t0 - timing["train"]
    frames = res.frames.source_index[res.sfm.image_index[res.view_index]]  # views may have been dropped
    true = orbit.masks[frames]
    ious = np.array([mask_iou(m, g) for m, g in zip(res.masks, true)])
    field = res.field_masks if res.field_masks is not None else res.masks  # before plane refinement + snap
    ious_field = np.array([mask_iou(m, g) for m, g in zip(field, true)])

    plane_variants = {"field masks": mask_stats(field, true), "refined (default)": mask_stats(res.masks, true)}
    variant_masks: dict[str, np.ndarray] = {}
    # the table plane's height that add_masks refined on (object frame, res.units)
    _, table_z = mask_box(res.box_size, cfg.nerf_box_pad, cfg.table_cut,
                          res.roi.plane_rms * res.roi.camera_distance * res.scale)  # fmt: skip
    if args.plane_variant and res.field_masks is not None:
        for spec in args.plane_variant:
            s_ = time.perf_counter()
            variant_masks[spec] = refine_variant(spec, res.images, res.field_masks, res.K, res.T_cam_from_obj, table_z)
            plane_variants[spec] = {**mask_stats(variant_masks[spec], true), "s": round(time.perf_counter() - s_, 2)}
    if args.dump is not None:
        args.dump.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            args.dump / "masks.npz", field=np.packbits(field, axis=-1), refined=np.packbits(res.masks, axis=-1),
            true=np.packbits(true, axis=-1), K=res.K, T_cam_from_obj=res.T_cam_from_obj, frames=frames,
            table_z=table_z, box_size=res.box_size,
            width=args.width, orbit=json.dumps({"n_frames": args.frames, "loops": args.loops, "width": args.width,
                                                "height": args.height, "seed": args.seed, "radius_mm": args.radius,
                                                "object_kind": args.object}))  # fmt: skip
    t0 = time.perf_counter()
    write_capture(res, args.out / "capture", overwrite=True)
    t["write"] = time.perf_counter() - t0

    views = res.posed_views()
    n = len(views)
    # Do the SfM cameras put the object where the truth does? Render the true mesh at the SfM camera (K and pose in the
    # true world after the Sim(3) fit) and compare with the generator's mask of that frame; and the pixel offset of
    # the object's surface points between the SfM camera and the true one.
    sim_all, T_est_all = align_cameras(res.sfm.T_cam_from_world[res.view_index], orbit.T_cam_from_world[frames])
    T_est_obj = T_est_all @ orbit.T_world_from_obj[None]
    T_true_obj = orbit.T_cam_from_world[frames] @ orbit.T_world_from_obj[None]
    geo = object_alignment(orbit, res.K[0], T_est_obj, T_true_obj, true, args.width, args.height)
    held = np.arange(0, n, args.holdout)
    train_idx = np.setdiff1d(np.arange(n), held)
    ncfg = NerfConfig.preset(args.nerf_preset, steps=args.nerf_steps, device=args.device, sampler=args.sampler)

    def object_nerf(masks: np.ndarray, tag: str, vs=None, cfg=None, derived=False) -> tuple[float, float, float]:
        vs = views if vs is None else vs
        v = vs.subset(train_idx)
        if masks is not vs.masks:  # other masks: the mask field's backgrounds apply only to other derived ones
            v.masks = masks[train_idx]
            v.backgrounds = v.backgrounds if derived else None
        _sync()
        s = time.perf_counter()
        model = train_nerf(v, cfg or ncfg, out_dir=args.out / f"nerf_{tag}", resume=False, progress=False)
        _sync()
        s1 = time.perf_counter()
        psnr, iou, extra, missing = [], [], [], []
        H, W = vs.images.shape[1:3]
        dump = {"rgb": [], "opacity": []}
        for j in held:
            r = model.render(vs.K[j], vs.T_cam_from_obj[j], W, H)
            dump["rgb"].append(r["rgb"])
            dump["opacity"].append(r["opacity"].astype(np.float16))
            psnr.append(masked_psnr(r["rgb"], vs.images[j], r["mask"], true[j]))
            iou.append(mask_iou(r["mask"], true[j]))
            extra.append((r["mask"] & ~true[j]).sum() / max(1, true[j].sum()))  # silhouette beyond the object
            missing.append((~r["mask"] & true[j]).sum() / max(1, true[j].sum()))  # object not covered
        _sync()
        dumped = ("derived", "true", "alpha_none", *(f"variant_{v}" for v in args.nerf_variant[:1]))
        if args.dump is not None and tag in dumped:
            np.savez_compressed(args.dump / f"renders_{tag.split('=')[0]}.npz", held=held,
                                **{k: np.stack(v) for k, v in dump.items()})  # fmt: skip
        psnrs[tag] = [round(float(x), 3) for x in psnr]
        nerf_mask_iou[tag] = round(float(np.mean(iou)), 4)  # the object NeRF's own silhouette on the held-out views
        nerf_mask_iou[tag + "_extra"] = round(float(np.mean(extra)), 4)  # fractions of the true mask's area
        nerf_mask_iou[tag + "_missing"] = round(float(np.mean(missing)), 4)
        return float(np.mean(psnr)), s1 - s, time.perf_counter() - s1

    psnrs: dict[str, list[float]] = {}
    nerf_mask_iou: dict[str, float] = {}
    edges = args.edge_band_px or [ncfg.edge_band_px]
    ncfg = dataclasses.replace(ncfg, edge_band_px=edges[0])
    psnr, t["nerf_train"], t["nerf_eval"] = object_nerf(views.masks, "derived")
    extra_edges = {}
    for e in edges[1:]:
        extra_edges[e], t[f"nerf_train_edge_{e:g}"], _ = object_nerf(
            views.masks, f"derived_edge_{e:g}", cfg=dataclasses.replace(ncfg, edge_band_px=e))
    variants = {}
    for spec in args.nerf_variant:
        vcfg = dataclasses.replace(ncfg, **parse_spec(spec))
        variants[spec], t[f"nerf_train_{spec}"], _ = object_nerf(views.masks, f"variant_{spec}", cfg=vcfg)
    for spec in args.alpha_variant if views.backgrounds is not None else ():
        rgb = views.backgrounds[..., :3]
        if spec == "none":
            bgs = rgb
        else:
            bgs = mark_unseen_table(rgb, views.masks, views.K, views.T_cam_from_obj, table_z, res.nerf_box[:, :2],
                                    **parse_spec(spec))  # fmt: skip
        av = dataclasses.replace(views, backgrounds=bgs)
        variants[f"alpha_{spec}"], t[f"nerf_train_alpha_{spec}"], _ = object_nerf(av.masks, f"alpha_{spec}", vs=av)
    by_plane = {}
    if args.plane_nerf:
        for spec, m in variant_masks.items():
            by_plane[spec], t[f"nerf_train_plane_{spec}"], _ = object_nerf(m, f"plane_{spec}", derived=True)
    out = {
        "device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
        "frames": args.frames, "size": [args.width, args.height], "radius_mm": args.radius, "object": args.object,
        "registered": int(res.sfm.n_registered), "input": int(res.sfm.n_input), "views": n,
        "reprojection_error_px": float(res.sfm.mean_reprojection_error),
        "rotation_error_max_deg": float(rot.max()),
        "centre_error_max_pct_radius": float(100 * centre.max() / orbit.radius_mm),
        "mask_iou_mean": float(ious.mean()), "mask_iou_median": float(np.median(ious)),
        "mask_iou_min": float(ious.min()),
        "plane_mask_variants": plane_variants,
        "mask_iou_mean_before_plane_refinement": float(ious_field.mean()),
        "mask_iou_min_before_plane_refinement": float(ious_field.min()),
        "heldout_views": len(held), "heldout_psnr_db": psnr,
        "mask_preset": mcfg.preset_name, "mask_steps": mcfg.steps, "nerf_preset": args.nerf_preset,
        "nerf_steps": args.nerf_steps, "seconds": {k: round(v, 2) for k, v in t.items()},
        "edge_band_px": edges[0], "backgrounds": views.backgrounds is not None,
        "heldout_psnr_db_by_edge_band_px": {f"{e:g}": v for e, v in ((edges[0], psnr), *extra_edges.items())},
        "heldout_psnr_db_by_variant": variants, "heldout_psnr_db_by_plane_variant": by_plane,
    }  # fmt: skip
    if args.reference:
        out["heldout_psnr_db_true_masks"], t["nerf_train_true_masks"], _ = object_nerf(true, "true")
    if args.true_poses:
        # The true cameras in the capture's object frame: the Sim(3) (SfM world -> true world) inverted, then the
        # capture's object pose and metric scale, as reconstruct() builds T_cam_from_obj from the SfM cameras.
        inv = Sim3(s=1.0 / sim_all.s, R=sim_all.R.T, t=-sim_all.R.T @ sim_all.t / sim_all.s)
        T_tp = inv.apply_to_cam_from_world(orbit.T_cam_from_world[frames]) @ res.roi.T_world_from_obj[None]
        T_tp[:, :3, 3] *= res.scale
        tv = PosedViews(images=orbit.images[frames], masks=true, K=np.repeat(orbit.K[None], n, 0),
                        T_cam_from_obj=T_tp, names=list(views.names), obj_id=1, source="orbit truth")  # fmt: skip
        out["heldout_psnr_db_true_poses"], t["nerf_train_true_poses"], _ = object_nerf(true, "true_poses", tv)
    out.update(geo)
    out["heldout_psnr_db_per_view"] = psnrs
    out["heldout_nerf_mask_iou"] = {**nerf_mask_iou, "derived_masks": round(float(ious[held].mean()), 4)}
    out["seconds"] = {k: round(v, 2) for k, v in t.items()}
    out["seconds"]["total"] = round(sum(t.values()), 2)
    print(f"{'registered':<28}{res.sfm.n_registered}/{res.sfm.n_input} ({res.sfm.mean_reprojection_error:.2f} px)")
    print(f"{'camera errors (max)':<28}{rot.max():.2f} deg, {100 * centre.max() / orbit.radius_mm:.2f} % radius")
    print(f"{'mask IoU mean/median/min':<28}{ious.mean():.3f} / {np.median(ious):.3f} / {ious.min():.3f}"
          f" (before the plane refinement: {ious_field.mean():.3f} / {np.median(ious_field):.3f} / "
          f"{ious_field.min():.3f})")
    for k, v in plane_variants.items():
        print(f"  masks, {k:<24}" + ", ".join(f"{a} {b}" for a, b in v.items()))
    print(f"{'held-out PSNR by edge band':<28}" + ", ".join(f"{k} px: {v:.2f} dB"
                                                         for k, v in out["heldout_psnr_db_by_edge_band_px"].items()))
    for spec, v in variants.items():
        print(f"  variant {spec}: {v:.2f} dB ({t[f'nerf_train_{spec}']:.1f} s)")
    for spec, v in by_plane.items():
        print(f"  masks {spec}: {v:.2f} dB")
    print(f"{'held-out PSNR':<28}{psnr:.2f} dB over {len(held)} views"
          + (f" (true masks: {out['heldout_psnr_db_true_masks']:.2f} dB)" if args.reference else "")
          + (f" (true poses+masks+frames: {out['heldout_psnr_db_true_poses']:.2f} dB)" if args.true_poses else ""))
    print(f"{'NeRF mask IoU (held-out)':<28}" + ", ".join(f"{k}: {v:.3f}" for k, v in nerf_mask_iou.items())
          + f" (the derived masks there: {ious[held].mean():.3f})")
    print(f"{'object offset SfM vs true':<28}{geo['object_offset_px_mean']:.2f} px mean, "
          f"{geo['object_offset_px_max']:.2f} px max; true mask IoU vs mesh at SfM / true camera "
          f"{geo['iou_true_mask_vs_mesh_at_sfm_camera_mean']:.3f} / "
          f"{geo['iou_true_mask_vs_mesh_at_true_camera_mean']:.3f}")
    for k, v in out["seconds"].items():
        print(f"{'  ' + k + ' s':<28}{v:.1f}")
    (args.out / "bench_capture.json").write_text(json.dumps({**out, "mask_iou": ious.round(4).tolist()}, indent=2))
    print(json.dumps(out))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
