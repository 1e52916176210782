"""Synthetic model-free captures: a textured mesh rendered as a BOP ``onboarding_static`` folder, plus held-out views.

What it imitates: a phone (60 deg horizontal field of view, slightly off-centre principal point) circling an object
on a table at several heights and distances, once with the object upright (``obj_{id:06d}_up``: cameras on the upper
hemisphere of the object frame) and once upside down (``_down``: the lower hemisphere), each view with a little roll
and aim jitter. Every view gets its own random background (gradients, noise, shapes), so a method that ignores the
masks sees clutter that no 3D scene explains. The light is fixed in the object frame for all views (up, down and
held-out), so the object's appearance is consistent and held-out RGB is a fair target for novel-view synthesis.

Layout written under ``out_dir`` (atomically):

- ``onboarding_static/obj_{id:06d}_up``, ``_down``: BOP scenes (``rgb/``, ``mask_visib/``, ``scene_camera.json``
  with cam_K and cam_R_w2c / cam_t_w2c of a table frame, ``scene_gt.json`` with cam_R_m2c / cam_t_m2c in mm);
  what `opformer_mf.readers.read_bop_onboarding` reads.
- ``heldout/``: a BOP scene from other viewpoints (all around the object) with ground truth: ``depth/`` (16-bit,
  depth_scale in scene_camera.json), ``nocs/`` (16-bit RGB PNG, value / 65535 = NOCS, 0 off the object) and
  ``gt.json`` (object frame centre / radius, diameter). Read with `heldout_views`. Evaluation only.
- ``models_eval/obj_{id:06d}.ply`` (+ texture PNG) and ``models_info.json``: the CAD model, for evaluation only (a
  model-free method must not use it).
- ``synthetic_capture.json``: the settings that made it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opformer_mf.files import (atomic_dir, atomic_write_bytes, atomic_write_json, read_json, read_png16, write_png,
                               write_png16)
from opformer_mf.geometry import invert_pose, look_at, make_K
from opformer_mf.nocs import ObjectFrame, object_frame_from_points
from opformer_mf.posed_views import PosedViews
from opformer_mf.readers import read_bop_scene, write_bop_onboarding

from opformer_mf.templates.mesh import Mesh
from opformer_mf.templates.renderer import Light, Renderer

__all__ = ["SyntheticCapture", "make_synthetic_capture", "heldout_views", "random_background", "capture_cameras"]

NOCS_PNG_SCALE = 65535.0
_LIGHT_DIR_OBJ = np.array([0.35, -0.25, 0.9])  # object frame, from the surface towards the light (above, off-axis)


@dataclass
class SyntheticCapture:
    root: Path
    onboarding_static: Path
    up_dir: Path
    down_dir: Path
    heldout_dir: Path | None
    models_dir: Path
    obj_id: int
    frame: ObjectFrame
    diameter: float  # mm
    K: np.ndarray  # [3, 3] shared by every view
    T_up: np.ndarray  # [n_up, 4, 4] T_cam_from_obj, mm, as written to the _up scene
    T_down: np.ndarray  # [n_down, 4, 4]
    T_heldout: np.ndarray  # [n_heldout, 4, 4]


# ----------------------------------------------------------------------------------------------------------------------
# cameras and backgrounds
# ----------------------------------------------------------------------------------------------------------------------
def phone_K(width: int, height: int, hfov_deg: float = 60.0) -> np.ndarray:
    """Square-pixel K with the given horizontal field of view and a principal point a little off centre (as phones
    have), under OpenCV pixel centres."""
    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return make_K(f, f, (width - 1) / 2.0 + 0.012 * width, (height - 1) / 2.0 - 0.009 * height)


def _distance_for_span(radius: float, K: np.ndarray, width: int, height: int, span: float) -> float:
    """Camera distance at which the bounding sphere's silhouette spans ``span`` of the image's smaller side."""
    tan_half = min(width / (2.0 * K[0, 0]), height / (2.0 * K[1, 1]))
    return radius / np.sin(np.arctan(span * tan_half))


def _roll(T: np.ndarray, deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    Rz = np.eye(4)
    Rz[:2, :2] = [[c, -s], [s, c]]
    return Rz @ T


def capture_cameras(rng: np.random.Generator, n: int, frame: ObjectFrame, K: np.ndarray, width: int, height: int,
                    hemisphere: int = 1, elevation_deg: tuple[float, float] = (8.0, 72.0),
                    span: tuple[float, float] = (0.5, 0.78), max_roll_deg: float = 8.0) -> np.ndarray:
    """T_cam_from_obj [n, 4, 4] of a hand-held orbit: rings at several elevations (hemisphere +1: above the object's
    xy plane, -1: below), each ring at its own distance with per-view jitter, aim and roll jitter. Image up follows
    the world's up (object +z for the upright capture, -z for the upside-down one)."""
    if n <= 0:
        return np.zeros((0, 4, 4))
    n_rings = int(np.clip(round(np.sqrt(n / 3.0)), 1, 4))
    elev = np.linspace(*elevation_deg, n_rings) + rng.uniform(-3, 3, n_rings)
    w = np.cos(np.deg2rad(elev))
    counts = np.floor(w / w.sum() * n).astype(int)
    counts[np.argsort(-w)[: n - counts.sum()]] += 1  # largest rings take the remainder
    up = np.array([0.0, 0.0, float(hemisphere)])
    poses = []
    for e, m in zip(elev, counts):
        ring_span = rng.uniform(*span)
        az0 = rng.uniform(0, 2 * np.pi)
        for k in range(m):
            az = az0 + 2 * np.pi * k / m + rng.uniform(-0.15, 0.15) * 2 * np.pi / m
            el = np.deg2rad(e + rng.uniform(-2, 2)) * hemisphere
            d = _distance_for_span(frame.radius, K, width, height, np.clip(ring_span * rng.uniform(0.95, 1.05), *span))
            direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            target = frame.center + rng.normal(0.0, 0.04 * frame.radius, 3)
            T = look_at(frame.center + d * direction, target, up)
            poses.append(_roll(T, rng.uniform(-max_roll_deg, max_roll_deg)))
    return np.stack(poses)


