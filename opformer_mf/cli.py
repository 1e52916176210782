"""The ``opformer-mf`` command line: it parses arguments and calls a workflow (``opformer_mf.workflows``).

One ``_add_X(sub)`` (the parser) and ``_cmd_X(args)`` (the call) per command. Each command imports what it needs
when it runs, so ``opformer-mf --help`` is instant and a missing optional dependency only affects the command that
needs it. Exit codes: 0 done, 1 done but a result failed (a pose, the demo's estimate), 2 bad input or an error
(one line; ``-v`` shows the traceback), 130 interrupted, 143 terminated (SIGTERM).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from opformer_mf import devices  # light: torch is imported only when a device is resolved

log = logging.getLogger("opformer_mf")

EPILOG = """\
Units are millimetres and cameras are OpenCV's (x right, y down, z forward) everywhere, as in BOP.

examples:
  opformer-mf demo --out demo_out
  opformer-mf templates from-mesh obj_000001.ply --out templates/obj_000001 --obj-id 1 --level 1
  opformer-mf bop evaluate --dataset ./lmo --split test --results mymethod_lmo-test.csv
"""


class CliError(Exception):
    """An error to report to the user in one line, without a traceback."""


class _Choices:
    """argparse choices read from a preset table only when needed (parsing that option, or --help), so that
    building the parser imports nothing heavy."""

    def __init__(self, module: str, name: str) -> None:
        self.module, self.name = module, name

    def _names(self) -> list[str]:
        import importlib

        return sorted(getattr(importlib.import_module(self.module), self.name))

    def __contains__(self, item) -> bool:
        return item in self._names()

    def __iter__(self):
        return iter(self._names())


NERF_PRESETS = _Choices("opformer_mf.nerf.config", "PRESETS")
MATCHERS = _Choices("opformer_mf.estimator.pipeline", "MATCHERS")
REFINE_MODES = _Choices("opformer_mf.estimator.refine", "MODES")
MATCHER_HELP = ("2D-3D matches from the network's descriptors (learned), OpenCV SIFT keypoints between the crop and "
                "the templates (classic: no training, good on textured objects at enough pixels), or the better pose "
                "of the two refitted on both (both): learned, classic or both. Default both: it scored at least as well "
                "as learned wherever both were measured; learned alone is faster")
DEVICE_HELP = f"{devices.DEVICE_HELP} (default auto: CUDA when available)"


def _verbose() -> argparse.ArgumentParser:
    """``-v`` for a sub-command's parser too, so it may come after the sub-command."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log debug messages")
    return p


# ----------------------------------------------------------------------------------------------------------------------
# templates
# ----------------------------------------------------------------------------------------------------------------------
def _add_templates(sub) -> None:
    p = sub.add_parser("templates", parents=[_verbose()],
                       help="make TemplateSets (RGB, depth, NOCS at icosphere views)")
    tsub = p.add_subparsers(dest="templates_cmd", required=True, metavar="{from-mesh}")
    m = tsub.add_parser(
        "from-mesh", parents=[_verbose()],
        help="render templates of a CAD mesh",
        description="Render a mesh (OBJ+MTL, PLY with vertex colours or a BOP texture_file, GLB) at the vertices of "
        "an icosphere and write a TemplateSet directory plus a contact-sheet PNG of all views.",
    )
    m.add_argument("mesh", type=Path, help="mesh file")
    m.add_argument("--out", type=Path, required=True, help="output TemplateSet directory (must not exist)")
    m.add_argument("--obj-id", type=int, default=1, help="object id stored in the set (positive; default 1)")
    m.add_argument("--level", type=int, default=1, choices=range(4),
                   help="icosphere level: 0=12, 1=42 (paper default), 2=162, 3=642 views")  # fmt: skip
    m.add_argument("--size", type=int, default=420,
                   help="template size in pixels, a multiple of 14 (default 420 = 30 x 30 patches)")  # fmt: skip
    m.add_argument("--units", choices=["mm", "m", "auto"], default="mm",
                   help="units of the mesh file; metres are converted to mm (default mm)")  # fmt: skip
    m.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    m.set_defaults(func=_cmd_templates_from_mesh)


