"""CAD renderer throughput: templates/s at icosphere views (42 = level 1, 162 = level 2) of a ~100k-face textured mesh.

    python benchmarks/bench_renderer.py                         # 100k faces, 420 px, 42 and 162 views, EGL
    python benchmarks/bench_renderer.py --faces 20000 --size 224 --repeats 5
    LP_NUM_THREADS=2 taskset -c 0,1 python benchmarks/bench_renderer.py   # llvmpipe pinned to 2 cores

What is timed, per row (best of --repeats, after one warm-up call that uploads the mesh):
``Renderer.render`` of all views in one call: rasterisation into the tiled float framebuffers and the read-back of
rgb [B,H,W,3] uint8, depth [B,H,W] and xyz [B,H,W,3] float32 into fresh numpy arrays (what a TemplateSet needs),
plus ``render_depth`` (depth only). Cameras follow ``templates.views.template_cameras`` (bounding sphere filling the
image, as templates are rendered), so the fragment load is realistic (about half the pixels covered).
``cpu s`` is process CPU time (all threads): on a busy shared machine it is the steadier number, and wall time on an
idle machine with n cores is roughly cpu / n plus the serial vertex stage.

Prints one table and a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def cameras(mesh, level: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        from opformer_mf.nocs import object_frame_from_points
        from opformer_mf.templates.views import template_cameras

        K, poses, _ = template_cameras(object_frame_from_points(mesh.vertices), level, size)
        return K, poses
    except ImportError:  # standalone fallback: same rule (4 radii away, sphere fills the image)
        from opformer_mf.geometry import make_K, viewpoint_poses

        r = mesh.bounding_radius()
        f = (size / 2) / (np.tan(np.arcsin(0.25)) * 1.02)
        poses = viewpoint_poses(level, 4 * r)
        poses[:, :3, 3] -= poses[:, :3, :3] @ mesh.bbox_center()
        return make_K(f, f, (size - 1) / 2, (size - 1) / 2), poses


def timed(fn, repeats: int) -> tuple[float, float, object]:
    best_wall, best_cpu, out = np.inf, np.inf, None
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        w, c = time.perf_counter() - w0, time.process_time() - c0
        if w < best_wall:
            best_wall, best_cpu = w, c
    return best_wall, best_cpu, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--faces", type=int, default=100_000, help="target triangle count of the procedural mesh")
    ap.add_argument("--kind", default="blob", help="procedural kind (box, cylinder, blob, torus, composite)")
    ap.add_argument("--texture", type=int, default=1024, help="texture side, px")
    ap.add_argument("--size", type=int, default=420, help="template side, px")
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2], help="icosphere levels (1 = 42, 2 = 162 views)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--backend", default=None, help="moderngl backend (default egl)")
    ap.add_argument("--device-index", type=int, default=0, help="EGL device on multi-GPU hosts")
    ap.add_argument("--no-cull-row", action="store_true", help="skip the row without back-face culling")
    args = ap.parse_args()

    from opformer_mf.synthetic.procedural import make_textured_object
    from opformer_mf.templates.renderer import Renderer

    t0 = time.perf_counter()
    mesh = make_textured_object(0, args.kind, faces_target=args.faces, texture_size=args.texture)
    t_mesh = time.perf_counter() - t0
    rows, record = [], {"faces": mesh.num_faces, "vertices": mesh.num_vertices, "size": args.size}

    with Renderer(args.size, args.size, backend=args.backend, device_index=args.device_index) as r:
        K, poses = cameras(mesh, max(args.levels), args.size)
        t0 = time.perf_counter()
        r.render(mesh, K, poses[:1])  # upload: crease normals, VBO, texture + mipmaps; shader warm-up
        t_upload = time.perf_counter() - t0
        record.update(gl_renderer=r.gl_renderer, upload_s=t_upload, mesh_s=t_mesh)
        for level in sorted(args.levels):
            Kl, P = cameras(mesh, level, args.size)
            w, c, out = timed(lambda: r.render(mesh, Kl, P), args.repeats)
            cover = float(out.mask.mean())
            rows.append((f"render rgb+depth+xyz", len(P), w, c, cover))
            record[f"render_{len(P)}_s"] = w
            w, c, _ = timed(lambda: r.render_depth(mesh, Kl, P), args.repeats)
            rows.append(("render_depth", len(P), w, c, cover))
            record[f"depth_{len(P)}_s"] = w
    if not args.no_cull_row:
        with Renderer(args.size, args.size, backend=args.backend, device_index=args.device_index,
                      cull_back_faces=False) as r:
            Kl, P = cameras(mesh, max(args.levels), args.size)
            r.render(mesh, Kl, P[:1])
            w, c, out = timed(lambda: r.render(mesh, Kl, P), args.repeats)
            rows.append(("render, no back-face culling", len(P), w, c, float(out.mask.mean())))
            record[f"render_nocull_{len(P)}_s"] = w

    print(f"GL: {record['gl_renderer']} | CPUs: {os.cpu_count()} | "
          f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', '-')} | {platform.processor() or platform.machine()}")
    print(f"mesh: procedural {args.kind}, {mesh.num_faces} faces, {mesh.num_vertices} vertices, texture "
          f"{args.texture}^2 (generated in {t_mesh:.2f} s); first call (upload) {t_upload:.2f} s")
    print(f"{'what':30s} {'views':>5s} {'size':>5s} {'wall s':>8s} {'cpu s':>8s} {'templates/s':>12s} {'covered':>8s}")
    for what, n, w, c, cover in rows:
        print(f"{what:30s} {n:5d} {args.size:5d} {w:8.3f} {c:8.3f} {n / w:12.1f} {cover:8.2f}")
    print(json.dumps(record))


if __name__ == "__main__":
    main()
