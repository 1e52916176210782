"""A synthetic "phone orbit": a textured object on a textured table in a textured room, filmed by a camera that
circles it, for testing capture (frames -> SfM -> object box) against exact ground truth.

World frame: z up, the table top is the plane z = 0, the object stands on it near the origin. Lighting is fixed in
the world (a directional sun plus ambient), so shading does not follow the camera as a headlight would. Everything in
millimetres, OpenCV cameras.

Written layout (atomically)::

    out_dir/images/000000.png ...   the frames, in recording order
    out_dir/video.mp4               the same frames as a video (when a writer is available, see ``video_writer``)
    out_dir/gt/cameras.json         K, width, height, per frame T_cam_from_world (4x4, mm)
    out_dir/gt/object.json          T_world_from_obj, mesh name/kind/seed, object bbox (object frame), table plane
    out_dir/gt/object_mesh.npz      vertices (object frame, mm), faces, uvs, texture
    out_dir/gt/masks/000000.png     visible object mask per frame
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opformer_mf.files import atomic_dir, write_png
from opformer_mf.geometry import camera_centers, look_at, make_K

from opformer_mf.templates.mesh import Mesh
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.templates.renderer import Light, Renderer

__all__ = ["PhoneOrbit", "make_phone_orbit", "orbit_scene", "surface_texture", "video_writer"]

log = logging.getLogger(__name__)


@dataclass
class PhoneOrbit:
    images: np.ndarray  # [N, H, W, 3] uint8
    masks: np.ndarray  # [N, H, W] bool, visible object
    K: np.ndarray  # [3, 3]
    T_cam_from_world: np.ndarray  # [N, 4, 4] mm
    T_world_from_obj: np.ndarray  # [4, 4] mm
    mesh: Mesh  # the object, in its own frame (mm)
    bbox_min: np.ndarray  # [3] object-frame AABB of the mesh
    bbox_max: np.ndarray  # [3]
    radius_mm: float  # orbit radius: mean distance of the cameras from the object's bbox centre
    out_dir: Path | None = None
    video_path: Path | None = None

    @property
    def object_center_world(self) -> np.ndarray:
        c = 0.5 * (self.bbox_min + self.bbox_max)
        return self.T_world_from_obj[:3, :3] @ c + self.T_world_from_obj[:3, 3]

    @property
    def object_size(self) -> np.ndarray:
        """[3] AABB side lengths in the object frame (its z is the world z: the object only turns about z)."""
        return self.bbox_max - self.bbox_min

    @property
    def table_normal(self) -> np.ndarray:
        return np.array([0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------------------------------------------------
def _quad(corners: np.ndarray, texture: np.ndarray, name: str, n: int = 1) -> Mesh:
    """Textured quad on corners [4, 3] (counter-clockwise seen from the side its normal points to), n x n cells."""
    s, t = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="ij")
    s, t = s.reshape(-1), t.reshape(-1)
    c0, c1, c2, c3 = corners
    v = (1 - s)[:, None] * (1 - t)[:, None] * c0 + s[:, None] * (1 - t)[:, None] * c1 \
        + s[:, None] * t[:, None] * c2 + (1 - s)[:, None] * t[:, None] * c3
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return Mesh(v, f, None, np.stack([s, t], 1), texture, name=name)


def surface_texture(rng: np.random.Generator, size: int = 1024, octaves: int = 6, contrast: float = 30.0) -> np.ndarray:
    """[size, size, 3] uint8 multi-scale colour noise with random marks: like granite, cork or a printed cloth.

    Detail at every scale gives SIFT blobs at every distance, and none of it repeats (unlike a checkerboard, whose
    flat cells and straight edges give few, ambiguous features). Fast: a few resizes of small random grids.
    ``contrast`` (grey levels) is kept below the object's, as a real table is duller than a product box: SIFT keeps
    the strongest features per image, and a loud background would take them all.
    """
    import cv2

    acc = np.zeros((size, size, 3), np.float32)
    base = rng.uniform(80, 180, 3).astype(np.float32)
    amp = float(contrast)
    for o in range(octaves):
        g = 4 * 2**o
        grid = rng.normal(0, 1, (g, g, 3)).astype(np.float32)
        acc += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        amp *= 0.7
    img = np.clip(acc + base, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(10, 20))):
        c = tuple(int(x) for x in np.clip(base + rng.normal(0, 2 * contrast, 3), 0, 255))
        centre = (int(rng.integers(size)), int(rng.integers(size)))
        axes = (int(rng.integers(size // 80, size // 20)), int(rng.integers(size // 80, size // 20)))
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, c, -1, cv2.LINE_AA)
    return img


def orbit_scene(seed: int = 0, object_kind: str | None = "box", object_size_mm: float = 150.0,
                table_mm: float = 900.0, room_mm: tuple[float, float, float] = (3000.0, 3000.0, 2200.0),
                table_height_mm: float = 750.0) -> tuple[list[Mesh], list[np.ndarray], Mesh, np.ndarray]:
    """Meshes and world poses of the object, the table and the room walls.

    Returns (meshes, T_world_from_mesh list, the object mesh, T_world_from_obj). The object turns about z by a random
    angle and stands on the table (its lowest vertex at z = 0).
    """
    rng = np.random.default_rng(seed + 7919)
    obj = make_textured_object(seed, kind=object_kind, size_mm=object_size_mm)
    yaw = rng.uniform(0, 2 * np.pi)
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    T_obj = np.eye(4)
    T_obj[:3, :3] = Rz
    T_obj[:3, 3] = [rng.uniform(-20, 20), rng.uniform(-20, 20), -float(obj.vertices[:, 2].min())]
    h = table_mm / 2
    table = _quad(np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float64),
                  surface_texture(rng, 1024), "table", n=4)  # fmt: skip
    X, Y, Z = room_mm[0] / 2, room_mm[1] / 2, room_mm[2]
    z0, z1 = -table_height_mm, Z - table_height_mm
    # Walls face the room's centre (corner order: counter-clockwise seen from inside).
    walls = [
        np.array([[-X, -Y, z0], [-X, Y, z0], [X, Y, z0], [X, -Y, z0]]),  # floor (normal +z)
        np.array([[-X, -Y, z1], [X, -Y, z1], [X, Y, z1], [-X, Y, z1]]),  # ceiling (normal -z)
        np.array([[-X, -Y, z0], [X, -Y, z0], [X, -Y, z1], [-X, -Y, z1]]),  # y = -Y (normal +y)
        np.array([[X, Y, z0], [-X, Y, z0], [-X, Y, z1], [X, Y, z1]]),  # y = +Y
        np.array([[X, -Y, z0], [X, Y, z0], [X, Y, z1], [X, -Y, z1]]),  # x = +X
        np.array([[-X, Y, z0], [-X, -Y, z0], [-X, -Y, z1], [-X, Y, z1]]),  # x = -X
    ]
    room = [_quad(c.astype(np.float64), surface_texture(rng, 512), f"wall{i}", n=4) for i, c in enumerate(walls)]
    meshes = [obj, table, *room]
    poses = [T_obj] + [np.eye(4)] * (1 + len(room))
    return meshes, poses, obj, T_obj


def _cameras(n_frames: int, loops: int, radius: float, elevations_deg: tuple[float, float], target: np.ndarray,
             rng: np.random.Generator) -> np.ndarray:
    """T_cam_from_world [N, 4, 4]: a helix of `loops` turns rising from the first to the second elevation."""
    t = np.arange(n_frames) / n_frames
    az = 2 * np.pi * loops * t + rng.uniform(0, 2 * np.pi)
    el = np.radians(elevations_deg[0] + (elevations_deg[1] - elevations_deg[0]) * t)
    r = radius * (1 + rng.normal(0, 0.02, n_frames))
    eye = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1) + target
    look = target + rng.normal(0, 8.0, (n_frames, 3))  # hand jitter of the aim point
    T = np.stack([look_at(e, l) for e, l in zip(eye, look)])
    roll = np.radians(rng.normal(0, 2.0, n_frames))
    for i, a in enumerate(roll):
        Rr = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        T[i, :3, :] = Rr @ T[i, :3, :]
    return T


def video_writer(path: str | os.PathLike, fps: float, size: tuple[int, int]):
    """An OpenCV VideoWriter for (width, height) frames (mp4v in .mp4, MJPG in .avi), or None if none opens."""
    import cv2

    fourcc = "MJPG" if str(path).lower().endswith(".avi") else "mp4v"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), size)
    if not w.isOpened():
        w.release()
        return None
    return w


def make_phone_orbit(out_dir: str | os.PathLike | None, n_frames: int = 80, loops: int = 2, width: int = 640,
                     height: int = 480, seed: int = 0, write_video: bool = True, write_images: bool = True,
                     object_kind: str | None = "box", object_size_mm: float = 150.0, radius_mm: float = 400.0,
                     elevations_deg: tuple[float, float] = (20.0, 50.0), fov_x_deg: float = 60.0,
                     fps: float = 10.0, supersample: int = 2, overwrite: bool = False,
                     renderer: Renderer | None = None) -> PhoneOrbit:
    """Render the orbit (and write it to ``out_dir`` unless that is None). See the module doc for the layout.

    ``supersample``: render at this many times the size and average down, as a sensor integrates over its pixels;
    without it, aliased texture edges cost SfM accuracy. A given ``renderer`` must have the supersampled size.
    """
    import cv2

    if n_frames < 1 or loops < 1:
        raise ValueError(f"n_frames and loops must be >= 1, got {n_frames}, {loops}")
    rng = np.random.default_rng(seed)
    meshes, poses, obj, T_obj = orbit_scene(seed, object_kind, object_size_mm)
    bmin, bmax = obj.vertices.min(0).astype(np.float64), obj.vertices.max(0).astype(np.float64)
    target = T_obj[:3, :3] @ (0.5 * (bmin + bmax)) + T_obj[:3, 3]
    f = (width / 2) / np.tan(np.radians(fov_x_deg) / 2)
    K = make_K(f, f, (width - 1) / 2, (height - 1) / 2)
    T_cw = _cameras(n_frames, loops, radius_mm, elevations_deg, target, rng)
    sun_world = np.array([0.4, 0.3, 1.0])  # towards the light, world frame
    ss = int(supersample)
    if ss < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    # Pixel (u, v) of the big image covers [u - 1/2, u + 1/2] / ss of the small one's: centres shift by (ss - 1) / 2.
    K_big = make_K(f * ss, f * ss, (K[0, 2] + 0.5) * ss - 0.5, (K[1, 2] + 0.5) * ss - 0.5)
    own = renderer is None
    r = renderer or Renderer(width * ss, height * ss)
    images = np.empty((n_frames, height, width, 3), np.uint8)
    masks = np.empty((n_frames, height, width), bool)
    try:
        for i, T in enumerate(T_cw):
            light = Light(direction=T[:3, :3] @ sun_world, ambient=0.55, diffuse=0.45)
            out = r.render_scene(meshes, [T @ P for P in poses], K_big, light=light, background=(90, 90, 90))
            if ss == 1:
                images[i], masks[i] = out.rgb, out.instance == 0
            else:
                images[i] = cv2.resize(out.rgb, (width, height), interpolation=cv2.INTER_AREA)
                cover = cv2.resize((out.instance == 0).astype(np.float32), (width, height),
                                   interpolation=cv2.INTER_AREA)
                masks[i] = cover >= 0.5
    finally:
        if own:
            r.close()
    dist = np.linalg.norm(camera_centers(T_cw) - target, axis=1)
    orbit = PhoneOrbit(images=images, masks=masks, K=K, T_cam_from_world=T_cw, T_world_from_obj=T_obj, mesh=obj,
                       bbox_min=bmin, bbox_max=bmax, radius_mm=float(dist.mean()))  # fmt: skip
    if out_dir is None:
        return orbit
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        if write_images:
            for i, img in enumerate(images):
                write_png(tmp / "images" / f"{i:06d}.png", img)
        if write_video:
            w = video_writer(tmp / "video.mp4", fps, (width, height))
            if w is None:
                log.warning("no video writer available (OpenCV without FFmpeg); wrote the image folder only")
            else:
                for img in images:
                    w.write(np.ascontiguousarray(img[..., ::-1]))
                w.release()
                orbit.video_path = out_dir / "video.mp4"
        gt = tmp / "gt"
        for i, m in enumerate(masks):
            write_png(gt / "masks" / f"{i:06d}.png", m)
        (gt / "cameras.json").write_text(json.dumps({
            "width": width, "height": height, "K": K.tolist(), "units": "mm",
            "T_cam_from_world": [T.tolist() for T in T_cw], "frames": [f"{i:06d}.png" for i in range(n_frames)],
        }))  # fmt: skip
        (gt / "object.json").write_text(json.dumps({
            "T_world_from_obj": T_obj.tolist(), "mesh": obj.name, "kind": object_kind, "seed": seed,
            "size_mm": object_size_mm, "bbox_min": bmin.tolist(), "bbox_max": bmax.tolist(),
            "center_world": target.tolist(), "table_plane": {"normal": [0.0, 0.0, 1.0], "d": 0.0},
            "orbit_radius_mm": orbit.radius_mm,
        }, indent=2))  # fmt: skip
        np.savez_compressed(gt / "object_mesh.npz", vertices=obj.vertices, faces=obj.faces, uvs=obj.uvs,
                            texture=obj.texture)  # fmt: skip
    orbit.out_dir = out_dir
    return orbit
