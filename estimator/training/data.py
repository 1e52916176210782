"""Generate OPFormer training data: objects -> cached templates -> multi-object scenes -> crops, in shards.

``python -m opformer_mf.estimator.train_data`` (or ``opformer-mf train-data``); :func:`build_parser` / :func:`main`
are its command line. Objects come from ``opformer_mf.synthetic.objects`` (procedural families or a GSO / ShapeNet /
flat mesh folder), scenes and crops from ``opformer_mf.synthetic.scenes``, the files are those of :mod:`.shards`.
Generation runs on the CPU (EGL + Mesa llvmpipe) and on a GPU (NVIDIA EGL) with the same code; ``--workers`` renders
in parallel processes (each with its own GL context; ``--egl-devices`` spreads them over GPUs). A rerun with the same
``--out`` completes a partial folder; ``--max-minutes`` stops taking shards after a wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from opformer_mf.synthetic.objects import (HELD_OUT_FAMILY, TRAIN_FAMILIES, ObjectEntry, build_object_table,
                                           find_meshes, load_object_mesh, mesh_cache_path, write_mesh_cache)  # fmt: skip
from opformer_mf.synthetic.procedural import FAMILIES
from opformer_mf.synthetic.scenes import PATCH, DataConfig, SceneGenerator

from opformer_mf.estimator.training.datasets import (ItemConfig, OnlineTrainingSet, ShardedTrainingSet, augment_image,
                                                     camera_effects, make_item, select_templates)  # fmt: skip
from opformer_mf.estimator.training.shards import (DATA_FORMAT, FORMAT_VERSION, SHARD_FORMAT, TEMPLATES_FORMAT,
                                                   TemplateStore, TrainDataError, read_header, read_index, read_shard,
                                                   render_object_templates, shard_path, template_path, write_shard,
                                                   write_templates)  # fmt: skip

__all__ = ["DataConfig", "ItemConfig", "ObjectEntry", "OnlineTrainingSet", "SceneGenerator", "ShardedTrainingSet",
           "TemplateStore", "TrainDataError", "augment_image", "build_object_table", "build_parser",
           "camera_effects", "find_meshes", "generate", "load_object_mesh", "main", "make_item", "read_index",
           "read_shard", "render_object_templates", "select_templates"]

log = logging.getLogger(__name__)

_WORKER: dict[str, Any] = {}


def _worker_init(objects: list[dict], cfg: dict, root: str, egl_devices: list[int], pooled: bool = True) -> None:
    import multiprocessing as mp

    ident = mp.current_process()._identity
    k = (ident[0] - 1) if ident else 0
    _WORKER.update(objects=[ObjectEntry.from_dict(o) for o in objects], cfg=DataConfig.from_dict(cfg), root=root,
                   egl=egl_devices[k % len(egl_devices)] if egl_devices else 0, gen=None, trenderer=None)  # fmt: skip
    if pooled:
        from threading import RLock

        from tqdm.auto import tqdm

        torch.set_num_threads(1)  # many render processes: no thread oversubscription
        tqdm.set_lock(RLock())  # templates_from_mesh's (disabled) bars would leave a multiprocessing semaphore


def _task_templates(index: int) -> dict[str, Any]:
    from opformer_mf.templates.renderer import Renderer

    cfg: DataConfig = _WORKER["cfg"]
    entry: ObjectEntry = _WORKER["objects"][index]
    path = template_path(_WORKER["root"], index)
    t0 = time.perf_counter()
    if path.is_file():
        try:
            meta = read_header(path, TEMPLATES_FORMAT)
            done = ObjectEntry.from_dict(json.loads(meta["object"]))
            if int(meta["size"]) == cfg.size and int(meta["level"]) == cfg.template_level:
                return {"entry": dataclasses.asdict(done), "skipped": True, "seconds": 0.0}
        except TrainDataError:
            pass  # re-render a broken / foreign file
    if _WORKER.get("trenderer") is None:
        _WORKER["trenderer"] = Renderer(cfg.size, cfg.size, device_index=_WORKER["egl"])
    try:
        mesh = load_object_mesh(entry, cfg.diameter_mm)
        arrays = render_object_templates(mesh, entry, cfg.template_level, cfg.size, _WORKER["trenderer"])
        _WORKER["trenderer"].forget(mesh)
        write_mesh_cache(mesh_cache_path(Path(_WORKER["root"]) / "meshes", index), mesh)
    except Exception as e:  # one bad mesh file must not stop a 1000-object run
        log.warning("object %d (%s) skipped: %s", index, entry.path or entry.name, e)
        entry.failed = f"{type(e).__name__}: {e}"
        return {"entry": dataclasses.asdict(entry), "skipped": False, "seconds": time.perf_counter() - t0}
    write_templates(path, arrays, entry, cfg.template_level, cfg.size)
    return {"entry": dataclasses.asdict(entry), "skipped": False, "seconds": time.perf_counter() - t0}


def _task_shard(job: tuple[int, int, int]) -> dict[str, Any]:
    j, first, count = job
    cfg: DataConfig = _WORKER["cfg"]
    path = shard_path(_WORKER["root"], j)
    if path.is_file():
        try:
            meta = read_header(path, SHARD_FORMAT)
            if int(meta["images"]) == count and int(meta["size"]) == cfg.size:
                return {"shard": j, "samples": int(meta["samples"]), "images": count, "skipped": True, "seconds": 0.0}
        except TrainDataError:
            pass
    t0 = time.perf_counter()
    if _WORKER.get("gen") is None:
        _WORKER["gen"] = SceneGenerator(_WORKER["objects"], cfg, seed=os.getpid(), egl_device=_WORKER["egl"],
                                        mesh_dir=Path(_WORKER["root"]) / "meshes")  # fmt: skip
    gen: SceneGenerator = _WORKER["gen"]
    # A shard's content depends on (seed, shard) only, not on which worker made it or what it made before.
    gen.rng = np.random.default_rng([cfg.seed, j, 5])
    gen.backgrounds.rng, gen.backgrounds.pool = gen.rng, []
    usable = gen.objects
    subset = [usable[i] for i in gen.rng.choice(len(usable), min(len(usable), cfg.objects_per_shard), replace=False)]
    samples: list[dict[str, Any]] = []
    for i in range(count):
        samples += gen.samples(subset, image_id=first + i)
    write_shard(path, samples, count, cfg.size)
    return {"shard": j, "samples": len(samples), "images": count, "skipped": False, "seconds": time.perf_counter() - t0,
            "gl": gen.gl_renderer}  # fmt: skip


def _run_tasks(fn, jobs: list, workers: int, init_args: tuple, desc: str, progress: bool,
               deadline: float | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Run jobs inline or in a spawn pool. Past ``deadline`` (perf_counter) no new job starts; the jobs already
    running finish and are kept, so a budget costs at most one job's time per worker and never discards work."""
    from tqdm.auto import tqdm

    results = []
    late = lambda: deadline is not None and time.perf_counter() > deadline  # noqa: E731
    if workers <= 1 or len(jobs) <= 1:
        _worker_init(*init_args, pooled=False)
        try:
            for job in tqdm(jobs, desc=desc, disable=not progress, unit="job"):
                if late():
                    break
                results.append(fn(job))
        finally:
            for key in ("gen", "trenderer"):
                if _WORKER.get(key) is not None:
                    _WORKER[key].close()
                    _WORKER[key] = None
        return results
    import multiprocessing as mp
    from collections import deque
    from threading import RLock

    tqdm.set_lock(RLock())  # tqdm's default multiprocessing lock would leak a semaphore with a spawn pool
    ctx = mp.get_context("spawn")  # fresh processes: no inherited GL / CUDA state
    n = min(workers, len(jobs))
    todo, running = deque(jobs), deque()
    with ctx.Pool(n, initializer=_worker_init, initargs=init_args) as pool, \
            tqdm(total=len(jobs), desc=desc, disable=not progress, unit="job") as bar:  # fmt: skip
        while todo or running:
            while todo and len(running) < n and not late():  # one job in flight per worker
                running.append(pool.apply_async(fn, (todo.popleft(),)))
            if not running:
                break
            running[0].wait(0.05)
            for r in [r for r in running if r.ready()]:
                running.remove(r)
                results.append(r.get())
                bar.update(1)
    if todo:
        log.warning("%s: time budget reached after %d of %d jobs", desc, len(results), len(jobs))
    return results


