"""BOP19 scores of the pose estimator on a (generated) test set of objects not used in training, with baselines.

    # generate 10 unseen procedural objects (seeds 3,000,000+: disjoint from training 0.., validation 1e6.. and
    # occluders 2e6..), 5 scenes x 10 images at 640x480, then score model + baselines, CAD and NeRF templates:
    python benchmarks/eval_bop.py --dataset /tmp/evalsynth --make-synth 10 --weights run/model.safetensors \\
        --templates both --detections both --out /tmp/eval_out

    # CPU smoke run (tiny sizes):
    python benchmarks/eval_bop.py --dataset /tmp/es --make-synth 2 --synth-scenes 1 --synth-images 2 \\
        --synth-size 160x120 --weights tiny.safetensors --level 0 --template-size 56 --templates cad --device cpu

Methods (opformer_mf.workflows.evaluation): ``model`` (full pipeline, BOP name "opformer"), ``retrieval`` (top-voted
template's pose placed in the box, no PnP), ``random`` (same pipeline, untrained network of the same config, BOP name
"randominit"). Detections: ``gt`` (visible GT masks / boxes) and ``default`` (the dataset's default detections:
jittered masks + false positives for bop_synth sets). Templates: ``cad`` (rendered from models/) and ``nerf`` (a
NeRF trained on a synthetic capture of each model). Prints one table (AR, AR_VSD, AR_MSSD, AR_MSPD per
method x detections x templates) and writes ``{out}/eval_bop.json``; the BOP CSVs are under
``{out}/{templates}/{detections}/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

from opformer_mf.workflows.evaluation import (
    METHODS,
    cad_templates_for_dataset,
    evaluate_methods,
    nerf_templates_for_dataset,
    summary_row,
)
from opformer_mf.estimator.classic_matching import FEATURES, VIEW_MODES, ClassicConfig
from opformer_mf.estimator.pipeline import MATCHERS, EstimatorConfig

# Procedural object seeds of generated test sets: procedural_meshes(n, seed) uses seed * 1000 + i, so 3000 gives
# 3,000,000 + i, disjoint from training (0..), validation (1e6..) and occluder (2e6..) objects of train_data.py.
SYNTH_SEED = 3000


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, got {s!r}") from None
    return w, h


def _both(v: str, choices: tuple[str, ...]) -> list[str]:
    return list(choices) if v == "both" else [v]


def _with_setting(cfg, setting: str):
    """A copy of the dataclass ``cfg`` with one ``field.sub=value`` setting, the value read as the field's type."""
    name, sep, text = setting.partition("=")
    head, _, rest = name.strip().partition(".")
    fields = {f.name for f in dataclasses.fields(cfg)}
    if not sep or head not in fields:
        raise ValueError(f"--set {setting!r}: expected FIELD=VALUE with FIELD one of {sorted(fields)}")
    old = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(old):
            raise ValueError(f"--set {setting!r}: {head} has no sub-fields")
        return dataclasses.replace(cfg, **{head: _with_setting(old, f"{rest}={text}")})
    text = text.strip()
    if text.lower() == "none":
        value = None
    elif isinstance(old, bool):
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"--set {setting!r}: {head} takes true or false")
        value = text.lower() in ("true", "1")
    elif isinstance(old, (int, float)):
        try:
            value = type(old)(float(text)) if isinstance(old, float) else int(text)
        except ValueError:
            raise ValueError(f"--set {setting!r}: {head} takes a {type(old).__name__}") from None
    else:
        value = text
    return dataclasses.replace(cfg, **{head: value})


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True, help="BOP dataset folder (written by --make-synth)")
    ap.add_argument("--split", default="test")
    g = ap.add_argument_group("generated test set")
    g.add_argument("--make-synth", type=int, metavar="N_OBJECTS", help="generate a bop_synth set of N unseen objects")
    g.add_argument("--synth-scenes", type=int, default=5)
    g.add_argument("--synth-images", type=int, default=10, help="images per scene")
    g.add_argument("--synth-size", type=_size, default=(640, 480), metavar="WxH")
    g.add_argument("--synth-objects-per-image", type=int, nargs=2, default=(3, 5), metavar=("MIN", "MAX"))
    g.add_argument("--synth-seed", type=int, default=SYNTH_SEED, help="procedural object seed (x1000 + i)")
    g.add_argument("--overwrite-synth", action="store_true", help="regenerate even if --dataset exists")
    ap.add_argument("--weights", type=Path, required=True, help="model file (.safetensors, estimator/checkpoint.py)")
    ap.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {','.join(METHODS)}")
    ap.add_argument("--templates", choices=("cad", "nerf", "both"), default="cad")
    ap.add_argument("--detections", choices=("gt", "default", "both"), default="both")
    ap.add_argument("--level", type=int, default=1, help="template icosphere level (0: 12 views, 1: 42, 2: 162)")
    ap.add_argument("--template-size", type=int, default=None, help="template px (default: the model's image size)")
    ap.add_argument("--template-cache", type=Path, default=None, help="default: {out}/templates")
    ap.add_argument("--nerf-preset", default="tiny", help="NerfConfig preset for the NeRF templates")
    ap.add_argument("--nerf-steps", type=int, default=None)
    ap.add_argument("--nerf-views", type=int, default=24, help="capture views per hemisphere")
    ap.add_argument("--nerf-capture-size", type=int, default=128)
    ap.add_argument("--crop-size", type=int, default=None, help="test crop px (default: the model's image size)")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--no-vsd", action="store_true", help="skip VSD (AR then = mean of MSSD and MSPD)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--compile", action="store_true",
                    help="CUDA: EstimatorConfig.compile (torch.compile of the network layers; ~a minute once per run)")
    ap.add_argument("--min-matches", type=int, default=None,
                    help="MatchConfig.min_matches: per-template top-up of the learned matches (0 = strict filter; "
                         "default: MatchConfig's)")  # fmt: skip
    ap.add_argument("--matcher", choices=MATCHERS, default="learned",
                    help="EstimatorConfig.matcher: learned descriptors, classic OpenCV features, or both")
    ap.add_argument("--classic-feature", choices=FEATURES, default=None, help="ClassicConfig.feature (default sift)")
    ap.add_argument("--classic-views", choices=VIEW_MODES, default=None,
                    help="ClassicConfig.views: templates the classic matcher tries (default: ClassicConfig's)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="settings",
                    help="any EstimatorConfig field, nested ones dotted (crop_pad=1.4, match.threshold=0.1, "
                         "pnp.reprojection_error=20, classic.ratio=0.9); repeatable, applied after the flags above")
    ap.add_argument("--seed", type=int, default=0, help="random-init seed of the 'random' baseline")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--progress", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods or any(m not in METHODS for m in methods):
        ap.error(f"--methods: choose from {METHODS}")
    t_start = time.perf_counter()
    classic = ClassicConfig(**{k: v for k, v in (("feature", args.classic_feature), ("views", args.classic_views))
                               if v is not None})  # fmt: skip
    est_cfg = EstimatorConfig(compile=args.compile, matcher=args.matcher, classic=classic)
    if args.min_matches is not None:
        est_cfg = dataclasses.replace(est_cfg, match=dataclasses.replace(est_cfg.match, min_matches=args.min_matches))
    for setting in args.settings:
        try:
            est_cfg = _with_setting(est_cfg, setting)
        except ValueError as e:
            ap.error(str(e))
    classic = est_cfg.classic

    if args.make_synth is not None and (args.overwrite_synth or not args.dataset.exists()):
        from opformer_mf.synthetic.bop_synth import make_bop_synth, procedural_meshes

        w, h = args.synth_size
        meshes = procedural_meshes(args.make_synth, seed=args.synth_seed)
        summary = make_bop_synth(meshes, args.dataset, n_scenes=args.synth_scenes,
                                 images_per_scene=args.synth_images,
                                 objects_per_image=tuple(args.synth_objects_per_image),
                                 width=w, height=h, seed=args.synth_seed, overwrite=args.overwrite_synth,
                                 progress=args.progress)  # fmt: skip
        print(summary, flush=True)
    elif args.make_synth is not None:
        print(f"{args.dataset} exists: using it (pass --overwrite-synth to regenerate)", flush=True)

    from opformer_mf.estimator.checkpoint import read_model_meta

    cfg = read_model_meta(args.weights)["config"]
    tsize = args.template_size or int(cfg["image_size"])
    cache = args.template_cache or args.out / "templates"
    tsets: dict[str, dict] = {}
    t_tmpl: dict[str, float] = {}
    for kind in _both(args.templates, ("cad", "nerf")):
        t0 = time.perf_counter()
        if kind == "cad":
            tsets[kind] = cad_templates_for_dataset(args.dataset, cache, level=args.level, size=tsize,
                                                    progress=args.progress)  # fmt: skip
        else:
            tsets[kind] = nerf_templates_for_dataset(args.dataset, cache, level=args.level, size=tsize,
                                                     preset=args.nerf_preset, device=args.device,
                                                     capture_size=args.nerf_capture_size, n_views=args.nerf_views,
                                                     steps=args.nerf_steps, progress=args.progress)  # fmt: skip
        t_tmpl[kind] = time.perf_counter() - t0
        print(f"{kind} templates of {len(tsets[kind])} objects at {tsize} px, level {args.level}: "
              f"{t_tmpl[kind]:.1f} s", flush=True)  # fmt: skip

    from opformer_mf.files import atomic_write_json

    def f(v) -> str:
        return "     -" if v is None else f"{100.0 * v:6.2f}"

    def write_report(rows: list[dict], full: dict, done: bool) -> str:
        ar_note = " (AR = mean of MSSD, MSPD: VSD skipped)" if args.no_vsd else ""
        lines = [f"BOP19 on {args.dataset} ({args.split}), weights {args.weights}{ar_note}; "
                 f"matcher {est_cfg.matcher}, min_matches {est_cfg.match.min_matches}"
                 + (f", classic {classic.feature} views {classic.views}" if est_cfg.matcher != "learned" else "")
                 + "".join(f", {v}" for v in args.settings),
                 f"{'method':<10} {'dets':<8} {'tmpl':<5} {'AR':>6} {'VSD':>6} {'MSSD':>6} {'MSPD':>6} {'est':>5} "
                 f"{'tgt':>5} {'posed':>7} {'s/img':>6}"]  # fmt: skip
        for r in rows:
            posed = f"{r['n_poses']}/{r['n_detections']}" if r.get("n_detections") is not None else "-"
            lines.append(f"{r['method']:<10} {r['detections']:<8} {r['templates']:<5} {f(r['AR'])} {f(r['AR_VSD'])} "
                         f"{f(r['AR_MSSD'])} {f(r['AR_MSPD'])} {r['n_estimates']:>5} {r['n_targets']:>5} "
                         f"{posed:>7} {r['time_per_image_s']:>6.3f}")  # fmt: skip
        table = "\n".join(lines)
        out = {"dataset": str(args.dataset), "split": args.split, "weights": str(args.weights), "model_config": cfg,
               "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "template_seconds": t_tmpl, "rows": rows, "scores": full, "table": table, "complete": done,
               "seconds": time.perf_counter() - t_start}  # fmt: skip
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out / "eval_bop.json", out)  # after every pass: a run cut short keeps what it scored
        return table

    # A pass (templates x detections) is kept in {out}/{templates}/{detections}/pass.json and reused by a rerun with
    # the same settings, so an interrupted evaluation resumes instead of starting over.
    wstat = args.weights.stat()
    key = {"weights": str(args.weights.resolve()), "weights_size": wstat.st_size, "weights_mtime": wstat.st_mtime,
           "methods": methods, "split": args.split, "vsd": not args.no_vsd, "crop_size": args.crop_size,
           "seed": args.seed, "max_images": args.max_images, "level": args.level, "template_size": tsize,
           "estimator_config": repr(est_cfg)}  # fmt: skip
    rows, full = [], {}
    for kind, tdirs in tsets.items():
        for det in _both(args.detections, ("gt", "default")):
            t0 = time.perf_counter()
            pass_dir = args.out / kind / det
            cached = pass_dir / "pass.json"
            res = None
            if cached.is_file():
                try:
                    prev = json.loads(cached.read_text())
                    res = prev["scores"] if prev.get("key") == {**key, "templates": kind} else None
                except (json.JSONDecodeError, KeyError):
                    res = None
            if res is None:
                res = evaluate_methods(args.dataset, tdirs, args.weights, methods, detections=det,
                                       out_dir=pass_dir, split=args.split, use_vsd=not args.no_vsd,
                                       device=args.device, crop_size=args.crop_size, seed=args.seed,
                                       max_images=args.max_images, progress=args.progress,
                                       estimator_config=est_cfg)  # fmt: skip
                atomic_write_json(cached, {"key": {**key, "templates": kind}, "scores": res})
                how = ""
            else:
                how = " (reused " + str(cached) + ")"
            dt = time.perf_counter() - t0
            for m in methods:
                r = res[m]
                row = {"method": m, "detections": det, "templates": kind, **summary_row(r),
                       "n_targets": r["n_targets"], "n_estimates": r["n_estimates_in_file"],
                       "n_detections": r.get("n_detections"), "n_poses": r.get("n_poses"),
                       "time_per_image_s": r["bop19_average_time_per_image"],
                       "result_csv": r["result_csv"]}  # fmt: skip
                rows.append(row)
                full[f"{kind}/{det}/{m}"] = r
            write_report(rows, full, done=False)
            print(f"  {kind} / {det}: {dt:.1f} s{how}", flush=True)

    print(write_report(rows, full, done=True))
    print(f"wrote {args.out / 'eval_bop.json'} ({time.perf_counter() - t_start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
