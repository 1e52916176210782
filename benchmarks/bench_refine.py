"""Pose refinement: time per instance per step (rgb, depth) and BOP19 AR coarse vs rgb- vs depth-refined.

    # The issue's benchmark on one GPU: 10 instances for the timing; the model card's 10 unseen procedural objects
    # (eval_bop.py's set: 5 scenes x 10 images at 640x480), GT boxes and default detections, CAD and NeRF objects
    python benchmarks/bench_refine.py --out OUT --device cuda --provider model --instances 10 \\
        --bop-dataset /tmp/ev10 --make-synth 10 --synth-scenes 5 --synth-images 10 --detections both --objects both

    # CPU, smaller: the same set, 6 target images, objects 1-3 only (NeRF onboarding on the CPU takes minutes each)
    python benchmarks/bench_refine.py --out OUT --device cpu --provider oracle --instances 6 \\
        --bop-dataset /tmp/ev10 --make-synth 10 --synth-scenes 5 --synth-images 10 --max-images 6 --obj-ids 1,2,3 \\
        --detections both --objects both

Timing (``--instances N``, 0 skips it): one image (``--size``) with N instances of a 100 mm procedural object on a
grid at 550-750 mm, coarse poses 5 deg / 10 mm off the truth, GT visible masks; ``refine`` in rgb mode (``--provider``:
oracle descriptors from GT NOCS, or the shipped model) and in depth mode; milliseconds per instance per refinement
step (a step = one render + compare at the current pose of every instance still refining; ``iterations`` updates take
up to ``iterations + 1`` steps), the median of ``--repeats`` calls after one warm-up call (GL context, CUDA init and
kernels), the device synchronised around every call.

AR (``--bop-dataset``; made with ``--make-synth N`` objects from eval_bop.py's seeds when missing): for each object
kind (``--objects``: ``cad``, the dataset's meshes; ``nerf``, a NeRF onboarded from a synthetic capture of each
object, ``--nerf-preset``) and each detection source (``--detections``: ``gt``, the visible GT masks and boxes;
``default``, the set's default detections file, as ``bop run`` reads it: jittered masks and false positives), the
estimator's coarse poses from that kind's templates (level ``--level``), then refined against that kind's object in
rgb mode and in depth mode (the test image's depth), each written as a BOP CSV and scored (BOP19: VSD, MSSD, MSPD;
``--no-vsd`` skips VSD). ``--max-images`` / ``--obj-ids`` restrict the images and the objects (the BOP19 targets are
restricted to match, in a targets file written next to the dataset's). Pose errors (rotation, translation, translation
along the viewing ray) are taken against the GT instance a detection's mask overlaps most (IoU >= 0.5).

Writes ``OUT/bench_refine.json`` and ``OUT/bench_refine.md`` (the tables) after every part, so a run cut short keeps
what it measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from opformer_mf.bop.results import Detection, mask_bbox
from opformer_mf.estimator.icp import ICPConfig
from opformer_mf.estimator.oracle import OracleProvider
from opformer_mf.estimator.refine import RefineConfig, refine
from opformer_mf.geometry import rotation_angle_deg

SYNTH_SEED = 3000  # eval_bop.py's unseen procedural objects (seeds 3,000,000 + i)
MODES = ("coarse", "rgb", "depth")
METHOD = {"coarse": "coarse", "rgb": "refinergb", "depth": "refinedepth"}  # BOP method names (no '_' or '-')


def _size(s: str) -> tuple[int, int]:
    w, h = (int(v) for v in s.lower().split("x"))
    return w, h


def _both(v: str, choices: tuple[str, ...]) -> list[str]:
    return list(choices) if v == "both" else [v]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _errors(T: np.ndarray, gt: np.ndarray) -> tuple[float, float, float]:
    """(rotation deg, translation mm, translation along the viewing ray through the GT centre mm)."""
    d = T[:3, 3] - gt[:3, 3]
    ray = gt[:3, 3] / np.linalg.norm(gt[:3, 3])
    return rotation_angle_deg(T[:3, :3], gt[:3, :3]), float(np.linalg.norm(d)), float(abs(d @ ray))


def _stats(errs: list[tuple[float, float, float]]) -> dict:
    if not errs:
        return {"n_errors": 0}
    e = np.asarray(errs)
    med = np.median(e, axis=0)
    return {"n_errors": len(e), "rot_deg_median": float(med[0]), "trans_mm_median": float(med[1]),
            "ray_mm_median": float(med[2]), "rot_deg_max": float(e[:, 0].max()), "trans_mm_max": float(e[:, 1].max())}


def _perturb(T: np.ndarray, deg: float, mm: float, rng: np.random.Generator) -> np.ndarray:
    a, d = rng.normal(size=3), rng.normal(size=3)
    P = T.copy()
    P[:3, :3] = Rotation.from_rotvec(np.radians(deg) * a / np.linalg.norm(a)).as_matrix() @ T[:3, :3]
    P[:3, 3] += mm * d / np.linalg.norm(d)
    return P


def _estimator(kind: str, device: str, weights: Path | None):
    """The PoseEstimator whose provider refinement uses: the shipped (or given) model, or oracle descriptors."""
    if kind == "oracle":
        from opformer_mf.estimator.pipeline import PoseEstimator

        return PoseEstimator(provider=OracleProvider(device=device), crop_size=224)
    from opformer_mf.estimator.build import build_estimator

    return build_estimator(weights, device=device)[0]


# --------------------------------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------------------------------
def _timing_scene(args):
    """(image, depth, K, detections, GT poses, the object as a MeshRenderable) of the timing image."""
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
        box = list(mask_bbox(vis))
        gt_nocs = np.where(vis[..., None], nocs, np.nan).astype(np.float32) if args.provider == "oracle" else None
        dets.append(Detection(1, np.asarray(box, float), 1.0, vis, gt_nocs))
    return sc.rgb, sc.depth, K, dets, gts, obj


def bench_timing(args, est) -> dict:
    """Refinement time per instance per step and the pose errors on one image of ``args.instances`` instances."""
    image, depth, K, dets, gts, obj = _timing_scene(args)
    dev, crop = est.device, est.config.crop_size
    coarse = [_perturb(T, 5.0, 10.0, np.random.default_rng(100 + i)) for i, T in enumerate(gts)]
    n = len(gts)
    out = {"instances": n, "image": list(args.size), "provider": args.provider, "crop_size": crop,
           "device": str(dev), "icp_device": args.icp_device or args.device, "repeats": args.repeats,
           "coarse": _stats([_errors(c, g) for c, g in zip(coarse, gts)])}  # fmt: skip
    icp_dev = args.icp_device or args.device
    # on CUDA also the eager ICP loop (ICPConfig.cuda_graph=False): what the captured graph saves
    for mode in ("rgb", "depth") + (("depth_eager",) if torch.device(icp_dev).type == "cuda" else ()):
        cfg = RefineConfig(mode=mode.split("_")[0], iterations=args.iterations, crop_size=crop, device=icp_dev,
                           icp=ICPConfig(cuda_graph=mode != "depth_eager"))  # fmt: skip
        kw = {"depth": depth if mode != "rgb" else None, "provider": est.provider, "config": cfg}
        warm = (dets, coarse) if dev.type == "cuda" else (dets[:1], coarse[:1])  # CPU: the full call is the cost
        _sync(dev)
        t0 = time.perf_counter()
        refine(image, K, *warm, obj, **kw)
        _sync(dev)
        first = time.perf_counter() - t0  # GL context, CUDA init and kernels, ICP graph capture
        runs = []
        for _ in range(max(1, args.repeats)):
            _sync(dev)
            t0 = time.perf_counter()
            res = refine(image, K, dets, coarse, obj, **kw)
            _sync(dev)
            runs.append((time.perf_counter() - t0, res))
        wall, res = sorted(runs, key=lambda r: r[0])[len(runs) // 2]
        steps = sum(x.steps for x in res.instances)
        out[mode] = {"seconds": wall, "first_call_s": first, "steps": steps, "ms_per_instance_step": 1e3 * wall / steps,
                     "ms_per_instance_step_all": [1e3 * w / steps for w, _ in runs],
                     "timings_s": res.timings, "changed": sum(x.changed for x in res.instances),
                     **_stats([_errors(x.T, g) for x, g in zip(res.instances, gts)])}  # fmt: skip
        if args.profile:  # one more call under torch.profiler: where the time of a step goes (operators, host)
            from torch.profiler import ProfilerActivity, profile

            acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
            with profile(activities=acts) as prof:
                refine(image, K, dets, coarse, obj, **kw)
                _sync(dev)
            key = "cuda_time_total" if dev.type == "cuda" else "cpu_time_total"
            tables = [prof.key_averages().table(sort_by=k, row_limit=40) for k in (key, "self_cpu_time_total")]
            (args.out / f"profile_{mode}.txt").write_text("\n\n".join(tables))
        o = out[mode]
        print(f"{mode:>11}: {o['ms_per_instance_step']:.1f} ms per instance per step ({n} instances, {steps} steps, "
              f"{wall:.3f} s); median error {o['rot_deg_median']:.2f} deg, {o['trans_mm_median']:.2f} mm "
              f"({o['ray_mm_median']:.2f} along the ray); coarse {out['coarse']['rot_deg_median']:.2f} deg, "
              f"{out['coarse']['trans_mm_median']:.2f} mm", flush=True)  # fmt: skip
    obj.close()
    return out


# --------------------------------------------------------------------------------------------------------------------
# AR
# --------------------------------------------------------------------------------------------------------------------
def _dataset(args):
    from opformer_mf.bop.dataset import BopDataset

    root = args.bop_dataset
    if args.make_synth and not root.exists():
        from opformer_mf.synthetic.bop_synth import make_bop_synth, procedural_meshes

        w, h = args.synth_size
        print(make_bop_synth(procedural_meshes(args.make_synth, seed=SYNTH_SEED), root, n_scenes=args.synth_scenes,
                             images_per_scene=args.synth_images, width=w, height=h, seed=SYNTH_SEED,
                             progress=False), flush=True)  # fmt: skip
    return BopDataset(root)


def _selection(ds, args) -> tuple[list[tuple[int, int]], list[int], str | None]:
    """(target images, object ids, targets file name or None for the dataset's): ``--obj-ids`` / ``--max-images``
    restrict both, and the BOP19 targets with them (a file next to the dataset's, named by its content)."""
    from opformer_mf.bop.dataset import TARGETS_BOP19
    from opformer_mf.files import atomic_write_text

    all_ids = sorted(ds.models_info(eval=False))
    ids = all_ids if args.obj_ids is None else [o for o in all_ids if o in args.obj_ids]
    targets = [t for t in ds.targets_bop19() if t.obj_id in ids]
    images = sorted({(t.scene_id, t.im_id) for t in targets})[: args.max_images]
    if ids == all_ids and args.max_images is None:
        return images, ids, None
    keep = set(images)
    rows = [{"scene_id": t.scene_id, "im_id": t.im_id, "obj_id": t.obj_id, "inst_count": t.inst_count}
            for t in targets if (t.scene_id, t.im_id) in keep]  # fmt: skip
    text = json.dumps(rows)
    name = f"{Path(TARGETS_BOP19).stem}_sub{hashlib.sha256(text.encode()).hexdigest()[:8]}.json"
    atomic_write_text(ds.root / name, text)
    return images, ids, name


def _objects(kind: str, ds, ids: list[int], args, size: int) -> dict:
    """{obj_id: (TemplateSet, Renderable)} of one object kind (templates cached under ``--template-cache``)."""
    from opformer_mf.templates.renderable import renderable_for_templates
    from opformer_mf.templates.template_set import TemplateSet
    from opformer_mf.workflows.evaluation import cad_templates_for_dataset, nerf_templates_for_dataset

    cache = args.template_cache or args.out / "templates"
    t0 = time.perf_counter()
    if kind == "cad":
        dirs = cad_templates_for_dataset(ds.root, cache, level=args.level, size=size, obj_ids=ids)
    else:
        dirs = nerf_templates_for_dataset(ds.root, cache, level=args.level, size=size, obj_ids=ids,
                                          preset=args.nerf_preset, device=args.device, steps=args.nerf_steps,
                                          n_views=args.nerf_views, capture_size=args.nerf_capture_size)  # fmt: skip
    print(f"{kind} templates and objects of {len(dirs)} objects: {time.perf_counter() - t0:.1f} s", flush=True)
    out = {}
    for o, d in dirs.items():
        ts = TemplateSet.load(d)
        out[o] = (ts, renderable_for_templates(ts, device=args.device))  # the object the templates came from
    return out


def _gt_index(rec, dets: list[Detection], gt_masks: list[np.ndarray]) -> list[int]:
    """Per detection, the GT instance of its object whose visible mask it overlaps most (IoU >= 0.5), else -1."""
    out = []
    for d in dets:
        best, k_best = 0.5, -1
        m = np.asarray(d.mask, bool) if d.mask is not None else None
        for k, g in enumerate(rec.gts):
            if g.obj_id != d.obj_id or m is None:
                continue
            inter = np.logical_and(m, gt_masks[k]).sum()
            iou = inter / max(1, np.logical_or(m, gt_masks[k]).sum())
            if iou >= best:
                best, k_best = iou, k
        out.append(k_best)
    return out


def _with_oracle_nocs(rec, dets: list[Detection], gt_idx: list[int], gt_masks, meshes: dict, frames: dict,
                      renderer) -> list[Detection]:  # fmt: skip
    """Detections with the GT NOCS (in the templates' frames) of the instance they found, all NaN for a false
    positive: what the oracle descriptors read."""
    sc = renderer.render_scene([meshes[g.obj_id] for g in rec.gts], [g.T_cam_from_obj for g in rec.gts], rec.camera.K)
    fr = [frames.get(g.obj_id, frames[next(iter(frames))]) for g in rec.gts]  # others only occlude: any frame
    nocs = sc.nocs([f.center for f in fr], [f.radius for f in fr])
    H, W = nocs.shape[:2]
    out = []
    for d, k in zip(dets, gt_idx):
        n = np.full((H, W, 3), np.nan, np.float32) if k < 0 else np.where(gt_masks[k][..., None], nocs, np.nan)
        out.append(dataclasses.replace(d, nocs=n.astype(np.float32)))
    return out


def _run_images(args, ds, images, ids, objs: dict, est, source: str, meshes: dict) -> tuple[dict, dict, dict, int]:
    """Coarse poses and their refinements on every image: (BOP rows, pose errors, seconds and steps, detections)."""
    from opformer_mf.bop.results import default_detections_file, pose_row, read_detections_json
    from opformer_mf.templates.renderer import Renderer
    from opformer_mf.workflows.evaluation import dataset_name, image_detections

    default = None
    if source == "default":  # the file bop run reads
        default = {}
        for d in read_detections_json(default_detections_file(ds.root, dataset_name(ds), "test")):
            default.setdefault((d.scene_id, d.im_id), []).append(d)
    renderers: dict[tuple[int, int], Renderer] = {}
    rows = {m: [] for m in MODES}
    errs = {m: [] for m in MODES}
    cost = {m: {"seconds": 0.0, "steps": 0, "changed": 0, "instances": 0} for m in MODES}
    n_dets = 0
    dev = est.device
    for scene_id, im_id in images:
        rec = ds.scene("test", scene_id).image(im_id)
        image, K, depth = rec.load_rgb(), rec.camera.K, rec.load_depth()
        dets = [d for d in image_detections(rec, source, default) if d.obj_id in ids]
        if not dets:
            continue
        n_dets += len(dets)
        gt_masks = [rec.load_mask(k, visib=True) for k in range(len(rec.gts))]
        gt_idx = _gt_index(rec, dets, gt_masks)
        if args.provider == "oracle":
            r = renderers.get(rec.size()) or renderers.setdefault(rec.size(), Renderer(*rec.size()))
            dets = _with_oracle_nocs(rec, dets, gt_idx, gt_masks, meshes, {o: ts.frame for o, (ts, _) in objs.items()},
                                     r)  # fmt: skip
        _sync(dev)
        t0 = time.perf_counter()
        coarse = est.estimate(image, K, dets)
        _sync(dev)
        t_est = time.perf_counter() - t0
        cost["coarse"]["seconds"] += t_est
        poses = {"coarse": coarse}
        t_img = {"coarse": t_est}
        for mode in ("rgb", "depth"):
            cfg = RefineConfig(mode=mode, iterations=args.iterations, crop_size=est.config.crop_size,
                               device=args.icp_device or args.device)  # fmt: skip
            _sync(dev)
            t0 = time.perf_counter()
            res = refine(image, K, dets, coarse, {o: x for o, (_, x) in objs.items()},
                         depth=depth if mode == "depth" else None, config=cfg, provider=est.provider)  # fmt: skip
            _sync(dev)
            dt = time.perf_counter() - t0
            c = cost[mode]
            c["seconds"] += dt
            c["steps"] += sum(x.steps for x in res.instances)
            c["changed"] += sum(x.changed for x in res.instances)
            c["instances"] += sum(x.mode != "none" for x in res.instances)
            poses[mode], t_img[mode] = res.apply(coarse), t_est + dt
        for m, ps in poses.items():
            for p in ps:
                if not p.success:
                    continue
                rows[m].append(pose_row(scene_id, im_id, p.obj_id, p.score, p.R, p.t, t_img[m]))
                k = gt_idx[p.det_index]
                if k >= 0:
                    errs[m].append(_errors(p.T, rec.gts[k].T_cam_from_obj))
    for r in renderers.values():
        r.close()
    return rows, errs, cost, n_dets


def bench_pass(args, ds, images, ids, targets_file, kind: str, source: str, objs: dict, est, meshes: dict,
               depth_renderer) -> dict:  # fmt: skip
    """One (object kind, detection source) pass: coarse vs rgb vs depth, each scored."""
    from opformer_mf.bop.evaluate import EvalOptions, evaluate
    from opformer_mf.bop.results import result_filename, write_pose_csv
    from opformer_mf.workflows.evaluation import dataset_name, summary_row

    t_start = time.perf_counter()
    for o, (ts, _) in objs.items():
        est.add_templates(ts)
    rows, errs, cost, n_dets = _run_images(args, ds, images, ids, objs, est, source, meshes)
    out = {"objects": kind, "detections": source, "images": len(images), "detections_run": n_dets}
    name = dataset_name(ds)
    for m in MODES:
        path = args.out / "bop" / kind / source / result_filename(METHOD[m], name, "test")
        path.parent.mkdir(parents=True, exist_ok=True)
        write_pose_csv(path, rows[m])
        sc = evaluate(ds.root, "test", path, task="bop19", use_vsd=not args.no_vsd, depth_renderer=depth_renderer,
                      options=EvalOptions(targets_filename=targets_file))  # fmt: skip
        c = cost[m]
        out[m] = {**summary_row(sc), "n_poses": len(rows[m]), "seconds": c["seconds"], **_stats(errs[m]),
                  **({"steps": c["steps"], "changed": c["changed"], "instances_refined": c["instances"],
                      "ms_per_instance_step": 1e3 * c["seconds"] / c["steps"] if c["steps"] else None}
                     if m != "coarse" else {})}  # fmt: skip
    out["seconds"] = time.perf_counter() - t_start
    print(_pass_table(out), flush=True)
    return out


# --------------------------------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------------------------------
def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def _num(v, fmt: str = ".2f") -> str:
    return "-" if v is None or not np.isfinite(v) else format(v, fmt)


def _pass_table(p: dict, header: bool = True) -> str:
    lines = []
    if header:
        lines += ["| objects | detections | poses | AR | VSD | MSSD | MSPD | posed | median rot (deg) / t / along the "
                  "ray (mm) | changed | ms / instance / step |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in MODES:
        o = p[m]
        err = (f"{_num(o.get('rot_deg_median'))} / {_num(o.get('trans_mm_median'))} / "
               f"{_num(o.get('ray_mm_median'))}")  # fmt: skip
        ch = "-" if m == "coarse" else f"{o['changed']} of {o['instances_refined']}"
        lines.append(f"| {p['objects']} | {p['detections']} | {m} | {_pct(o['AR'])} | {_pct(o['AR_VSD'])} | "
                     f"{_pct(o['AR_MSSD'])} | {_pct(o['AR_MSPD'])} | {o['n_poses']} of {p['detections_run']} | {err} | "
                     f"{ch} | {_num(o.get('ms_per_instance_step'), '.1f')} |")  # fmt: skip
    return "\n".join(lines)


def write_report(report: dict, out: Path) -> None:
    from opformer_mf.files import atomic_write_json, atomic_write_text

    atomic_write_json(out / "bench_refine.json", report)
    a = report["args"]
    md = [f"# bench_refine: {a['provider']} descriptors, device {report['device']}", ""]
    if "timing" in report:
        t = report["timing"]
        md += [f"Timing: {t['instances']} instances in one {t['image'][0]}x{t['image'][1]} image, {t['crop_size']} px "
               f"crops, {a['iterations']} iterations, median of {t['repeats']} calls.", "",
               "| mode | ms / instance / step | steps | changed | median error after (rot deg, t mm, along the ray mm) "
               "| max (rot deg, t mm) | stages (s) |", "|---|---|---|---|---|---|---|"]  # fmt: skip
        for m in (m for m in ("rgb", "depth", "depth_eager") if m in t):
            o = t[m]
            st = ", ".join(f"{k} {v:.3f}" for k, v in o["timings_s"].items() if v > 0)
            md.append(f"| {m} | {o['ms_per_instance_step']:.1f} | {o['steps']} | {o['changed']} of {t['instances']} | "
                      f"{o['rot_deg_median']:.2f}, {o['trans_mm_median']:.2f}, {o['ray_mm_median']:.2f} | "
                      f"{o['rot_deg_max']:.2f}, {o['trans_mm_max']:.2f} | {st} |")  # fmt: skip
        c = t["coarse"]
        md += [f"| coarse (input) | | | | {c['rot_deg_median']:.2f}, {c['trans_mm_median']:.2f}, "
               f"{c['ray_mm_median']:.2f} | {c['rot_deg_max']:.2f}, {c['trans_mm_max']:.2f} | |", ""]
    if report.get("bop"):
        b = report["bop_set"]
        md += [f"BOP19 on {b['dataset']}: {b['images']} target images, objects {b['obj_ids']}, targets "
               f"{b['targets_file'] or 'all'}; AR in %{' (AR = mean of MSSD, MSPD: no VSD)' if a['no_vsd'] else ''}.",
               ""]  # fmt: skip
        for i, p in enumerate(report["bop"].values()):
            md.append(_pass_table(p, header=i == 0))
        md.append("")
    atomic_write_text(out / "bench_refine.md", "\n".join(md))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--device", default="cpu", help="cpu or cuda: descriptors, PnP, ICP, NeRF")
    ap.add_argument("--icp-device", default=None, help="where depth refinement's ICP runs (default: --device)")
    ap.add_argument("--provider", choices=("oracle", "model"), default="oracle")
    ap.add_argument("--weights", type=Path, default=None, help="model file (default: the shipped one)")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--instances", type=int, default=10, help="timing: instances in the image (0: skip)")
    ap.add_argument("--size", type=_size, default=(640, 480), metavar="WxH", help="timing image size")
    ap.add_argument("--repeats", type=int, default=3, help="timing: calls measured (their median is reported)")
    ap.add_argument("--profile", action="store_true", help="timing: also OUT/profile_MODE.txt (torch.profiler tables)")
    g = ap.add_argument_group("AR")
    g.add_argument("--bop-dataset", type=Path, default=None, help="a bop_synth set (made if missing)")
    g.add_argument("--make-synth", type=int, default=0, metavar="N_OBJECTS")
    g.add_argument("--synth-scenes", type=int, default=5)
    g.add_argument("--synth-images", type=int, default=10)
    g.add_argument("--synth-size", type=_size, default=(640, 480), metavar="WxH")
    g.add_argument("--detections", choices=("gt", "default", "both"), default="both")
    g.add_argument("--objects", choices=("cad", "nerf", "both"), default="cad")
    g.add_argument("--obj-ids", type=lambda s: [int(v) for v in s.split(",") if v.strip()], default=None,
                   help="only these objects (comma-separated ids)")
    g.add_argument("--max-images", type=int, default=None, help="only the first N target images")
    g.add_argument("--level", type=int, default=1, help="template icosphere level")
    g.add_argument("--template-cache", type=Path, default=None, help="CAD / NeRF templates (default OUT/templates)")
    g.add_argument("--nerf-preset", default="tiny")
    g.add_argument("--nerf-steps", type=int, default=None)
    g.add_argument("--nerf-views", type=int, default=24, help="synthetic capture views per hemisphere")
    g.add_argument("--nerf-capture-size", type=int, default=128)
    g.add_argument("--no-vsd", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    est = _estimator(args.provider, args.device, args.weights)
    report = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
              "device": torch.cuda.get_device_name(est.device) if est.device.type == "cuda" else "cpu"}  # fmt: skip
    t0 = time.perf_counter()
    if args.instances > 0:
        report["timing"] = bench_timing(args, est)
        write_report(report, args.out)
    if args.bop_dataset is not None:
        from opformer_mf.templates.mesh import load_mesh

        ds = _dataset(args)
        images, ids, targets_file = _selection(ds, args)
        report["bop_set"] = {"dataset": str(ds.root), "images": len(images), "obj_ids": ids,
                             "targets_file": targets_file}  # fmt: skip
        report["bop"] = {}
        depth_renderer = None
        if not args.no_vsd:
            from opformer_mf.templates.bop_depth import DatasetDepthRenderer

            depth_renderer = DatasetDepthRenderer(ds.root)
        meshes = {o: load_mesh(ds.model_path(o, eval=False)) for o in ds.models_info(eval=False)}  # oracle's GT NOCS
        for kind in _both(args.objects, ("cad", "nerf")):
            objs = _objects(kind, ds, ids, args, est.config.crop_size)
            for source in _both(args.detections, ("gt", "default")):
                report["bop"][f"{kind}/{source}"] = bench_pass(args, ds, images, ids, targets_file, kind, source, objs,
                                                               est, meshes, depth_renderer)  # fmt: skip
                report["seconds"] = time.perf_counter() - t0
                write_report(report, args.out)
    report["seconds"] = time.perf_counter() - t0
    write_report(report, args.out)
    print(f"wrote {args.out / 'bench_refine.json'} and bench_refine.md ({report['seconds']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