def _cmd_templates_from_mesh(args) -> int:
    from opformer_mf.workflows.cad import templates_from_mesh_file

    r = templates_from_mesh_file(args.mesh, args.out, obj_id=args.obj_id, level=args.level, size=args.size,
                                 units=args.units, overwrite=args.overwrite)  # fmt: skip
    print(f"wrote {r.n_templates} templates of obj {args.obj_id} ({args.size} px, level {args.level}) to {r.out_dir} "
          f"in {r.seconds:.1f} s; contact sheet {r.contact_sheet}")  # fmt: skip
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# demo
# ----------------------------------------------------------------------------------------------------------------------
def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo", parents=[_verbose()],
        help="run the whole toolkit on an embedded example (no data needed)",
        description="On a procedurally textured object: (1) CAD templates and their contact sheet; (2) a synthetic "
        "posed, masked capture -> hash-grid NeRF -> NeRF templates with a held-out quality report; (3) the "
        "object's pose in a rendered test image estimated from its templates, with the error against the truth "
        "and an overlay PNG. Needs no data and no GPU (a few minutes on a CPU; faster, larger settings on a GPU).",
    )
    p.add_argument("--out", type=Path, default=Path("opformer_demo"), help="output folder (default ./opformer_demo)")
    p.add_argument("--level", type=int, default=1, choices=range(4), help="icosphere level of the templates")
    p.add_argument("--size", type=int, default=420, help="CAD template size in pixels")
    p.add_argument("--seed", type=int, default=0, help="seed of the procedural object")
    p.add_argument("--no-nerf", action="store_true", help="skip the model-free (NeRF) stage")
    p.add_argument("--device", default="auto", help=DEVICE_HELP)
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args) -> int:
    from opformer_mf.workflows.demo import run_demo

    res = run_demo(args.out, level=args.level, size=args.size, seed=args.seed, overwrite=args.overwrite,
                   nerf=not args.no_nerf, device=args.device)  # fmt: skip
    print(res.summary)
    return 0 if res.estimate_ok else 1


