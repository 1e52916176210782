"""Benchmark of opformer_mf.bop scoring: BOP19 (VSD + MSSD + MSPD) and BOP24 (MSSD + MSPD) on a synthetic set.

Builds a BOP dataset of 1000 images x 5 objects on disk (sphere world: icosphere models_eval, depth PNGs, GT,
GT info, targets), writes noisy estimates (plus false positives for BOP24) and times `evaluate`.

Depth renderers for VSD:
  --renderer sphere  analytic sphere renderer (fast; its cost is counted in the VSD time)
  --renderer gl      opformer_mf.templates.renderer.Renderer(w, h).render(mesh, K, poses[B,4,4]).depth on the
                     models_eval meshes (needs that module)

    python benchmarks/bench_bop_scoring.py --images 1000 --objects 5
    taskset -c 0,1 python benchmarks/bench_bop_scoring.py   # two cores, as the target budget assumes
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from opformer_mf.bop.analytic import SphereRenderer, write_sphere_dataset
from opformer_mf.bop.dataset import BopDataset
from opformer_mf.bop.evaluate import evaluate, format_table
from opformer_mf.bop.results import PoseEstimates, write_pose_csv
from opformer_mf.bop.symmetry import symmetry_transformations


def GLDepthRenderer(dataset_root: Path):
    from opformer_mf.templates.bop_depth import DatasetDepthRenderer

    return DatasetDepthRenderer(dataset_root)


def make_estimates(world, rng, fp_per_image: int, dup_prob: float) -> list[dict]:
    recs = []
    for s, ims in world.scene_gt.items():
        for im, gts in ims.items():
            t_im = float(rng.uniform(0.05, 0.5))
            for g in gts:
                R = Rotation.from_rotvec(rng.normal(0, 0.08, 3)).as_matrix() @ g.R
                recs.append(dict(scene_id=s, im_id=im, obj_id=g.obj_id, score=float(rng.random()), R=R,
                                 t=g.t + rng.normal(0, [3.0, 3.0, 10.0]), time=t_im))
                if rng.random() < dup_prob:
                    recs.append(dict(scene_id=s, im_id=im, obj_id=g.obj_id, score=float(rng.random() * 0.5), R=g.R,
                                     t=g.t + rng.normal(0, 20.0, 3), time=t_im))
            for _ in range(fp_per_image):
                o = int(rng.choice(sorted(world.radii)))
                z = rng.uniform(600, 1000)
                recs.append(dict(scene_id=s, im_id=im, obj_id=o, score=float(rng.random() * 0.7),
                                 R=Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(),
                                 t=np.array([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.15, 0.15) * z, z]), time=t_im))
    return recs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=1000)
    ap.add_argument("--objects", type=int, default=5)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--subdivisions", type=int, default=4, help="icosphere level of models_eval (4 -> 2562 vertices)")
    ap.add_argument("--renderer", choices=("sphere", "gl"), default="sphere")
    ap.add_argument("--workdir", type=Path, default=None, help="reuse/keep the dataset here (default: temp dir)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    tmp = None
    work = args.workdir
    if work is None:
        tmp = tempfile.mkdtemp(prefix="bench_bop_")
        work = Path(tmp)
    root = work / "spheres"
    radii = {o: float(r) for o, r in zip(range(1, args.objects + 1), np.linspace(25, 65, args.objects))}
    symmetric = {1: "continuous", 2: "discrete"}
    t0 = time.perf_counter()
    world = write_sphere_dataset(root, n_scenes=args.scenes, n_images=args.images // args.scenes, radii=radii,
                                 objects_per_image=args.objects, width=args.width, height=args.height,
                                 subdivisions=args.subdivisions, seed=args.seed, symmetric=symmetric)
    t_data = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed + 1)
    csv19 = work / "bench_spheres-test.csv"
    write_pose_csv(csv19, PoseEstimates.from_records(make_estimates(world, rng, fp_per_image=0, dup_prob=0.0)))
    csv24 = work / "benchdet_spheres-test.csv"
    write_pose_csv(csv24, PoseEstimates.from_records(make_estimates(world, rng, fp_per_image=2, dup_prob=0.2)))
    ds = BopDataset(root)
    n_vert = len(ds.model(1).vertices)
    n_sym = {o: len(symmetry_transformations(info)[0]) for o, info in ds.models_info().items()}
    print(f"dataset: {args.images} images x {args.objects} objects, {args.width}x{args.height}, models_eval "
          f"{n_vert} vertices, symmetry transformations per object {n_sym}; built in {t_data:.1f} s at {root}")

    renderer = SphereRenderer(radii) if args.renderer == "sphere" else GLDepthRenderer(root)
    report = {}
    for task, csv, use_vsd in (("bop19", csv19, True), ("bop24", csv24, False)):
        c0, w0 = time.process_time(), time.perf_counter()
        res = evaluate(root, "test", csv, task, use_vsd=use_vsd, depth_renderer=renderer)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        print(format_table(res))
        print(f"{task}: wall {wall:.2f} s, process CPU {cpu:.2f} s, "
              f"stages {json.dumps({k: round(v, 2) for k, v in res['timing'].items()})}")
        report[task] = {"wall_s": wall, "cpu_s": cpu, "timing": res["timing"],
                        "n_estimates": res["n_estimates_evaluated"],
                        "score": res.get("bop19_average_recall", res.get("bop24_mAP"))}
    print(json.dumps(report, indent=1))
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