def generate(out: str | os.PathLike, n_objects: int, n_images: int, config: DataConfig | None = None,
             meshes: str | os.PathLike | None = None, workers: int = 1, egl_devices: Sequence[int] = (0,),
             progress: bool = True, object_seed: int | None = None,
             max_minutes: float | None = None) -> dict[str, Any]:  # fmt: skip
    """Make (or complete) a training-data folder; returns the index dict. See the module doc.

    max_minutes: stop taking shards after this wall time; the index then lists the shards done so far (a rerun
    completes the rest).
    """
    cfg = config or DataConfig()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    deadline = t0 + 60.0 * max_minutes if max_minutes is not None else None
    for stale in [p for sub in ("shards", "templates", "meshes") for p in (root / sub).glob(".*.tmp")]:
        stale.unlink(missing_ok=True)  # left by a killed run
    seed_objects = cfg.seed if object_seed is None else object_seed
    objects_path = root / "objects.json"
    if objects_path.is_file():
        table = [ObjectEntry.from_dict(o) for o in json.loads(objects_path.read_text())["objects"]]
        if len(table) != (n_objects if meshes is None else len(table)):
            raise TrainDataError(f"{objects_path}: holds {len(table)} objects, asked for {n_objects}; use another "
                                 f"--out folder or delete it")  # fmt: skip
    else:
        table = build_object_table(n_objects, meshes, seed_objects, cfg.diameter_mm, cfg.families)
    init = ([dataclasses.asdict(o) for o in table], cfg.to_dict(), str(root), list(egl_devices))
    res = _run_tasks(_task_templates, list(range(len(table))), workers, init, "templates", progress)
    for r in res:
        e = ObjectEntry.from_dict(r["entry"])
        table[e.index] = e
    t_templates = time.perf_counter() - t0
    from opformer_mf.files import atomic_write_json

    atomic_write_json(objects_path, {"format": "opformer-mf.train-objects", "format_version": FORMAT_VERSION,
                                     "objects": [dataclasses.asdict(o) for o in table]})  # fmt: skip
    usable = [o for o in table if not o.failed]
    if not usable:
        raise TrainDataError(f"{root}: no object could be loaded ({table[0].failed if table else 'empty table'})")
    n_shards = math.ceil(n_images / cfg.shard_images) if n_images > 0 else 0
    jobs = [(j, j * cfg.shard_images, min(cfg.shard_images, n_images - j * cfg.shard_images)) for j in range(n_shards)]
    init = ([dataclasses.asdict(o) for o in table], cfg.to_dict(), str(root), list(egl_devices))
    t1 = time.perf_counter()
    shard_res = sorted(_run_tasks(_task_shard, jobs, workers, init, "shards", progress, deadline),
                       key=lambda r: r["shard"])  # fmt: skip
    t_shards = time.perf_counter() - t1
    index = {
        "format": DATA_FORMAT, "format_version": FORMAT_VERSION, "config": cfg.to_dict(), "patch": PATCH,
        "n_objects": len(table), "n_usable_objects": len(usable), "n_images": int(sum(r["images"] for r in shard_res)),
        "n_images_requested": int(n_images),
        "n_samples": int(sum(r["samples"] for r in shard_res)),
        "shards": [{"file": str(shard_path(root, r["shard"]).relative_to(root)), "samples": r["samples"],
                    "images": r["images"]} for r in shard_res],
        "timing_s": {"templates": round(t_templates, 2), "shards": round(t_shards, 2)},
        "gl_renderer": next((r.get("gl") for r in shard_res if r.get("gl")), None),
    }  # fmt: skip
    atomic_write_json(root / "index.json", index)
    new_images = sum(r["images"] for r in shard_res if not r["skipped"])
    new_samples = sum(r["samples"] for r in shard_res if not r["skipped"])
    index["summary"] = {"templates_s": t_templates, "shards_s": t_shards, "new_images": new_images,
                        "new_samples": new_samples,
                        "new_objects": sum(1 for r in res if not r["skipped"])}  # fmt: skip
    return index


