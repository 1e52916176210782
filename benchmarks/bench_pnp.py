"""PnP latency and accuracy: OpenCV solvePnPRansac + SQPnP (estimator/pnp.py) vs the batched torch RANSAC
(estimator/pnp_batched.py: P3P + 4th point, MSAC, LM), one image of instances x kept templates at a time.

Workloads (``--instances`` x ``--templates`` problems, 40 % / 60 % outliers uniform over a 420 px crop, PnPConfig
defaults: 800 iterations, 14 px, confidence 0.99, refine):

* ``trained``: 300 matches per template, 60 % inliers, 1 px noise (a trained model; adaptive stop after ~30 draws)
* ``random_weights``: 80 matches per template, 8 % inliers (what the untrained network of bench_estimator.py gives:
  every RANSAC runs all 800 iterations, the worst case)
* ``planar``: 200 matches on one face of a box tilted 20-70 deg from facing the camera, 50 % inliers, 1 px noise
  (every 6-point DLT sample is degenerate here; P3P is not)

OpenCV runs the problems in a thread pool of ``--workers`` threads, as the estimator does; torch solves all
problems of the image in one call on each ``--device``, for each ``--round-size`` ("auto" is the estimator's; on CUDA
"100,700" lets easy problems stop after 100 hypotheses at the price of a second round).
Timing: median / p90 of ``--repeats`` calls after a warm-up, wall clock around the whole call (the torch call ends
with its device -> host copy, so it is synchronised; a ``torch.cuda.synchronize`` is added anyway). On CUDA also the
host syncs of one call (``torch.cuda.set_sync_debug_mode``) and its ATen op count (the launch-bound cost).

    python benchmarks/bench_pnp.py                             # CUDA if present (else CPU), all workloads
    python benchmarks/bench_pnp.py --device cpu --repeats 3 --workloads trained
    python benchmarks/bench_pnp.py --json out.json
    python benchmarks/bench_pnp.py --kernels torch triton --round-size auto   # the Triton kernels vs their twin
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path


def _bootstrap() -> None:
    """Use the installed package (``opformer_mf`` on the path, as on the GPU machine after device_setup.sh); only
    without one fall back to this checkout (setuptools maps its top-level folders under ``opformer_mf``)."""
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

import opformer_mf  # noqa: E402
from opformer_mf.estimator.pnp import PnPConfig, solve_pnp_ransac  # noqa: E402
from opformer_mf.estimator.pnp_batched import solve_pnp_ransac_batched  # noqa: E402
from opformer_mf.geometry import make_K  # noqa: E402

K = make_K(600.0, 600.0, 209.5, 209.5)  # a 420 px crop camera
WORKLOADS = {  # points per problem, inlier ratio, noise px, planar
    "trained": (300, 0.6, 1.0, False),
    "random_weights": (80, 0.08, 1.0, False),
    "planar": (200, 0.5, 1.0, True),
}


def make_problems(instances: int, templates: int, points: int, inlier_ratio: float, noise: float, planar: bool,
                  seed: int = 0) -> tuple[list, list]:  # fmt: skip
    """instances x templates problems (X [n, 3] mm, uv [n, 2] px, K) and each one's GT (R, t)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    probs, gts = [], []
    for i in range(instances):
        if planar:
            tilt, az = np.radians(rng.uniform(20, 70)), rng.uniform(0, 2 * np.pi)
            spin = Rotation.from_rotvec([0, 0, rng.uniform(0, 2 * np.pi)]).as_matrix()
            R = Rotation.from_rotvec(tilt * np.array([np.cos(az), np.sin(az), 0])).as_matrix() @ spin @ np.diag(
                [1.0, -1.0, -1.0])  # fmt: skip
        else:
            R = Rotation.random(random_state=seed + i).as_matrix()
        t = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(450, 700)])
        for _ in range(templates):
            X = rng.uniform(-70, 70, (points, 3))
            if planar:
                X[:, 2] = 0.0
            cam = X @ R.T + t
            uv = (cam @ K.T)[:, :2] / cam[:, 2:3] + rng.normal(0, noise, (points, 2))
            bad = rng.random(points) >= inlier_ratio
            uv[bad] = rng.uniform(0, 420, (int(bad.sum()), 2))
            probs.append((X, uv, K))
            gts.append((R, t))
    return probs, gts


