"""Throughput of the synthetic BOP test-set generator (opformer_mf/synthetic/bop_synth.py).

    python benchmarks/make_bop_synth.py --images 1000 --objects 5            # 640x480, 10 procedural objects
    python benchmarks/make_bop_synth.py --images 100 --profile               # where the time goes (cProfile)

Prints the GL renderer (check it is the GPU, not llvmpipe), seconds per image, and dataset statistics read back with
opformer_mf.bop (instances, occlusion, truncation, targets, detections).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import shutil
import time
from pathlib import Path

import numpy as np

from opformer_mf.bop.dataset import BopDataset
from opformer_mf.bop.results import read_detections_json
from opformer_mf.synthetic.bop_synth import make_bop_synth, procedural_meshes
from opformer_mf.templates.renderer import Renderer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=1000)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--objects", type=int, default=5, help="objects per image (fixed)")
    ap.add_argument("--n-meshes", type=int, default=10, help="procedural objects in the dataset")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--write-workers", type=int, default=4)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bop_synth_bench"))
    ap.add_argument("--profile", action="store_true", help="run under cProfile and print the top functions")
    ap.add_argument("--keep", action="store_true", help="keep the dataset")
    args = ap.parse_args()

    t = time.perf_counter()
    meshes = procedural_meshes(args.n_meshes, seed=0)
    print(f"{len(meshes)} procedural meshes ({sum(m.num_faces for m in meshes)} faces) in "
          f"{time.perf_counter() - t:.1f} s")
    renderer = Renderer(args.width, args.height)
    print(f"GL: {renderer.gl_renderer} (software: {renderer.software})")
    per_scene = max(1, args.images // args.scenes)
    kw = dict(n_scenes=args.scenes, images_per_scene=per_scene, objects_per_image=args.objects, width=args.width,
              height=args.height, seed=0, overwrite=True, renderer=renderer, progress=False,
              write_workers=args.write_workers)  # fmt: skip
    prof = cProfile.Profile() if args.profile else None
    t = time.perf_counter()
    if prof:
        prof.enable()
    summary = make_bop_synth(meshes, args.out, **kw)
    if prof:
        prof.disable()
    dt = time.perf_counter() - t
    n = summary.n_images
    print(summary)
    print(f"{n} images x {args.objects} objects at {args.width}x{args.height}: {dt:.1f} s, "
          f"{1000 * dt / n:.1f} ms/image, {n / dt:.1f} images/s (write_workers={args.write_workers})")  # fmt: skip
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(25)
        print(s.getvalue())

    ds = BopDataset(args.out)
    fr, trunc, inst = [], 0, 0
    for sid in ds.scene_ids("test"):
        sc = ds.scene("test", sid)
        for infos in sc.gt_infos.values():
            for i in infos:
                inst += 1
                fr.append(i.visib_fract)
                trunc += i.px_count_all > i.px_count_valid
    fr = np.array(fr)
    dets = read_detections_json(summary.detections_path)
    print(f"read back: {inst} instances, visib_fract mean {fr.mean():.2f}, < 0.1: {(fr < 0.1).mean():.1%}, "
          f"< 0.9: {(fr < 0.9).mean():.1%}, truncated: {trunc / inst:.1%}; {len(ds.targets_bop19())} bop19 targets; "
          f"{len(dets)} detections ({summary.n_false_positives} FP)")  # fmt: skip
    size = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
    print(f"dataset size {size / 2**20:.0f} MiB")
    renderer.close()
    if not args.keep:
        shutil.rmtree(args.out, ignore_errors=True)


if __name__ == "__main__":
    main()
