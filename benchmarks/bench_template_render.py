"""Templates from a trained NeRF: time per template against how many templates one render call marches together.

    python benchmarks/bench_template_render.py --nerf ONBOARD_OUT/nerf/nerf.pt [--level 2 --size 420] --out OUT

For each stack size k (templates per ``NerfModel.render_tensors`` call, one chunk of k * size^2 rays) it renders the
icosphere's templates, checks that the depth equals the one-template-per-call render, and reports seconds per
template and peak device memory (JSON to OUT/bench_template_render.json). ``templates_from_nerf`` stacks as many
templates as fit in the model's ``render_chunk_rays``; this measures whether a larger chunk would pay.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nerf", type=Path, required=True, help="a trained NeRF (onboarding's nerf/nerf.pt)")
    ap.add_argument("--out", type=Path, required=True, help="folder for bench_template_render.json")
    ap.add_argument("--level", type=int, default=2, help="icosphere level of the templates (2: 162 views)")
    ap.add_argument("--size", type=int, default=420, help="template size (px)")
    ap.add_argument("--stacks", type=int, nargs="+", default=[1, 2, 4, 8], help="templates per render call")
    ap.add_argument("--device", default="auto")
    args = ap.parse_args()

    from opformer_mf.files import atomic_write_json
    from opformer_mf.nerf import NerfModel
    from opformer_mf.templates.views import template_cameras

    model = NerfModel.load(args.nerf, device=args.device)
    frame = model.estimate_object_frame()
    K, poses, _ = template_cameras(frame, args.level, args.size)
    dev, px = model.device, args.size * args.size

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    ref, rows = None, []
    for rep in range(2):  # the first pass also compiles / warms the allocator; the second is reported
        for k in args.stacks:
            if dev.type == "cuda":
                torch.cuda.reset_peak_memory_stats(dev)
            sync()
            t0 = time.perf_counter()
            depth = []
            for s in range(0, len(poses), k):
                r = model.render_tensors(K, poses[s : s + k], args.size, args.size, chunk_rays=k * px, surface="median")
                depth.append(r["depth"].cpu().numpy())
            sync()
            dt = time.perf_counter() - t0
            d = np.concatenate(depth)
            ref = d if ref is None else ref
            if rep == 1:
                rows.append({"stack": k, "seconds": dt, "ms_per_template": 1e3 * dt / len(poses),
                             "peak_gb": torch.cuda.max_memory_allocated(dev) / 2**30 if dev.type == "cuda" else None,
                             "depth_max_diff_mm": float(np.abs(d - ref).max()),
                             "mask_differs": int(((d > 0) != (ref > 0)).sum())})  # fmt: skip
                print(json.dumps(rows[-1]))
    env = {"device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu", "torch": torch.__version__}
    args.out.mkdir(parents=True, exist_ok=True)
    res = {"env": env, "templates": len(poses), "size": args.size, "rows": rows}
    atomic_write_json(args.out / "bench_template_render.json", res)
    best = min(rows, key=lambda r: r["seconds"])
    print(f"{len(poses)} templates at {args.size} px on {env['device']}: "
          + ", ".join(f"stack {r['stack']} {r['seconds']:.2f} s" for r in rows) + f"; fastest stack {best['stack']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