def _time(fn, repeats: int, sync=lambda: None) -> tuple[dict, object]:
    out = fn()  # warm-up
    sync()
    ts = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        out = fn()
        sync()
        ts.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(ts), "p90_s": float(np.percentile(ts, 90)), "min_s": min(ts)}, out


def _accuracy(results, gts) -> dict:
    rot, rel_t = [], []
    for r, (R, t) in zip(results, gts):
        if r.success:
            rot.append(float(np.degrees(np.arccos(np.clip((np.trace(R.T @ r.R) - 1) / 2, -1, 1)))))
            rel_t.append(float(np.linalg.norm(r.t - t) / t[2]))
    return {"solved": len(rot), "problems": len(results), "median_rot_deg": float(np.median(rot)) if rot else None,
            "max_rot_deg": max(rot, default=None), "max_rel_t": max(rel_t, default=None)}  # fmt: skip


def _agreement(res, ref, probs) -> dict:
    """Inlier-set agreement (fraction of points classified alike) and rotation difference vs the OpenCV results."""
    agree, drot = [], []
    for a, b, (X, _, _) in zip(res, ref, probs):
        ia, ib = np.zeros(len(X), bool), np.zeros(len(X), bool)
        ia[a.inliers], ib[b.inliers] = True, True
        agree.append(float((ia == ib).mean()))
        if a.success and b.success:
            drot.append(float(np.degrees(np.arccos(np.clip((np.trace(a.R.T @ b.R) - 1) / 2, -1, 1)))))
    return {"min_inlier_agreement": min(agree), "max_rot_diff_vs_opencv_deg": max(drot, default=None)}


def count_host_syncs(fn) -> int | None:
    """Host syncs of one call on CUDA (torch.cuda.set_sync_debug_mode warnings); None off CUDA."""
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