# ----------------------------------------------------------------------------------------------------------------------
# onboard (model-free)
# ----------------------------------------------------------------------------------------------------------------------
def _add_onboard(sub) -> None:
    p = sub.add_parser(
        "onboard", parents=[_verbose()],
        help="posed, masked views -> NeRF -> TemplateSet (no CAD model)",
        description="Train a hash-grid NeRF on posed, masked views of one object and render its templates (RGB, "
        "depth, NOCS) at icosphere views, in the same format as CAD templates. Input: a BOP model-free onboarding "
        "folder (obj_XXXXXX_up and _down merged), an Instant-NGP/nerfstudio transforms.json, or a COLMAP model. "
        "An interrupted run resumes from its last checkpoint when started again with the same --out.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--bop-onboarding", type=Path, metavar="DIR",
                     help="BOP dataset root or its onboarding_static folder (needs --obj-id)")
    src.add_argument("--transforms", type=Path, metavar="FILE", help="transforms.json (OpenGL camera-to-world)")
    src.add_argument("--colmap", type=Path, metavar="DIR", help="COLMAP sparse model folder (needs --images)")
    p.add_argument("--obj-id", type=int, default=1, help="object id (selects the BOP onboarding object)")
    p.add_argument("--images", type=Path, help="image folder of a COLMAP model")
    p.add_argument("--masks", type=Path, help="mask folder (transforms.json / COLMAP; default: alpha channel)")
    p.add_argument("--scale-mm", type=float, default=None,
                   help="millimetres per unit of transforms.json / COLMAP poses (1000 for metres); required there")
    p.add_argument("--out", type=Path, required=True, help="output folder (NeRF checkpoints, templates, report)")
    p.add_argument("--preset", choices=NERF_PRESETS, default=None, metavar="NAME",
                   help="NeRF preset, one of %(choices)s (default: fast with CUDA, cpu without; the log gives the "
                        "expected time): fast, default and quality are for a GPU")  # fmt: skip
    p.add_argument("--pixel-center", choices=("opencv", "corner"), default=None,
                   help="where the source's K puts pixel centres: opencv (u, v) or corner (u + 0.5, v + 0.5: "
                        "BlenderProc, COLMAP, nerfstudio); default: BOP opencv, transforms.json and COLMAP corner")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--camera-opt", dest="camera_opt", action="store_const", const="on", default=None,
                     help="refine the cameras (per-view pose, shared principal point and focal) while training "
                          "(default: on for estimated poses, i.e. transforms.json and COLMAP)")
    cam.add_argument("--no-camera-opt", dest="camera_opt", action="store_const", const="off",
                     help="keep the cameras as given")
    p.add_argument("--steps", type=int, default=None, help="training steps (overrides the preset)")
    p.add_argument("--max-seconds", type=float, default=None, metavar="S",
                   help="training time budget: stop after S seconds of training (whichever of --steps and this comes "
                        "first; the lr decay follows the elapsed time) and write the checkpoint; a run resumed with "
                        "the same --out counts the time already spent")  # fmt: skip
    p.add_argument("--device", default="auto", help=DEVICE_HELP)
    p.add_argument("--level", type=int, default=1, choices=range(4), help="icosphere level of the templates")
    p.add_argument("--size", type=int, default=420, help="template size in pixels (a multiple of 14)")
    p.add_argument("--max-views", type=int, default=None, help="use at most this many views (evenly spread)")
    p.add_argument("--image-scale", type=float, default=1.0, help="downscale input images by this factor")
    p.add_argument("--heldout", type=Path, default=None,
                   help="ground truth for a quality report (a synthetic capture root; default: found next to a "
                        "BOP onboarding folder made by the generator)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="replace existing templates in --out")
    p.set_defaults(func=_cmd_onboard)


def _cmd_onboard(args) -> int:
    from opformer_mf.workflows.onboard import ViewSource, onboard, onboard_summary

    source = ViewSource(bop_onboarding=args.bop_onboarding, transforms=args.transforms, colmap=args.colmap,
                        images=args.images, masks=args.masks, scale_mm=args.scale_mm, obj_id=args.obj_id,
                        max_views=args.max_views, image_scale=args.image_scale,
                        pixel_center=args.pixel_center)  # fmt: skip
    res = onboard(source, args.out, preset=args.preset, steps=args.steps, max_seconds=args.max_seconds,
                  device=args.device, level=args.level, size=args.size, heldout=args.heldout,
                  overwrite=args.overwrite, camera_opt=args.camera_opt)  # fmt: skip
    print(onboard_summary(res))
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# capture (phone video)
# ----------------------------------------------------------------------------------------------------------------------
def _add_capture(sub) -> None:
    p = sub.add_parser(
        "capture", parents=[_verbose()],
        help="phone video or image folder -> SfM poses -> object -> (NeRF -> templates)",
        description="Select sharp, well-spread frames from a video (or an image folder), register them with "
        "pycolmap SfM (SIFT, one shared camera, undistorted to PINHOLE), find the object as the region the cameras "
        "look at, sitting on the table plane, and write its posed views in the BOP onboarding layout (object frame "
        "at the box centre, z up from the table). Masks: the user's (--masks), else the object opacity of a radiance "
        "field of the whole scene (object voxels in the box, textured table plane, surroundings) fitted to the "
        "frames. The masked views are then onboarded with the NeRF into templates, as `opformer-mf onboard` does. "
        "Scale: --object-size-mm (largest box side) or --scale-mm (mm per SfM unit); without either, poses stay in "
        "SfM units and no templates are made.",
    )
    p.add_argument("input", type=Path, help="video file or folder of images")
    p.add_argument("--out", type=Path, required=True, help="output folder (must not exist)")
    sc = p.add_mutually_exclusive_group()
    sc.add_argument("--object-size-mm", type=float, default=None, help="the object's largest box side in mm")
    sc.add_argument("--scale-mm", type=float, default=None, help="millimetres per SfM unit")
    p.add_argument("--masks", type=Path, default=None, help="per-frame masks named like the frames (override)")
    p.add_argument("--obj-id", type=int, default=1, help="object id of the output")
    p.add_argument("--poses-only", action="store_true", help="stop after SfM and the object box")
    p.add_argument("--preset", choices=NERF_PRESETS, default=None, metavar="NAME",
                   help="NeRF preset, one of %(choices)s (default: fast with CUDA, cpu without; the log gives the "
                        "expected time); without --masks the mask field takes its preset of that name, else the "
                        "machine's (tiny on a CPU, default on a GPU)")  # fmt: skip
    p.add_argument("--steps", type=int, default=None, help="NeRF training steps (overrides the preset)")
    p.add_argument("--level", type=int, default=1, choices=range(4), help="icosphere level of the templates")
    p.add_argument("--size", type=int, default=420, help="template size in pixels (a multiple of 14)")
    p.add_argument("--device", default="auto", help=DEVICE_HELP)
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.set_defaults(func=_cmd_capture)


def _cmd_capture(args) -> int:
    from opformer_mf.workflows.capture import capture_and_onboard

    run = capture_and_onboard(args.input, args.out, scale_mm=args.scale_mm, object_size_mm=args.object_size_mm,
                              masks_dir=args.masks, obj_id=args.obj_id, poses_only=args.poses_only, preset=args.preset,
                              steps=args.steps, level=args.level, size=args.size, device=args.device,
                              overwrite=args.overwrite)  # fmt: skip
    print(run.summary())
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# estimate
# ----------------------------------------------------------------------------------------------------------------------
def _add_estimate(sub) -> None:
    p = sub.add_parser(
        "estimate", parents=[_verbose()],
        help="templates + image + K + detections -> 6D poses (OPFormer)",
        description="Estimate the 6D pose (mm, OpenCV camera) of each detection in an image from the objects' "
        "TemplateSets (CAD- or NeRF-made alike). Writes the poses (obj_id, R, t, score, inliers, or a failure "
        "reason per detection) as JSON and an overlay PNG of the estimated silhouettes.",
    )
    p.add_argument("--templates", type=Path, nargs="+", required=True, metavar="DIR", help="TemplateSet directories")
    p.add_argument("--image", type=Path, required=True, help="RGB test image")
    p.add_argument("--K", required=True,
                   help="intrinsics fx,fy,cx,cy, a JSON file with cam_K, or a BOP scene_camera.json (with --im-id)")
    det = p.add_mutually_exclusive_group(required=True)
    det.add_argument("--detections", type=Path, help="BOP default-detections JSON or a list of {obj_id, bbox}")
    det.add_argument("--bbox", help="one box x,y,w,h (with --obj-id)")
    p.add_argument("--obj-id", type=int, default=None, help="object of --bbox (default: the only template set's)")
    p.add_argument("--scene-id", type=int, default=None, help="keep only detections of this BOP scene")
    p.add_argument("--im-id", type=int, default=None,
                   help="BOP image id: its camera in a scene_camera.json --K, and only its detections")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="poses JSON; the overlay goes next to it")
    w = p.add_mutually_exclusive_group()
    w.add_argument("--weights", type=Path, default=None, help="model file (default: the shipped small model)")
    w.add_argument("--random-init", action="store_true", help="untrained network of the default architecture (timing)")
    p.add_argument("--device", default="auto", help=DEVICE_HELP)
    p.add_argument("--cache-dir", type=Path, default=None, metavar="DIR",
                   help="where template embeddings are cached (default $OPFORMER_MF_CACHE, else "
                        "~/.cache/opformer-mf/embeddings)")  # fmt: skip
    p.add_argument("--allow-failures", action="store_true",
                   help="exit 0 even when some detections get no pose (default: exit 1)")  # fmt: skip
    p.add_argument("--matcher", choices=MATCHERS, metavar="NAME", default="both", help=MATCHER_HELP)
    r = p.add_argument_group("refinement (after the coarse pose)")
    r.add_argument("--refine", choices=REFINE_MODES, metavar="MODE", default="none",
                   help="none, rgb, depth or auto. rgb: render the object at the pose and match the image to the "
                        "render; depth: ICP of the rendered surface to --depth; auto: depth when given, else rgb when "
                        "the object renders "
                        "(default none). A refined pose is kept only when a score without ground truth rises")
    r.add_argument("--refine-iters", type=int, default=3, metavar="N", help="pose updates at most (default 3)")
    r.add_argument("--depth", type=Path, default=None, metavar="PNG", help="16-bit depth image of --image")
    r.add_argument("--depth-scale", type=float, default=None, metavar="S",
                   help="mm per --depth unit (BOP: scene_camera.json's depth_scale)")
    r.add_argument("--object", type=Path, default=None, metavar="FILE",
                   help="the object to render: a NeRF (nerf.pt) or a mesh (default: the one the TemplateSet records)")
    p.set_defaults(func=_cmd_estimate)


