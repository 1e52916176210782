"""The demo's pose estimate (stage 3 of ``opformer-mf demo``) on more objects and views, for two model files.

    MATCHER=both python benchmarks/demo_cases.py 0 1 2 3 4 5 6 7 8 9 [--prev FILE]

For each seed: ``make_textured_object(seed)``, CAD templates at level 1 and 420 px, and one 640 x 480 image from each
of 3 viewpoints (the object 200-300 px across) with its GT box; prints the rotation / translation error and the
inliers of the shipped model and of ``--prev`` (a second model file) per case.
"""

import argparse
import os

import numpy as np
import torch

from opformer_mf.bop.results import mask_bbox
from opformer_mf.estimator.build import SHIPPED_WEIGHTS, build_estimator
from opformer_mf.estimator.pipeline import EstimatorConfig
from opformer_mf.geometry import look_at, make_K, rotation_angle_deg
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.templates.cad import templates_from_mesh
from opformer_mf.templates.renderer import Renderer

EYES = [np.array([180.0, -420.0, 260.0]), np.array([-300.0, 250.0, 300.0]), np.array([400.0, 200.0, -150.0])]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("seeds", type=int, nargs="+")
    ap.add_argument("--prev", default=None, help="a second model file to compare with the shipped one")
    args = ap.parse_args()
    torch.set_num_threads(1)
    W, H = 640, 480
    K = make_K(600.0, 600.0, (W - 1) / 2, (H - 1) / 2)
    cfg = EstimatorConfig(matcher=os.environ.get("MATCHER", "both"))
    files = {"shipped": SHIPPED_WEIGHTS, **({"prev": args.prev} if args.prev else {})}
    ests = {k: build_estimator(weights=w, device="cpu", config=cfg)[0] for k, w in files.items()}
    ok = dict.fromkeys(ests, 0)
    n = 0
    renderer = Renderer(W, H)
    for seed in args.seeds:
        mesh = make_textured_object(seed=seed)
        cad = templates_from_mesh(mesh, obj_id=1, level=1, size=420)
        for est in ests.values():
            est.add_templates(cad)
        for e_i, eye in enumerate(EYES):
            T_gt = look_at(eye, np.array([15.0, -10.0, 0.0]))
            test = renderer.render(mesh, K, T_gt[None])
            box = [float(x) for x in mask_bbox(test.mask[0])]
            row, n = [], n + 1
            for k, est in ests.items():
                p = est.estimate(test.rgb[0], K, [{"obj_id": 1, "bbox": box}])[0]
                if not p.success:
                    row.append(f"{k}: failed ({p.reason})")
                    continue
                rot, t = rotation_angle_deg(p.R, T_gt[:3, :3]), float(np.linalg.norm(p.t - T_gt[:3, 3]))
                ok[k] += rot < 15.0
                row.append(f"{k}: {rot:5.1f} deg {t:6.1f} mm {p.inliers:3d} inliers")
            print(seed, e_i, " | ".join(row), flush=True)
    renderer.close()
    print(f"{cfg.matcher} matcher, within 15 deg: " + ", ".join(f"{k} {v}/{n}" for k, v in ok.items()))


if __name__ == "__main__":
    main()
