"""Where the estimator's time goes on a GPU: per stage, GPU busy time against host wall time, and the top kernels.

Same model and scene as ``bench_estimator.py`` (ViT-L/14-reg4 + d = 576, random weights, 420 px, 42 templates,
cached embeddings, 10 instances of one object). ``torch.profiler`` records a few ``estimate`` calls with the stage
boundaries synchronised (``sync_timing``), so every kernel that starts inside a stage's host interval belongs to it:

* ``wall``: host time of the stage; ``gpu``: summed kernel time in it; ``kernels``: how many; ``launches``: CUDA
  runtime launch calls. ``gpu`` well under ``wall`` means the stage waits on the host (launches, Python, syncs).
* the top kernels by GPU time, and the top operators by host time.

    python benchmarks/profile_estimator.py --out DIR [--templates composite] [--instances 10]

Writes DIR/profile.json (the per-stage split) and DIR/kernels.txt, DIR/host_ops.txt (profiler tables).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_estimator as be  # noqa: E402  (also puts the package on the path)

import torch  # noqa: E402

from opformer_mf.estimator import pipeline  # noqa: E402

STAGE_FUNCS = {  # stage name -> (object, attribute) wrapped in a profiler range
    "crop_prepare": ("estimator", "_prepare"),
    "crop_warp": ("pipeline", "warp_to_crops"),
    "backbone": ("model", "backbone_features"),
    "adapter": ("model", "adapt"),
    "decoder": ("model", "decode"),
    "matching": ("pipeline", "match_descriptors_batched"),
    "matching_readback": ("batched", "to_numpy"),
    "pnp_device": ("pipeline", "_safe_pnp_batched"),
    "pnp_finish": ("estimator", "_pnp_finish"),
}


def _wrap(owner, attr: str, name: str) -> None:
    fn = getattr(owner, attr)

    def wrapped(*a, **k):
        with torch.profiler.record_function("stage:" + name):
            return fn(*a, **k)

    setattr(owner, attr, wrapped)


def build(args):
    from opformer_mf.estimator.backbone import vit_large_reg4
    from opformer_mf.estimator.model import OPFormer, OPFormerConfig
    from opformer_mf.estimator.pipeline import EstimatorConfig, PoseEstimator

    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    if args.small:  # a CPU smoke run of this script
        import dataclasses

        from opformer_mf.estimator.backbone import vit_tiny_reg4

        cfg = OPFormerConfig(backbone=dataclasses.replace(vit_tiny_reg4(), depth=2), dim=48, heads=2, ffn_hidden=96,
                             encoder_layers=1, image_size=args.crop)  # fmt: skip
    else:
        cfg = OPFormerConfig(backbone=vit_large_reg4(), image_size=args.crop)
    model = OPFormer(cfg).eval().to(dev)
    est = PoseEstimator(model, crop_size=args.crop, config=EstimatorConfig(), device=dev)
    if args.templates == "spheres":
        ts = be.sphere_templates(1, args.crop, 1)
    else:
        from opformer_mf.templates.cad import templates_from_mesh
        from opformer_mf.synthetic.procedural import make_textured_object

        ts = templates_from_mesh(make_textured_object(1, args.templates), obj_id=1, level=1, size=args.crop,
                                 progress=False)  # fmt: skip
    est.add_templates(ts)
    img, K, dets = be.sphere_scene(args.instances, 1)
    return est, model, img, K, dets


def stage_split(trace: dict) -> dict:
    """Per 'stage:*' range: host wall, kernel time and count, launches (kernels / launches matched by interval)."""
    ev = trace["traceEvents"]
    ranges = [e for e in ev if e.get("cat") == "user_annotation" and str(e.get("name", "")).startswith("stage:")]
    kernels = [e for e in ev if e.get("cat") in ("kernel", "gpu_memcpy", "gpu_memset")]
    # cudaLaunchKernel, cudaGraphLaunch and the driver's cuLaunchKernelEx (cuDNN's fused attention launches through
    # it: counting runtime launches alone missed the attention kernels)
    launches = [e for e in ev if e.get("cat") in ("cuda_runtime", "cuda_driver") and "Launch" in str(e.get("name", ""))]
    out: dict = defaultdict(lambda: {"wall_us": 0.0, "gpu_us": 0.0, "kernels": 0, "launches": 0, "calls": 0})
    for r in ranges:
        a, b = r["ts"], r["ts"] + r["dur"]
        s = out[r["name"][6:]]
        s["calls"] += 1
        s["wall_us"] += r["dur"]
        # A launch inside the range; its kernel (correlated by id) is the stage's, wherever it runs.
        ids = {e["args"].get("correlation") for e in launches if a <= e["ts"] <= b}
        for k in kernels:
            if k.get("args", {}).get("correlation") in ids:
                s["gpu_us"] += k["dur"]
                s["kernels"] += 1
        s["launches"] += len(ids)
    return dict(out)


def _time(fn, repeats: int = 10) -> float:
    """Median ms of fn() with CUDA events (after two warm-up calls)."""
    for _ in range(2):
        fn()
    ts = []
    for _ in range(repeats):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        b.synchronize()
        ts.append(a.elapsed_time(b))
    return statistics.median(ts)


def experiments(est, model, img, K, dets) -> dict:
    """Variants of the three large stages, timed alone on the crops of the scene (B = its instances)."""
    import copy

    from torch.nn.attention import SDPBackend, sdpa_kernel

    from opformer_mf.estimator.matching import MatchConfig, match_descriptors_batched

    dev = torch.device("cuda")
    entry = est.objects[1]
    emb = entry.embedding
    B, S = len(dets), est.config.crop_size
    x = torch.rand(B, 3, S, S, device=dev)
    grid = model.backbone.check_image_size(S, S)
    amp = lambda: torch.autocast("cuda", dtype=torch.bfloat16)  # noqa: E731
    res: dict = {}
    with torch.no_grad():
        with amp():
            res["backbone_autocast"] = _time(lambda: model.backbone_features(x))
            for name, be_ in [("flash", SDPBackend.FLASH_ATTENTION), ("efficient", SDPBackend.EFFICIENT_ATTENTION),
                              ("cudnn", SDPBackend.CUDNN_ATTENTION)]:  # fmt: skip
                try:
                    with sdpa_kernel([be_]):
                        res[f"backbone_autocast_{name}"] = _time(lambda: model.backbone_features(x))
                        tokens = model.adapt(model.backbone_features(x), grid)
                        res[f"decoder_{name}"] = _time(lambda: model.decode(tokens, grid, emb))
                except Exception as e:  # a backend that does not take these shapes
                    res[f"{name}_error"] = f"{type(e).__name__}: {str(e)[:200]}"
            res["backbone_no_layers"] = _time(lambda: model.backbone.forward_layers(x, layers=[23]))
            feats = model.backbone_features(x)
            res["adapter"] = _time(lambda: model.adapt(feats, grid))
            tokens = model.adapt(feats, grid)
            res["decoder_autocast"] = _time(lambda: model.decode(tokens, grid, emb))
            # Launch overhead of the decoder: the same work replayed as one CUDA graph.
            try:
                s = torch.cuda.Stream()
                s.wait_stream(torch.cuda.current_stream())
                with torch.cuda.stream(s):
                    for _ in range(2):
                        model.decode(tokens, grid, emb)
                torch.cuda.current_stream().wait_stream(s)
                g = torch.cuda.CUDAGraph()
                with torch.cuda.graph(g):
                    model.decode(tokens, grid, emb)
                res["decoder_graph"] = _time(g.replay)
                del g
            except Exception as e:
                res["decoder_graph_error"] = f"{type(e).__name__}: {str(e)[:200]}"
        bb = copy.deepcopy(model.backbone).to(torch.bfloat16)
        xb = x.to(torch.bfloat16)
        res["backbone_bf16_weights"] = _time(lambda: bb.forward_layers(xb, norm=True))
        del bb
        with amp():
            desc = model.decode(tokens, grid, emb)
        test_fg = torch.ones(B, grid[0] * grid[1], dtype=torch.bool, device=dev)
        f = lambda cfg: lambda: match_descriptors_batched(desc.image, desc.templates, entry.template_fg,  # noqa: E731
                                                          entry.n_templates, entry.neighbours, test_fg, cfg)
        res["matching"] = _time(f(MatchConfig()))
        res["matching_one_chunk"] = _time(f(MatchConfig(max_sim_elements=2**31)))
        res["decoder_output_bytes"] = int(desc.image.numel() * 4 + desc.templates.numel() * 4)
    print("experiments (ms):", json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in res.items()},
                                          indent=1))  # fmt: skip
    return res


def compiled(model, S: int, B: int, emb, compile_parts: list[str]) -> dict:
    """torch.compile of whole stages on the scene's batch: what inductor's fusion gives, and its compile time."""
    import time

    dev = torch.device("cuda")
    x = torch.rand(B, 3, S, S, device=dev)
    grid = model.backbone.check_image_size(S, S)
    amp = lambda: torch.autocast("cuda", dtype=torch.bfloat16)  # noqa: E731
    res: dict = {}
    with torch.no_grad(), amp():
        tokens = model.adapt(model.backbone_features(x), grid)
        for name in compile_parts:
            try:
                t0 = time.perf_counter()
                with torch.no_grad(), amp():
                    if name == "backbone":
                        fn = torch.compile(model.backbone.forward_layers)
                        run = lambda: fn(x)  # noqa: E731
                    elif name == "decoder":
                        fn = torch.compile(model.decode)
                        run = lambda: fn(tokens, grid, emb)  # noqa: E731
                    run()
                    torch.cuda.synchronize()
                    res[f"compile_{name}_s"] = time.perf_counter() - t0
                    res[f"{name}_compiled"] = _time(run)
            except Exception as e:
                res[f"compile_{name}_error"] = f"{type(e).__name__}: {str(e)[:300]}"
    print("compiled (ms, s):", json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in res.items()}))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--templates", default="composite", choices=["spheres", "composite", "box", "torus"])
    p.add_argument("--instances", type=int, default=10)
    p.add_argument("--crop", type=int, default=420)
    p.add_argument("--calls", type=int, default=3, help="estimate() calls recorded")
    p.add_argument("--compile", nargs="*", default=[], choices=["backbone", "decoder"],
                   help="with --experiments: also time these stages through torch.compile")
    p.add_argument("--small", action="store_true", help="tiny ViT (use with --crop 112): a CPU smoke run")
    p.add_argument("--experiments", action="store_true", help="also time variants of backbone, decoder, matching")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    est, model, img, K, dets = build(args)
    for _ in range(3):
        est.estimate(img, K, dets)
    walls = []
    for _ in range(10):
        est.estimate(img, K, dets)
        walls.append(dict(est.last_timings))
    med = {k: statistics.median(w[k] for w in walls) * 1e3 for k in walls[0]}
    print("stage medians (ms, sync_timing):", {k: round(v, 2) for k, v in med.items()})

    exp = experiments(est, model, img, K, dets) if args.experiments else {}
    originals = {n: getattr(model, n) for n in ("backbone_features", "adapt", "decode")}
    from opformer_mf.estimator.matching import BatchedMatches

    owners = {"estimator": est, "model": model, "pipeline": pipeline, "batched": BatchedMatches}
    for name, (o, attr) in STAGE_FUNCS.items():
        _wrap(owners[o], attr, name)
    est.estimate(img, K, dets)  # warm the wrapped path
    acts = [torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA]
    if not torch.cuda.is_available():
        acts = acts[:1]
    with torch.profiler.profile(activities=acts) as prof:
        for _ in range(args.calls):
            with torch.profiler.record_function("stage:estimate"):
                est.estimate(img, K, dets)
    tpath = args.out / "trace.json"
    prof.export_chrome_trace(str(tpath))
    split = stage_split(json.loads(tpath.read_text()))
    tpath.unlink()  # tens of MB: the split and the tables below are what we keep
    n = args.calls
    print(f"{'stage':<18}{'wall ms':>9}{'gpu ms':>9}{'kernels':>9}{'launches':>9}")
    for name in ["estimate", *STAGE_FUNCS]:
        s = split.get(name)
        if s:
            print(f"{name:<18}{s['wall_us'] / n / 1e3:9.2f}{s['gpu_us'] / n / 1e3:9.2f}{s['kernels'] / n:9.0f}"
                  f"{s['launches'] / n:9.0f}")  # fmt: skip
    ka = prof.key_averages()
    (args.out / "kernels.txt").write_text(ka.table(sort_by="self_cuda_time_total", row_limit=45,
                                                   max_name_column_width=70))  # fmt: skip
    (args.out / "host_ops.txt").write_text(ka.table(sort_by="self_cpu_time_total", row_limit=45,
                                                    max_name_column_width=70))  # fmt: skip
    print(ka.table(sort_by="self_cuda_time_total", row_limit=25, max_name_column_width=60))
    for n, f in originals.items():
        setattr(model, n, f)
    comp = compiled(model, args.crop, len(dets), est.objects[1].embedding, args.compile) if args.compile else {}
    (args.out / "profile.json").write_text(json.dumps({"medians_ms": med, "split_per_call": {
        k: {kk: (vv / n if kk != "calls" else vv) for kk, vv in v.items()} for k, v in split.items()},
        "experiments_ms": exp, "compiled": comp,
        "device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu", "torch": torch.__version__},
        indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