def _cmd_estimate(args) -> int:
    from opformer_mf.estimator.refine import RefineConfig
    from opformer_mf.workflows.estimate import RefineRequest, run_estimate

    refinement = RefineRequest(RefineConfig(mode=args.refine, iterations=args.refine_iters), args.depth,
                               args.depth_scale, args.object)  # fmt: skip
    res = run_estimate(args.templates, args.image, args.K, args.out, bbox=args.bbox, obj_id=args.obj_id,
                       detections=args.detections, scene_id=args.scene_id, im_id=args.im_id, weights=args.weights,
                       random_init=args.random_init, device=args.device, cache_dir=args.cache_dir,
                       refinement=refinement, matcher=args.matcher)  # fmt: skip
    n = len(res["poses"])
    ok = sum(p["success"] for p in res["poses"])
    print(f"{ok}/{n} poses estimated in {res['seconds_total']:.2f} s ({res['seconds']:.2f} s estimating, the rest "
          f"loading the model and embedding the templates) -> {args.out} "
          f"(overlay {args.out.with_name(args.out.stem + '_overlay.png')})")  # fmt: skip
    if ok < n and not args.allow_failures:
        reasons = sorted({p["reason"] for p in res["poses"] if not p["success"]})
        print(f"opformer-mf: {n - ok} of {n} detections got no pose ({'; '.join(reasons)}); pass --allow-failures "
              "to exit 0 anyway", file=sys.stderr)  # fmt: skip
        return 1
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# bop
# ----------------------------------------------------------------------------------------------------------------------
def _add_bop(sub) -> None:
    p = sub.add_parser("bop", parents=[_verbose()],
                       help="BOP datasets: run a submission, score results, make synthetic test sets")
    bsub = p.add_subparsers(dest="bop_cmd", required=True, metavar="{evaluate,synth,run}")
    _add_bop_evaluate(bsub)
    _add_bop_synth(bsub)
    _add_bop_run(bsub)


