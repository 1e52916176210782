"""Estimator latency (and, with --oracle-accuracy, the oracle chain's accuracy).

Latency: OPFormer with the paper's architecture (DINOv2 ViT-L/14-reg backbone, d = 576), RANDOM weights, 420 px
crops and 42 templates (icosphere level 1) with the template embedding cached; per image of 1 and of 10 instances,
split into crop / backbone / adapter / decoder / matching / PnP, per image and per instance, for each PnP backend
(OpenCV in a thread pool; the batched torch RANSAC on the estimator's device; on CUDA also torch with float32
instead of TF32 voting), plus the one-off template embedding per object. CUDA uses bf16 autocast.

Timing: the stage split is host wall clock with ``torch.cuda.synchronize`` at every stage boundary (the estimator's
``sync_timing``), so each stage's number is its full latency, launch overhead included; "e2e" repeats the same
calls without the intermediate synchronize calls (synchronised before and after): the latency an application sees.
Also counted: host syncs of one call (``torch.cuda.set_sync_debug_mode``). The scene is analytic (ray-cast textured
spheres), so no renderer is needed on the GPU machine. With random weights the matches are arbitrary (few inliers:
every RANSAC runs all 800 iterations), so the PnP time of a trained model is also measured on synthetic
correspondences ("pnp_trained_like": 10 instances x 7 templates x 300 matches, 60 % inliers; see bench_pnp.py).

    python benchmarks/bench_estimator.py --json out.json     # CUDA if present: ViT-L, 420 px, 42 templates
    python benchmarks/bench_estimator.py --small --device cpu  # tiny ViT, 112 px: a CPU smoke run
    python benchmarks/bench_estimator.py --templates composite # CAD templates of a procedural object (renderer)
    python benchmarks/bench_estimator.py --oracle-accuracy   # CPU + renderer: pose error of the oracle chain

Prints a table and, with --json PATH, writes all numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path


def _bootstrap() -> None:
    """Use the installed package (``opformer_mf`` on the path, as on the GPU machine after device_setup.sh); only
    without one fall back to this checkout (setuptools maps its top-level folders under ``opformer_mf``; adding the
    repo root to the package path does the same mapping)."""
    try:
        import opformer_mf.estimator  # noqa: F401
    except ImportError:
        root = Path(__file__).resolve().parents[1]
        sys.path.insert(0, str(root))
        import opformer_mf

        opformer_mf.__path__.append(str(root))


_bootstrap()

import numpy as np  # noqa: E402
import torch  # noqa: E402

from opformer_mf.bop.results import mask_bbox  # noqa: E402
from opformer_mf.estimator.pipeline import Detection, EstimatorConfig, PoseEstimator  # noqa: E402
from opformer_mf.geometry import make_K  # noqa: E402
from opformer_mf.nocs import ObjectFrame  # noqa: E402
from opformer_mf.templates.template_set import TemplateSet  # noqa: E402
from opformer_mf.templates.views import template_cameras  # noqa: E402

STAGES = ("crop", "backbone", "adapter", "decoder", "matching", "pnp", "other", "total")


# ------------------------------------------------------------------------------------------------ analytic scene
def _texture(p: np.ndarray, phase: float) -> np.ndarray:
    """RGB uint8 of object points [..., 3] mm: smooth colourful stripes (a function of the surface point)."""
    k = np.array([[0.11, 0.07, 0.05], [0.04, 0.13, 0.08], [0.09, 0.03, 0.12]])
    return (127.5 + 127.5 * np.sin(p @ k.T + phase)).astype(np.uint8)


def _cast_spheres(K: np.ndarray, H: int, W: int, centres_cam: np.ndarray, radius: float, R_cam_from_obj: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast spheres (centres [S, 3] camera mm): (depth [H, W], index [H, W] (-1 none), object points [H, W, 3])."""
    v, u = np.mgrid[0:H, 0:W]
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=np.float64)], -1)
    dd = (d * d).sum(-1)
    depth = np.full((H, W), np.inf)
    index = -np.ones((H, W), np.int64)
    for s, c in enumerate(centres_cam):
        b = d @ c
        disc = b * b - dd * (c @ c - radius * radius)
        lam = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) / dd, np.inf)
        closer = lam < depth
        depth = np.where(closer, lam, depth)
        index = np.where(closer, s, index)
    hit = index >= 0
    X = d * np.where(hit, depth, 0.0)[..., None]
    pts = np.zeros((H, W, 3))
    for s, c in enumerate(centres_cam):
        m = index == s
        pts[m] = (X[m] - c) @ R_cam_from_obj  # R^T (x - c), row-vector form
    return np.where(hit, depth, 0.0).astype(np.float32), index, pts


