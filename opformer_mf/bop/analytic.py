"""Analytic depth renderers and a "sphere world" BOP dataset writer, for tests and benchmarks.

Spheres and fronto-parallel planes have closed-form depth, so VSD can be exercised without the GL renderer.
Both renderers follow the `DepthRenderer` protocol: (obj_id, K, R, t, width, height) -> depth [H, W] float32 mm,
pixel (u, v) = ray K^-1 [u, v, 1] (OpenCV centres).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .dataset import CameraInfo, ContinuousSymmetry, GTInfo, GTPose
from .errors import depth_to_dist, estimate_visib_mask_gt, nonzero_box
from opformer_mf.files import atomic_write_json
from .writers import (
    compute_model_info,
    targets_from_gt,
    write_depth_png,
    write_model_ply,
    write_models_info,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
    write_targets_bop19,
    write_targets_bop24,
)


@dataclass
class SphereRenderer:
    """Each object is a sphere of radius radii[obj_id] (mm) centred at the model origin; R is irrelevant."""

    radii: dict[int, float]
    calls: int = 0

    def __call__(self, obj_id: int, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int) -> np.ndarray:
        self.calls += 1
        depth = np.zeros((height, width), np.float32)
        r = float(self.radii[int(obj_id)])
        c = np.asarray(t, np.float64).reshape(3)
        if c[2] - r <= 1e-6:  # touching/behind the camera: not rendered, as a near plane would
            return depth
        corners = c[None, :] + r * np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float64)
        uv = (K @ corners.T)
        uv = uv[:2] / uv[2]
        u0, v0 = int(np.floor(uv[0].min())), int(np.floor(uv[1].min()))
        u1, v1 = int(np.ceil(uv[0].max())) + 1, int(np.ceil(uv[1].max())) + 1
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width), min(v1, height)
        if u0 >= u1 or v0 >= v1:
            return depth
        Kinv = np.linalg.inv(K)
        us, vs = np.meshgrid(np.arange(u0, u1, dtype=np.float64), np.arange(v0, v1, dtype=np.float64))
        d = np.einsum("ij,jhw->ihw", Kinv, np.stack([us, vs, np.ones_like(us)]))  # rays with z = 1 (K[2] = 0 0 1)
        dd = (d * d).sum(0)
        dc = np.einsum("ihw,i->hw", d, c)
        disc = dc * dc - dd * (c @ c - r * r)
        hit = disc >= 0
        s = np.where(hit, (dc - np.sqrt(np.maximum(disc, 0.0))) / dd, 0.0)
        depth[v0:v1, u0:u1] = np.where(hit & (s > 0), s * d[2], 0.0).astype(np.float32)
        return depth


@dataclass
class PlaneRenderer:
    """A fronto-parallel square of side `sizes[obj_id]` mm centred at t (None = infinite plane); R is ignored."""

    sizes: dict[int, float | None] = field(default_factory=dict)

    def __call__(self, obj_id: int, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int) -> np.ndarray:
        t = np.asarray(t, np.float64).reshape(3)
        depth = np.full((height, width), t[2], np.float32)
        size = self.sizes.get(int(obj_id))
        if size is not None:
            us, vs = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
            x = (us - K[0, 2]) / K[0, 0] * t[2]
            y = (vs - K[1, 2]) / K[1, 1] * t[2]
            inside = (np.abs(x - t[0]) <= size / 2) & (np.abs(y - t[1]) <= size / 2)
            depth[~inside] = 0
        return depth


def composite_depth(depths: list[np.ndarray]) -> np.ndarray:
    """Nearest non-zero depth per pixel (z-buffer of several renders)."""
    if not depths:
        raise ValueError("no depth images")
    stack = np.stack(depths).astype(np.float32)
    stack[stack <= 0] = np.inf
    out = stack.min(0)
    out[~np.isfinite(out)] = 0
    return out


def gt_info_from_renders(depth_scene: np.ndarray, depth_obj: np.ndarray, K: np.ndarray, delta: float = 15.0) -> GTInfo:
    """scene_gt_info entry as calc_gt_info.py computes it (visibility as in VSD, visib_fract = visib / all)."""
    box = nonzero_box(depth_obj)
    if box is None:
        return GTInfo((-1, -1, -1, -1), (-1, -1, -1, -1), 0, 0, 0, 0.0)
    y0, y1, x0, x1 = box  # every count below is zero outside the object's own footprint
    dobj, dscene = depth_obj[y0:y1, x0:x1], depth_scene[y0:y1, x0:x1]
    mask_all = dobj > 0
    n_all = int(mask_all.sum())
    visib = estimate_visib_mask_gt(depth_to_dist(dscene, K, x0, y0), depth_to_dist(dobj, K, x0, y0), delta)
    n_vis = int(visib.sum())

    def bbox(m: np.ndarray) -> tuple[int, int, int, int]:
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            return (-1, -1, -1, -1)
        return (int(xs.min()) + x0, int(ys.min()) + y0, int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))

    return GTInfo(bbox(mask_all), bbox(visib), n_all, int((mask_all & (dscene > 0)).sum()), n_vis, n_vis / n_all)


def icosphere_vertices(radius: float, subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


@dataclass
class SphereWorld:
    """What write_sphere_dataset produced (in memory, for building estimates)."""

    root: Path
    radii: dict[int, float]
    K: np.ndarray
    width: int
    height: int
    scene_gt: dict[int, dict[int, list[GTPose]]]  # scene -> image -> GTs
    scene_gt_info: dict[int, dict[int, list[GTInfo]]]


def write_sphere_dataset(root: str | Path, n_scenes: int = 2, n_images: int = 3, radii: dict[int, float] | None = None,
                         objects_per_image: int = 3, width: int = 640, height: int = 480, seed: int = 0,
                         subdivisions: int = 3, depth_scale: float = 0.1, split: str = "test",
                         symmetric: dict[int, str] | None = None, focal: float = 600.0,
                         repeats: bool = False) -> SphereWorld:
    """A BOP dataset of spheres: models/ and models_eval/ (icospheres), test scenes with depth, scene_gt(_info),
    both targets files and camera.json. symmetric[obj] = "continuous" (z axis) or "discrete" (z 180 deg);
    repeats: an object may appear several times in one image."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    radii = radii or {1: 40.0, 2: 25.0, 3: 60.0}
    symmetric = symmetric or {}
    K = np.array([[focal, 0, width / 2 - 0.5], [0, focal, height / 2 - 0.5], [0, 0, 1]])
    infos = {}
    for o, r in radii.items():
        v, f = icosphere_vertices(r, subdivisions)
        disc, cont = [], []
        if symmetric.get(o) == "continuous":
            cont = [ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3))]
        elif symmetric.get(o) == "discrete":
            disc = [np.diag([-1.0, -1.0, 1.0, 1.0])]
        infos[o] = compute_model_info(o, v, disc, cont)
        for folder in ("models", "models_eval"):
            write_model_ply(root / folder / f"obj_{o:06d}.ply", v, f)
    write_models_info(root / "models" / "models_info.json", infos)
    write_models_info(root / "models_eval" / "models_info.json", infos)
    atomic_write_json(root / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": depth_scale, "fx": K[0, 0],
                                             "fy": K[1, 1], "height": height, "width": width}, lines=True)
    ren = SphereRenderer(radii)
    obj_list = sorted(radii)
    all_gt, all_info, t19, t24 = {}, {}, [], []
    for s in range(1, n_scenes + 1):
        sdir = root / split / f"{s:06d}"
        cams, gts, ginfos = {}, {}, {}
        for im in range(n_images):
            n = objects_per_image if repeats else min(objects_per_image, len(obj_list))
            objs = list(rng.choice(obj_list, size=n, replace=repeats))
            poses = []
            for k, o in enumerate(objs):
                z = rng.uniform(600, 1000)
                x, y = rng.uniform(-0.25, 0.25) * z * width / K[0, 0], rng.uniform(-0.25, 0.25) * z * height / K[1, 1]
                if k == n - 1 and n > 1 and im % 3 == 2:  # hide the last object behind the first one
                    x, y, z = poses[0][1][0] * 1.2, poses[0][1][1] * 1.2, poses[0][1][2] * 1.2 + 150
                q = rng.normal(size=4)
                q /= np.linalg.norm(q)
                poses.append((int(o), np.array([x, y, z]), Rotation.from_quat(q).as_matrix()))
            renders = [ren(o, K, R, t, width, height) for o, t, R in poses]
            scene_depth = composite_depth(renders)
            depth_q = (np.round(scene_depth / depth_scale) * depth_scale).astype(np.float32)
            write_depth_png(sdir / "depth" / f"{im:06d}.png", scene_depth, depth_scale)
            cams[im] = CameraInfo(K, depth_scale)
            gts[im] = [GTPose(o, R, t) for o, t, R in poses]
            ginfos[im] = [gt_info_from_renders(depth_q, d, K) for d in renders]
        write_scene_camera(sdir / "scene_camera.json", cams)
        write_scene_gt(sdir / "scene_gt.json", gts)
        write_scene_gt_info(sdir / "scene_gt_info.json", ginfos)
        a, b = targets_from_gt(s, gts, ginfos)
        t19 += a
        t24 += b
        all_gt[s], all_info[s] = gts, ginfos
    write_targets_bop19(root / "test_targets_bop19.json", t19)
    write_targets_bop24(root / "test_targets_bop24.json", t24)
    return SphereWorld(root, dict(radii), K, width, height, all_gt, all_info)
