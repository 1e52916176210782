"""NeRF onboarding benchmark (issue 3): quality against training time, onboarding wall time, hash-grid and sampler
throughput, peak GPU memory. One call gives every figure the issue asks for.

    python benchmarks/bench_nerf.py --out /tmp/bench_nerf               # GPU, the issue's setting (~4-5 min, H100)
    python benchmarks/bench_nerf.py --out /tmp/bench_nerf --nerfacc     # + nerfacc's sampler (its JIT build ~1 min)
    python benchmarks/bench_nerf.py --smoke --out /tmp/bench_smoke      # CPU, tiny sizes: the script end to end
    python benchmarks/bench_nerf.py --replot RUN/bench_nerf.json --out /tmp/p  # only psnr_vs_time.png, again

Needs ``import opformer_mf`` (an install, or PYTHONPATH as ``benchmarks/device_setup.sh`` sets it); runs from any
directory. Sections, in order (the JSON is rewritten after each, so a run cut short keeps what it measured):

1. capture: ``make_synthetic_capture(make_textured_object(seed=1))``: 50 up + 50 down views at 512 x 512, 8 held-out
   views with ground truth, read back as ``opformer-mf onboard`` reads them (``read_bop_onboarding`` + ``HeldOut``).
2. hashgrid: forward + backward of 2^18 points (L 16, F 2, T 2^19) per backend (torch, Triton, tinycudann when
   importable), fp32 and under fp16 autocast; the first call of each is timed on its own (Triton's JIT compile).
3. warmup: the field's Triton kernels in every specialisation training and rendering use, then a 30-step training
   run and one render: compile and CUDA start-up costs land here, never in the timed runs below.
4. curves: per ``--presets``, training with ``max_seconds = --curve-seconds`` (the lr decay follows the clock) and the
   held-out quality (``workflows.onboard.quality_report``: masked PSNR / SSIM, depth MAE mm and % of the diameter,
   NOCS error) at ``--eval-at`` seconds of training; the training clock is paused and synchronised while evaluating.
5. profile: on a copy of the last curve's model: marching time against the early-termination first round (and
   Phase A over the occupied region against the whole box), one training step split into CUDA-synchronised phases,
   an occupancy update, one 420 px template render per (chunk, first round), and torch.profiler's top kernels.
6. onboarding: per budget S (``--budgets``, then one at the curve's time to 32 dB): ``train_nerf`` with
   ``max_seconds = S`` (checkpoint written) + ``templates_from_nerf`` (object frame from the density and 162 templates
   at 420 px). Onboarding wall time = the whole ``train_nerf`` call (set-up, training, checkpoint) + templates.
7. nerfacc (``--nerfacc``, CUDA): the extension's build time (before the profile, which then times nerfacc's
   sampler on the same rays as ours) and, last, a curve with it.

Issue 24 (a capture the generator does not make as such): ``--outside`` renders it with a headlight and states its K
for pixel centres at (u + 0.5, v + 0.5), read as OpenCV's (half a pixel off; ``--k-convention opencv`` states it right,
the clean reference); ``--pose-noise 0.3 2`` turns and moves every onboarding pose as an estimated camera is off;
``--object-span 0.2 0.3`` makes the object small in the frame; ``--curve-specs fast:on fast:off default:on@90`` trains
presets at their own budget with camera refinement on / off; ``--cli-onboard fast@20`` times ``opformer-mf onboard``
from the shell to its last file (quality.json) on an empty Triton cache (``+opencv``: K restated first), first of all
sections, and reports its stages: start (process start and imports, what the stages do not hold), quality.json's
stages, the set-up's parts, the warm-up thread's, and the exit after the last file.

Writes four files to OUT: bench_nerf.json, psnr_vs_time.png (held-out PSNR against training seconds, a line per
curve, stars for the onboarding runs), heldout.png (the best onboarding run's held-out GT | NeRF | depths | error)
and torch_profile.txt (CUDA); scratch (capture, checkpoints) goes to --work. Prints a summary, the last line as JSON.
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import logging
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import torch

T_START = time.perf_counter()

TARGETS = {"psnr_db": 32.0, "depth_mae_pct_diameter": 0.5, "onboarding_s": 20.0, "peak_gpu_gb": 8.0}


# ----------------------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------------------
def say(msg: str) -> None:
    print(f"[+{time.perf_counter() - T_START:6.1f} s] {msg}", flush=True)


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def reset_peak(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)


def peak_gb(dev: torch.device) -> dict | None:
    if dev.type != "cuda":
        return None
    return {"allocated_gb": torch.cuda.max_memory_allocated(dev) / 2**30,
            "reserved_gb": torch.cuda.max_memory_reserved(dev) / 2**30}  # fmt: skip


def timed_mean(fn, dev: torch.device, repeats: int, warmup: int = 2) -> float:
    """Mean seconds of fn() over repeats calls after warm-ups, synchronised."""
    for _ in range(warmup):
        fn()
    sync(dev)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    sync(dev)
    return (time.perf_counter() - t0) / repeats


class Deadline:
    """Optional sections are skipped once the run has used this many seconds (a device call has a hard limit)."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def left(self) -> float:
        return self.seconds - (time.perf_counter() - T_START)

    def allows(self, need_s: float, what: str, results: dict) -> bool:
        if self.left() >= need_s:
            return True
        say(f"skipping {what}: needs ~{need_s:.0f} s, {self.left():.0f} s left before --deadline-s")
        results.setdefault("skipped", []).append(what)
        return False


def env_info(dev: torch.device) -> dict:
    from importlib import metadata

    def version(pkg: str) -> str | None:
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return None

    info = {"python": platform.python_version(), "torch": torch.__version__, "device": str(dev),
            "triton": version("triton"), "nerfacc": version("nerfacc"),
            "tinycudann": importlib.util.find_spec("tinycudann") is not None, "cpu_count": os.cpu_count()}  # fmt: skip
    if dev.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(dev)
        info["cuda"] = torch.version.cuda
        try:
            info["driver"] = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                                            capture_output=True, text=True, timeout=20).stdout.strip()  # fmt: skip
        except (OSError, subprocess.SubprocessError):
            pass
    repo = Path(__file__).resolve().parent.parent
    try:
        info["commit"] = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                                        timeout=20, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=20).stdout.strip()  # fmt: skip
        info["dirty"] = bool(dirty)
    except (OSError, subprocess.SubprocessError):
        info["commit"] = None
    return info