def _add_bop_evaluate(bsub) -> None:
    e = bsub.add_parser(
        "evaluate", parents=[_verbose()],
        help="score a pose CSV exactly as the BOP toolkit does",
        description="Score a BOP results file ({method}_{dataset}-{split}.csv: scene_id,im_id,obj_id,score,R,t,time) "
        "against a dataset's ground truth with models_eval/. localization = BOP19 average recall (VSD, MSSD, MSPD); "
        "detection = BOP24 mAP (MSSD, MSPD). Prints a per-object and overall table and writes the scores JSON with "
        "the toolkit's key names. A file whose name names another dataset is refused.",
    )
    e.add_argument("--dataset", type=Path, required=True, help="BOP dataset root (models_eval/, SPLIT/, targets)")
    e.add_argument("--split", default="test", help="split folder (default test)")
    e.add_argument("--results", type=Path, required=True, help="results CSV")
    e.add_argument("--task", choices=["localization", "detection"], default="localization",
                   help="localization (BOP19 AR) or detection (BOP24 mAP)")  # fmt: skip
    e.add_argument("--no-vsd", action="store_true", help="skip VSD (no rendering); the BOP19 AR is then not reported")
    e.add_argument("--targets", default=None, help="targets file name (default test_targets_bop19/bop24.json)")
    e.add_argument("--out", type=Path, default=None, help="scores JSON (default: next to the results file)")
    e.add_argument("--strict", action="store_true", help="fail (instead of warning) when no row matches a target")
    e.set_defaults(func=_cmd_bop_evaluate)


