"""Mask variants on a GPU run's dumped masks, on the CPU: the orbit re-rendered here, the dumped mask field's masks
refined and snapped with each variant, scored against the true masks. A mask change can be studied without device
time; what it does to the held-out PSNR still needs the GPU (``bench_capture.py --plane-variant ... --plane-nerf``).

    python benchmarks/bench_capture.py --out /tmp/bc --sampler torch --dump /tmp/dump     # the GPU run
    python benchmarks/replay_capture_masks.py /tmp/dump "" "footprint_fraction=0.7" "texture_min=0;snap=null"

Each variant is a ``--plane-variant`` of bench_capture.py ("" = the defaults). The orbit comes from the dump's own
record of it (bench_capture.py since this script; older dumps: ``--orbit '{"seed": 1}'`` over the bench's defaults).
The run refined its undistorted frames (SfM fits a small radial distortion); the replay uses the renders as they are,
so its figures match the run's to about 0.001 IoU (its "(defaults)" row against "refined (the run)", at the same
code).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_capture import mask_stats, refine_variant  # noqa: E402

# bench_capture.py's orbit defaults, for dumps that do not record theirs
ORBIT = {"n_frames": 80, "loops": 2, "width": 640, "height": 480, "seed": 0, "radius_mm": 400.0, "object_kind": "box"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dump", type=Path, help="a bench_capture.py --dump folder (its masks.npz)")
    ap.add_argument("variant", nargs="*", default=[""], help="--plane-variant specs; \"\" is the defaults")
    ap.add_argument("--orbit", default=None, help="JSON overrides of the orbit (make_phone_orbit's arguments)")
    args = ap.parse_args()
    from opformer_mf.synthetic.orbit import make_phone_orbit

    path = args.dump / "masks.npz"
    if not path.is_file():
        raise SystemExit(f"{path}: no such file (a bench_capture.py --dump folder holds it)")
    d = np.load(path, allow_pickle=False)
    spec = {**ORBIT, **(json.loads(str(d["orbit"])) if "orbit" in d else {}), **json.loads(args.orbit or "{}")}
    W = int(spec["width"])

    def unpack(key: str) -> np.ndarray:
        return np.unpackbits(d[key], axis=-1)[..., :W].astype(bool)

    field, true, frames = unpack("field"), unpack("true"), d["frames"]
    t0 = time.perf_counter()
    orbit = make_phone_orbit(None, write_video=False, **spec)
    images = orbit.images[frames]
    if np.mean(orbit.masks[frames] == true) < 0.999:
        raise SystemExit(f"{path}: the re-rendered orbit {spec} is not the dump's (true masks differ); pass --orbit")
    print(f"orbit {spec}: {len(frames)} views re-rendered in {time.perf_counter() - t0:.1f} s")
    print(f"{'field masks':<40}{mask_stats(field, true)}")
    print(f"{'refined (the run)':<40}{mask_stats(unpack('refined'), true)}")
    for v in args.variant:
        t0 = time.perf_counter()
        masks = refine_variant(v, images, field, d["K"], d["T_cam_from_obj"], float(d["table_z"]))
        print(f"{v or '(defaults)':<40}{mask_stats(masks, true)} {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