def settings(args) -> dict:
    """Sizes of the run: the issue's (GPU) or tiny ones (--smoke, CPU)."""
    if args.smoke:
        s = dict(size=64, n_up=8, n_down=8, n_heldout=2, faces=3000, level=0, tsize=56, hash_points=2**12,
                 hash_repeats=2, warmup_steps=5, repeats=2, profile_steps=2, template_renders=1)  # fmt: skip
    else:
        s = dict(size=512, n_up=50, n_down=50, n_heldout=8, faces=None, level=2, tsize=420, hash_points=2**18,
                 hash_repeats=20, warmup_steps=30, repeats=10, profile_steps=5, template_renders=3)  # fmt: skip
    if args.views:
        s.update(n_up=(args.views + 1) // 2, n_down=args.views // 2)
    s["outside"] = bool(args.outside)
    s["k_convention"] = args.k_convention
    s["pose_noise"] = list(args.pose_noise) if args.pose_noise else None
    s["span"] = list(args.object_span) if args.object_span else None
    return s


def nerf_config(preset: str, dev: torch.device, **kw):
    from opformer_mf.nerf.config import NerfConfig

    # steps is only a cap: every timed run is bounded by max_seconds. sampler "torch" unless asked: "auto" would
    # JIT-build nerfacc (~1 min) on first use.
    base = dict(steps=10**7, device=str(dev), sampler="torch", log_every=10**9, checkpoint_every=0)
    base.update(kw)
    return NerfConfig.preset(preset, **base)


# ----------------------------------------------------------------------------------------------------------------------
# sections
# ----------------------------------------------------------------------------------------------------------------------
def headlight_renderer(width: int, height: int):
    """The project's renderer with a headlight (the light at the camera, whatever light the caller asks for), as a
    renderer made for viewing rather than for the project's captures lights a scene: the object's shading changes
    with the view, which no view-independent colour explains."""
    from opformer_mf.templates.renderer import Light, Renderer

    class HeadlightRenderer(Renderer):
        def render(self, mesh, K, poses, light=None, background=None):
            return super().render(mesh, K, poses, light=Light(np.array([0.0, 0.0, -1.0]), ambient=0.3, diffuse=0.7),
                                  background=background)  # fmt: skip

    return HeadlightRenderer(width, height)


def state_corner_convention(root: Path) -> None:
    """Restate every ``cam_K`` of a capture for pixel centres at (u + 0.5, v + 0.5) (BlenderProc's, COLMAP's): cx, cy
    + 0.5. The images stay as rendered, so a reader that takes the file for OpenCV's centres is half a pixel off."""
    for cam_file in root.rglob("scene_camera.json"):
        cams = json.loads(cam_file.read_text())
        for c in cams.values():
            c["cam_K"][2] += 0.5
            c["cam_K"][5] += 0.5
        cam_file.write_text(json.dumps(cams))


def perturb_onboarding_poses(root: Path, deg: float, mm: float, seed: int = 1) -> dict:
    """Every onboarding view's pose (``onboarding_static/*/scene_gt.json``) turned by ``deg`` and moved by ``mm`` in
    its camera frame (``geometry.perturb_poses``), as an estimated camera is off; the held-out truth stays exact.
    Returns the poses before the noise, {(scene folder name, image id): T [4, 4]}."""
    from opformer_mf.geometry import perturb_poses

    rng = np.random.default_rng(seed)
    exact = {}
    for gt_file in sorted((root / "onboarding_static").rglob("scene_gt.json")):
        gt = json.loads(gt_file.read_text())
        for im_id, entries in gt.items():
            for e in entries:
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = np.reshape(e["cam_R_m2c"], (3, 3)), e["cam_t_m2c"]
                exact.setdefault((gt_file.parent.name, int(im_id)), T)
                P = perturb_poses(T, deg, mm, rng)[0]
                e["cam_R_m2c"], e["cam_t_m2c"] = P[:3, :3].reshape(-1).tolist(), P[:3, 3].tolist()
        gt_file.write_text(json.dumps(gt))
    return exact


def make_capture(root: Path, s: dict, keep_exact: bool = False) -> tuple[object, object, dict]:
    """The project's own capture, or with ``s["outside"]`` one it did not make: headlight shading and K stated in
    the other pixel-centre convention (read as OpenCV's, as the CLI does for BOP folders). ``keep_exact``: with pose
    noise, ``info["exact_T_cam_from_obj"]`` [N, 4, 4] holds the training views' poses before the noise."""
    from opformer_mf.readers import read_bop_onboarding
    from opformer_mf.workflows.onboard import HeldOut
    from opformer_mf.synthetic.procedural import make_textured_object
    from opformer_mf.synthetic.capture import make_synthetic_capture

    t0 = time.perf_counter()
    mesh = make_textured_object(seed=1, faces_target=s["faces"])
    renderer = headlight_renderer(s["size"], s["size"]) if s.get("outside") else None
    try:
        cap = make_synthetic_capture(mesh, root, obj_id=1, n_up=s["n_up"], n_down=s["n_down"], width=s["size"],
                                     height=s["size"], n_heldout=s["n_heldout"], seed=0, overwrite=True,
                                     renderer=renderer, span=s.get("span") or (0.5, 0.78))  # fmt: skip
    finally:
        if renderer is not None:
            renderer.close()
    if s.get("outside") and s.get("k_convention", "corner") == "corner":
        state_corner_convention(root)
    exact = perturb_onboarding_poses(root, *s["pose_noise"]) if s.get("pose_noise") else None
    t1 = time.perf_counter()
    views = read_bop_onboarding(root / "onboarding_static", 1)
    held = HeldOut.from_synthetic_capture(root)
    t2 = time.perf_counter()
    info = {"views": len(views), "size": s["size"], "heldout": len(held.views), "diameter_mm": cap.diameter,
            "mesh_faces": int(len(mesh.faces)), "generate_s": t1 - t0, "read_s": t2 - t1,
            "fg_fraction": float(np.mean([m.mean() for m in views.masks])), "outside": bool(s.get("outside")),
            "k_convention": s.get("k_convention", "corner") if s.get("outside") else "opencv",
            "pose_noise_deg_mm": s.get("pose_noise"), "span": s.get("span"), "root": str(root)}  # fmt: skip
    if exact is not None and keep_exact:  # in the reader's order of views (each named by its image file)
        info["exact_T_cam_from_obj"] = np.stack([exact[(Path(n).parent.parent.name, int(Path(n).stem))]
                                                 for n in views.names])  # fmt: skip
    return views, held, info


def bench_hashgrid(dev: torch.device, s: dict) -> dict:
    from opformer_mf.nerf.hashgrid import BackendUnavailableError, HashGridEncoding, tcnn_available, triton_available

    out: dict = {"points": s["hash_points"], "levels": 16, "features": 2, "log2_T": 19, "rows": []}
    n = s["hash_points"]
    for backend in ("torch", "triton", "tcnn"):
        if backend != "torch" and dev.type != "cuda":
            out["rows"].append({"backend": backend, "skipped": "needs CUDA"})
            continue
        if backend == "triton" and not triton_available():
            out["rows"].append({"backend": backend, "skipped": "triton not importable"})
            continue
        if backend == "tcnn" and not tcnn_available():
            out["rows"].append({"backend": backend, "skipped": "tinycudann not installed"})
            continue
        try:
            enc = HashGridEncoding(16, 2, 19, 16, 2048.0, backend=backend).to(dev)
        except BackendUnavailableError as e:
            out["rows"].append({"backend": backend, "skipped": str(e)})
            continue
        g = torch.Generator(device=dev).manual_seed(0)
        x = torch.rand(n, 3, device=dev, generator=g)
        for mode in ("fp32", "fp16-autocast"):
            if mode != "fp32" and dev.type != "cuda":
                continue
            ctx = (lambda: torch.autocast("cuda", dtype=torch.float16)) if mode != "fp32" else None

            def fwd_bwd():
                enc.params.grad = None
                if ctx is None:
                    y = enc(x)
                else:
                    with ctx():
                        y = enc(x)
                y.backward(torch.ones_like(y))

            def fwd():
                with torch.no_grad():
                    if ctx is None:
                        enc(x)
                    else:
                        with ctx():
                            enc(x)

            sync(dev)
            t0 = time.perf_counter()
            fwd_bwd()  # first call: JIT compile for Triton
            sync(dev)
            first = time.perf_counter() - t0
            t_fb = timed_mean(fwd_bwd, dev, s["hash_repeats"], warmup=3)
            t_f = timed_mean(fwd, dev, s["hash_repeats"], warmup=3)
            out["rows"].append({
                "backend": backend, "mode": mode, "first_call_s": first, "fwd_bwd_ms": 1e3 * t_fb,
                "fwd_bwd_Mpts_per_s": n / t_fb / 1e6, "fwd_ms": 1e3 * t_f, "fwd_Mpts_per_s": n / t_f / 1e6,
            })  # fmt: skip
            r = out["rows"][-1]
            say(f"hash grid {backend:6s} {mode:13s}: fwd+bwd {r['fwd_bwd_ms']:.2f} ms = {r['fwd_bwd_Mpts_per_s']:.1f} "
                f"M points/s, fwd {r['fwd_ms']:.2f} ms (first call {first:.2f} s)")  # fmt: skip
        del enc
    return out


def warm_up(views, held, preset: str, dev: torch.device, s: dict) -> dict:
    """Compile and start up everything the timed runs use, outside their clocks."""
    from opformer_mf.nerf.config import NerfConfig
    from opformer_mf.nerf.field import NerfField
    from opformer_mf.nerf.trainer import train_nerf

    info: dict = {}
    cfg = nerf_config(preset, dev)
    t0 = time.perf_counter()
    if dev.type == "cuda":
        # Triton specialises integer arguments on divisibility by 16: both kinds of point count, fp16 (autocast:
        # training, rendering) and fp32 outputs (the backend's first-use check), forward and backward.
        c = NerfConfig.preset(preset)
        field = NerfField(c.n_levels, c.n_features_per_level, c.log2_hashmap_size, c.base_resolution, c.max_resolution,
                          c.hidden_dim, c.geo_feat_dim, c.sh_degree, backend=c.hashgrid_backend).to(dev)  # fmt: skip
        info["hashgrid_backend"] = field.encoding.resolved_backend(dev)
        for n in (4096, 4099):
            for amp in (True, False):
                x = torch.rand(n, 3, device=dev) * 2 - 1
                d = torch.nn.functional.normalize(torch.randn(n, 3, device=dev), dim=-1)
                with torch.autocast("cuda", dtype=torch.float16, enabled=amp):
                    sigma, rgb = field(x, d)
                (sigma.sum() + rgb.sum()).backward()
                with torch.no_grad(), torch.autocast("cuda", dtype=torch.float16, enabled=amp):
                    field.density(x)
        sync(dev)
        del field
    info["kernels_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    model = train_nerf(views, nerf_config(preset, dev, steps=s["warmup_steps"]), progress=False)
    v = held.views
    model.render(v.K[0], v.T_cam_from_obj[0], v.images.shape[2], v.images.shape[1])
    sync(dev)
    info["train_and_render_s"] = time.perf_counter() - t1
    info["sampler"] = model.renderer().resolved_sampler()
    say(f"warm-up: kernels {info['kernels_s']:.1f} s, {s['warmup_steps']}-step training + a render "
        f"{info['train_and_render_s']:.1f} s (backend {info.get('hashgrid_backend', 'torch')}, sampler "
        f"{info['sampler']})")  # fmt: skip
    del cfg
    return info


def evaluate(model, held) -> dict:
    from opformer_mf.workflows.onboard import quality_report

    t0 = time.perf_counter()
    q = quality_report(model, held)
    q["eval_s"] = time.perf_counter() - t0
    return q


def expected_depth_mae(model, held) -> dict:
    """Depth MAE of the opacity-gated expected termination depth, for comparison with the report's, which scores
    the median depth the templates hold."""
    from opformer_mf.image_metrics import depth_errors

    v = held.views
    H, W = v.images.shape[1:3]
    errs = []
    for i in range(len(v)):
        r = model.render(v.K[i], v.T_cam_from_obj[i], W, H, surface="expected")
        errs.append(depth_errors(r["depth"], held.depth[i], held.diameter))
    return {"expected_" + k: float(np.nanmean([e[k] for e in errs])) for k in errs[0]}


def parse_curve_spec(text: str) -> tuple[str, str, float]:
    """``"fast:on@60"`` -> ("fast", "on", 60.0): a preset trained for its own steps with camera refinement on / off
    (default off), stopped at the cap in seconds (default 120) if it has not finished by then."""
    body, _, cap = text.partition("@")
    preset, _, cam = body.partition(":")
    cam = cam or "off"
    if cam not in ("on", "off"):
        raise SystemExit(f"--curve-specs: camera refinement must be on or off, got {text!r}")
    return preset, cam, float(cap) if cap else 120.0


def run_own_budget_curve(views, held, spec: str, dev: torch.device, eval_at: list[float]) -> tuple:
    """A preset at its own budget (its steps, the lr schedule on steps), evaluated at ``eval_at`` seconds and at
    the end; the cap only guards the device time."""
    from opformer_mf.nerf.config import NerfConfig

    preset, cam, cap = parse_curve_spec(spec)
    steps = NerfConfig.preset(preset).steps
    res, model = run_curve(views, held, preset, dev, cap, [t for t in eval_at if t < cap], steps=steps,
                           camera_opt=cam)  # fmt: skip
    res["spec"] = spec
    res["cameras"] = model.train_stats.get("cameras")
    return res, model


# `opformer-mf onboard` without the warm-up thread (nerf/warmup.py): the comparison run of `--cli-onboard ...+nowarm`
NO_WARMUP_CLI = """
import sys
import opformer_mf.nerf.warmup as w

class NoWarmup:
    seconds, error = {}, None
    def __init__(self, *args, **kwargs): pass
    def wait(self): return 0.0

w.Warmup = NoWarmup
from opformer_mf.cli import main
sys.exit(main(sys.argv[1:]))
"""


def parse_cli_spec(spec: str) -> tuple[str, float, bool, bool]:
    """``"fast@20+opencv+nowarm"`` -> ("fast", 20.0, restate K, warm-up thread): the preset, its ``--max-seconds``
    (default 20), ``+opencv`` (K restated for OpenCV's centres first), ``+nowarm`` (without the warm-up thread)."""
    head, *flags = spec.split("+")
    if set(flags) - {"opencv", "nowarm"}:
        raise SystemExit(f"--cli-onboard: unknown flags in {spec!r} (known: +opencv, +nowarm)")
    preset, _, sec = head.partition("@")
    return preset, float(sec or 20.0), "opencv" in flags, "nowarm" not in flags


def run_cli_onboard(root: Path, work: Path, preset: str, seconds: float, s: dict, restate_opencv: bool,
                    warmup: bool = True) -> dict:
    """``opformer-mf onboard`` as a user runs it, timed from the shell to its exit (every file written): read the
    capture, set up, compile, train, templates, write. ``restate_opencv``: on a copy whose K is restated for
    OpenCV's centres (what ``--pixel-center corner`` does; nothing to do where the K is stated right already).
    ``warmup=False``: without the warm-up thread."""
    src = root
    restate_opencv = restate_opencv and bool(s.get("outside")) and s.get("k_convention", "corner") == "corner"
    if restate_opencv:
        src = work / "capture_opencv"
        shutil.rmtree(src, ignore_errors=True)
        shutil.copytree(root, src)
        for cam_file in src.rglob("scene_camera.json"):
            cams = json.loads(cam_file.read_text())
            for c in cams.values():
                c["cam_K"][2] -= 0.5
                c["cam_K"][5] -= 0.5
            cam_file.write_text(json.dumps(cams))
    out = work / f"cli_onboard_{preset}_{seconds:g}{'_opencv' if restate_opencv else ''}{'' if warmup else '_nowarm'}"
    shutil.rmtree(out, ignore_errors=True)
    entry = ["-m", "opformer_mf.cli"] if warmup else ["-c", NO_WARMUP_CLI]
    cmd = [sys.executable, *entry, "onboard", "--bop-onboarding", str(src), "--obj-id", "1",
           "--out", str(out), "--preset", preset, "--max-seconds", f"{seconds:g}", "--level", str(s["level"]),
           "--size", str(s["tsize"])]  # fmt: skip
    # a cold start as on a fresh machine: an empty Triton cache, so the CLI compiles every kernel itself
    env = {**os.environ, "TRITON_CACHE_DIR": tempfile.mkdtemp(prefix="triton_cold_")}
    t0 = time.perf_counter()
    # cwd: not the checkout, whose opformer_mf/ (without the nerf/ link device_setup.sh makes) would shadow PYTHONPATH
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=str(work))
    wall, t_exit = time.perf_counter() - t0, time.time()
    shown = " ".join(["-m opformer_mf.cli", *cmd[1 + len(entry):]]) + ("" if warmup else " (no warm-up thread)")
    res = {"cmd": shown, "rc": r.returncode, "shell_to_exit_s": wall, "stdout_tail": r.stdout[-1500:],
           "stderr_tail": r.stderr[-3000:], "restated_opencv": restate_opencv, "triton_cache": "empty",
           "warmup_thread": warmup}  # fmt: skip
    q_path = out / "quality.json"  # the command's last file
    if q_path.is_file():
        q = json.loads(q_path.read_text())
        res.update({k: q.get(k) for k in ("psnr", "ssim", "mask_iou", "depth_mae_pct_diameter", "stage_seconds",
                                          "warnings", "templates")})  # fmt: skip
        train = q.get("train", {})
        res.update(train_steps=train.get("steps"), setup_parts=train.get("setup_parts"), warmup=train.get("warmup"))
        # shell to the last file = to exit minus the exit (interpreter and CUDA teardown after quality.json); what
        # the stages do not hold before that is process start and imports (and argument checks)
        res["exit_s"] = max(t_exit - q_path.stat().st_mtime, 0.0)
        res["wall_s"] = wall - res["exit_s"]
        res["start_s"] = res["wall_s"] - sum((res.get("stage_seconds") or {}).values())
    else:
        res["wall_s"] = wall
    say(f"CLI onboard {preset} {seconds:g} s{' (K restated)' if restate_opencv else ''}"
        f"{'' if warmup else ' (no warm-up thread)'}: rc {r.returncode}, shell to "
        f"last file {res['wall_s']:.1f} s (exit {res.get('exit_s', 0.0):.1f} s more); PSNR {res.get('psnr')}, "
        f"{res.get('train_steps')} steps; {fmt_stages(res)}")  # fmt: skip
    return res


def fmt_stages(r: dict) -> str:
    """One line of a CLI run's stages (s): start (process start and imports), then quality.json's, the set-up's
    parts and the warm-up thread's."""
    st = {"start": r.get("start_s", float("nan")), **(r.get("stage_seconds") or {})}
    out = "stages " + ", ".join(f"{k} {v:.1f}" for k, v in st.items())
    if r.get("setup_parts"):
        out += "; set-up " + ", ".join(f"{k} {v:.2f}" for k, v in r["setup_parts"].items())
    w = r.get("warmup") or {}
    if w:
        out += (f"; warm-up thread kernels {w.get('kernels', 0.0):.1f}, waited "
                f"{w.get('waited_s', 0.0):.1f}{', error ' + str(w['error']) if w.get('error') else ''}")
    return out


def run_curve(views, held, preset: str, dev: torch.device, seconds: float, eval_at: list[float], **overrides) -> tuple:
    from opformer_mf.nerf.trainer import train_nerf

    cfg = nerf_config(preset, dev, max_seconds=seconds, **overrides)
    points: list[dict] = []

    def on_eval(model, info):
        q = evaluate(model, held)
        points.append({"target_s": info["target_s"], "seconds": info["seconds"], "step": info["step"],
                       "samples": info["samples"], **q})  # fmt: skip
        say(f"  {preset}: {info['seconds']:5.1f} s, step {info['step']:5d}: PSNR {q['psnr']:.2f} dB, SSIM "
            f"{q['ssim']:.3f}, depth MAE {q['depth_mae_mm']:.2f} mm ({q['depth_mae_pct_diameter']:.2f}%), "
            f"eval {q['eval_s']:.1f} s")  # fmt: skip

    reset_peak(dev)
    t0 = time.perf_counter()
    model = train_nerf(views, cfg, progress=False, eval_at=eval_at, on_eval=on_eval)
    wall = time.perf_counter() - t0
    mem = peak_gb(dev)
    st = dict(model.train_stats)
    final = evaluate(model, held)
    final.update(expected_depth_mae(model, held))
    res = {
        "preset": preset, "overrides": {k: v for k, v in overrides.items()}, "config": cfg.to_dict(),
        "train_stats": st, "call_wall_s": wall, "setup_and_eval_s": wall - st["seconds"],
        "steps_per_s": st["steps"] / max(st["seconds"], 1e-9),
        "samples_per_s": st["samples"] / max(st["seconds"], 1e-9),
        "samples_per_step": st["samples"] / max(st["steps"], 1), "peak_memory": mem, "points": points, "final": final,
        "time_to_target_s": time_to_psnr(points, TARGETS["psnr_db"]),
    }  # fmt: skip
    say(f"curve {preset}: {st['steps']} steps in {st['seconds']:.1f} s = {res['steps_per_s']:.1f} steps/s, "
        f"{res['samples_per_s'] / 1e6:.2f} M samples/s; final PSNR {final['psnr']:.2f} dB, depth MAE "
        f"{final['depth_mae_pct_diameter']:.2f}% (expected depth {final['expected_depth_mae_pct_diameter']:.2f}%); "
        f"peak {fmt_mem(mem)}; time to {TARGETS['psnr_db']:.0f} dB: {fmt_s(res['time_to_target_s'])}")  # fmt: skip
    return res, model


def time_to_psnr(points: list[dict], target: float) -> float | None:
    """Training seconds at which the held-out PSNR first reaches target, interpolated linearly between evaluations."""
    prev = None
    for p in points:
        if p["psnr"] >= target:
            if prev is None or prev["psnr"] >= target:
                return float(p["seconds"])
            f = (target - prev["psnr"]) / (p["psnr"] - prev["psnr"])
            return float(prev["seconds"] + f * (p["seconds"] - prev["seconds"]))
        prev = p
    return None


def _jsonable(v):
    if isinstance(v, (np.generic,)):
        return v.item()
    if isinstance(v, (np.ndarray, torch.Tensor)):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    return repr(v)


def fmt_s(v: float | None) -> str:
    return "not reached" if v is None else f"{v:.1f} s"


def fmt_mem(m: dict | None) -> str:
    return "n/a (CPU)" if m is None else f"{m['allocated_gb']:.2f} GB allocated ({m['reserved_gb']:.2f} GB reserved)"


class _CountingDensity:
    """Wraps field.density to count the points the sampler's early termination evaluates (host ints: no sync)."""

    def __init__(self, field) -> None:
        self.field, self.fn, self.points, self.calls = field, field.density, 0, 0

    def __enter__(self):
        def counted(x):
            self.points += int(x.shape[0])
            self.calls += 1
            return self.fn(x)

        self.field.density = counted
        return self

    def __exit__(self, *exc):
        del self.field.density  # the instance override goes; the method is back


def profile(model, views, dev: torch.device, s: dict, out_dir: Path, with_nerfacc: bool) -> dict:
    """Where a training step's and a template render's time goes, on a copy of a trained model."""
    from opformer_mf.nerf.adam import Adam
    from opformer_mf.nerf.rays import Cameras, PixelPool
    from opformer_mf.nerf.sampling import march_rays
    from opformer_mf.nerf.step_graph import StepBatch
    from opformer_mf.nerf.trainer import _batch_loss, _view_arrays
    from opformer_mf.templates.views import template_cameras

    model = copy.deepcopy(model)
    cfg = model.config
    images, masks, K, T, _ = _view_arrays(views)
    cams = Cameras.create(K, T, model.frame, dev)
    pool = PixelPool.build(images, masks, dev, band_rel=cfg.band_rel, band_min_px=cfg.band_min_px)
    rnd = model.renderer()
    field = model.field
    gen = torch.Generator(device=dev).manual_seed(123)
    res: dict = {}

    def batch(n_rays: int):
        idx, is_fg = pool.sample(n_rays, cfg.fg_fraction, gen)
        u, v = pool.u[idx], pool.v[idx]
        jit = torch.rand(2, n_rays, device=dev, generator=gen) - 0.5
        o, d, _ = cams.rays(pool.view[idx], u + jit[0], v + jit[1])
        bg = torch.rand(n_rays, 3, device=dev, generator=gen)
        target = torch.where(is_fg[:, None], pool.rgb[idx].float() * (1.0 / 255.0), bg)
        return o, d, is_fg, bg, target

    # batch size as the trainer would pick it for this model: ~target_samples kept samples
    model.train()
    o, d, *_ = batch(4096)
    with model.autocast():
        spr = max(rnd.sample(o, d, stratified=True, generator=gen).n_samples, 1) / 4096
    n_rays = int(min(cfg.max_rays, max(cfg.min_rays, cfg.target_samples / spr)) // 64 * 64)
    res["batch"] = {"samples_per_ray": spr, "n_rays": n_rays}
    o, d, is_fg, bg, target = batch(n_rays)

    # marching: kernels x early-termination first round; Phase A over the occupied region vs the whole box
    kernels = ["torch", "triton"] if dev.type == "cuda" and importlib.util.find_spec("triton") else ["torch"]
    rows = []
    for kern in kernels:
        rnd.march_kernel = kern
        for fr in (4, 8, 16, 32, 64, 128, 256):
            rnd.first_round = fr
            with _CountingDensity(field) as cnt, model.autocast():
                kept = rnd.sample(o, d, stratified=True, generator=gen).n_samples
            evals, rounds = cnt.points, cnt.calls

            def go():
                with model.autocast():
                    rnd.sample(o, d, stratified=True, generator=gen)

            ms = 1e3 * timed_mean(go, dev, s["repeats"])
            rows.append({"kernel": kern, "first_round": fr, "ms": ms, "density_points": evals, "rounds": rounds,
                         "kept_samples": kept})  # fmt: skip
            say(f"  march ({kern}), first round {fr:2d}: {ms:6.2f} ms, {rounds} rounds, {evals / 1e3:.1f} k density "
                f"points for {kept / 1e3:.1f} k kept samples ({n_rays} rays)")  # fmt: skip
    if len(kernels) > 1:  # the two kernels on this trained model's grid: the same samples?
        same = []
        for fr in (8, 32):
            rnd.first_round = fr
            got = []
            for kern in kernels:
                rnd.march_kernel = kern
                g2 = torch.Generator(device=dev).manual_seed(5)
                with model.autocast():
                    got.append(rnd.sample(o, d, stratified=True, generator=g2))
            a, b = got
            same.append(bool(a.n_samples == b.n_samples and torch.equal(a.ray_indices, b.ray_indices)
                             and torch.equal(a.t_starts, b.t_starts)))  # fmt: skip
        res["kernels_same_samples"] = same
        say(f"  torch and Triton kernels give the same samples (first round 8, 32): {same}")
    rnd.march_kernel = cfg.march_kernel
    rnd.first_round = cfg.march_first_round
    res["march"] = rows
    grid = model.grid

    def phase_a(whole_box: bool):
        if whole_box:
            grid.occupied_region = lambda: None
        try:
            return march_rays(o, d, grid, cfg.step_size, stratified=True, generator=gen)
        finally:
            grid.__dict__.pop("occupied_region", None)

    res["phase_a"] = {
        "occupied_region_ms": 1e3 * timed_mean(lambda: phase_a(False), dev, s["repeats"]),
        "whole_box_ms": 1e3 * timed_mean(lambda: phase_a(True), dev, s["repeats"]),
        "occupied_samples": phase_a(False).n_samples, "bounds": grid.occupied_bounds(),
        "occupied_fraction": float(grid.occupied_fraction()),
    }  # fmt: skip
    say(f"  phase A (occupancy lookups, no density): occupied region {res['phase_a']['occupied_region_ms']:.2f} ms, "
        f"whole box {res['phase_a']['whole_box_ms']:.2f} ms")  # fmt: skip
    if with_nerfacc and dev.type == "cuda":
        from opformer_mf.nerf.sampling import NerfaccSampler, nerfacc_status

        ok, why = nerfacc_status(dev)
        if ok:
            sampler = NerfaccSampler(grid)

            def sigma_fn(ts, te, ri):
                return field.density(o[ri] + (0.5 * (ts + te))[:, None] * d[ri])

            def nacc():
                with model.autocast():
                    return sampler(o, d, cfg.step_size, sigma_fn=sigma_fn, early_stop_eps=cfg.early_stop_eps,
                                   alpha_thre=cfg.alpha_thre, stratified=True, cone_angle=cfg.cone_angle)  # fmt: skip

            res["nerfacc_march"] = {"ms": 1e3 * timed_mean(nacc, dev, s["repeats"]), "kept_samples": nacc().n_samples}
            nm = res["nerfacc_march"]
            say(f"  march, nerfacc: {nm['ms']:.2f} ms, {nm['kept_samples'] / 1e3:.1f} k kept samples")
        else:
            res["nerfacc_march"] = {"skipped": why}

    # one eager training step, phase by phase (the trainer's batch and loss; syncs between phases)
    groups = [{"params": [field.encoding.params], "weight_decay": 0.0},
              {"params": field.mlp_parameters(), "weight_decay": cfg.mlp_weight_decay}]  # fmt: skip
    opt = Adam(groups, lr=1e-4, betas=cfg.betas, eps=cfg.eps)  # the trainer's optimiser
    use_amp = dev.type == "cuda" and cfg.amp
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp, init_scale=2.0**10)

    def step(phases: dict | None):
        def mark(name):
            if phases is not None:
                sync(dev)
                phases[name] = phases.get(name, 0.0) + time.perf_counter() - mark.t
                mark.t = time.perf_counter()

        mark.t = time.perf_counter()
        o, d, is_fg, bg, target = batch(n_rays)
        mark("rays")
        with model.autocast():
            samples = rnd.sample(o, d, stratified=True, generator=gen)
        mark("march")
        b = StepBatch(o, d, samples, target, bg, is_fg.float(), torch.ones(n_rays, device=dev),
                      torch.full((), 1.0 / n_rays, device=dev))  # fmt: skip
        with model.autocast():
            loss = _batch_loss(rnd, cfg, b)[0]  # the trainer's loss, run eagerly
        mark("forward")
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        mark("backward")
        scaler.step(opt)
        scaler.update()
        mark("optimizer")

    for kern in kernels:  # the configured kernel last: the profile below runs with it
        rnd.march_kernel = kern
        for _ in range(2):
            step(None)
        phases: dict = {}
        for _ in range(s["repeats"]):
            step(phases)
        ph = {k: 1e3 * v / s["repeats"] for k, v in phases.items()}
        ph["sum"] = sum(ph.values())
        res.setdefault("step_phases_ms_by_kernel", {})[kern] = ph
        res.setdefault("step_ms_unsynced_by_kernel", {})[kern] = 1e3 * timed_mean(lambda: step(None), dev, s["repeats"])
        say(f"  training step ({kern} kernels, synced phases): " + ", ".join(f"{k} {v:.2f}" for k, v in ph.items())
            + f" ms; unsynced {res['step_ms_unsynced_by_kernel'][kern]:.2f} ms")  # fmt: skip
    rnd.march_kernel = cfg.march_kernel
    res["step_phases_ms"] = ph
    res["step_ms_unsynced"] = res["step_ms_unsynced_by_kernel"][kernels[-1]]

    def occ():
        with model.autocast():
            grid.update(10**6, field.density, cfg.step_size, threshold=cfg.occ_threshold, decay=cfg.occ_decay,
                        warmup_steps=cfg.occ_warmup_steps, generator=gen)  # fmt: skip
        grid.occupied_region()  # the next march recomputes the region: part of an update's cost

    res["occupancy_update_ms"] = 1e3 * timed_mean(occ, dev, s["repeats"])
    res["occupancy_update_ms_per_step"] = res["occupancy_update_ms"] / cfg.occ_update_every
    ph = res["step_phases_ms"]
    say("  training step (synced phases): " + ", ".join(f"{k} {v:.2f}" for k, v in ph.items()) + f" ms; unsynced "
        f"{res['step_ms_unsynced']:.2f} ms; occupancy update {res['occupancy_update_ms']:.2f} ms every "
        f"{cfg.occ_update_every} steps")  # fmt: skip

    if dev.type == "cuda":
        try:
            from torch.profiler import ProfilerActivity
            from torch.profiler import profile as tprofile

            with tprofile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
                for _ in range(s["profile_steps"]):
                    step(None)
                sync(dev)
            ka = prof.key_averages()
            table = None
            for key in ("self_device_time_total", "self_cuda_time_total"):
                try:
                    table = ka.table(sort_by=key, row_limit=30)
                    break
                except Exception:  # noqa: BLE001  (the key's name changed across torch versions)
                    continue
            (out_dir / "torch_profile.txt").write_text(f"{s['profile_steps']} training steps, {n_rays} rays\n{table}\n")
            res["torch_profile"] = str(out_dir / "torch_profile.txt")
        except Exception as e:  # noqa: BLE001  (CUPTI missing etc.: the rest of the profile stands)
            res["torch_profile"] = f"failed: {type(e).__name__}: {e}"

    # one template: render chunk size and first round
    model.eval()
    frame, _ = object_frame(model)
    Kt, poses, _ = template_cameras(frame, 1, s["tsize"])
    rows = []
    chunk = 2**18
    fr0 = cfg.render_first_round
    for kern in kernels:
        rnd.march_kernel = kern
        for fr in (16, 32, 64, 128):
            model.config.render_first_round = fr

            def render():
                for i in range(s["template_renders"]):
                    model.render(Kt, poses[i * 7 % len(poses)], s["tsize"], s["tsize"], chunk_rays=chunk)

            ms = 1e3 * timed_mean(render, dev, 1, warmup=1) / s["template_renders"]
            rows.append({"kernel": kern, "chunk_rays": chunk, "first_round": fr, "ms_per_template": ms})
            say(f"  template render {s['tsize']} px ({kern} kernels), chunk 2^18, first round {fr:2d}: {ms:.1f} ms")
    model.config.render_first_round = fr0
    rnd.march_kernel = cfg.march_kernel
    res["template_render"] = rows
    return res


def object_frame(model) -> tuple[object, bool]:
    """The object frame from the density (what ``templates_from_nerf`` does), or, when a barely trained model (the
    CPU smoke run) has no solid cell yet, its work frame, flagged."""
    try:
        return model.estimate_object_frame(), False
    except RuntimeError as e:
        say(f"  object frame: {e}; using the work frame instead (flagged frame_fallback)")
        return model.frame, True


def run_onboarding(views, held, preset: str, dev: torch.device, budget: float, s: dict, work: Path,
                   png: Path | None, **overrides) -> dict:
    from opformer_mf.nerf.trainer import train_nerf
    from opformer_mf.templates.from_nerf import templates_from_nerf
    from opformer_mf.workflows.onboard import quality_report

    cfg = nerf_config(preset, dev, max_seconds=budget, **overrides)
    run_dir = work / f"onboard_{preset}_{budget:g}s"
    shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run: an old checkpoint would resume
    reset_peak(dev)
    t0 = time.perf_counter()
    model = train_nerf(views, cfg, out_dir=run_dir / "nerf", progress=False)  # checkpoint + nerf.pt written
    sync(dev)
    t1 = time.perf_counter()
    frame, fallback = object_frame(model)
    ts = templates_from_nerf(model, obj_id=1, level=s["level"], size=s["tsize"], frame=frame, progress=False)
    sync(dev)
    t2 = time.perf_counter()
    mem = peak_gb(dev)
    q = quality_report(model, held, png)
    st = dict(model.train_stats)
    res = {
        "preset": preset, "overrides": overrides, "budget_s": budget, "train_stats": st, "train_call_s": t1 - t0,
        "setup_and_checkpoint_s": (t1 - t0) - st["seconds"], "templates": len(ts), "template_size": s["tsize"],
        "templates_s": t2 - t1, "templates_render_s_reported": ts.render_settings.get("seconds"),
        "onboarding_s": t2 - t0, "peak_memory": mem, "quality": q, "frame_fallback": fallback,
        "frame_center_error_mm": float(np.linalg.norm(ts.frame.center - held.frame.center)),
        "frame_radius_error_pct": float(100 * abs(ts.frame.radius - held.frame.radius) / held.frame.radius),
        "checkpoint_mb": sum(f.stat().st_size for f in (run_dir / "nerf").rglob("*") if f.is_file()) / 2**20,
    }  # fmt: skip
    shutil.rmtree(run_dir / "nerf", ignore_errors=True)
    say(f"onboarding {preset}{_fmt_overrides(overrides)} {budget:g} s: {st['steps']} steps, "
        f"train_nerf {t1 - t0:.1f} s + {len(ts)} templates {t2 - t1:.1f} s = {t2 - t0:.1f} s; "
        f"PSNR {q['psnr']:.2f} dB, SSIM {q['ssim']:.3f}, depth MAE "
        f"{q['depth_mae_mm']:.2f} mm ({q['depth_mae_pct_diameter']:.2f}%), NOCS {q['nocs_error_mm']:.2f} mm; "
        f"peak {fmt_mem(mem)}")  # fmt: skip
    return res


def _fmt_overrides(o: dict) -> str:
    return "".join(f" {k}={v}" for k, v in o.items())


def parse_variant(text: str) -> dict:
    """``"lr_decay_start=0.6,render_chunk_rays=262144"`` -> {"lr_decay_start": 0.6, "render_chunk_rays": 262144}
    (values parsed as JSON where they can be: numbers, true/false; strings otherwise); ``""`` -> {}."""
    out: dict = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        k, sep, v = part.partition("=")
        if not sep:
            raise SystemExit(f"--variants: expected key=value, got {part!r}")
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v.strip()
    return out


def plot_title(results: dict) -> str:
    """``"<GPU or device>: <views> views + <held-out> held-out at <size> px[, headlight, K half a pixel off][, poses
    off by ...]"``, from a bench_nerf JSON's ``env`` and ``capture``."""
    env, cap = results.get("env") or {}, results.get("capture") or {}
    title = str(env.get("gpu") or env.get("device") or "unknown device")
    if cap:
        title += f": capture of {cap.get('views')} views + {cap.get('heldout')} held-out at {cap.get('size')} px"
        if cap.get("outside"):
            title += ", headlight" + (", K half a pixel off" if cap.get("k_convention", "corner") == "corner" else "")
        if cap.get("span"):
            title += f", object spanning {cap['span'][0]:g}-{cap['span'][1]:g} of the frame"
        if cap.get("pose_noise_deg_mm"):
            deg, mm = cap["pose_noise_deg_mm"]
            title += f", poses off by {deg:g} deg / {mm:g} mm"
    return title


def curve_xy(c: dict) -> np.ndarray:
    """A curve's (training seconds, PSNR dB) [N, 2]: its evaluations, then its final one (``final`` at
    ``train_stats["seconds"]``) unless that is the last evaluation already."""
    xy = [(p["seconds"], p["psnr"]) for p in c.get("points") or []]
    end_s, end_psnr = (c.get("train_stats") or {}).get("seconds"), (c.get("final") or {}).get("psnr")
    if end_s is not None and end_psnr is not None and (not xy or end_s > xy[-1][0] + 1e-3):
        xy.append((end_s, end_psnr))
    return np.array(xy, np.float64).reshape(-1, 2)


def plot(path: Path, curves: dict, onboard: list[dict], title: str = "") -> bool:
    """Held-out PSNR against training seconds -> PNG written atomically; False (nothing written) with nothing to draw.

    A line per curve through its evaluations and its final one (``final`` at ``train_stats["seconds"]``), the PSNR
    target as a dashed line, the onboarding runs as stars.
    """
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from opformer_mf.files import atomic_write_bytes

    series = [(name, xy) for name, xy in ((n, curve_xy(c)) for n, c in curves.items()) if len(xy)]
    marks = np.array([(o["train_stats"]["seconds"], o["quality"]["psnr"]) for o in onboard], np.float64)
    if not series and not len(marks):
        return False
    fig, ax = plt.subplots(figsize=(9.6, 6.0), dpi=100)
    try:
        for name, xy in series:
            ax.plot(xy[:, 0], xy[:, 1], marker="o", ms=5, lw=2, label=f"{name} (final {xy[-1, 1]:.2f} dB)")
        if len(marks):
            presets = ", ".join(sorted({str(o["preset"]) for o in onboard}))
            ax.scatter(marks[:, 0], marks[:, 1], marker="*", s=180, c="black", zorder=3,
                       label=f"onboarding runs ({presets}, own budget)")  # fmt: skip
        ax.axhline(TARGETS["psnr_db"], color="tab:red", ls="--", lw=1.2, label=f"target {TARGETS['psnr_db']:g} dB")
        ax.set_xlim(left=0.0)
        ax.set_xlabel("training time (s)")
        ax.set_ylabel("held-out masked PSNR (dB)")
        ax.set_title(title or "held-out PSNR against training time", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=9)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return True


def replot(src: Path, out: Path) -> int:
    """``--replot``: draw OUT/psnr_vs_time.png from a saved bench_nerf.json, running nothing."""
    from opformer_mf.files import read_json

    try:
        results = read_json(src, "bench_nerf JSON (--replot)")
        if not isinstance(results, dict):
            raise ValueError("not a JSON object")
        out.mkdir(parents=True, exist_ok=True)
        drawn = plot(out / "psnr_vs_time.png", results.get("curves") or {}, results.get("onboarding") or [],
                     plot_title(results))  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"--replot {src}: {type(e).__name__}: {e}") from None
    if not drawn:
        raise SystemExit(f"--replot {src}: no curves or onboarding runs to plot")
    say(f"wrote {out / 'psnr_vs_time.png'}")
    return 0