def _cmd_bop_evaluate(args) -> int:
    from opformer_mf.bop.evaluate import format_table
    from opformer_mf.workflows.evaluation import score_results

    res, out = score_results(args.dataset, args.results, split=args.split, task=args.task, use_vsd=not args.no_vsd,
                             targets_filename=args.targets, out_json=args.out, strict=args.strict)  # fmt: skip
    print(format_table(res))
    print(f"scores written to {out}")
    return 0


def _add_bop_synth(bsub) -> None:
    p = bsub.add_parser(
        "synth", parents=[_verbose()],
        help="render a synthetic BOP test split (GT, targets, default detections) from meshes",
        description="Render textured meshes into cluttered multi-object scenes at random poses and write a BOP "
        "dataset: models/ + models_eval/ with models_info.json, {split}/{scene}/ with rgb, depth, mask, mask_visib and "
        "scene_camera/gt/gt_info JSON (as bop_toolkit computes them), test_targets_bop19/24.json, camera.json and "
        "default detections (CNOS format: ground-truth masks with jitter plus false positives).",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--meshes", nargs="+", type=Path, metavar="MESH",
                     help="mesh files (PLY/OBJ/GLB, textured or vertex-coloured) or folders of them (a BOP models/ "
                     "folder: ids from the obj_XXXXXX.ply names)")  # fmt: skip
    src.add_argument("--procedural", type=int, metavar="N", help="use N procedurally textured objects instead")
    p.add_argument("--out", type=Path, required=True, help="output dataset folder (must not exist)")
    p.add_argument("--obj-ids", type=int, nargs="+", help="object id of each mesh (default: from BOP names, else 1..N)")
    p.add_argument("--scenes", type=int, default=2, help="number of scenes (default 2)")
    p.add_argument("--images-per-scene", type=int, default=10, help="images per scene (default 10)")
    p.add_argument("--objects-per-image", type=int, nargs=2, default=(3, 5), metavar=("MIN", "MAX"),
                   help="objects per image, inclusive range (default 3 5)")  # fmt: skip
    p.add_argument("--max-instances", type=int, default=2, help="max instances of one object per image (default 2)")
    p.add_argument("--width", type=int, default=640, help="image width (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height (default 480)")
    p.add_argument("--split", default="test", help="split folder name (default test)")
    p.add_argument("--dataset-name", default="synth", help="dataset name used in the detections file name")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--det-jitter", type=float, default=0.05, help="default-detection jitter, fraction of bbox size")
    p.add_argument("--fp-rate", type=float, default=0.1, help="false positive detections per true one (default 0.1)")
    p.add_argument("--units", choices=["mm", "cm", "m", "auto"], default="mm", help="units of the mesh files")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.set_defaults(func=_cmd_bop_synth)


