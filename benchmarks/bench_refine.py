"""Pose refinement: time per instance per iteration (rgb, depth) and BOP19 AR coarse vs refined on a synthetic set.

    # CPU, small: 6 instances for the timing; 3 unseen procedural objects, 1 scene x 3 images at 320x240 for AR
    python benchmarks/bench_refine.py --out /tmp/bench_refine --device cpu --instances 6 \\
        --bop-dataset /tmp/bench_refine/synth --make-synth 3 --synth-images 3 --synth-size 320x240

    # one GPU: 10 instances at 640x480, the model card's 10 unseen objects (5 scenes x 10 images)
    python benchmarks/bench_refine.py --out /tmp/bench_refine --device cuda --instances 10 \\
        --bop-dataset /tmp/ev10 --make-synth 10 --synth-scenes 5 --synth-images 10

Timing (``--instances N``): one image with N instances of a 100 mm procedural object laid out on a grid at 550-750 mm,
coarse poses 5 deg / 10 mm off the truth; ``refine`` in rgb mode (``--provider``: oracle descriptors, or the shipped
model) and depth mode; seconds per instance per refinement step (a step = one render + compare at the current pose;
``iterations`` updates take ``iterations + 1`` steps), after one warm-up call (GL context, CUDA init). The pose errors
before and after (rotation, translation, translation along the viewing ray) come with it.

AR (``--bop-dataset``): a bop_synth set (``--make-synth N`` objects, seeds of eval_bop.py's unseen objects), CAD
templates at level 1, GT detections (visible masks, boxes), the estimator with the shipped model (``--provider
model``) or oracle descriptors from GT NOCS (``oracle``); the coarse poses, then refined in rgb mode and in depth mode
(the dataset's depth images), each written as a BOP CSV and scored (BOP19: VSD, MSSD, MSPD; ``--no-vsd`` skips VSD).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from opformer_mf.bop.results import Detection
from opformer_mf.estimator.oracle import OracleProvider
from opformer_mf.estimator.refine import RefineConfig, refine
from opformer_mf.geometry import rotation_angle_deg

SYNTH_SEED = 3000  # eval_bop.py's unseen procedural objects


def _size(s: str) -> tuple[int, int]:
    w, h = (int(v) for v in s.lower().split("x"))
    return w, h


def _errors(T: np.ndarray, gt: np.ndarray) -> tuple[float, float, float]:
    d = T[:3, 3] - gt[:3, 3]
    return rotation_angle_deg(T[:3, :3], gt[:3, :3]), float(np.linalg.norm(d)), float(abs(d @ gt[:3, 3]) / np.linalg.norm(gt[:3, 3]))


def _perturb(T: np.ndarray, deg: float, mm: float, rng: np.random.Generator) -> np.ndarray:
    a, d = rng.normal(size=3), rng.normal(size=3)
    P = T.copy()
    P[:3, :3] = Rotation.from_rotvec(np.radians(deg) * a / np.linalg.norm(a)).as_matrix() @ T[:3, :3]
    P[:3, 3] += mm * d / np.linalg.norm(d)
    return P


def _provider(kind: str, device: str, weights: Path | None):
    """(DescriptorProvider, estimator or None, crop size)."""
    if kind == "oracle":
        return OracleProvider(device=device), None, 224
    from opformer_mf.estimator.build import build_estimator

    est, _ = build_estimator(weights, device=device)
    return est.provider, est, est.config.crop_size


def _stats(errs: list[tuple[float, float, float]]) -> dict:
    e = np.asarray(errs)
    return {"rot_deg_median": float(np.median(e[:, 0])), "trans_mm_median": float(np.median(e[:, 1])),
            "ray_mm_median": float(np.median(e[:, 2])), "rot_deg_max": float(e[:, 0].max()),
            "trans_mm_max": float(e[:, 1].max())}  # fmt: skip


def bench_timing(args, provider, crop: int) -> dict:
    """Refinement time per instance per step and the pose errors on one image of ``args.instances`` instances."""
    from opformer_mf.synthetic.bop_synth import synth_camera
    from opformer_mf.synthetic.procedural import make_textured_object
    from opformer_mf.templates.renderable import MeshRenderable
    from opformer_mf.templates.renderer import Renderer

    W, H = args.size
    K = synth_camera(W, H)
    obj = MeshRenderable(make_textured_object(1))
    n = args.instances
    cols = int(np.ceil(np.sqrt(n * W / H)))
    rows = int(np.ceil(n / cols))
    rng = np.random.default_rng(0)
    gts = []
    for i in range(n):  # a grid of instances at 550-750 mm, each in its own cell
        z = rng.uniform(550, 750)
        u, v = (i % cols + 0.5) * W / cols, (i // cols + 0.5) * H / rows
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=i).as_matrix()
        T[:3, 3] = [(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]
        gts.append(T)
    with Renderer(W, H) as r:
        sc = r.render_scene([obj.mesh] * n, gts, K)
    nocs = sc.nocs([obj.frame.center] * n, [obj.frame.radius] * n)
    dets = []
    for i in range(n):
        vis = sc.instance == i
        v, u = np.nonzero(vis)
        box = [u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1]
        dets.append(Detection(1, np.asarray(box, float), 1.0, vis,
                              np.where(vis[..., None], nocs, np.nan).astype(np.float32) if args.provider == "oracle"
                              else None))  # fmt: skip
    coarse = [_perturb(T, 5.0, 10.0, rng) for T in gts]
    out = {"instances": n, "image": [W, H], "provider": args.provider, "crop_size": crop,
           "coarse": _stats([_errors(c, g) for c, g in zip(coarse, gts)])}  # fmt: skip
    for mode in ("rgb", "depth"):
        cfg = RefineConfig(mode=mode, iterations=args.iterations, crop_size=crop, device=args.device)
        kw = {"depth": sc.depth, "provider": provider} if mode == "depth" else {"provider": provider}
        refine(sc.rgb, K, dets[:1], coarse[:1], obj, config=cfg, **kw)  # warm-up
        res = refine(sc.rgb, K, dets, coarse, obj, config=cfg, **kw)
        steps = sum(x.steps for x in res.instances)
        out[mode] = {"seconds": res.seconds, "steps": steps, "ms_per_instance_step": 1e3 * res.seconds / steps,
                     "timings_s": res.timings, "changed": sum(x.changed for x in res.instances),
                     **_stats([_errors(x.T, g) for x, g in zip(res.instances, gts)])}  # fmt: skip
        print(f"{mode:>5}: {out[mode]['ms_per_instance_step']:.1f} ms per instance per step ({n} instances, {steps} "
              f"steps, {res.seconds:.2f} s); median error {out[mode]['rot_deg_median']:.2f} deg, "
              f"{out[mode]['trans_mm_median']:.2f} mm ({out[mode]['ray_mm_median']:.2f} along the ray); coarse "
              f"{out['coarse']['rot_deg_median']:.2f} deg, {out['coarse']['trans_mm_median']:.2f} mm", flush=True)
    obj.close()
    return out


def _oracle_nocs(rec, meshes: dict, frames: dict, dets: list[dict]) -> None:
    """GT NOCS of each GT detection (the oracle provider's input), from the GT poses, in place."""
    from opformer_mf.templates.renderer import Renderer

    W, H = rec.size()
    with Renderer(W, H) as r:
        sc = r.render_scene([meshes[g.obj_id] for g in rec.gts], [g.T_cam_from_obj for g in rec.gts], rec.camera.K)
    nocs = sc.nocs([frames[g.obj_id].center for g in rec.gts], [frames[g.obj_id].radius for g in rec.gts])
    for d in dets:
        vis = sc.instance == d["gt_index"]
        d["nocs"] = np.where(vis[..., None], nocs, np.nan).astype(np.float32)


def bench_bop(args, provider, est, crop: int) -> dict:
    """BOP19 AR of the coarse poses and of their rgb / depth refinements on a bop_synth set."""
    from opformer_mf.bop.dataset import BopDataset
    from opformer_mf.bop.evaluate import evaluate
    from opformer_mf.bop.results import result_filename, write_pose_csv
    from opformer_mf.workflows.evaluation import cad_templates_for_dataset, dataset_name, summary_row
    from opformer_mf.templates.renderable import renderable_for_templates
    from opformer_mf.templates.template_set import TemplateSet

    root = args.bop_dataset
    if args.make_synth and not root.exists():
        from opformer_mf.synthetic.bop_synth import make_bop_synth, procedural_meshes

        w, h = args.synth_size
        make_bop_synth(procedural_meshes(args.make_synth, seed=SYNTH_SEED), root, n_scenes=args.synth_scenes,
                       images_per_scene=args.synth_images, width=w, height=h, seed=SYNTH_SEED, progress=False)
    ds = BopDataset(root)
    tdirs = cad_templates_for_dataset(root, args.out / "templates", level=1, size=crop)
    sets = {o: TemplateSet.load(d) for o, d in tdirs.items()}
    objs = {o: renderable_for_templates(ts, device=args.device) for o, ts in sets.items()}  # the models they came from
    if est is None:  # oracle descriptors: a pipeline around them
        from opformer_mf.estimator.pipeline import PoseEstimator

        est = PoseEstimator(provider=provider, crop_size=crop)
    for o, ts in sets.items():
        est.add_templates(ts)
    name = dataset_name(ds)
    rows = {m: [] for m in ("coarse", "rgb", "depth")}
    errs = {m: [] for m in rows}
    secs = {m: 0.0 for m in rows}
    n_inst = 0
    images = sorted({(t.scene_id, t.im_id) for t in ds.targets_bop19()})[: args.max_images]
    for scene_id, im_id in images:
        rec = ds.scene("test", scene_id).image(im_id)
        image, K, depth = rec.load_rgb(), rec.camera.K, rec.load_depth()
        dets = [{"obj_id": g.obj_id, "bbox": [float(v) for v in info.bbox_visib], "score": 1.0,
                 "mask": rec.load_mask(k), "gt_index": k}
                for k, (g, info) in enumerate(zip(rec.gts, rec.gt_infos)) if info.px_count_visib > 0]  # fmt: skip
        if args.provider == "oracle":
            _oracle_nocs(rec, {o: x.mesh for o, x in objs.items()}, {o: x.frame for o, x in objs.items()}, dets)
        t0 = time.perf_counter()
        coarse = est.estimate(image, K, dets)
        t_est = time.perf_counter() - t0
        ok = [p for p in coarse if p.success]
        n_inst += len(ok)
        results = {"coarse": ok}
        for mode in ("rgb", "depth"):
            cfg = RefineConfig(mode=mode, iterations=args.iterations, crop_size=crop, device=args.device)
            res = refine(image, K, dets, coarse, objs, depth=depth if mode == "depth" else None, config=cfg,
                         provider=est.provider)  # fmt: skip
            secs[mode] += res.seconds
            results[mode] = [p for p in res.apply(coarse) if p.success]
        for m, ps in results.items():
            for p in ps:
                gt = rec.gts[dets[p.det_index]["gt_index"]].T_cam_from_obj
                errs[m].append(_errors(p.T, gt))
                rows[m].append({"scene_id": scene_id, "im_id": im_id, "obj_id": p.obj_id, "score": p.score,
                                "R": p.R.reshape(-1).tolist(), "t": p.t.tolist(),
                                "time": t_est + (secs[m] if m != "coarse" else 0.0)})  # fmt: skip
    out = {"dataset": str(root), "images": len(images), "instances_with_a_coarse_pose": n_inst,
           "provider": args.provider}  # fmt: skip
    depth_renderer = None
    if not args.no_vsd:
        from opformer_mf.templates.bop_depth import DatasetDepthRenderer

        depth_renderer = DatasetDepthRenderer(root)
    for m, r in rows.items():
        method = {"coarse": "coarse", "rgb": "refinergb", "depth": "refinedepth"}[m]
        path = args.out / "bop" / result_filename(method, name, "test")
        path.parent.mkdir(parents=True, exist_ok=True)
        write_pose_csv(path, r)
        sc = evaluate(root, "test", path, task="bop19", use_vsd=not args.no_vsd, depth_renderer=depth_renderer)
        out[m] = {**summary_row(sc), "refine_seconds": secs[m], **(_stats(errs[m]) if errs[m] else {})}
    f = lambda v: "   -" if v is None else f"{100 * v:5.1f}"  # noqa: E731
    print(f"BOP19 on {root} ({len(images)} images, {n_inst} instances with a coarse pose, {args.provider} descriptors)")
    print("| poses | AR | VSD | MSSD | MSPD | median rot (deg) | median t (mm) | along the ray (mm) |")
    for m in rows:
        o = out[m]
        print(f"| {m} | {f(o['AR'])} | {f(o['AR_VSD'])} | {f(o['AR_MSSD'])} | {f(o['AR_MSPD'])} | "
              f"{o.get('rot_deg_median', float('nan')):.2f} | {o.get('trans_mm_median', float('nan')):.2f} | "
              f"{o.get('ray_mm_median', float('nan')):.2f} |")  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--device", default="cpu", help="cpu or cuda (descriptors, PnP, ICP)")
    ap.add_argument("--provider", choices=("oracle", "model"), default="oracle")
    ap.add_argument("--weights", type=Path, default=None, help="model file (default: the shipped one)")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--instances", type=int, default=10, help="timing: instances in the image (0: skip)")
    ap.add_argument("--size", type=_size, default=(640, 480), metavar="WxH", help="timing image size")
    ap.add_argument("--bop-dataset", type=Path, default=None, help="AR part: a bop_synth set (made if missing)")
    ap.add_argument("--make-synth", type=int, default=0, metavar="N_OBJECTS")
    ap.add_argument("--synth-scenes", type=int, default=1)
    ap.add_argument("--synth-images", type=int, default=3)
    ap.add_argument("--synth-size", type=_size, default=(320, 240), metavar="WxH")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--no-vsd", action="store_true")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    provider, est, crop = _provider(args.provider, args.device, args.weights)
    report = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}}
    if args.instances > 0:
        report["timing"] = bench_timing(args, provider, crop)
    if args.bop_dataset is not None:
        report["bop"] = bench_bop(args, provider, est, crop)
    from opformer_mf.files import atomic_write_json

    atomic_write_json(args.out / "bench_refine.json", report)
    print(f"wrote {args.out / 'bench_refine.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