# ----------------------------------------------------------------------------------------------------------------------
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="results folder (JSON, PNGs, profile)")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "bench_nerf_work",
                    help="scratch folder for the capture, checkpoints and full-size PNGs (default: TMPDIR/"
                         "bench_nerf_work; not under --out: a device call brings back at most 8 files)")  # fmt: skip
    ap.add_argument("--smoke", action="store_true", help="CPU-sized run (64 px, 16 views, tiny preset, 3 s curve)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    ap.add_argument("--presets", nargs="+", default=None,
                    help="presets for the PSNR-vs-time curves (default: fast; smoke: tiny)")
    ap.add_argument("--curve-seconds", type=float, default=None, help="training budget of each curve (default 40)")
    ap.add_argument("--eval-at", type=float, nargs="+", default=None,
                    help="training seconds of the curve's held-out evaluations (default 2.5 5 7.5 10 15 20 30 40)")
    ap.add_argument("--budgets", type=float, nargs="*", default=None,
                    help="training budgets (s) of the onboarding runs (default 10 15; one at the curve's time to "
                         "32 dB, rounded up, is added after them)")  # fmt: skip
    ap.add_argument("--onboard-preset", default=None,
                    help="preset of the onboarding runs (default: the curve preset with the best PSNR at 10 s)")
    ap.add_argument("--variants", nargs="+", default=None, metavar="K=V,K=V",
                    help="onboarding runs with these NerfConfig overrides, each at every budget (\"\" = the preset "
                         "as is); e.g. --variants '' lr_decay_start=0.6")  # fmt: skip
    ap.add_argument("--only-onboarding", action="store_true",
                    help="skip the hash-grid, curve and profile sections (for --variants sweeps)")
    ap.add_argument("--nerfacc", action="store_true", help="also nerfacc's sampler (CUDA; its JIT build takes ~1 min)")
    ap.add_argument("--no-profile", action="store_true", help="skip the step / marching / render profile")
    ap.add_argument("--outside", action="store_true",
                    help="a capture the project's generator does not make as such: headlight shading and K stated "
                         "with pixel centres at (u + 0.5, v + 0.5), read as OpenCV's")  # fmt: skip
    ap.add_argument("--pose-noise", type=float, nargs=2, default=None, metavar=("DEG", "MM"),
                    help="turn every onboarding pose by DEG and move it by MM in its camera frame (an estimated "
                         "camera's error, e.g. 0.3 2); the held-out truth stays exact")  # fmt: skip
    ap.add_argument("--k-convention", choices=("corner", "opencv"), default="corner",
                    help="with --outside: the pixel centres the capture's cam_K is stated for. corner (default): "
                         "(u + 0.5, v + 0.5), read as OpenCV's, so half a pixel off; opencv: stated right, the "
                         "clean reference for camera refinement's check")  # fmt: skip
    ap.add_argument("--object-span", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                    help="the object's bounding sphere spans LOW..HIGH of the image's smaller side (default 0.5 "
                         "0.78; e.g. 0.2 0.3 for a small object in the frame)")  # fmt: skip
    ap.add_argument("--views", type=int, default=None, help="onboarding views (half up, half down; default 100)")
    ap.add_argument("--curve-specs", nargs="+", default=None, metavar="PRESET[:on|off][@CAP]",
                    help="curves of presets at their own budget (steps), camera refinement on / off, e.g. fast:on "
                         "fast:off default:on@90; instead of --presets' time-budget curves")  # fmt: skip
    ap.add_argument("--cli-onboard", nargs="*", default=None, metavar="PRESET@SECONDS",
                    help="time `opformer-mf onboard` from the shell to its last file, e.g. fast@20; '+opencv' runs "
                         "on a copy with K restated for OpenCV's centres, '+nowarm' without the warm-up thread "
                         "(e.g. fast@14+opencv+nowarm)")  # fmt: skip
    ap.add_argument("--no-hashgrid", action="store_true", help="skip the hash-grid throughput section")
    ap.add_argument("--deadline-s", type=float, default=400.0,
                    help="skip optional work (extra budget, nerfacc, profile) once the run has taken this long")
    ap.add_argument("--replot", type=Path, default=None, metavar="JSON",
                    help="only draw OUT/psnr_vs_time.png from a saved bench_nerf.json (runs nothing)")
    args = ap.parse_args()
    if args.replot is not None:
        return replot(args.replot, args.out)

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stdout)
    logging.getLogger("opformer_mf.nerf").setLevel(logging.INFO)
    from opformer_mf.files import atomic_write_bytes
    from opformer_mf.devices import resolve_device

    dev = resolve_device(args.device)
    s = settings(args)
    presets = args.presets or (["tiny"] if args.smoke else ["fast"])
    curve_s = args.curve_seconds or (3.0 if args.smoke else 40.0)
    eval_at = args.eval_at or ([1.0, 2.0, 3.0] if args.smoke else [2.5, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 40.0])
    eval_at = sorted(t for t in eval_at if t <= curve_s)
    budgets = args.budgets if args.budgets is not None else ([2.0] if args.smoke else [10.0, 15.0])
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    deadline = Deadline(args.deadline_s)
    if dev.type != "cuda" and not args.smoke:
        say("WARNING: no CUDA device; the issue's sizes on a CPU take hours. Use --smoke here.")

    results: dict = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                     "settings": s, "targets": TARGETS, "env": env_info(dev), "errors": {}}  # fmt: skip
    json_path = out / "bench_nerf.json"

    def save() -> None:
        results["total_s"] = time.perf_counter() - T_START
        atomic_write_bytes(json_path, json.dumps(results, indent=1, default=_jsonable).encode())

    def section(name: str, fn):
        try:
            return fn()
        except Exception as e:  # noqa: BLE001  (one failed section must not lose the others' numbers)
            say(f"{name} FAILED: {type(e).__name__}: {e}")
            results["errors"][name] = traceback.format_exc()
            return None
        finally:
            save()

    say(f"bench_nerf on {results['env'].get('gpu', dev)}; presets {presets}, curve {curve_s:g} s, budgets {budgets}")
    cap = section("capture", lambda: make_capture(work / "capture", s))
    if cap is None:
        return 1
    views, held, results["capture"] = cap
    say(f"capture: {len(views)} views + {len(held.views)} held-out at {s['size']} px in "
        f"{results['capture']['generate_s']:.1f} s (+ {results['capture']['read_s']:.1f} s reading back)")
    cli_runs: list[dict] = []
    results["cli_onboard"] = cli_runs
    for i, spec in enumerate(args.cli_onboard or []):
        preset, sec_f, restate, warm = parse_cli_spec(spec)
        if i > 0 and not deadline.allows(sec_f + 35, f"CLI onboard {spec}", results):
            continue
        r = section(f"cli_onboard_{spec}", lambda p=preset, t=sec_f, rs=restate, w=warm: run_cli_onboard(
            Path(results["capture"]["root"]), work, p, t, s, rs, w))  # fmt: skip
        if r is not None:
            cli_runs.append(r)

    if not args.only_onboarding and not args.no_hashgrid:
        results["hashgrid"] = section("hashgrid", lambda: bench_hashgrid(dev, s))
    in_process = bool(args.curve_specs or budgets or not args.only_onboarding)
    if in_process:  # compile and start up outside the timed in-process runs (the CLI runs above start cold)
        results["warmup"] = section("warmup", lambda: warm_up(views, held, presets[0], dev, s))

    curves: dict = {}
    models: dict = {}
    results["curves"] = curves
    for p in [] if args.only_onboarding or args.curve_specs else presets:
        r = section(f"curve_{p}", lambda p=p: run_curve(views, held, p, dev, curve_s, eval_at))
        if r is not None:
            curves[p], models[p] = r
            save()
        r = None  # the models live in `models` only (freed before the onboarding runs' memory peaks)
    own_eval = args.eval_at or ([1.0, 2.0] if args.smoke else [5.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 90.0])
    for i, spec in enumerate(args.curve_specs or []):
        cap = parse_curve_spec(spec)[2]
        if i > 0 and not deadline.allows(min(cap, 90.0) + 20, f"curve {spec}", results):
            continue
        r = section(f"curve_{spec}", lambda spec=spec: run_own_budget_curve(views, held, spec, dev, own_eval))
        if r is not None:
            curves[spec] = r[0]
            save()
        r = None
    nerfacc_ok = False
    if args.nerfacc:
        def nerfacc_build():
            from opformer_mf.nerf.sampling import nerfacc_status

            t0 = time.perf_counter()
            ok, why = nerfacc_status(dev)
            info = {"usable": ok, "why": why, "build_or_load_s": time.perf_counter() - t0}
            say(f"nerfacc: {why} ({info['build_or_load_s']:.1f} s to build / load its extension)")
            return info

        results["nerfacc"] = section("nerfacc_build", nerfacc_build) or {}
        nerfacc_ok = bool(results["nerfacc"].get("usable"))

    if models and not args.no_profile and deadline.allows(25, "profile", results):
        last = list(models)[-1]
        results["profile"] = section("profile", lambda: {"preset": last, **profile(models[last], views, dev, s, out,
                                                                                    nerfacc_ok)})  # fmt: skip

    # onboarding runs: the preset that was ahead at 10 s (or the one asked for)
    def psnr_at(c: dict, t: float) -> float:
        before = [q for q in c["points"] if q["seconds"] <= t * 1.05]
        return before[-1]["psnr"] if before else -1.0

    best = max(curves, key=lambda k: psnr_at(curves[k], min(10.0, curve_s))) if curves else None
    ob_preset = args.onboard_preset or (curves[best]["preset"] if best else presets[0])  # a spec's preset
    t32 = curves.get(args.onboard_preset or best, {}).get("time_to_target_s")
    todo = sorted(set(budgets))
    extra = [] if t32 is None or not todo else [float(math.ceil(t32))]  # its own schedule: likely >= 32 dB there
    todo += [b for b in extra if b not in todo]
    onboard: list[dict] = []
    results["onboarding"] = onboard
    models.clear()
    variants = [parse_variant(v) for v in args.variants] if args.variants else [{}]
    for vi, ov in enumerate(variants):
        for i, b in enumerate(todo):
            need = b + 30 + (0 if args.smoke else 15)
            if (i >= len(set(budgets)) or vi > 0) and not deadline.allows(need, f"onboarding {b:g} s", results):
                continue
            tag = f"{b:g}s" + (f"_v{vi}" if vi else "")
            r = section(f"onboarding_{tag}", lambda b=b, ov=ov, tag=tag: run_onboarding(
                views, held, ob_preset, dev, b, s, work, work / f"heldout_{tag}.png", **ov))  # fmt: skip
            if r is not None:
                r["heldout_png"] = str(work / f"heldout_{tag}.png")
                onboard.append(r)
                save()

    if nerfacc_ok and deadline.allows(curve_s + 30, "nerfacc curve", results):
        r = section("curve_nerfacc",
                    lambda: run_curve(views, held, ob_preset, dev, curve_s, eval_at, sampler="nerfacc"))  # fmt: skip
        if r is not None:
            curves[f"{ob_preset}+nerfacc"] = r[0]

    section("plot", lambda: plot(out / "psnr_vs_time.png", curves, onboard, plot_title(results)))
    section("heldout_png", lambda: best_heldout_png(onboard, work, out / "heldout.png"))
    results["summary"] = summary = summarise(curves, onboard, results)
    save()
    print_summary(summary, results)
    return 0 if not results["errors"] else 2


