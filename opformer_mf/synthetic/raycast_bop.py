"""A second BOP test-set generator whose images come from the CPU ray caster (``synthetic.raycast``), not from the
project's renderer: data made another way (issue 21), to evaluate a model on conventions, lighting, backgrounds and
noise it was not trained on.

It writes exactly the layout of ``synthetic.bop_synth.make_bop_synth`` (models/ and models_eval/ with
models_info.json, camera.json, test/SCENE/{rgb,depth,mask,mask_visib} with scene_camera / scene_gt / scene_gt_info,
test_targets_bop19/24.json, the default detections ``default_detections/gtjitter_{dataset}-{split}.json`` and
bop_synth.json) through the same writers, scene layout and ground-truth code; only the images differ:

- camera: K is defined with pixel centres at (u + 0.5, v + 0.5) (BlenderProc's convention; 54 deg horizontal field
  of view, principal point off the image centre in the other direction than bop_synth's) and rendered so; the
  scene_camera.json / camera.json cam_K is that K restated for OpenCV centres (``raycast.opencv_K``), so the dataset
  is valid BOP and a correct reader gets exact poses;
- look: ``synthetic.raycast_look`` (point lights with highlights, warped and blurred photographs or gradients,
  blur + shot / read noise + JPEG);
- ground truth: amodal masks from each object cast alone, the visible masks and visib_fract from the ray caster's
  instance buffer (``visib_delta=None``; a number selects the toolkit's depth test instead), px_count_all on the
  toolkit's 3x canvas by casting the tiles around the image.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from opformer_mf.geometry import random_rotation
from opformer_mf.synthetic.bop_synth import (
    BopSynthSummary,
    _begin,
    _camera_json,
    _gt_info,
    _Image,
    _layout,
    _Outside,
    _outside_silhouette,
    _pick_objects,
    _projected_bbox,
    _quantise_depth,
    _Settings,  # fmt: skip
    _write_split,
)
from opformer_mf.synthetic.raycast import Material, RayCaster, composite, corner_K, opencv_K
from opformer_mf.synthetic.raycast_look import outside_background, random_lighting, random_material, sensor
from opformer_mf.templates.mesh import Mesh

__all__ = ["make_raycast_bop", "raycast_camera"]


def raycast_camera(width: int, height: int, hfov_deg: float = 54.0) -> np.ndarray:
    """K [3,3] in the ray caster's convention (pixel centres at u + 0.5): square pixels, the principal point 1.4 %
    left of and 1.2 % below the image centre. Write ``raycast.opencv_K`` of it to BOP files."""
    from opformer_mf.geometry import make_K

    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return make_K(f, f, width / 2.0 - 0.014 * width, height / 2.0 + 0.012 * height)


def _raycast_image(caster: RayCaster, meshes: list[Mesh], materials: list[Material], boxes: list, radii: np.ndarray,
                   cfg: _Settings, n: int, rng_layout: np.random.Generator, rng_look: np.random.Generator) -> _Image:
    """One test image: bop_synth's layout, ray-cast objects, lights, background and sensor, then the GT."""
    W, H = caster.width, caster.height
    K = cfg.K  # OpenCV centres: layout, GT boxes and the files
    Kc = corner_K(K)  # the ray caster's own
    idx = _pick_objects(rng_layout, len(meshes), n, cfg.max_instances)
    centres = _layout(rng_layout, radii[idx], K, W, H, cfg.depth_range)
    poses = np.tile(np.eye(4), (len(idx), 1, 1))
    for j in range(len(idx)):
        poses[j, :3, :3] = random_rotation(rng_layout)
        poses[j, :3, 3] = centres[j]  # meshes are centred: origin = bbox centre
    objs = [meshes[k] for k in idx]
    hits = [caster.cast(m, Kc, T) for m, T in zip(objs, poses)]
    depth, instance = composite(hits)
    lighting = random_lighting(rng_look, centres.mean(0))
    background = outside_background(rng_look, H, W)
    img = caster.shade(objs, list(poses), Kc, hits, instance, depth, lighting, [materials[k] for k in idx],
                       background)  # fmt: skip
    rgb = sensor(rng_look, img)

    raw, dist_im = _quantise_depth(depth, cfg.depth_scale, cfg.pre)
    masks, visibs, infos = [], [], []
    for j, k in enumerate(idx):
        box = _projected_bbox(poses[j], *boxes[k], K)
        inside = box is not None and box[0] >= -0.5 and box[1] >= -0.5 and box[2] <= W - 0.5 and box[3] <= H - 0.5
        if inside:
            outside = _Outside()
        else:  # tiles around the image, cast with the caster's K (the box moves by its +0.5 px too)
            box_c = None if box is None else tuple(b + 0.5 for b in box)
            outside = _outside_silhouette(caster, objs[j], poses[j], Kc, box_c)
        m, v, info = _gt_info(hits[j].depth, dist_im, cfg.pre, outside, cfg.visib_delta,
                              instance == j if cfg.visib_delta is None else None)  # fmt: skip
        masks.append(m)
        visibs.append(v)
        infos.append(info)
    return _Image(idx, poses, rgb, raw, masks, visibs, infos)