def count_ops(fn) -> int:
    """ATen ops of one call (kernels + views): on a GPU each costs a few microseconds of launch."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class _Count(TorchDispatchMode):
        n = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            _Count.n += 1
            return func(*args, **(kwargs or {}))

    with _Count():
        fn()
    return _Count.n


def run(args) -> dict:
    from concurrent.futures import ThreadPoolExecutor

    devices = args.device or (["cuda"] if torch.cuda.is_available() else ["cpu"])
    cfg = PnPConfig()
    out: dict = {
        "host": platform.node(), "torch": torch.__version__, "package": str(Path(opformer_mf.__file__).parent),
        "cpu_threads": torch.get_num_threads(), "opencv_workers": args.workers,
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "instances": args.instances, "templates": args.templates, "repeats": args.repeats, "workloads": {},
    }  # fmt: skip
    pool = ThreadPoolExecutor(max_workers=args.workers)
    try:
        for wl in args.workloads:
            points, ratio, noise, planar = WORKLOADS[wl]
            probs, gts = make_problems(args.instances, args.templates, points, ratio, noise, planar)
            rows = []
            timing, ref = _time(lambda: list(pool.map(lambda p: solve_pnp_ransac(*p, cfg), probs)), args.repeats)
            rows.append({"backend": "opencv", "where": f"{args.workers} threads", **timing, **_accuracy(ref, gts)})
            for d in devices:
                dev = torch.device(d)
                sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
                where = (torch.cuda.get_device_name(dev) if dev.type == "cuda"
                         else f"cpu, {torch.get_num_threads()} threads")  # fmt: skip
                # on CUDA, one round runs as a CUDA graph by default: time it eagerly too
                variants = [(rs, g, k) for k in args.kernels for rs in args.round_size
                            for g in ((False, None) if dev.type == "cuda" and rs in ("auto", "all") else (None,))]
                for rs, graph, kern in variants:
                    rsv = None if rs == "all" else (rs if rs == "auto" else [int(v) for v in rs.split(",")])
                    fn = lambda: solve_pnp_ransac_batched(probs, cfg, dev, round_size=rsv, cuda_graph=graph,  # noqa: E731
                                                          kernels=kern)  # fmt: skip
                    t0 = time.perf_counter()
                    fn()
                    sync()
                    first_s = time.perf_counter() - t0  # with a graph: its capture
                    timing, res = _time(fn, args.repeats, sync)
                    one_round_cuda = dev.type == "cuda" and rs in ("auto", "all")
                    label = f"{rs}, eager" if graph is False else (f"{rs}, graph" if one_round_cuda else rs)
                    row = {"backend": f"torch ({kern} kernels)", "where": where, "round_size": label,
                           "first_call_s": first_s, **timing, **_accuracy(res, gts), **_agreement(res, ref, probs),
                           "aten_ops": count_ops(fn)}  # fmt: skip
                    if dev.type == "cuda":
                        row["host_syncs"] = count_host_syncs(fn)
                    rows.append(row)
            out["workloads"][wl] = {"points": points, "inlier_ratio": ratio, "noise_px": noise, "planar": planar,
                                    "rows": rows}  # fmt: skip
    finally:
        pool.shutdown()
    return out


def print_table(r: dict) -> None:
    n = r["instances"]
    print(f"PnP of one image: {n} instances x {r['templates']} templates; median (p90) of {r['repeats']} calls; "
          f"package {r['package']}; GPU {r['gpu']}")
    print("| workload | backend | where | rounds | ms / image | ms / instance | solved | median / max rot err (deg) "
          "| max rot diff vs OpenCV (deg) | inlier agreement | host syncs | ATen ops |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    f = lambda v, fmt: "-" if v is None else format(v, fmt)  # noqa: E731
    for wl, w in r["workloads"].items():
        for row in w["rows"]:
            ms = row["median_s"] * 1e3
            agree = row.get("min_inlier_agreement")
            print(f"| {wl} | {row['backend']} | {row['where']} | {row.get('round_size', '-')} | {ms:.1f} "
                  f"({row['p90_s'] * 1e3:.1f}) | {ms / n:.2f} | {row['solved']}/{row['problems']} | "
                  f"{f(row['median_rot_deg'], '.2f')} / {f(row['max_rot_deg'], '.2f')} | "
                  f"{f(row.get('max_rot_diff_vs_opencv_deg'), '.3f')} | {'-' if agree is None else f'{agree:.1%}'} | "
                  f"{f(row.get('host_syncs'), 'd')} | {f(row.get('aten_ops'), 'd')} |")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--instances", type=int, default=10)
    ap.add_argument("--templates", type=int, default=7)
    ap.add_argument("--workloads", nargs="+", default=list(WORKLOADS), choices=list(WORKLOADS))
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--device", action="append", help="torch device(s) (repeatable); default cuda if present, else cpu")
    ap.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1), help="OpenCV thread pool")
    ap.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    ap.add_argument("--round-size", nargs="+", default=["auto", "100,700", "100"],
                    help="adaptive-stop rounds of the torch solver, one row each: auto (the estimator's: one round "
                         "on CUDA, 100s on the CPU) | all | N (rounds of N) | N,M,... (these, the last repeated)")
    ap.add_argument("--kernels", nargs="+", default=["auto"], choices=["auto", "torch", "triton"],
                    help="the batched solver's kernels, one set of rows each: auto (Triton on CUDA where installed) | "
                         "torch (tensor ops) | triton (estimator/_triton_pnp.py; CUDA, or the CPU interpreter)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    res = run(args)
    print_table(res)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.json.with_suffix(args.json.suffix + ".tmp")
        tmp.write_text(json.dumps(res, indent=1))
        tmp.replace(args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