def _cmd_bop_synth(args) -> int:
    from opformer_mf.workflows.synth import make_synthetic_dataset

    print(make_synthetic_dataset(args.out, meshes=args.meshes, procedural=args.procedural, obj_ids=args.obj_ids,
                                 overwrite=args.overwrite, n_scenes=args.scenes, images_per_scene=args.images_per_scene,
                                 objects_per_image=tuple(args.objects_per_image), width=args.width, height=args.height,
                                 split=args.split, dataset_name=args.dataset_name, seed=args.seed,
                                 detections_jitter=args.det_jitter, false_positive_rate=args.fp_rate,
                                 max_instances=args.max_instances, units=args.units))  # fmt: skip
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# bop run (one self-contained block: the parser and the command)
# ----------------------------------------------------------------------------------------------------------------------
def _add_bop_run(sub) -> None:
    r = sub.add_parser(
        "run", parents=[_verbose()],
        help="BOP dataset -> onboarding -> poses -> METHOD_DATASET-SPLIT.csv -> scores (resumable)",
        description="Make a BOP submission in one command: onboard every object into RUN_DIR/objects/ (NeRF from "
        "onboarding_static for the model-free track, CAD templates from models/ with --onboarding models), estimate "
        "the poses of the target images from the default detections (localization: the inst_count best detections "
        "per target object; detection: those above --det-threshold, at most 100 per image), write "
        "METHOD_DATASET-SPLIT.csv with per-image times, score it when the split has ground truth, and write "
        "summary.json, time_table.txt and overlays.png. Killed and started again with the same command, it goes on "
        "where it stopped. Under `torchrun --nproc-per-node=N` objects and images are shared among the ranks.",
    )
    r.add_argument("--dataset", type=Path, required=True, help="BOP dataset root")
    r.add_argument("--split", default="test", help="split folder (default test)")
    r.add_argument("--out", type=Path, required=True, help="run folder RUN_DIR (created, or resumed)")
    r.add_argument("--task", choices=["localization", "detection"], default="localization",
                   help="localization (BOP19 targets) or detection (BOP24 targets)")  # fmt: skip
    r.add_argument("--detections", type=Path, default=None,
                   help="default-detections JSON (default: the one default_detections/*_DATASET-SPLIT.json)")
    r.add_argument("--onboarding", choices=["static", "models"], default="static",
                   help="static: NeRF from onboarding_static (model-free); models: CAD templates from models/")
    r.add_argument("--objects", default=None, help="comma-separated object ids (default: all of models_info.json)")
    r.add_argument("--method", default="opformer", help="method name in the CSV name (no '_' or '-')")
    r.add_argument("--preset", choices=NERF_PRESETS, metavar="NAME", default="fast",
                   help="NeRF preset of the model-free track (default fast)")
    r.add_argument("--steps", type=int, default=None, help="NeRF training steps (overrides the preset)")
    r.add_argument("--max-views", type=int, default=None, help="onboarding views per object (evenly spread)")
    r.add_argument("--level", type=int, default=1, choices=range(4), help="icosphere level of the templates")
    r.add_argument("--size", type=int, default=224, help="template size in pixels (default 224)")
    w = r.add_mutually_exclusive_group()
    w.add_argument("--weights", type=Path, default=None, help="model file (default: the shipped small model)")
    w.add_argument("--random-init", action="store_true", help="untrained network of the default architecture (timing)")
    r.add_argument("--max-images", type=int, default=None, help="only the first N target images")
    r.add_argument("--det-threshold", type=float, default=0.1, help="detection task: minimum detection score")
    r.add_argument("--no-vsd", action="store_true", help="score BOP19 without VSD (no rendering)")
    r.add_argument("--retry-failed", action="store_true", help="redo objects / images a previous session failed")
    r.add_argument("--matcher", choices=MATCHERS, metavar="NAME", default="both", help=MATCHER_HELP)
    r.add_argument("--refine", choices=REFINE_MODES, metavar="MODE", default="none",
                   help="none, rgb, depth or auto: pose refinement after PnP (as estimate's --refine; depth uses the "
                        "test images' depth)")
    r.add_argument("--refine-iters", type=int, default=3, metavar="N", help="refinement updates at most (default 3)")
    r.add_argument("--device", default="auto", help=DEVICE_HELP)
    r.set_defaults(func=_cmd_bop_run)


