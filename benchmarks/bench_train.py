"""Training throughput (samples/s) and training-data generation throughput on the current device.

    python benchmarks/bench_train.py                      # small preset, 224 px, K = 8, batch 8, auto device
    python benchmarks/bench_train.py --preset tiny --size 112 --batch 4 --templates 4 --device cpu
    python benchmarks/bench_train.py --data DIR           # also time the real DataLoader on a data folder
    python benchmarks/bench_train.py --skip gen train --data DIR --loader-workers 12 6   # the loader alone
    python benchmarks/bench_train.py --skip gen --profile 10 [--data DIR]   # per-stage times of 10 steps

What is timed:

* ``gen``: ``SceneGenerator.samples`` (scene render for visibility + one crop render per sample, NOCS, background)
  over ``--gen-images`` scenes of procedural objects, after a warm-up scene; and ``templates_from_mesh`` of one object
  at icosphere level 2 (162 views). EGL: llvmpipe on a CPU machine, the NVIDIA driver on a GPU one.
* ``train``: full optimizer steps (backbone + adapter on B x (K + 1) images, batched encoder + decoder on the
  foreground template patches (``--no-pack``: on all of them), batched loss on the output layers, backward, AdamW;
  no host sync inside the timed loop) on synthetic batches already on the device, after 2 warm-up steps; bf16
  autocast on CUDA. Also the peak GPU memory.
* ``loader`` (with ``--data``): batches/s of the DataLoader ``train`` builds (``ShardedTrainingSet``, pinned, copied
  to the device) alone, per worker count (``--loader-workers 12 6``), against which the training step rate tells
  whether training waits on its data.
* ``--profile N``: N more steps, each stage timed with a device sync at its end (so their sum exceeds the unprofiled
  step time, which overlaps them): data wait (``next`` on the DataLoader of ``--data``, pinned memory on CUDA; without
  ``--data`` a prepared CPU batch), h2d (non-blocking copies), forward (backbone + encoder + decoder + targets), loss,
  backward, optimizer (zero_grad + clip + AdamW). ``--profile-ops`` adds a torch.profiler table of one step.

Prints one table and a final JSON line (for logs).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def synthetic_batch(b: int, k: int, size: int, device: torch.device, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch shaped like ShardedTrainingSet's: points in a 100 mm cube, 60% foreground, tol 8 mm."""
    from opformer_mf.estimator.model import pack_template_patches

    g = torch.Generator().manual_seed(seed)
    p = (size // 14) ** 2
    batch = {
        "image": torch.randint(0, 256, (b, size, size, 3), generator=g, dtype=torch.uint8),
        "tmpl_rgb": torch.randint(0, 256, (b, k, size, size, 3), generator=g, dtype=torch.uint8),
        "img_points": torch.rand(b, p, 3, generator=g) * 100,
        "img_valid": torch.rand(b, p, generator=g) < 0.6,
        "tmpl_nocs": torch.rand(b, k, p, 3, generator=g),
        "tmpl_fg": torch.rand(b, k, p, generator=g) < 0.6,
        "tmpl_points": torch.rand(b, k, p, 3, generator=g) * 100,
        "tol": torch.full((b,), 8.0),
    }
    batch["tmpl_valid"] = batch["tmpl_fg"] & (torch.rand(b, k, p, generator=g) < 0.9)
    batch["tmpl_pack"] = pack_template_patches(batch["tmpl_fg"])  # as the training loop adds it
    return {key: v.to(device) for key, v in batch.items()}


def bench_train(preset: str, size: int, batch: int, k: int, steps: int, device: torch.device, amp: bool,
                compile_: bool, loss_layers: str = "each", batched: bool = True, profile: int = 0,
                data_dir: str | None = None, workers: int = 0, profile_ops: bool = False, sync_debug: bool = False,
                pad_heads: bool = True, pack: bool = True) -> dict[str, float]:  # fmt: skip
    from opformer_mf.estimator import model as model_mod
    from opformer_mf.estimator.model import count_parameters
    from opformer_mf.estimator.training.loop import TrainConfig, TrainStep, build_model
    from opformer_mf.estimator.training.state import make_optimizer

    model_mod.PAD_HEADS_ON_CUDA = pad_heads

    cfg = TrainConfig(data="", model_preset=preset, batch=batch, templates_per_step=k, loss_layers=loss_layers)
    model = build_model(cfg, size).to(device).train()
    step = TrainStep(model, cfg, batched=batched)
    if compile_:
        step.embed = torch.compile(step.embed)
    opt = make_optimizer(model, cfg.lr, cfg.weight_decay, cfg.betas)
    data = synthetic_batch(batch, k, size, device)
    if not pack:  # every template patch through the encoder, decoder and loss, as before the packing
        m = data["tmpl_fg"][0].numel()
        data["tmpl_pack"] = torch.arange(m, device=device).expand(batch, m)
    from contextlib import nullcontext

    ctx = (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if amp else nullcontext

    def one() -> torch.Tensor:  # no host sync: the timing syncs once at the end
        with ctx():
            loss, _ = step(data)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        return loss.detach()

    for _ in range(2):
        one()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    _sync(device)
    if sync_debug and device.type == "cuda":  # every host sync inside the timed steps prints a warning with its line
        torch.cuda.set_sync_debug_mode("warn")
    t0 = time.perf_counter()
    for _ in range(steps):
        one()
    if sync_debug and device.type == "cuda":
        torch.cuda.set_sync_debug_mode(0)
    _sync(device)
    dt = (time.perf_counter() - t0) / steps
    out = {"train_step_s": dt, "train_samples_per_s": batch / dt, "params_M": count_parameters(model) / 1e6}
    if device.type == "cuda":
        out["peak_mem_GB"] = torch.cuda.max_memory_allocated(device) / 1e9
    if profile > 0:
        out.update(profile_stages(step, model, opt, ctx, profile, device, batch, k, size, data_dir, workers,
                                  profile_ops))  # fmt: skip
    return out


def profile_stages(step, model, opt, ctx, n: int, device: torch.device, batch: int, k: int, size: int,
                   data_dir: str | None, workers: int, profile_ops: bool) -> dict[str, float]:  # fmt: skip
    """Mean seconds per stage over n steps (device-synchronised stage boundaries); prints a table."""
    from opformer_mf.estimator.model import pack_template_patches
    from opformer_mf.estimator.training.step import check_template_masks

    pin = device.type == "cuda"
    if data_dir:
        it = iter(training_loader(data_dir, batch, k, workers, device))
        next(it)  # worker start-up
        source = lambda: next(it)  # noqa: E731
    else:
        cpu = synthetic_batch(batch, k, size, torch.device("cpu"))
        if pin:
            cpu = {key: v.pin_memory() for key, v in cpu.items()}
        source = lambda: cpu  # noqa: E731
    names = ("data_wait", "h2d", "forward", "loss", "backward", "optimizer")
    tot = dict.fromkeys(names, 0.0)

    def run_step(timed: bool) -> None:
        marks = [time.perf_counter()]

        def mark() -> None:
            if timed:
                _sync(device)
                marks.append(time.perf_counter())

        b = source()
        check_template_masks(b["tmpl_fg"])
        b["tmpl_pack"] = pack_template_patches(b["tmpl_fg"])
        mark()
        b = {key: v.to(device, non_blocking=True) for key, v in b.items()}
        mark()
        with ctx():
            desc = step.describe(b)
            mark()
            loss, _ = step.loss(desc)
        mark()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        mark()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        mark()
        if timed:
            for name, t0, t1 in zip(names, marks, marks[1:]):
                tot[name] += t1 - t0

    for _ in range(n):
        run_step(True)
    res = {f"prof_{name}_s": tot[name] / n for name in names}
    total = sum(res.values())
    print(f"profile: {n} steps, mean per step (stage ends synchronised), total {total * 1e3:.1f} ms = "
          f"{batch / total:.1f} samples/s")  # fmt: skip
    for name in names:
        v = res[f"prof_{name}_s"]
        print(f"  {name:10s} {v * 1e3:9.2f} ms  {100 * v / max(total, 1e-12):5.1f} %")
    if profile_ops:
        from torch.profiler import ProfilerActivity, profile

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
        with profile(activities=acts) as prof:
            run_step(False)
            _sync(device)
        key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
        print(prof.key_averages().table(sort_by=key, row_limit=20))
    return res


def bench_gen(size: int, n_images: int, egl_device: int) -> dict[str, float]:
    from opformer_mf.synthetic.objects import ObjectEntry, load_object_mesh
    from opformer_mf.synthetic.scenes import DataConfig, SceneGenerator
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.templates.renderer import Renderer

    cfg = DataConfig(size=size)
    objs = [ObjectEntry(i, f"p{i}", "procedural", seed=i, diameter_mm=float(80 + 20 * i)) for i in range(8)]
    t0 = time.perf_counter()
    gen = SceneGenerator(objs, cfg, seed=0, egl_device=egl_device)
    for o in objs:
        gen.mesh(o)
    t_setup = time.perf_counter() - t0
    gen.samples()  # warm-up: mesh uploads, occluders, background pool
    n = 0
    t0 = time.perf_counter()
    for i in range(n_images):
        n += len(gen.samples(image_id=i))
    dt = time.perf_counter() - t0
    r = Renderer(size, size, device_index=egl_device)
    mesh = load_object_mesh(objs[0])
    t1 = time.perf_counter()
    templates_from_mesh(mesh, level=2, size=size, renderer=r, progress=False)
    t_tmpl = time.perf_counter() - t1
    gl = gen.gl_renderer
    gen.close()
    r.close()
    return {"gen_images_per_s": n_images / dt, "gen_samples_per_s": n / dt, "gen_setup_s": t_setup,
            "templates_162_s": t_tmpl, "gl": gl}  # fmt: skip


def training_loader(data: str, batch: int, k: int, workers: int, device: torch.device):
    """The DataLoader ``train`` builds on a data folder (the same workers, prefetch and pinning)."""
    from opformer_mf.estimator.training.config import TrainConfig
    from opformer_mf.estimator.training.loop import _make_loader

    cfg = TrainConfig(data=str(data), batch=batch, templates_per_step=k, workers=workers)
    return _make_loader(cfg, seed=0, device=device)[0]


def bench_loader(data: str, batch: int, k: int, workers: list[int], device: torch.device, seconds: float = 10.0,
                 warmup: int = 10) -> dict[str, object]:
    """Batches per second of the training DataLoader alone, per worker count, copied to ``device`` as in training
    (after ``warmup`` batches: workers start, shards enter the page cache). If training runs at this rate, it waits
    on the loader and a larger network costs no training time."""
    rows = []
    for w in workers:
        it = iter(training_loader(data, batch, k, w, device))
        for _ in range(warmup):
            next(it)
        n, nbytes, t0 = 0, 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            b = {key: v.to(device, non_blocking=True) for key, v in next(it).items()}
            nbytes += sum(v.numel() * v.element_size() for v in b.values())
            n += 1
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        dt = time.perf_counter() - t0
        del it
        rows.append({"workers": w, "batches_per_s": n / dt, "samples_per_s": n * batch / dt,
                     "MB_per_batch": nbytes / max(n, 1) / 2**20})  # fmt: skip
        print(f"  loader, {w} workers: {n / dt:.1f} batches/s ({n * batch / dt:.0f} samples/s)", flush=True)
    best = max(rows, key=lambda r: r["samples_per_s"])
    return {"loader_samples_per_s": best["samples_per_s"], "loader": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="small", choices=("tiny", "small", "large"))
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--templates", type=int, default=8, help="K templates per sample")
    p.add_argument("--steps", type=int, default=5, help="timed training steps")
    p.add_argument("--gen-images", type=int, default=10, help="timed scenes")
    p.add_argument("--device", default="auto")
    p.add_argument("--amp", choices=("auto", "bf16", "off"), default="auto")
    p.add_argument("--compile", action="store_true")
    p.add_argument("--loss-layers", choices=("each", "concat", "last"), default="each")
    p.add_argument("--no-batched", action="store_true", help="per-sample encoder / decoder (reference path)")
    p.add_argument("--egl-device", type=int, default=0)
    p.add_argument("--data", default=None, help="data folder: also time the DataLoader")
    p.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1),
                   help="DataLoader workers of the --profile steps' loader")
    p.add_argument("--loader-workers", type=int, nargs="+", default=None,
                   help="with --data: time the training DataLoader alone at these worker counts (default --workers)")
    p.add_argument("--loader-seconds", type=float, default=10.0, help="timed seconds per loader worker count")
    p.add_argument("--skip", nargs="*", default=[], choices=("gen", "train"))
    p.add_argument("--profile", type=int, default=0, metavar="N", help="time the stages of N more training steps "
                   "(data wait, h2d, forward, loss, backward, optimizer); with --data the data come from its loader")
    p.add_argument("--profile-ops", action="store_true", help="with --profile: torch.profiler table of one step")
    p.add_argument("--sync-debug", action="store_true", help="CUDA: warn at every host sync in the timed steps "
                   "(torch.cuda.set_sync_debug_mode); the step should print none")
    p.add_argument("--no-pack", action="store_true", help="the step on every template patch, not only on the "
                   "foreground ones (the synthetic batches' timing only)")
    p.add_argument("--no-pad-heads", action="store_true", help="CUDA: do not zero-pad the 36-wide attention heads of "
                   "the small preset to 40 (estimator.model.PAD_HEADS_ON_CUDA), i.e. let SDPA pick its kernel for 36")
    args = p.parse_args()
    dev = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                       ("cpu" if args.device == "auto" else args.device))  # fmt: skip
    amp = args.amp == "bf16" or (args.amp == "auto" and dev.type == "cuda")
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU x {torch.get_num_threads()} threads"
    res: dict[str, object] = {"device": name, "preset": args.preset, "size": args.size, "batch": args.batch,
                              "templates": args.templates, "amp": amp, "torch": torch.__version__}  # fmt: skip
    if "gen" not in args.skip:
        res.update(bench_gen(args.size, args.gen_images, args.egl_device))
    if "train" not in args.skip:
        res.update(bench_train(args.preset, args.size, args.batch, args.templates, args.steps, dev, amp, args.compile,
                               args.loss_layers, not args.no_batched, args.profile, args.data, args.workers,
                               args.profile_ops, args.sync_debug, not args.no_pad_heads, not args.no_pack))  # fmt: skip
        res.update(pad_heads=not args.no_pad_heads, pack=not args.no_pack)
        res.update(loss_layers=args.loss_layers, batched=not args.no_batched)
    if args.data:
        res.update(bench_loader(args.data, args.batch, args.templates, args.loader_workers or [args.workers], dev,
                                args.loader_seconds))  # fmt: skip
    print(f"device: {name}   preset {args.preset}, {args.size} px, batch {args.batch}, K {args.templates}, amp {amp}")
    for k_, v in res.items():
        if isinstance(v, float):
            print(f"  {k_:24s} {v:10.3f}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