def make_raycast_bop(meshes: Sequence[Mesh | str | os.PathLike], out_dir: str | os.PathLike, n_scenes: int = 5,
                     images_per_scene: int = 10, objects_per_image: int | tuple[int, int] = (3, 5),
                     width: int = 640, height: int = 480, seed: int = 0, *, obj_ids: Sequence[int] | None = None,
                     split: str = "test", dataset_name: str = "outside", detections_jitter: float = 0.05,
                     false_positive_rate: float = 0.1, overwrite: bool = False,
                     depth_range_mm: tuple[float, float] = (350.0, 1000.0), depth_scale: float = 0.1,
                     hfov_deg: float = 54.0, max_instances: int = 2, visib_delta: float | None = None,
                     units: str = "mm", progress: bool = True, write_workers: int = 2) -> BopSynthSummary:
    """Ray-cast a BOP test split of ``meshes`` (Mesh objects or mesh files in ``units``) under ``out_dir``.

    Arguments as ``make_bop_synth``'s (obj_ids default 1..N; objects_per_image (min, max) or one number; meshes are
    re-centred on their bbox); visib_delta None = visibility from the instance buffer. Each mesh gets one material
    for the whole dataset. Raises ValueError / FileNotFoundError / FileExistsError naming the problem; a failed run
    leaves nothing behind. Returns the summary (printable in one line)."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    meshes, obj_ids, det_name, cfg = _begin(
        meshes, out_dir, obj_ids, objects_per_image, lambda w, h, f: opencv_K(raycast_camera(w, h, f)),
        n_scenes=n_scenes, images_per_scene=images_per_scene, width=width, height=height, split=split,
        dataset_name=dataset_name, detections_jitter=detections_jitter, false_positive_rate=false_positive_rate,
        overwrite=overwrite, depth_range_mm=depth_range_mm, depth_scale=depth_scale, hfov_deg=hfov_deg,
        max_instances=max_instances, visib_delta=visib_delta, units=units)  # fmt: skip
    K, K_render, n_range = cfg.K, raycast_camera(width, height, hfov_deg), cfg.n_range
    rng_mat = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
    materials = [random_material(rng_mat) for _ in meshes]
    settings = {
        "generator": "opformer_mf.synthetic.raycast_bop", "dataset_name": dataset_name, "split": split,
        "obj_ids": obj_ids, "meshes": [m.name for m in meshes], "n_scenes": n_scenes,
        "images_per_scene": images_per_scene, "objects_per_image": list(n_range), "max_instances": max_instances,
        "width": width, "height": height, "hfov_deg": hfov_deg, "cam_K": K.reshape(9).tolist(),
        "cam_K_rendered": K_render.reshape(9).tolist(),
        "pixel_centres": "rendered at (u + 0.5, v + 0.5) with cam_K_rendered; cam_K is it for OpenCV centres",
        "materials": [{"specular": m.specular, "shininess": m.shininess} for m in materials],
        "depth_range_mm": list(cfg.depth_range), "depth_scale": depth_scale, "visib_delta": visib_delta,
        "seed": seed, "detections": f"default_detections/{det_name}", "detections_jitter": detections_jitter,
        "false_positive_rate": false_positive_rate,
    }  # fmt: skip
    caster = RayCaster(width, height)
    boxes = [m.bbox() for m in meshes]
    radii = np.array([m.bounding_radius() for m in meshes])

    def render(n: int, rng_layout: np.random.Generator, rng_look: np.random.Generator) -> _Image:
        return _raycast_image(caster, meshes, materials, boxes, radii, cfg, n, rng_layout, rng_look)

    return _write_split(out_dir, overwrite, meshes, obj_ids, cfg, seed, n_scenes, images_per_scene, split, det_name,
                        _camera_json(K, width, height, depth_scale), settings, render, progress, write_workers, t0,
                        "raycast bop")  # fmt: skip