def _cmd_bop_run(args) -> int:
    from opformer_mf.workflows.bop_run import BopRunConfig, run_bop
    from opformer_mf.workflows.bop_run.report import format_time_table

    objects = None
    if args.objects:
        try:
            objects = tuple(int(v) for v in args.objects.split(",") if v.strip())
        except ValueError:
            raise CliError(f"--objects {args.objects!r}: expected comma-separated integer ids") from None
    cfg = BopRunConfig(dataset=args.dataset, out=args.out, split=args.split, task=args.task,
                       detections=args.detections, onboarding=args.onboarding, objects=objects, method=args.method,
                       preset=args.preset, nerf_steps=args.steps, max_views=args.max_views, level=args.level,
                       template_size=args.size, weights=args.weights, random_init=args.random_init,
                       max_images=args.max_images,
                       device=args.device, det_score_threshold=args.det_threshold, use_vsd=not args.no_vsd,
                       retry_failed=args.retry_failed, refine=args.refine, refine_iters=args.refine_iters,
                       matcher=args.matcher)  # fmt: skip
    s = run_bop(cfg)
    if "csv" not in s:  # a rank other than 0: rank 0 reports
        return 0
    print(format_time_table(s["times"]))
    sc = s["scores"] or {}
    score = sc.get("bop19_average_recall", sc.get("bop24_mAP"))
    if score is None:
        score = sc.get("bop19_average_recall_mssd_mspd")
    print(f"{s['rows']} poses of {s['images_ok']}/{s['images']} images ({len(s['images_failed'])} failed), "
          f"{s['objects_ok']}/{s['objects']} objects onboarded -> {s['csv']}"
          + ("" if score is None else f"; score {100 * score:.2f}") + f"; summary {args.out / 'summary.json'}")
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# ----------------------------------------------------------------------------------------------------------------------
# train, train-data (the estimator's own parsers: their --help documents every option)
# ----------------------------------------------------------------------------------------------------------------------
TRAINING = {
    "train-data": ("opformer_mf.estimator.training.data",
                   "render a synthetic training set (procedural objects, templates, scenes, crops) into shards"),
    "train": ("opformer_mf.estimator.training.loop",
              "train OPFormer on a training set (resumable; torchrun for several GPUs)"),
}


def _add_training(sub) -> None:
    """Listed here for --help; `main` hands their arguments to the training modules' own parsers."""
    for name, (_, what) in TRAINING.items():
        sub.add_parser(name, help=what, add_help=False)


def _run_training(name: str, argv: list[str]) -> int:
    import importlib

    return int(importlib.import_module(TRAINING[name][0]).main(argv) or 0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="opformer-mf",
        description="Onboard unseen objects (CAD mesh, posed masked views, or a phone video) into templates, and "
        "estimate their 6D poses with OPFormer.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    _add_demo(sub)
    _add_templates(sub)
    _add_onboard(sub)
    _add_estimate(sub)
    _add_bop(sub)
    _add_capture(sub)
    _add_training(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from opformer_mf.workflows.outputs import Terminated, sigterm_as_interrupt

    argv = sys.argv[1:] if argv is None else list(argv)
    lead = 1 if argv[:1] in (["-v"], ["--verbose"]) else 0
    if argv[lead:lead + 1] and argv[lead] in TRAINING:  # the training modules parse their own arguments
        rest = [a for a in argv[lead + 1:] if a not in ("-v", "--verbose")]
        verbose = bool(lead) or len(rest) < len(argv) - lead - 1
        run = lambda: _run_training(argv[lead], rest)  # noqa: E731
    else:
        args = build_parser().parse_args(argv)
        logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                            format="%(levelname)s %(name)s: %(message)s")  # fmt: skip
        if args.verbose:
            logging.getLogger().setLevel(logging.DEBUG)  # also when logging was set up before (in-process calls)
        verbose = args.verbose
        run = lambda: int(args.func(args) or 0)  # noqa: E731
    try:
        with sigterm_as_interrupt():
            return run()
    except (CliError, OSError, ValueError, RuntimeError, ImportError) as e:  # RuntimeError: e.g. no EGL
        if verbose:
            raise
        print(f"opformer-mf: error: {e}", file=sys.stderr)
        return 2
    except Terminated:
        print("opformer-mf: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("opformer-mf: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
