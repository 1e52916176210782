"""The training loader alone: batches per second of the DataLoader that ``train`` builds, at several worker counts.

    python benchmarks/bench_loader.py --data TRAIN_DATA --workers 4 12 [--batch 32 --seconds 15] [--out OUT]

Compare its rate with the steps per second of a training run on the same data: if they match, training waits on
the loader, and a larger network costs no training time (the loader, not the GPU, sets the pace). Batches are
pinned and copied to the device as in training when CUDA is there. Each worker count gets a warm-up of
``--warmup`` batches before the clock starts (workers start, shards are read into the page cache).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="training-data folder (train_data CLI)")
    ap.add_argument("--workers", type=int, nargs="+", default=[4, 12], help="DataLoader worker counts to time")
    ap.add_argument("--batch", type=int, default=32, help="samples per batch (train's --batch)")
    ap.add_argument("--templates-per-step", type=int, default=8, help="templates per sample (train's K)")
    ap.add_argument("--seconds", type=float, default=15.0, help="timed seconds per worker count")
    ap.add_argument("--warmup", type=int, default=10, help="batches before the clock starts")
    ap.add_argument("--out", type=Path, default=None, help="folder for bench_loader.json")
    args = ap.parse_args()

    from opformer_mf.estimator.training.config import TrainConfig
    from opformer_mf.estimator.training.loop import _make_loader

    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    rows = []
    for w in args.workers:
        cfg = TrainConfig(data=str(args.data), batch=args.batch, templates_per_step=args.templates_per_step,
                          workers=w)  # fmt: skip
        loader, _ = _make_loader(cfg, seed=0, device=dev)
        it = iter(loader)
        t_start = time.perf_counter()
        for _ in range(args.warmup):
            next(it)
        first = time.perf_counter() - t_start
        n, nbytes, t0 = 0, 0, time.perf_counter()
        while time.perf_counter() - t0 < args.seconds:
            batch = next(it)
            batch = {k: v.to(dev, non_blocking=True) for k, v in batch.items()}
            nbytes += sum(v.numel() * v.element_size() for v in batch.values())
            n += 1
        if dev.type == "cuda":
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
        del it, loader
        rows.append({"workers": w, "batches_per_s": n / dt, "samples_per_s": n * args.batch / dt,
                     "MB_per_batch": nbytes / n / 2**20, "warmup_s": first})  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    env = {"device": torch.cuda.get_device_name() if dev.type == "cuda" else "cpu", "torch": torch.__version__,
           "cpus": len(__import__("os").sched_getaffinity(0))}  # fmt: skip
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench_loader.json").write_text(json.dumps({"env": env, "args": vars(args) | {"data": str(args.data),
                                                                "out": str(args.out)}, "rows": rows}, indent=1))
    print(f"loader on {env['device']} ({env['cpus']} CPUs): "
          + ", ".join(f"{r['workers']} workers {r['batches_per_s']:.1f} batches/s" for r in rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