def _heldout_cameras(rng: np.random.Generator, n: int, frame: ObjectFrame, K: np.ndarray, width: int, height: int,
                     span: tuple[float, float] = (0.5, 0.78)) -> np.ndarray:
    """Viewpoints all around the object (uniform on the sphere, poles excluded), random distance and roll."""
    poses = []
    for _ in range(n):
        z = rng.uniform(-0.9, 0.9)
        az = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.sqrt(1 - z * z) * np.cos(az), np.sqrt(1 - z * z) * np.sin(az), z])
        d = _distance_for_span(frame.radius, K, width, height, rng.uniform(*span))
        T = look_at(frame.center + d * direction, frame.center, (0.0, 0.0, 1.0))
        poses.append(_roll(T, rng.uniform(-15, 15)))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def random_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """[H, W, 3] uint8 clutter: corner-colour value noise at four scales (summed on a small grid, one resize to full
    size), random filled circles, rectangles and lines, and grain. A few ms at 640x480, so it never dominates the
    synthetic generators (captures, BOP scenes, training data) that all use it."""
    import cv2

    H, W = height, width
    side = max(H, W)
    img = rng.uniform(0, 255, (2, 2, 3)).astype(np.float32)
    for cells, amp in ((3, 45.0), (12, 30.0), (48, 20.0), (128, 12.0)):
        gh, gw = max(2, round(cells * H / side)), max(2, round(cells * W / side))
        img = cv2.resize(img, (gw, gh), interpolation=cv2.INTER_CUBIC)
        img += rng.uniform(-amp, amp, (gh, gw, 3)).astype(np.float32)
    np.clip(img, 0, 255, out=img)
    img = np.ascontiguousarray(cv2.resize(img, (W, H), interpolation=cv2.INTER_LINEAR).astype(np.uint8))
    s = max(4, min(H, W))
    for _ in range(int(rng.integers(6, 16))):
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        kind = int(rng.integers(3))
        p = (int(rng.integers(W)), int(rng.integers(H)))
        if kind == 0:
            cv2.circle(img, p, int(rng.integers(s // 30 + 1, s // 6 + 2)), colour, -1, cv2.LINE_AA)
        elif kind == 1:
            q = (p[0] + int(rng.integers(-s // 4, s // 4 + 1)), p[1] + int(rng.integers(-s // 4, s // 4 + 1)))
            cv2.rectangle(img, p, q, colour, -1)
        else:
            q = (int(rng.integers(W)), int(rng.integers(H)))
            cv2.line(img, p, q, colour, int(rng.integers(1, max(2, s // 60))), cv2.LINE_AA)
    grain = rng.integers(-4, 5, img.shape, dtype=np.int16)
    return np.clip(img.astype(np.int16) + grain, 0, 255).astype(np.uint8)


def _backgrounds(rng: np.random.Generator, n: int, height: int, width: int, background) -> np.ndarray | None:
    if background is None:
        return None
    if isinstance(background, str):
        if background == "random":
            return np.stack([random_background(rng, height, width) for _ in range(n)]) if n else None
        if background in ("black", "white"):
            return np.full((n, height, width, 3), 0 if background == "black" else 255, np.uint8)
        raise ValueError(f"background must be 'random', 'black', 'white', an RGB triple or None; got {background!r}")
    rgb = np.asarray(background)
    if rgb.shape != (3,):
        raise ValueError(f"background must be 'random', 'black', 'white', an RGB triple or None; got {background!r}")
    return np.broadcast_to(np.clip(rgb, 0, 255).astype(np.uint8), (n, height, width, 3)).copy()


# ----------------------------------------------------------------------------------------------------------------------
# rendering and writing
# ----------------------------------------------------------------------------------------------------------------------
def _render(renderer: Renderer, mesh: Mesh, K: np.ndarray, poses: np.ndarray, backgrounds: np.ndarray | None,
            frame: ObjectFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rgb [N,H,W,3], depth [N,H,W] mm, nocs [N,H,W,3]; one call per view since the light is fixed in the object
    frame and so differs per camera."""
    n = len(poses)
    H, W = renderer.height, renderer.width
    rgb = np.zeros((n, H, W, 3), np.uint8)
    depth = np.zeros((n, H, W), np.float32)
    nocs = np.zeros((n, H, W, 3), np.float32)
    for i in range(n):
        light = Light(direction=poses[i][:3, :3] @ _LIGHT_DIR_OBJ, ambient=0.5, diffuse=0.5)
        out = renderer.render(mesh, K, poses[i : i + 1], light=light,
                              background=None if backgrounds is None else backgrounds[i])  # fmt: skip
        rgb[i], depth[i] = out.rgb[0], out.depth[0]
        nocs[i] = np.clip(out.nocs(frame.center, frame.radius)[0], 0.0, 1.0)
    return rgb, depth, nocs


def _check_in_view(depth: np.ndarray, what: str) -> None:
    for i, d in enumerate(depth):
        m = d > 0
        if not m.any():
            raise RuntimeError(f"synthetic capture: {what} view {i} does not see the object")
        if m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any():
            raise RuntimeError(f"synthetic capture: the object touches the border of {what} view {i}")


def _write_ply(path: Path, mesh: Mesh, texture_name: str | None) -> None:
    """Binary little-endian PLY in mm; BOP-style ``comment TextureFile`` + per-vertex ``texture_u/v`` when textured,
    else per-vertex colours when the mesh has them."""
    fields = [("xyz", "<f4", 3)]
    props = ["property float x", "property float y", "property float z"]
    comments = ["comment opformer-mf synthetic capture: evaluation only"]
    if mesh.is_textured and texture_name:
        fields.append(("uv", "<f4", 2))
        props += ["property float texture_u", "property float texture_v"]
        comments.append(f"comment TextureFile {texture_name}")
    elif mesh.vertex_colors is not None:
        fields.append(("rgb", "u1", 3))
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    vert = np.zeros(mesh.num_vertices, np.dtype(fields))
    vert["xyz"] = mesh.vertices
    if "uv" in vert.dtype.names:
        vert["uv"] = mesh.uvs
    if "rgb" in vert.dtype.names:
        vert["rgb"] = np.clip(np.round(mesh.vertex_colors * 255), 0, 255).astype(np.uint8)
    faces = np.zeros(mesh.num_faces, np.dtype([("n", "u1"), ("idx", "<i4", 3)]))
    faces["n"], faces["idx"] = 3, mesh.faces
    header = ["ply", "format binary_little_endian 1.0", *comments, f"element vertex {len(vert)}", *props,
              f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]  # fmt: skip
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + faces.tobytes())


def _write_models(models_dir: Path, mesh: Mesh, obj_id: int) -> None:
    tex_name = f"obj_{obj_id:06d}.png" if mesh.is_textured else None
    if tex_name:
        write_png(models_dir / tex_name, mesh.texture)
    _write_ply(models_dir / f"obj_{obj_id:06d}.ply", mesh, tex_name)
    lo, hi = mesh.bbox()
    info = {"diameter": float(mesh.diameter()), "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}  # fmt: skip
    atomic_write_json(models_dir / "models_info.json", {str(obj_id): info})


def make_synthetic_capture(mesh: Mesh, out_dir: str | os.PathLike, obj_id: int = 1, n_up: int = 50, n_down: int = 50,
                           width: int = 640, height: int = 480, n_heldout: int = 8, seed: int = 0,
                           background="random", hfov_deg: float = 60.0, overwrite: bool = False,
                           renderer: Renderer | None = None, span: tuple[float, float] = (0.5, 0.78)
                           ) -> SyntheticCapture:
    """Render ``mesh`` (mm) as a BOP model-free onboarding capture plus held-out ground truth under ``out_dir``.

    ``background``: "random" (a different clutter image per view), "black", "white", an RGB triple, or None (black).
    The camera distance makes the object's bounding sphere span ``span`` (default 50-78%) of the image's smaller
    side, so the object itself spans roughly 40-70% (less for elongated or boxy shapes, whose sphere is loose); a
    smaller span gives a small object in the frame. Raises if a view does not see the whole object; nothing is left
    under ``out_dir`` then.
    """
    if n_up < 1 or n_down < 0 or n_heldout < 0:
        raise ValueError(f"need n_up >= 1, n_down >= 0, n_heldout >= 0; got {n_up}, {n_down}, {n_heldout}")
    span = (float(span[0]), float(span[1]))
    if not 0.0 < span[0] <= span[1] < 1.0:
        raise ValueError(f"span must satisfy 0 < low <= high < 1 (of the image's smaller side), got {span}")
    rng = np.random.default_rng(seed)
    frame = object_frame_from_points(mesh.vertices)
    K = phone_K(width, height, hfov_deg)
    T_up = capture_cameras(rng, n_up, frame, K, width, height, hemisphere=1, span=span)
    T_down = capture_cameras(rng, n_down, frame, K, width, height, hemisphere=-1, span=span)
    T_held = _heldout_cameras(rng, n_heldout, frame, K, width, height, span=span)
    lo, hi = mesh.bbox()
    # Table frames (world z up, table at z = 0): upright, and flipped about the object's x axis. Only written as
    # cam_R_w2c / cam_t_w2c, as BOP does; the object-frame poses are the ground truth.
    W_up = np.eye(4)
    W_up[2, 3] = -lo[2]
    W_down = np.diag([1.0, -1.0, -1.0, 1.0])
    W_down[2, 3] = hi[2]
    own = renderer is None
    renderer = renderer or Renderer(width, height)
    if (renderer.width, renderer.height) != (width, height):
        raise ValueError(f"renderer is {renderer.width}x{renderer.height}, capture {width}x{height}")
    out_dir = Path(out_dir)
    try:
        with atomic_dir(out_dir, overwrite=overwrite) as tmp:
            ob = tmp / "onboarding_static"
            for name, T, W_from_obj in (("up", T_up, W_up), ("down", T_down, W_down)):
                if not len(T):
                    continue
                bg = _backgrounds(rng, len(T), height, width, background)
                rgb, depth, _ = _render(renderer, mesh, K, T, bg, frame)
                _check_in_view(depth, name)
                views = PosedViews(images=rgb, masks=depth > 0, K=np.repeat(K[None], len(T), 0), T_cam_from_obj=T,
                                   obj_id=obj_id, source=f"synthetic:{name}")  # fmt: skip
                write_bop_onboarding(views, ob, obj_id, split_name=f"obj_{{id:06d}}_{name}",
                                     T_cam_from_world=T @ invert_pose(W_from_obj))  # fmt: skip
            diameter = float(mesh.diameter())
            if n_heldout:
                bg = _backgrounds(rng, n_heldout, height, width, background)
                rgb, depth, nocs = _render(renderer, mesh, K, T_held, bg, frame)
                _check_in_view(depth, "held-out")
                mask = depth > 0
                views = PosedViews(images=rgb, masks=mask, K=np.repeat(K[None], n_heldout, 0), T_cam_from_obj=T_held,
                                   obj_id=obj_id, source="synthetic:heldout")  # fmt: skip
                held = write_bop_onboarding(views, tmp, obj_id, split_name="heldout", depth=depth)
                for i in range(n_heldout):
                    q = np.round(nocs[i] * NOCS_PNG_SCALE).astype(np.uint16) * mask[i][..., None]
                    write_png16(held / "nocs" / f"{i:06d}.png", q.astype(np.uint16))
                atomic_write_json(held / "gt.json", {
                    "note": "ground truth for evaluation only; a model-free method must not read it",
                    "obj_id": obj_id, "object_frame": frame.to_dict(), "diameter_mm": diameter,
                    "nocs_png_scale": NOCS_PNG_SCALE,
                    "nocs": "nocs/{im:06d}.png, 16-bit RGB, value / scale, 0 off the object",
                    "image_size": [width, height],
                })  # fmt: skip
            _write_models(tmp / "models_eval", mesh, obj_id)
            atomic_write_json(tmp / "synthetic_capture.json", {
                "mesh": mesh.name, "obj_id": obj_id, "n_up": n_up, "n_down": n_down, "n_heldout": n_heldout,
                "width": width, "height": height, "hfov_deg": hfov_deg, "seed": seed,
                "background": background if isinstance(background, (str, type(None))) else list(map(int, background)),
                "light_direction_obj": _LIGHT_DIR_OBJ.tolist(),
                "eval_only": ["heldout", "models_eval"],
            })  # fmt: skip
    finally:
        if own:
            renderer.close()
    ob = out_dir / "onboarding_static"
    return SyntheticCapture(
        root=out_dir, onboarding_static=ob, up_dir=ob / f"obj_{obj_id:06d}_up", down_dir=ob / f"obj_{obj_id:06d}_down",
        heldout_dir=out_dir / "heldout" if n_heldout else None, models_dir=out_dir / "models_eval", obj_id=obj_id,
        frame=frame, diameter=diameter, K=K, T_up=T_up, T_down=T_down, T_heldout=T_held,
    )  # fmt: skip


def heldout_views(out_dir: str | os.PathLike) -> tuple[PosedViews, np.ndarray, np.ndarray, ObjectFrame]:
    """Ground truth of a synthetic capture's held-out views: (views, depth [N,H,W] float32 mm, nocs [N,H,W,3]
    float32 in [0, 1] (0 off the object), object frame). ``out_dir``: the capture root or its ``heldout/``."""
    out_dir = Path(out_dir)
    held = out_dir / "heldout" if (out_dir / "heldout").is_dir() else out_dir
    gt_path = held / "gt.json"
    gt = read_json(gt_path)
    try:
        obj_id = int(gt["obj_id"])
        frame = ObjectFrame.from_dict(gt["object_frame"])
        scale = float(gt.get("nocs_png_scale", NOCS_PNG_SCALE))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{gt_path}: malformed ground truth ({e})") from None
    views = read_bop_scene(held, obj_id)
    cams = read_json(held / "scene_camera.json")
    n, H, W = views.masks.shape
    depth = np.zeros((n, H, W), np.float32)
    nocs = np.zeros((n, H, W, 3), np.float32)
    for i, name in enumerate(views.names):
        im = Path(name).stem
        d = read_png16(held / "depth" / f"{im}.png")
        q = read_png16(held / "nocs" / f"{im}.png")
        if d.shape != (H, W) or q.shape != (H, W, 3):
            raise ValueError(f"{held}: depth / nocs of frame {im} do not match the {W}x{H} image")
        depth[i] = d.astype(np.float32) * float(cams[str(int(im))]["depth_scale"])
        nocs[i] = q.astype(np.float32) / scale
    return views, depth, nocs, frame