def best_run(onboard: list[dict]) -> dict | None:
    """The quickest onboarding run that reached the PSNR target, else the one with the best PSNR."""
    ok = [o for o in onboard if o["quality"]["psnr"] >= TARGETS["psnr_db"]]
    if ok:
        return min(ok, key=lambda o: o["onboarding_s"])
    return max(onboard, key=lambda o: o["quality"]["psnr"]) if onboard else None


def best_heldout_png(onboard: list[dict], work: Path, dest: Path) -> None:
    """The best run's held-out comparison (GT | NeRF | GT depth | NeRF depth | error), halved to stay small."""
    import cv2

    from opformer_mf.files import write_png

    best = best_run(onboard)
    src = Path(best["heldout_png"]) if best else None
    if src is None or not src.is_file():
        return
    img = cv2.imread(str(src), cv2.IMREAD_COLOR)[..., ::-1]
    if img.shape[1] > 1600:
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    write_png(dest, np.ascontiguousarray(img))


def summarise(curves: dict, onboard: list[dict], results: dict) -> dict:
    best = best_run(onboard)
    summ: dict = {"curves": {}, "onboarding": None}
    for name, c in curves.items():
        at = {f"{t:g}": round(p["psnr"], 2) for p in c["points"] for t in p["target_s"]}
        mem = c["peak_memory"]
        summ["curves"][name] = {
            "psnr_at_s": at, "time_to_32db_s": c["time_to_target_s"], "steps_per_s": c["steps_per_s"],
            "Msamples_per_s": c["samples_per_s"] / 1e6, "final_psnr": c["final"]["psnr"],
            "final_depth_mae_pct": c["final"]["depth_mae_pct_diameter"],
            "final_expected_depth_mae_pct": c["final"].get("expected_depth_mae_pct_diameter"),
            "peak_gb": None if mem is None else mem["allocated_gb"], "steps": c["train_stats"]["steps"],
            "train_s": c["train_stats"]["seconds"], "cameras": c.get("cameras"),
        }  # fmt: skip
    if best is not None:
        q = best["quality"]
        mem = best["peak_memory"]
        summ["onboarding"] = {
            "preset": best["preset"], "budget_s": best["budget_s"], "onboarding_s": best["onboarding_s"],
            "train_call_s": best["train_call_s"], "templates_s": best["templates_s"], "psnr": q["psnr"],
            "ssim": q["ssim"], "depth_mae_mm": q["depth_mae_mm"], "depth_mae_pct": q["depth_mae_pct_diameter"],
            "peak_gb": None if mem is None else mem["allocated_gb"],
            "meets": {"psnr": q["psnr"] >= TARGETS["psnr_db"],
                      "depth": q["depth_mae_pct_diameter"] <= TARGETS["depth_mae_pct_diameter"],
                      "time": best["onboarding_s"] <= TARGETS["onboarding_s"],
                      "memory": None if mem is None else mem["allocated_gb"] <= TARGETS["peak_gpu_gb"]},
        }  # fmt: skip
    hg = (results.get("hashgrid") or {}).get("rows", [])
    summ["hashgrid_Mpts_per_s"] = {f"{r['backend']}/{r['mode']}": round(r["fwd_bwd_Mpts_per_s"], 1) for r in hg
                                   if "fwd_bwd_Mpts_per_s" in r}  # fmt: skip
    summ["triton_first_call_s"] = next((r["first_call_s"] for r in hg if r.get("backend") == "triton"
                                        and "first_call_s" in r), None)  # fmt: skip
    return summ