def sphere_templates(obj_id: int, size: int, level: int, radius: float = 50.0) -> TemplateSet:
    frame = ObjectFrame(np.zeros(3), radius)
    K, poses, vertex = template_cameras(frame, level, size)
    n = len(poses)
    rgb = np.zeros((n, size, size, 3), np.uint8)
    depth = np.zeros((n, size, size), np.float32)
    nocs = np.zeros((n, size, size, 3), np.float32)
    for i, T in enumerate(poses):
        z, idx, pts = _cast_spheres(K, size, size, T[None, :3, 3], radius, T[:3, :3])
        m = idx >= 0
        depth[i] = z
        rgb[i][m] = _texture(pts[m], obj_id)
        nocs[i][m] = np.clip(frame.to_nocs(pts[m]), 0, 1)
    return TemplateSet(obj_id=obj_id, rgb=rgb, depth=depth, mask=depth > 0, nocs=nocs, K=np.repeat(K[None], n, 0),
                       poses=poses, frame=frame, level=level, view_vertex=vertex)  # fmt: skip


def sphere_scene(n_instances: int, n_objects: int, H: int = 960, W: int = 1280, radius: float = 50.0, seed: int = 0):
    """An image with n spheres on a grid (no overlap) and their detections (boxes, GT-like masks)."""
    rng = np.random.default_rng(seed)
    K = make_K(1000.0, 1000.0, (W - 1) / 2, (H - 1) / 2)
    cols = int(np.ceil(np.sqrt(n_instances * W / H)))
    rows = int(np.ceil(n_instances / cols))
    z = 1000.0
    centres = []
    for k in range(n_instances):
        r, c = divmod(k, cols)
        u = (c + 0.5) / cols * W
        v = (r + 0.5) / rows * H
        centres.append([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z + rng.uniform(-50, 50)])
    centres = np.array(centres)
    depth, index, pts = _cast_spheres(K, H, W, centres, radius, np.eye(3))
    img = np.full((H, W, 3), 40, np.uint8)
    dets = []
    for k in range(n_instances):
        m = index == k
        obj_id = 1 + k % n_objects
        img[m] = _texture(pts[m], obj_id)
        dets.append(Detection(obj_id, mask_bbox(m), 1.0, m))
    return img, K, dets


# ------------------------------------------------------------------------------------------------ latency
def _median_timings(runs: list[dict[str, float]]) -> dict[str, float]:
    keys = sorted({k for r in runs for k in r})
    return {k: statistics.median(r.get(k, 0.0) for r in runs) for k in keys}


def _host_syncs(fn) -> int | None:
    """Host syncs of one call on CUDA (torch.cuda.set_sync_debug_mode warnings); None off CUDA."""
    import warnings

    if not torch.cuda.is_available():
        return None
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("warn")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            fn()
    finally:
        torch.cuda.set_sync_debug_mode(0)
    return sum("synchroniz" in str(w.message).lower() for w in caught)