def _dir_size(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def parse_families(spec: str) -> tuple[str, ...] | None:
    """``--families``: "train" -> TRAIN_FAMILIES, "legacy" -> None (the first generator), else a comma list."""
    if spec == "train":
        return TRAIN_FAMILIES
    if spec == "legacy":
        return None
    fams = tuple(f.strip() for f in spec.split(",") if f.strip())
    bad = [f for f in fams if f not in FAMILIES]
    if bad or not fams:
        raise SystemExit(f"--families: unknown {bad or spec!r}; choose from {', '.join(FAMILIES)}, train or legacy")
    return fams


def build_parser() -> argparse.ArgumentParser:
    d = DataConfig()
    p = argparse.ArgumentParser(
        prog="opformer-mf train-data",
        description="Generate OPFormer training data: objects (procedural or a mesh folder) -> 162 cached templates "
        "each -> multi-object scenes -> crops with exact NOCS + visibility, in safetensors shards. Rerunning with the "
        "same --out completes a partial folder.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )  # fmt: skip
    p.add_argument("--out", required=True, help="data folder to write (index.json, objects.json, templates/, shards/)")
    p.add_argument("--objects", type=int, required=True, help="procedural objects to make, or meshes to use from "
                   "--meshes (<= 0: all of them)")  # fmt: skip
    p.add_argument("--images", type=int, required=True, help="scene images to render (0: objects and templates only, "
                   "e.g. for --online training)")  # fmt: skip
    p.add_argument("--size", type=int, default=d.size, help="crop and template side in px (multiple of 14)")
    p.add_argument("--meshes", default=None, help="folder of meshes (GSO, ShapeNet or flat); default: procedural")
    p.add_argument("--backgrounds", default=None, help="folder of .jpg/.png background images; default: procedural")
    p.add_argument("--crops-per-image", type=int, default=d.crops_per_image, help="samples (targets) per scene")
    p.add_argument("--template-level", type=int, default=d.template_level, help="icosphere level of the templates "
                   "(2 = 162 views, 1 = 42, 0 = 12)")  # fmt: skip
    p.add_argument("--shard-images", type=int, default=d.shard_images, help="scene images per shard file")
    p.add_argument("--scene-size", type=int, nargs=2, default=(d.scene_width, d.scene_height), metavar=("W", "H"),
                   help="scene camera image size (boxes and visibility are measured there)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of scenes and, unless --object-seed, of the objects")
    p.add_argument("--object-seed", type=int, default=None, help="first procedural object seed (validation sets "
                   "use a disjoint range, e.g. 1000000)")  # fmt: skip
    p.add_argument("--families", default="train", help=f"procedural shape families, comma-separated, of "
                   f"{','.join(FAMILIES)}; 'train' = all but the held-out {HELD_OUT_FAMILY!r}; 'legacy' = the first "
                   "generator's five kinds and pattern textures")  # fmt: skip
    p.add_argument("--diameter-mm", type=float, nargs=2, default=d.diameter_mm, metavar=("MIN", "MAX"),
                   help="object sizes (bounding-sphere diameter, log-uniform)")  # fmt: skip
    p.add_argument("--specular", type=float, default=d.specular, help="fraction of scenes with specular highlights")
    p.add_argument("--workers", type=int, default=max(1, min(8, (os.cpu_count() or 1))),
                   help="render processes (each its own EGL context)")  # fmt: skip
    p.add_argument("--egl-devices", type=int, nargs="*", default=[0], help="EGL device index per worker (round "
                   "robin), e.g. 0 1 2 3 on a 4-GPU host")  # fmt: skip
    p.add_argument("--max-minutes", type=float, default=None, help="stop rendering shards after this wall time; the "
                   "index lists what is done (rerun to complete)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = DataConfig(size=args.size, crops_per_image=args.crops_per_image, template_level=args.template_level,
                     shard_images=args.shard_images, scene_width=args.scene_size[0], scene_height=args.scene_size[1],
                     backgrounds=args.backgrounds, seed=args.seed, families=parse_families(args.families),
                     diameter_mm=tuple(args.diameter_mm), specular=args.specular)  # fmt: skip
    t0 = time.perf_counter()
    index = generate(args.out, args.objects, args.images, cfg, meshes=args.meshes, workers=args.workers,
                     egl_devices=args.egl_devices, progress=not args.no_progress, object_seed=args.object_seed,
                     max_minutes=args.max_minutes)  # fmt: skip
    dt = time.perf_counter() - t0
    s = index["summary"]
    rate = s["new_images"] / s["shards_s"] if s["shards_s"] > 0 and s["new_images"] else 0.0
    srate = s["new_samples"] / s["shards_s"] if s["shards_s"] > 0 and s["new_samples"] else 0.0
    size_gb = _dir_size(Path(args.out)) / 1e9
    print(f"train_data: {index['n_samples']} samples from {index['n_images']} images of {index['n_usable_objects']}/"
          f"{index['n_objects']} objects at {cfg.size} px in {args.out} ({size_gb:.2f} GB); this run: "
          f"{s['new_objects']} template sets in {s['templates_s']:.1f} s, {s['new_images']} images / "
          f"{s['new_samples']} samples in {s['shards_s']:.1f} s ({rate:.1f} img/s, {srate:.1f} samples/s), total "
          f"{dt:.1f} s, GL: {index.get('gl_renderer')}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