def print_summary(summ: dict, results: dict) -> None:
    print("\n================ bench_nerf summary ================")
    env = results["env"]
    print(f"device: {env.get('gpu', env['device'])}  torch {env['torch']}  triton {env['triton']}  commit "
          f"{env.get('commit')}{' (dirty)' if env.get('dirty') else ''}")  # fmt: skip
    print(f"hash grid fwd+bwd, {results['settings']['hash_points']} points (M points/s): {summ['hashgrid_Mpts_per_s']}"
          f"; Triton first call (JIT) {summ['triton_first_call_s']}")  # fmt: skip
    print("curves (held-out masked PSNR dB at training seconds):")
    for name, c in summ["curves"].items():
        pk = "n/a" if c["peak_gb"] is None else f"{c['peak_gb']:.2f} GB"
        print(f"  {name:14s} {c['psnr_at_s']}  -> 32 dB at {fmt_s(c['time_to_32db_s'])}; {c['steps_per_s']:.1f} "
              f"steps/s, {c['Msamples_per_s']:.2f} M samples/s; final {c['final_psnr']:.2f} dB, depth MAE "
              f"{c['final_depth_mae_pct']:.2f}% (expected depth {c['final_expected_depth_mae_pct']:.2f}%); peak {pk}")
    o = summ["onboarding"]
    if o is not None:
        pk = "n/a" if o["peak_gb"] is None else f"{o['peak_gb']:.2f} GB"
        print(f"onboarding ({o['preset']}, {o['budget_s']:g} s budget): {o['onboarding_s']:.1f} s = train_nerf "
              f"{o['train_call_s']:.1f} s + templates {o['templates_s']:.1f} s; PSNR {o['psnr']:.2f} dB, SSIM "
              f"{o['ssim']:.3f}, depth MAE {o['depth_mae_mm']:.2f} mm ({o['depth_mae_pct']:.2f}%), peak {pk}")
        print(f"targets met: {o['meets']}")
    for r in results.get("onboarding", []):
        print(f"  budget {r['budget_s']:5.1f} s: onboarding {r['onboarding_s']:5.1f} s, PSNR "
              f"{r['quality']['psnr']:.2f} dB, depth MAE {r['quality']['depth_mae_pct_diameter']:.2f}%, "
              f"{r['train_stats']['steps']} steps, templates {r['templates_s']:.1f} s{_fmt_overrides(r['overrides'])}")
    for name, c in summ["curves"].items():
        cam = c.get("cameras")
        if cam:
            print(f"  {name}: camera refinement found principal point {cam['principal_point_shift_px']} px, focal "
                  f"{cam['focal_change_pct']:+.3f}%, rotation {cam['rotation_deg']}, "
                  f"translation {cam['translation_mm']}")
    for r in results.get("cli_onboard", []):
        print(f"CLI onboard: {r['cmd']}\n  rc {r['rc']}, shell to last file {r['wall_s']:.1f} s (to exit "
              f"{r['shell_to_exit_s']:.1f} s), PSNR {r.get('psnr')}, SSIM {r.get('ssim')}, mask IoU "
              f"{r.get('mask_iou')}, {r.get('train_steps')} steps\n  {fmt_stages(r)}")
    if results.get("skipped"):
        print(f"skipped: {results['skipped']}")
    if results["errors"]:
        print(f"ERRORS in: {sorted(results['errors'])} (tracebacks in the JSON)")
    print(f"total {time.perf_counter() - T_START:.1f} s; JSON {results['args']['out']}/bench_nerf.json")
    print("json: " + json.dumps({"summary": summ}, default=str))


if __name__ == "__main__":
    sys.exit(main())