def _pnp_trained_like(backend: str, device: torch.device, repeats: int) -> dict:
    """PnP of one image of 10 instances x 7 templates x 300 synthetic matches with 60 % inliers (a trained model's
    load; random weights give few inliers, so their RANSACs all run 800 iterations): per-template RANSAC + the refit
    on all templates' inliers, as the estimator does."""
    from concurrent.futures import ThreadPoolExecutor

    from bench_pnp import make_problems

    from opformer_mf.estimator.pnp import PnPConfig, refine_on_inliers, solve_pnp_ransac
    from opformer_mf.estimator.pnp_batched import solve_pnp_ransac_batched

    n_inst, n_tmpl = 10, 7
    probs, _ = make_problems(n_inst, n_tmpl, 300, 0.6, 1.0, False)
    cfg = PnPConfig()

    def one_image(pool):
        if backend == "torch":
            res = solve_pnp_ransac_batched(probs, cfg, device)
        else:
            res = list(pool.map(lambda p: solve_pnp_ransac(*p, cfg), probs))
        for i in range(n_inst):
            group = list(range(i * n_tmpl, (i + 1) * n_tmpl))
            best = max((res[k] for k in group if res[k].success), key=lambda r: r.num_inliers)
            X = np.concatenate([probs[k][0] for k in group])
            uv = np.concatenate([probs[k][1] for k in group])
            refine_on_inliers(X, uv, probs[0][2], best.R, best.t, cfg.reprojection_error)

    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
        one_image(pool)
        ts = []
        for _ in range(repeats):
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            one_image(pool)
            ts.append(time.perf_counter() - t0)
    return {"per_image_s": statistics.median(ts), "per_instance_s": statistics.median(ts) / n_inst}


@torch.no_grad()
def _backbone_agreement(model, image: np.ndarray, size: int, dev: torch.device) -> dict:
    """Cosine similarity, token by token, of the bf16-weight backbone's patch tokens (every layer) with the float32
    weights' under bf16 autocast, on the scene resized to one crop: what backbone_dtype="bfloat16" changes."""
    x = torch.from_numpy(image).to(dev).permute(2, 0, 1)[None].float() / 255.0
    x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=True)
    dtype = next(model.backbone.parameters()).dtype
    feats = {}
    for name, d in (("float32", torch.float32), ("bfloat16", torch.bfloat16)):
        model.backbone.to(d)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            feats[name] = model.backbone_features(x).float()  # [1, L, P, D]
    model.backbone.to(dtype)
    cos = torch.nn.functional.cosine_similarity(feats["float32"], feats["bfloat16"], dim=-1)[0]  # [L, P]
    return {"mean_cos_per_layer": [round(float(c), 6) for c in cos.mean(1)], "min_cos": float(cos.min()),
            "mean_cos_last_layer": float(cos[-1].mean())}


