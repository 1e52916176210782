"""Whole-run time of `opformer-mf bop run` on a generated BOP dataset, and where it goes.

    # the issue's GPU figure: 5 objects, 100 test images (5 scenes x 20) at 640x480, model-free track, fast preset
    python benchmarks/bench_bop_run.py --out /tmp/bench_bop_run
    # the test suite's dataset on the CPU (2 objects, 4 images at 160x120, tiny NeRF of 60 steps)
    python benchmarks/bench_bop_run.py --out /tmp/bench_bop_run_cpu --test-dataset --device cpu

The dataset is generated once into OUT/dataset (``make_bop_synth`` + synthetic ``onboarding_static`` folders) and
reused; each run goes to a fresh OUT/run_{track}_{task} (``--resume`` keeps it, to time a resumed run). Prints the
time table and writes OUT/bench_{track}_{task}.json (summary, settings, host, commit).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import shutil
import subprocess
import time
from pathlib import Path

TEST_DATASET = dict(objects=2, scenes=1, images_per_scene=4, width=160, height=120, onboarding_views=8,
                    onboarding_size=64, preset="tiny", steps=60, level=0, size=56)  # fmt: skip


def make_dataset(root: Path, args) -> float:
    """Generate the dataset unless it is there; returns the seconds it took (0 when reused)."""
    from opformer_mf.synthetic.bop_onboarding import add_onboarding_static
    from opformer_mf.synthetic.bop_synth import make_bop_synth, procedural_meshes

    if (root / "onboarding_static").is_dir() and (root / "bop_synth.json").is_file():
        return 0.0
    t0 = time.perf_counter()
    meshes = procedural_meshes(args.objects, seed=args.seed, texture_size=256 if args.width >= 320 else 64)
    make_bop_synth(meshes, root, n_scenes=args.scenes, images_per_scene=args.images_per_scene,
                   objects_per_image=(min(3, args.objects), min(5, 2 * args.objects)), width=args.width,
                   height=args.height, seed=args.seed, overwrite=True, progress=False)  # fmt: skip
    add_onboarding_static(root, n_views=args.onboarding_views, size=args.onboarding_size, seed=args.seed)
    return time.perf_counter() - t0


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--test-dataset", action="store_true", help="the test suite's small dataset and CPU settings")
    ap.add_argument("--objects", type=int, default=5)
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--images-per-scene", type=int, default=20)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--onboarding-views", type=int, default=24, help="views per side (up, down) of each object")
    ap.add_argument("--onboarding-size", type=int, default=256, help="onboarding image side in px")
    ap.add_argument("--track", choices=["static", "models"], default="static")
    ap.add_argument("--task", choices=["localization", "detection"], default="localization")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--weights", type=Path, default=None, help="model file (default: the shipped one)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--no-vsd", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true", help="keep an existing run folder (times a resumed run)")
    args = ap.parse_args()
    if args.test_dataset:
        for k, v in TEST_DATASET.items():
            setattr(args, k, v)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    import torch

    from opformer_mf.workflows.bop_run import BopRunConfig, run_bop
    from opformer_mf.workflows.bop_run.report import format_time_table

    ds = args.out / "dataset"
    t_gen = make_dataset(ds, args)
    run_dir = args.out / f"run_{args.track}_{args.task}"
    if run_dir.exists() and not args.resume:
        shutil.rmtree(run_dir)
    cfg = BopRunConfig(ds, run_dir, task=args.task, onboarding=args.track, preset=args.preset, nerf_steps=args.steps,
                       level=args.level, template_size=args.size, weights=args.weights, device=args.device,
                       use_vsd=not args.no_vsd, progress=False)  # fmt: skip
    t0 = time.perf_counter()
    s = run_bop(cfg)
    wall = time.perf_counter() - t0
    print(format_time_table(s["times"]))
    sc = s["scores"] or {}
    made = f"generated in {t_gen:.1f} s" if t_gen else "reused"
    print(f"dataset: {args.objects} objects, {s['images']} images ({made})"
          f"; run wall {wall:.1f} s on {s['device']}; {s['rows']} poses; scores "
          + ", ".join(f"{k} {v:.4f}" for k, v in sc.items() if isinstance(v, float)))  # fmt: skip
    dev = torch.cuda.get_device_name() if s["device"].startswith("cuda") else platform.processor() or "cpu"
    report = {"date": time.strftime("%Y-%m-%d"), "commit": _commit(), "device": dev, "wall_s": wall,
              "settings": {k: str(v) for k, v in vars(args).items()}, "summary": s}  # fmt: skip
    out = args.out / f"bench_{args.track}_{args.task}.json"
    out.write_text(json.dumps(report, indent=1))
    print(f"report: {out}")


if __name__ == "__main__":
    main()
