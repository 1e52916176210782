"""A BOP test set made another way (issue 21): evaluation-only objects (synthetic.outside_objects) ray-cast on the
CPU by synthetic.raycast_bop, with its own conventions, lights, backgrounds and sensor noise.

    OMP_NUM_THREADS=1 python benchmarks/make_outside_bop.py --out /tmp/outside10
    python benchmarks/eval_bop.py --dataset /tmp/outside10 --weights estimator/weights/opformer_small.safetensors \\
        --methods model --templates cad --detections gt --level 1 --device cpu --out /tmp/outside10_eval

Prints one line: what was written and how long it took.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from opformer_mf.synthetic.outside_objects import outside_objects
from opformer_mf.synthetic.raycast_bop import make_raycast_bop


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="dataset folder to write")
    ap.add_argument("--objects", type=int, default=10, help="evaluation-only objects in the dataset")
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--images-per-scene", type=int, default=10)
    ap.add_argument("--objects-per-image", type=int, nargs=2, default=(3, 5), metavar=("MIN", "MAX"))
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0, help="seeds the objects and the scenes")
    ap.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    meshes = outside_objects(args.objects, seed=args.seed)
    t_obj = time.perf_counter() - t0
    summary = make_raycast_bop(meshes, args.out, n_scenes=args.scenes, images_per_scene=args.images_per_scene,
                               objects_per_image=tuple(args.objects_per_image), width=args.width, height=args.height,
                               seed=args.seed, overwrite=args.overwrite, progress=True)  # fmt: skip
    print(f"{summary}; objects {t_obj:.1f} s, total {time.perf_counter() - t0:.1f} s "
          f"({summary.seconds / summary.n_images:.2f} s/image)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