def bench_latency(args) -> dict:
    from opformer_mf.estimator.backbone import vit_large_reg4, vit_tiny_reg4
    from opformer_mf.estimator.matching import MatchConfig
    from opformer_mf.estimator.model import OPFormer, OPFormerConfig

    dev = torch.device(args.device)
    torch.manual_seed(0)
    if args.small:
        cfg = OPFormerConfig(backbone=dataclasses.replace(vit_tiny_reg4(), depth=2), dim=48, heads=2, ffn_hidden=96,
                             encoder_layers=1, image_size=args.crop)  # fmt: skip
    else:
        cfg = OPFormerConfig(backbone=vit_large_reg4(), image_size=args.crop)
    t0 = time.perf_counter()
    model = OPFormer(cfg).eval().to(dev)
    build_s = time.perf_counter() - t0
    est = PoseEstimator(model, crop_size=args.crop, config=EstimatorConfig(max_batch=args.max_batch), device=dev)
    t0 = time.perf_counter()
    est.provider.fingerprint()
    fp_s = time.perf_counter() - t0

    if args.templates == "spheres":
        objects = [sphere_templates(o, args.crop, args.level) for o in range(1, args.objects + 1)]
    else:  # CAD-rendered templates of procedural objects: a real object's share of foreground template patches
        from opformer_mf.templates.cad import templates_from_mesh
        from opformer_mf.synthetic.procedural import make_textured_object

        objects = [templates_from_mesh(make_textured_object(o, args.templates), obj_id=o, level=args.level,
                                       size=args.crop, progress=False) for o in range(1, args.objects + 1)]  # fmt: skip

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    # One-off template embedding per object: the provider's encode (backbone + adapter + encoder), then the whole
    # add_templates (also hashes the TemplateSet and lifts patch centres to 3D).
    est.provider.encode_templates(objects[0])  # warm-up (cuDNN / kernels)
    enc = []
    for _ in range(args.embed_repeats):
        sync()
        t0 = time.perf_counter()
        est.provider.encode_templates(objects[0])
        sync()
        enc.append(time.perf_counter() - t0)
    add = []
    for ts in objects:
        est.cache.clear()
        sync()
        t0 = time.perf_counter()
        est.add_templates(ts)
        sync()
        add.append(time.perf_counter() - t0)
    cached = []
    for ts in objects:  # a cached object costs a fingerprint + lifting only
        t0 = time.perf_counter()
        est.add_templates(ts)
        cached.append(time.perf_counter() - t0)

    import opformer_mf

    out: dict = {
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__,
        "package": str(Path(opformer_mf.__file__).parent),
        "small": bool(args.small),
        "crop": args.crop,
        "templates": len(objects[0]),
        "template_patches": len(objects[0]) * (args.crop // 14) ** 2,
        # the decoder runs on the foreground template patches only
        "template_fg_patches": int(est.provider.encode_templates(objects[0]).fg.sum()),
        "objects": args.objects,
        "model_build_s": build_s,
        "weights_fingerprint_s": fp_s,
        "embed_encode_s": statistics.median(enc),
        "embed_add_templates_s": statistics.median(add),
        "add_templates_cached_s": statistics.median(cached),
        "timing": "per-stage: host wall clock with torch.cuda.synchronize at every stage boundary (sync_timing); "
                  "end_to_end: the same calls with no intermediate synchronize, synchronised before and after",
        "crop_backend": est.crop_backend,
        "variants": {},
    }  # fmt: skip
    # The same estimator (model, cached embeddings) for every variant; only the PnP backend / voting precision / crop
    # backend change (crops: the estimator's default for the device, i.e. grid_sample on CUDA; "cv2 crops" = OpenCV).
    crops = est.crop_backend
    variants = [("opencv", "opencv", MatchConfig(), crops, False), ("torch", "torch", MatchConfig(), crops, False)]
    if dev.type == "cuda":
        variants.append(("torch, fp32 voting", "torch", MatchConfig(vote_tf32=False), crops, False))
        variants.append(("torch, cv2 crops", "torch", MatchConfig(), "opencv", False))
        # EstimatorConfig.backbone_dtype="float32": the backbone's float32 weights under bf16 autocast (the
        # embeddings stay those of the default bf16 backbone: the same shapes, so the same work)
        variants.append(("torch, float32 backbone", "torch", MatchConfig(), crops, False))
        # EstimatorConfig.decoder_dtype="bfloat16" (last: casting back leaves bf16-rounded weights, same timing)
        variants.append(("torch, bf16 decoder", "torch", MatchConfig(), crops, False))
        if args.compile:  # EstimatorConfig.compile: the layers through torch.compile (first call = compile time)
            variants.append(("torch, compiled", "torch", MatchConfig(), crops, True))
    bb_dtype = next(model.backbone.parameters()).dtype
    compiled_fns = None
    base_cfg = est.config
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    scenes = {n: sphere_scene(n, args.objects) for n in sorted({1, args.instances})}
    for name, backend, mcfg, crop_backend, compiled in variants:
        est.pnp_backend = backend
        est.crop_backend = crop_backend
        est.config = dataclasses.replace(base_cfg, match=mcfg)
        if compiled and compiled_fns is None:
            from opformer_mf.estimator.backbone import vit_layer
            from opformer_mf.estimator.model import decoder_step

            compiled_fns = (torch.compile(vit_layer), torch.compile(decoder_step))
        est.provider.layer_fns = compiled_fns if compiled else (None, None)
        model.backbone.to(torch.float32 if name.endswith("float32 backbone") else bb_dtype)
        model.decoder.to(torch.bfloat16 if name.endswith("bf16 decoder") else torch.float32)
        res_v: dict = {}
        for n, (img, K, dets) in sorted(scenes.items(), reverse=compiled):
            if name.endswith(("fp32 voting", "cv2 crops", "float32 backbone", "bf16 decoder")) and n == 1:
                continue
            est.provider.sync_timing = True
            first = time.perf_counter()
            est.estimate(img, K, dets)
            first = time.perf_counter() - first
            for _ in range(args.warmup):
                est.estimate(img, K, dets)
            runs, ncorr, nsucc = [], [], []
            for _ in range(args.repeats):
                res = est.estimate(img, K, dets)
                t = dict(est.last_timings)
                t["other"] = t["total"] - sum(v for k, v in t.items() if k != "total")  # untimed glue
                runs.append(t)
                ncorr.append(np.mean([r.num_correspondences for r in res]))
                nsucc.append(sum(r.success for r in res))
            est.provider.sync_timing = False
            e2e = []
            for _ in range(args.repeats):
                sync()
                t0 = time.perf_counter()
                est.estimate(img, K, dets)
                sync()
                e2e.append(time.perf_counter() - t0)
            med = _median_timings(runs)
            res_v[str(n)] = {
                "instances": n,
                "per_image_s": med,
                "per_instance_s": {k: v / n for k, v in med.items()},
                "total_p90_s": float(np.percentile([r["total"] for r in runs], 90)),
                "end_to_end_s": statistics.median(e2e),
                "end_to_end_per_instance_s": statistics.median(e2e) / n,
                "host_syncs": _host_syncs(lambda: est.estimate(img, K, dets)),
                "first_call_s": first,  # with compiled layers: the compile (a new batch size: a recompile)
                "mean_correspondences": float(np.mean(ncorr)),
                "successes": float(np.mean(nsucc)),
            }
        out["variants"][name] = res_v
    est.config = base_cfg
    est.crop_backend = crops
    est.provider.layer_fns = (None, None)
    est.provider.sync_timing = True
    if dev.type == "cuda":
        out["peak_gpu_mem_gib"] = torch.cuda.max_memory_allocated(dev) / 2**30
        out["backbone_bf16_vs_float32"] = _backbone_agreement(model, scenes[1][0], args.crop, dev)
    out["pnp_trained_like"] = {b: _pnp_trained_like(b, dev, 10) for b in ("opencv", "torch")}
    return out


def print_latency(r: dict) -> None:
    print(f"device: {r['device']}  torch {r['torch']}  {'SMALL (tiny ViT)' if r['small'] else 'ViT-L/14 + d=576'}  "
          f"crop {r['crop']} px  {r['templates']} templates ({r['template_patches']} patches)  {r['objects']} object(s)"
          f"  package {r['package']}")
    print(f"template patches: {r['template_patches']}, {r['template_fg_patches']} of them foreground (decoder tokens)")
    print(f"template embedding per object (one-off): encode {r['embed_encode_s'] * 1e3:.1f} ms, add_templates "
          f"{r['embed_add_templates_s'] * 1e3:.1f} ms (cached: {r['add_templates_cached_s'] * 1e3:.1f} ms); "
          f"weights fingerprint once {r['weights_fingerprint_s'] * 1e3:.0f} ms")
    cols = STAGES + ("e2e",)
    print("| PnP | instances | per | " + " | ".join(cols) + " | host syncs | matches/inst | solved |")
    print("|---|---|---|" + "---|" * (len(cols) + 3))
    for name, v in r["variants"].items():
        for n, d in v.items():
            for per, key, div in (("image", "per_image_s", 1), ("instance", "per_instance_s", int(n))):
                vals = [d[key].get(s, 0.0) * 1e3 for s in STAGES] + [d["end_to_end_s"] * 1e3 / div]
                syncs = d["host_syncs"] if d["host_syncs"] is not None else "-"
                print(f"| {name} | {n} | {per} | " + " | ".join(f"{x:.1f}" for x in vals)
                      + f" | {syncs} | {d['mean_correspondences']:.0f} | {d['successes']:.0f}/{n} |")  # fmt: skip
    print("(ms, medians; stage split with a synchronize at each stage boundary, e2e = end to end without them)")
    for name, v in r["variants"].items():
        if "compiled" in name:
            print(f"{name}: first call " + ", ".join(f"{n} instance(s) {d['first_call_s']:.1f} s" for n, d in v.items())
                  + " (compiling)")  # fmt: skip
    p = r["pnp_trained_like"]
    print("PnP on synthetic trained-like matches (10 instances x 7 x 300, 60% inliers), per instance: "
          + ", ".join(f"{b} {d['per_instance_s'] * 1e3:.2f} ms" for b, d in p.items()))
    if "peak_gpu_mem_gib" in r:
        print(f"peak GPU memory: {r['peak_gpu_mem_gib']:.2f} GiB")
    if "backbone_bf16_vs_float32" in r:
        a = r["backbone_bf16_vs_float32"]
        print(f"bf16 vs float32 backbone weights, patch-token cosine: last layer mean {a['mean_cos_last_layer']:.5f}, "
              f"min over layers and tokens {a['min_cos']:.5f}")


# ------------------------------------------------------------------------------------------------ oracle accuracy
def bench_oracle_accuracy(args) -> dict:
    """Pose error of the oracle chain (CAD renderer + oracle descriptors) on random poses with jittered boxes."""
    from scipy.spatial.transform import Rotation

    from opformer_mf.estimator.oracle import OracleProvider
    from opformer_mf.estimator.pnp import PnPConfig
    from opformer_mf.geometry import rotation_angle_deg
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.synthetic.procedural import make_textured_object
    from opformer_mf.templates.renderer import Renderer

    K = make_K(600.0, 600.0, 319.5, 239.5)
    modes = {
        "per_template (paper)": PnPConfig(per_template=True, refit_all=False),
        "per_template + refit_all (default)": PnPConfig(per_template=True, refit_all=True),
        "pooled": PnPConfig(per_template=False),
    }
    out: dict = {}
    with Renderer(640, 480) as r:
        for size in args.oracle_sizes:
            meshes = [make_textured_object(s) for s in range(1, args.oracle_objects + 1)]
            sets = [templates_from_mesh(m, obj_id=i + 1, level=1, size=size, progress=False)
                    for i, m in enumerate(meshes)]  # fmt: skip
            ests = {}
            for name, pcfg in modes.items():
                e = PoseEstimator(provider=OracleProvider(), config=EstimatorConfig(crop_size=size, pnp=pcfg))
                for ts in sets:
                    e.add_templates(ts)
                ests[name] = e
            errs: dict[str, list] = {name: [] for name in modes}
            rng = np.random.default_rng(0)
            for mesh, ts in zip(meshes, sets):
                for _ in range(args.oracle_poses):
                    T = np.eye(4)
                    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
                    T[:3, 3] = [rng.uniform(-80, 80), rng.uniform(-60, 60), rng.uniform(450, 700)]
                    o = r.render(mesh, K, T[None])
                    m = o.mask[0]
                    box = np.array(mask_bbox(m), np.float64)
                    box += rng.uniform(-0.03, 0.03, 4) * box[[2, 3, 2, 3]]
                    nocs = o.nocs(ts.frame.center, ts.frame.radius)[0]
                    nocs[~m] = np.nan
                    det = Detection(ts.obj_id, box, 1.0, None, nocs, T)
                    for name, e in ests.items():
                        (p,) = e.estimate(o.rgb[0], K, [det])
                        errs[name].append((rotation_angle_deg(p.R, T[:3, :3]) if p.success else 180.0,
                                           np.linalg.norm(p.t - T[:3, 3]) if p.success else 1e9))  # fmt: skip
            out[str(size)] = {}
            for name, e in errs.items():
                a = np.array(e)
                out[str(size)][name] = {
                    "n": len(a),
                    "rot_deg_median": float(np.median(a[:, 0])), "rot_deg_p90": float(np.percentile(a[:, 0], 90)),
                    "rot_deg_max": float(a[:, 0].max()),
                    "t_mm_median": float(np.median(a[:, 1])), "t_mm_p90": float(np.percentile(a[:, 1], 90)),
                    "t_mm_max": float(a[:, 1].max()),
                    "frac_lt_1deg_2mm": float(np.mean((a[:, 0] < 1) & (a[:, 1] < 2))),
                }  # fmt: skip
    return out


def print_oracle(r: dict) -> None:
    print("oracle chain: 100 mm procedural objects at 450-700 mm, random rotations, boxes jittered +-3 %")
    print(f"{'crop':>5} | {'PnP mode':<36} | {'n':>3} | {'rot med/p90/max (deg)':>22} | {'t med/p90/max (mm)':>20} | "
          f"<1deg&<2mm")
    for size, modes in r.items():
        for name, s in modes.items():
            print(f"{size:>5} | {name:<36} | {s['n']:>3} | {s['rot_deg_median']:6.2f} {s['rot_deg_p90']:6.2f} "
                  f"{s['rot_deg_max']:7.2f} | {s['t_mm_median']:6.2f} {s['t_mm_p90']:6.2f} {s['t_mm_max']:6.2f} | "
                  f"{s['frac_lt_1deg_2mm']:.2f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--small", action="store_true", help="tiny ViT and 112 px: a quick CPU run")
    p.add_argument("--crop", type=int, default=None, help="crop and template size (default 420, --small 112)")
    p.add_argument("--level", type=int, default=1, help="icosphere level of the templates (1 = 42)")
    p.add_argument("--templates", default="spheres",
                   choices=["spheres", "box", "cylinder", "blob", "torus", "composite"],
                   help="templates: ray-cast spheres (no renderer; they fill ~80%% of the template patches) or a "
                        "procedural object of that kind rendered by the CAD renderer (40-55%%, like real objects)")
    p.add_argument("--instances", type=int, default=10)
    p.add_argument("--objects", type=int, default=1, help="objects the instances are spread over")
    p.add_argument("--max-batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--embed-repeats", type=int, default=3)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--compile", action="store_true", help="CUDA: also the variant with EstimatorConfig.compile")
    p.add_argument("--oracle-accuracy", action="store_true", help="pose error of the oracle chain instead (CPU)")
    p.add_argument("--oracle-sizes", type=int, nargs="+", default=[224, 420])
    p.add_argument("--oracle-objects", type=int, default=3)
    p.add_argument("--oracle-poses", type=int, default=6)
    args = p.parse_args(argv)
    if args.crop is None:
        args.crop = 112 if args.small else 420
    if args.small and args.device == "cpu":
        args.repeats, args.warmup = min(args.repeats, 3), min(args.warmup, 1)
    if args.oracle_accuracy:
        res = bench_oracle_accuracy(args)
        print_oracle(res)
    else:
        with torch.inference_mode():
            res = bench_latency(args)
        print_latency(res)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
