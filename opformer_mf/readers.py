"""Readers (and writers, for round trips) of posed, masked captures: every one returns a validated `PosedViews`.

Formats:

- BOP model-free onboarding (BOP 2024, HOPEv2 / HANDAL / HOT3D): ``onboarding_static/obj_{id:06d}_up`` and ``_down``,
  each a BOP scene folder. ``scene_gt.json`` gives ``T_cam_from_obj`` in the *object* frame for both captures (the
  object lies differently on the table in the two, but that only changes ``cam_R_w2c``, which is ignored), so merging
  them is plain concatenation.
- ``transforms.json`` (Instant-NGP / nerfstudio): OpenGL camera-to-world matrices, converted to OpenCV world-to-camera.
- COLMAP sparse models (via pycolmap), undistorted pinhole cameras.

Pixel centres. Our K follows OpenCV (pixel (u, v) is the ray ``K^-1 [u, v, 1]``), as BOP's ``cam_K`` does. COLMAP,
Instant-NGP and nerfstudio put the centre of pixel (u, v) at (u + 0.5, v + 0.5) (COLMAP: "the centre of the upper-left
pixel is (0.5, 0.5)"; Instant-NGP and nerfstudio add 0.5 before un-projecting), so their ``cx, cy`` are shifted by
-0.5 on reading and +0.5 on writing. The same rule resizes images: for scale ``s``, ``u' = s (u + 0.5) - 0.5``.
Each reader takes ``pixel_center`` ("opencv" | "corner") to state the file's convention when it is known (a BOP capture
rendered by BlenderProc, or a transforms.json written with OpenCV's centres); its default is the format's own. Half a
pixel read the wrong way costs several dB of NeRF quality (camera refinement, ``NerfConfig.camera_opt``, finds it).

Units. Poses are millimetres. SfM / NeRF worlds have no scale of their own, so the transforms.json and COLMAP readers
take ``scale_mm_per_unit`` (1000 for a world in metres) and refuse to guess; cameras a median < 20 units or > 50 m
from the object are reported as a unit mistake.
"""

from __future__ import annotations

import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opformer_mf.files import (
    DataError, atomic_dir, atomic_write_json, image_size, inside, read_image, read_json, read_mask, write_png,
)
from opformer_mf.geometry import check_K, check_pose, invert_pose, make_K, rescale_K
from opformer_mf.posed_views import PosedViews, PosedViewsError

__all__ = [
    "MaskNotFoundError",
    "read_bop_onboarding",
    "read_bop_scene",
    "write_bop_onboarding",
    "read_transforms_json",
    "write_transforms_json",
    "read_colmap",
    "write_colmap",
    "rescale_view",
    "rescale_K",
]

log = logging.getLogger(__name__)

# OpenGL camera (x right, y up, z backward) <-> OpenCV camera (x right, y down, z forward): flip y and z.
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_MAX_CAMERA_DISTANCE_MM = 50_000.0  # an object onboarding capture from > 50 m away is a unit mistake
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


class MaskNotFoundError(DataError, FileNotFoundError):
    """A view has no mask; the message names the file that was looked for and how to get masks."""


PIXEL_CENTERS = ("opencv", "corner")


def _center_shift(pixel_center: str) -> float:
    """What to add to a file's cx, cy for OpenCV pixel centres: 0 for "opencv" (pixel (u, v) centred at (u, v)),
    -0.5 for "corner" (centred at (u + 0.5, v + 0.5): COLMAP, Instant-NGP, nerfstudio, BlenderProc)."""
    if pixel_center not in PIXEL_CENTERS:
        raise ValueError(f"pixel_center must be 'opencv' or 'corner', got {pixel_center!r}")
    return 0.0 if pixel_center == "opencv" else -0.5


# ----------------------------------------------------------------------------------------------------------------------
# shared helpers
# ----------------------------------------------------------------------------------------------------------------------
@dataclass
class _Frame:
    """One view before its pixels are loaded (so max_views can skip files it will not read)."""

    image: Path
    mask: Path | None  # None: take the mask from the image's alpha channel
    K: np.ndarray  # [3, 3] OpenCV pixel centres
    T: np.ndarray  # [4, 4] T_cam_from_obj, mm
    size: tuple[int, int] | None = None  # (W, H) the source says the image has, checked on load


def rescale_view(image: np.ndarray, mask: np.ndarray, K: np.ndarray, scale: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize one view by ``scale`` (image [H,W,3] uint8, mask [H,W] bool, K [3,3]); K follows exactly."""
    import cv2

    if scale == 1.0:
        return image, mask, K
    H, W = image.shape[:2]
    W2, H2 = max(1, round(W * scale)), max(1, round(H * scale))
    interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    img = cv2.resize(image, (W2, H2), interpolation=interp)
    # Area-average the mask and keep pixels that are mostly foreground, so thin parts shrink rather than vanish.
    m = cv2.resize(mask.astype(np.float32), (W2, H2), interpolation=interp) >= 0.5
    return img, m, rescale_K(K, W2 / W, H2 / H)


def _read_rgb_alpha(path: Path, want_alpha: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """RGB uint8 [H,W,3] and, when asked for and present, the alpha channel as a mask [H,W] bool."""
    rgb = read_image(path)  # size-checks the header and decodes
    if not want_alpha:
        return rgb, None
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # header already checked by read_image
    if raw is None or raw.ndim != 3 or raw.shape[2] != 4:
        return rgb, None
    alpha = raw[..., 3]
    thresh = 32767 if alpha.dtype == np.uint16 else 127
    return rgb, alpha > thresh


def _load_frames(frames: list[_Frame], image_scale: float, source: str, obj_id: int,
                 mask_hint: str = "", poses_estimated: bool = False) -> PosedViews:
    """Decode the images and masks of ``frames`` (optionally resized) into a validated PosedViews."""
    if not frames:
        raise PosedViewsError(f"{source}: no views")
    if not (np.isfinite(image_scale) and 0.0 < image_scale <= 4.0):
        raise ValueError(f"image_scale must be in (0, 4], got {image_scale}")
    rgb, mask, K0 = _decode_view(frames[0], image_scale, mask_hint)
    images = np.empty((len(frames), *rgb.shape), np.uint8)
    masks = np.empty((len(frames), *rgb.shape[:2]), bool)
    images[0], masks[0] = rgb, mask

    def one(i: int) -> np.ndarray:  # decoded into its slot; OpenCV and numpy's copies release the GIL
        fr = frames[i]
        rgb, mask, K = _decode_view(fr, image_scale, mask_hint)
        if rgb.shape != images.shape[1:]:
            raise DataError(f"{fr.image}: image is {rgb.shape[1]}x{rgb.shape[0]} after scaling, unlike the first "
                            f"view {frames[0].image} ({images.shape[2]}x{images.shape[1]} after scaling); all views "
                            "must share one size")  # fmt: skip
        images[i], masks[i] = rgb, mask
        return K

    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
        Ks = [K0, *ex.map(one, range(1, len(frames)))]  # the first failing view's error, in view order
    names = [str(fr.image) for fr in frames]
    views = PosedViews(images=images, masks=masks, K=np.stack(Ks), T_cam_from_obj=np.stack([f.T for f in frames]),
                       names=names, obj_id=obj_id, source=source, poses_estimated=poses_estimated)  # fmt: skip
    _check_distance(views)
    views.validate()
    return views


def _decode_view(fr: _Frame, image_scale: float, mask_hint: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame's checked RGB [H, W, 3], mask [H, W] and K, rescaled by ``image_scale``."""
    rgb, alpha = _read_rgb_alpha(fr.image, want_alpha=fr.mask is None)
    H, W = rgb.shape[:2]
    if fr.size is not None and (W, H) != tuple(fr.size):
        raise DataError(f"{fr.image}: image is {W}x{H} but its camera says {fr.size[0]}x{fr.size[1]} "
                        "(resized images? scale the intrinsics too)")  # fmt: skip
    if fr.mask is None:
        if alpha is None:
            raise MaskNotFoundError(f"{fr.image}: no mask for this view (the image has no alpha channel{mask_hint})")
        mask = alpha
    else:
        if not fr.mask.is_file():
            raise MaskNotFoundError(f"{fr.mask}: mask file not found (for image {fr.image}){mask_hint}")
        mask = read_mask(fr.mask)
        if mask.shape != (H, W):
            raise DataError(f"{fr.mask}: mask is {mask.shape[1]}x{mask.shape[0]} but image {fr.image} is {W}x{H}")
    return rescale_view(rgb, mask, fr.K, image_scale)


def _check_distance(views: PosedViews) -> None:
    dist = float(np.median(np.linalg.norm(views.T_cam_from_obj[:, :3, 3], axis=1)))
    if dist > _MAX_CAMERA_DISTANCE_MM:
        raise PosedViewsError(f"{views.source}: cameras are a median {dist / 1000:.4g} m from the object; "
                              "the translation scale looks wrong (millimetres multiplied by 1000 again?)")  # fmt: skip


def _subsample(n: int, max_views: int | None) -> np.ndarray:
    """Evenly spread indices of at most ``max_views`` of ``n`` views (captures are sequences: neighbours look alike)."""
    if max_views is None or max_views >= n:
        return np.arange(n)
    if max_views < 1:
        raise ValueError(f"max_views must be >= 1, got {max_views}")
    return np.unique(np.round(np.linspace(0, n - 1, max_views)).astype(np.int64))


def _pose(R, t, where: str) -> np.ndarray:
    try:
        R = np.asarray(R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(t, dtype=np.float64).reshape(3)
    except (ValueError, TypeError):
        raise DataError(f"{where}: rotation must be 9 numbers and translation 3, got {R!r} and {t!r}") from None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    try:
        return check_pose(T, where)
    except ValueError as e:
        raise DataError(str(e)) from None


def _K(values, where: str) -> np.ndarray:
    try:
        K = np.asarray(values, dtype=np.float64).reshape(3, 3)
    except (ValueError, TypeError):
        raise DataError(f"{where}: cam_K must be 9 numbers, got {values!r}") from None
    try:
        return check_K(K, where)
    except ValueError as e:
        raise DataError(str(e)) from None


def _positive_scale(scale_mm_per_unit, what: str) -> float:
    try:
        s = float(scale_mm_per_unit)
    except (TypeError, ValueError):
        s = float("nan")
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"{what}: scale_mm_per_unit must be a positive number (1000 for a world in metres), "
                         f"got {scale_mm_per_unit!r}")  # fmt: skip
    return s


# ----------------------------------------------------------------------------------------------------------------------
# BOP onboarding
# ----------------------------------------------------------------------------------------------------------------------
def _int_keys(d, path: Path) -> dict[int, object]:
    if not isinstance(d, dict):
        raise DataError(f"{path}: expected a JSON object keyed by image id, got {type(d).__name__}")
    out = {}
    for k, v in d.items():
        try:
            out[int(k)] = v
        except ValueError:
            raise DataError(f"{path}: key {k!r} is not an image id") from None
    return out


def _scan_bop_scene(scene: Path, obj_id: int, derive_masks: bool, require_all_poses: bool = True) -> list[_Frame]:
    scene = Path(scene)
    if not scene.is_dir():
        raise FileNotFoundError(f"{scene}: BOP scene folder not found")
    cam_path, gt_path = inside(scene, "scene_camera.json"), inside(scene, "scene_gt.json")
    cams = _int_keys(read_json(cam_path), cam_path)
    gts = _int_keys(read_json(gt_path), gt_path)
    rgb_dir = inside(scene, "rgb")
    if not rgb_dir.is_dir():
        raise FileNotFoundError(f"{rgb_dir}: rgb folder not found")
    rgb_ids = {}
    for p in rgb_dir.iterdir():
        if p.suffix in _IMAGE_EXTS and p.stem.isdigit():
            rgb_ids[int(p.stem)] = p
    no_cam = sorted(set(gts) - set(cams))
    if no_cam:
        raise DataError(f"{cam_path}: intrinsics for {len(cams)} frames but {gt_path} has poses for {len(gts)}; "
                        f"frame {no_cam[0]} has a pose and no cam_K")  # fmt: skip
    no_img = sorted(set(gts) - set(rgb_ids))
    if no_img:
        raise FileNotFoundError(f"{rgb_dir / f'{no_img[0]:06d}.png'}: image not found ({gt_path} has poses for "
                                f"{len(gts)} frames, {rgb_dir} holds {len(rgb_ids)} images)")  # fmt: skip
    no_pose = sorted(set(rgb_ids) - set(gts))
    if no_pose and require_all_poses:
        raise DataError(f"{rgb_ids[no_pose[0]]}: image has no pose in {gt_path} ({len(rgb_ids)} images, "
                        f"{len(gts)} poses)")  # fmt: skip
    frames = []
    for im in sorted(gts):
        where = f"{gt_path} frame {im}"
        entries = gts[im]
        if not isinstance(entries, list):
            raise DataError(f"{where}: expected a list of annotations, got {type(entries).__name__}")
        idx = [j for j, e in enumerate(entries) if isinstance(e, dict) and int(e.get("obj_id", -1)) == obj_id]
        if not idx:
            ids = sorted({e.get("obj_id") for e in entries if isinstance(e, dict)})
            raise DataError(f"{where}: no annotation of obj_id {obj_id} (found {ids})")
        gt_idx = idx[0]
        e = entries[gt_idx]
        if "cam_R_m2c" not in e or "cam_t_m2c" not in e:
            raise DataError(f"{where}: annotation lacks cam_R_m2c / cam_t_m2c")
        T = _pose(e["cam_R_m2c"], e["cam_t_m2c"], where)
        cam = cams[im]
        if not isinstance(cam, dict) or "cam_K" not in cam:
            raise DataError(f"{cam_path} frame {im}: no cam_K")
        K = _K(cam["cam_K"], f"{cam_path} frame {im}")
        mask = inside(scene, f"mask_visib/{im:06d}_{gt_idx:06d}.png")
        if not mask.is_file():
            amodal = inside(scene, f"mask/{im:06d}_{gt_idx:06d}.png")
            if derive_masks and amodal.is_file():
                mask = amodal  # unoccluded onboarding views: the full mask is the visible one
            elif derive_masks:
                raise MaskNotFoundError(
                    f"{mask}: mask not found, and neither is {amodal}. Masks cannot be derived from RGB alone without "
                    "a segmentation model, which opformer-mf does not ship: write 0/255 masks to "
                    f"{scene / 'mask_visib'}/{{im:06d}}_000000.png (e.g. with SAM / CNOS), or capture with a static "
                    "background and use the capture pipeline's object ROI."
                )
            else:
                raise MaskNotFoundError(f"{mask}: mask not found (for image {rgb_ids[im]}); pass derive_masks=True "
                                        "to fall back to the amodal mask/ folder")  # fmt: skip
        frames.append(_Frame(image=rgb_ids[im], mask=mask, K=K, T=T))
    return frames


def read_bop_scene(scene_dir: str | os.PathLike, obj_id: int, derive_masks: bool = False, max_views: int | None = None,
                   image_scale: float = 1.0) -> PosedViews:
    """One BOP scene folder (``rgb/``, ``mask_visib/``, ``scene_camera.json``, ``scene_gt.json``) as PosedViews."""
    frames = _scan_bop_scene(Path(scene_dir), obj_id, derive_masks)
    frames = [frames[i] for i in _subsample(len(frames), max_views)]
    return _load_frames(frames, image_scale, f"bop-scene:{scene_dir}", obj_id)


def _onboarding_base(path: Path, which: str) -> Path:
    """Accept the dataset root, the onboarding_{which} folder, or (handled by the caller) a single scene."""
    if (path / f"onboarding_{which}").is_dir():
        return path / f"onboarding_{which}"
    return path


def read_bop_onboarding(dataset_or_onboarding_dir: str | os.PathLike, obj_id: int, which: str = "static",
                        derive_masks: bool = False, max_views: int | None = None, image_scale: float = 1.0,
                        pixel_center: str = "opencv") -> PosedViews:
    """BOP model-free onboarding views of one object as PosedViews (mm, OpenCV, T_cam_from_obj).

    ``dataset_or_onboarding_dir``: the dataset root (holding ``onboarding_static/``), the ``onboarding_static`` folder
    itself, or one scene folder. ``which="static"`` merges ``obj_{id:06d}_up`` and ``obj_{id:06d}_down`` (whichever
    exist; both poses are in the object frame, so this is concatenation). ``which="dynamic"`` reads
    ``onboarding_dynamic/obj_{id:06d}`` when every frame has a pose; BOP gives the first frame's only, and then this
    raises NotImplementedError (the other frames would need registering by SfM or tracking first).

    ``derive_masks``: when ``mask_visib`` is missing, use the amodal ``mask/`` of the frame (identical for unoccluded
    onboarding views); there is no RGB-only segmentation, so a frame with neither is an error that says how to get
    masks. ``max_views``: evenly spread subset. ``image_scale``: resize images, with K following exactly.
    ``pixel_center``: the convention of ``cam_K``; "opencv" by default (BOP's), "corner" for captures whose renderer
    centres pixels at (u + 0.5, v + 0.5) (BlenderProc): cx, cy - 0.5 on reading. The poses are given (measured or
    rendered), so ``poses_estimated`` is False.
    """
    shift = _center_shift(pixel_center)
    if which not in ("static", "dynamic"):
        raise ValueError(f"which must be 'static' or 'dynamic', got {which!r}")
    root = Path(dataset_or_onboarding_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: onboarding folder not found")
    if (root / "scene_gt.json").is_file():
        scenes = [root]
    else:
        base = _onboarding_base(root, which)
        names = [f"obj_{obj_id:06d}_up", f"obj_{obj_id:06d}_down"] if which == "static" else [f"obj_{obj_id:06d}"]
        scenes = [inside(base, n) for n in names if inside(base, n).is_dir()]
        if not scenes:
            raise FileNotFoundError(f"{base}: no onboarding_{which} folder of object {obj_id} "
                                    f"(looked for {', '.join(names)})")  # fmt: skip
    frames: list[_Frame] = []
    for scene in scenes:
        if which == "dynamic":
            fr = _scan_bop_scene(scene, obj_id, derive_masks, require_all_poses=False)
            n_rgb = sum(1 for p in inside(scene, "rgb").iterdir() if p.suffix in _IMAGE_EXTS)
            if len(fr) < n_rgb:
                raise NotImplementedError(
                    f"{scene}: dynamic onboarding gives a pose for {len(fr)} of {n_rgb} frames (BOP annotates the "
                    "first frame only); the others must be registered (SfM / tracking) before they can be used. "
                    "Use which='static', or run SfM on the frames (e.g. pycolmap) and read the model with read_colmap."
                )
            frames += fr
        else:
            frames += _scan_bop_scene(scene, obj_id, derive_masks)
    frames = [frames[i] for i in _subsample(len(frames), max_views)]
    for fr in frames:
        fr.K = fr.K + np.array([[0.0, 0.0, shift], [0.0, 0.0, shift], [0.0, 0.0, 0.0]])
    source = "bop-onboarding:" + ",".join(str(s) for s in scenes)
    return _load_frames(frames, image_scale, source, obj_id)


def write_bop_onboarding(views: PosedViews, out_dir: str | os.PathLike, obj_id: int | None = None,
                         split_name: str = "obj_{id:06d}_up", overwrite: bool = False,
                         depth: np.ndarray | None = None, depth_scale: float | None = None,
                         T_cam_from_world: np.ndarray | None = None) -> Path:
    """Write ``views`` as the BOP scene ``out_dir / split_name.format(id=obj_id)`` (atomically); returns its path.

    ``out_dir`` is the ``onboarding_static`` folder. Writes ``rgb/``, ``mask_visib/``, ``scene_camera.json`` (cam_K,
    depth_scale, and cam_R_w2c / cam_t_w2c when ``T_cam_from_world`` [N,4,4] mm is given) and ``scene_gt.json``.
    Optional ``depth`` [N,H,W] float mm goes to ``depth/`` as 16-bit PNGs (mm = value * depth_scale; by default the
    finest scale in {0.1, 1, 10, ...} mm that holds the largest depth).
    """
    from opformer_mf.files import write_png16

    obj_id = views.obj_id if obj_id is None else int(obj_id)
    views.validate()
    n = len(views)
    if depth is not None:
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != views.masks.shape:
            raise ValueError(f"depth has shape {depth.shape}, views {views.masks.shape}")
        if depth_scale is None:
            depth_scale = 0.1
            while float(depth.max()) / depth_scale > 65535:
                depth_scale *= 10.0
        elif float(depth.max()) / depth_scale > 65535:
            raise ValueError(f"depth up to {depth.max():.1f} mm does not fit 16 bits at depth_scale {depth_scale}")
    final = Path(out_dir) / split_name.format(id=obj_id)
    with atomic_dir(final, overwrite=overwrite) as tmp:
        scene_camera, scene_gt = {}, {}
        for i in range(n):
            write_png(tmp / "rgb" / f"{i:06d}.png", views.images[i])
            write_png(tmp / "mask_visib" / f"{i:06d}_000000.png", views.masks[i])
            cam = {"cam_K": [float(v) for v in views.K[i].reshape(-1)], "depth_scale": float(depth_scale or 1.0)}
            if T_cam_from_world is not None:
                cam["cam_R_w2c"] = [float(v) for v in T_cam_from_world[i][:3, :3].reshape(-1)]
                cam["cam_t_w2c"] = [float(v) for v in T_cam_from_world[i][:3, 3]]
            scene_camera[str(i)] = cam
            T = views.T_cam_from_obj[i]
            scene_gt[str(i)] = [{"obj_id": obj_id, "cam_R_m2c": [float(v) for v in T[:3, :3].reshape(-1)],
                                 "cam_t_m2c": [float(v) for v in T[:3, 3]]}]  # fmt: skip
            if depth is not None:
                write_png16(tmp / "depth" / f"{i:06d}.png", np.round(depth[i] / depth_scale).astype(np.uint16))
        atomic_write_json(tmp / "scene_camera.json", scene_camera)
        atomic_write_json(tmp / "scene_gt.json", scene_gt)
    return final


# ----------------------------------------------------------------------------------------------------------------------
# transforms.json (Instant-NGP / nerfstudio)
# ----------------------------------------------------------------------------------------------------------------------
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def _transforms_K(top: dict, frame: dict, W: int, H: int, where: str, shift: float = -0.5) -> np.ndarray:
    """OpenCV-centred K from Instant-NGP / nerfstudio intrinsics (per-frame keys override top-level ones); ``shift``
    is added to cx, cy (``_center_shift``)."""

    def focal(level: dict, fl_key: str, angle_key: str, extent: int) -> float | None:
        if level.get(fl_key) is not None:
            return float(level[fl_key])
        if level.get(angle_key) is not None:
            return 0.5 * extent / math.tan(0.5 * float(level[angle_key]))
        return None

    fx = focal(frame, "fl_x", "camera_angle_x", W)
    fx = focal(top, "fl_x", "camera_angle_x", W) if fx is None else fx
    fy = focal(frame, "fl_y", "camera_angle_y", H)
    fy = focal(top, "fl_y", "camera_angle_y", H) if fy is None else fy
    if fx is None:
        raise DataError(f"{where}: no intrinsics (need fl_x or camera_angle_x, at the top level or in the frame)")
    fy = fx if fy is None else fy
    cx = float(frame.get("cx", top.get("cx", W / 2.0)))
    cy = float(frame.get("cy", top.get("cy", H / 2.0)))
    model = frame.get("camera_model", top.get("camera_model", "OPENCV"))
    dist = {k: float(frame.get(k, top.get(k, 0.0)) or 0.0) for k in _DISTORTION_KEYS}
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE") or any(v != 0.0 for v in dist.values()):
        nonzero = {k: v for k, v in dist.items() if v != 0.0}
        raise DataError(f"{where}: camera model {model} with distortion {nonzero}; only undistorted pinhole cameras "
                        "are supported: undistort the images first (e.g. colmap image_undistorter, or "
                        "ns-process-data which writes undistorted images)")  # fmt: skip
    try:
        return check_K(make_K(fx, fy, cx + shift, cy + shift), where)
    except ValueError as e:
        raise DataError(str(e)) from None


def _frame_image(root: Path, file_path: str, where: str) -> Path:
    p = inside(root, file_path)
    if p.is_file():
        return p
    if not p.suffix:  # NeRF-synthetic style "./train/r_0"
        for ext in _IMAGE_EXTS:
            q = p.with_name(p.name + ext)
            if q.is_file():
                return q
    raise FileNotFoundError(f"{p}: image not found ({where})")


def _mask_in_dir(masks_dir: Path, rel: str, where: str, flat: bool = False) -> Path:
    """Mask of image ``rel`` in ``masks_dir``: COLMAP's ``{name}.png`` or ``{stem}.png``, in the same sub-folders
    (or, with ``flat``, also directly in ``masks_dir``, as nerfstudio's ``images/`` + ``masks/`` layout has it)."""
    rels = [rel, Path(rel).name] if flat and Path(rel).name != rel else [rel]
    cands = [inside(masks_dir, c) for r in rels for c in (r + ".png", str(Path(r).with_suffix(".png")))]
    for p in cands:
        if p.is_file():
            return p
    others = ", ".join(sorted({c.name for c in cands} - {cands[1].name}))
    raise MaskNotFoundError(f"{cands[1]}: mask not found (nor {others}) for {where}")


def read_transforms_json(path: str | os.PathLike, scale_mm_per_unit: float, masks_dir: str | os.PathLike | None = None,
                         mask_from_alpha: bool = True, obj_id: int = 1, root: str | os.PathLike | None = None,
                         max_views: int | None = None, image_scale: float = 1.0, pixel_center: str = "corner"
                         ) -> PosedViews:
    """Instant-NGP / nerfstudio ``transforms.json`` as PosedViews (mm, OpenCV, T_cam_from_obj).

    ``transform_matrix`` is an OpenGL camera-to-world matrix (camera x right, y up, z backward); it becomes
    ``T_cam_from_obj = inv(c2w @ diag(1, -1, -1, 1))`` with translations times ``scale_mm_per_unit`` (required: 1000
    for a world in metres). The file's world frame *is* the object frame. Instant-NGP's own loader further rescales,
    offsets and cycles axes (``nerf_matrix_to_ngp``, the top-level ``scale`` / ``offset`` / ``aabb_scale``) and
    nerfstudio's records an ``applied_transform``: neither is applied here, because both only move the world frame,
    which a model-free object frame does not care about.

    Intrinsics: ``fl_x/fl_y/cx/cy/w/h`` or ``camera_angle_x`` (``camera_angle_y``), top level or per frame; the
    principal point is shifted by -0.5 px to OpenCV pixel centres (``pixel_center="corner"``, the format's
    convention and the default; "opencv" for a file written with OpenCV's centres); nonzero distortion is refused.
    The poses come from SfM or a tracker, so ``poses_estimated`` is True (NeRF onboarding refines them).
    Masks, first that applies: ``masks_dir`` (``{image name}.png`` or ``{stem}.png``), the frame's ``mask_path``
    (nerfstudio), the image's alpha channel (``mask_from_alpha``). Image paths must stay inside ``root`` (default the
    JSON's folder).
    """
    path = Path(path)
    shift = _center_shift(pixel_center)
    scale = _positive_scale(scale_mm_per_unit, str(path))
    meta = read_json(path)
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise DataError(f"{path}: expected an object with a non-empty 'frames' list")
    root = path.parent if root is None else Path(root)
    masks_dir = None if masks_dir is None else Path(masks_dir)
    if masks_dir is not None and not masks_dir.is_dir():
        raise FileNotFoundError(f"{masks_dir}: masks folder not found")
    frames: list[_Frame] = []
    for i, fr in enumerate(meta["frames"]):
        where = f"{path} frame {i}"
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise DataError(f"{where}: a frame needs 'file_path' and 'transform_matrix'")
        where = f"{path} frame {i} ({fr['file_path']})"
        image = _frame_image(root, str(fr["file_path"]), where)
        try:
            c2w = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (ValueError, TypeError):
            raise DataError(f"{where}: transform_matrix is not a numeric matrix") from None
        if c2w.shape == (3, 4):
            c2w = np.concatenate([c2w, [[0.0, 0.0, 0.0, 1.0]]])
        if c2w.shape != (4, 4):
            raise DataError(f"{where}: transform_matrix must be 4x4 (or 3x4), got shape {c2w.shape}")
        try:
            check_pose(c2w, f"{where}: transform_matrix")
        except ValueError as e:
            raise DataError(str(e)) from None
        c2w_cv = c2w @ _GL_FROM_CV
        c2w_cv[:3, 3] *= scale
        if masks_dir is not None:
            mask = _mask_in_dir(masks_dir, str(image.relative_to(root.resolve())), where, flat=True)
        elif fr.get("mask_path"):
            mask = inside(root, str(fr["mask_path"]))
        elif mask_from_alpha:
            mask = None
        else:
            raise MaskNotFoundError(f"{where}: no mask (give masks_dir, a 'mask_path' per frame, or mask_from_alpha)")
        W = fr.get("w", meta.get("w"))
        H = fr.get("h", meta.get("h"))
        size = None if W is None or H is None else (int(W), int(H))
        if size is None:  # intrinsics defaults (cx = w / 2, camera_angle_x) need the size: read the header only
            size = image_size(image)
        K = _transforms_K(meta, fr, size[0], size[1], where, shift)
        frames.append(_Frame(image=image, mask=mask, K=K, T=invert_pose(c2w_cv), size=size))
    frames = [frames[i] for i in _subsample(len(frames), max_views)]
    hint = "; give masks_dir, a 'mask_path' per frame, or RGBA images" if masks_dir is None else ""
    return _load_frames(frames, image_scale, f"transforms.json:{path}", obj_id, mask_hint=hint, poses_estimated=True)


def write_transforms_json(views: PosedViews, path: str | os.PathLike, scale_mm_per_unit: float,
                          masks: str = "alpha", overwrite: bool = False) -> Path:
    """Write ``views`` as a nerfstudio-style ``transforms.json`` with images in ``images/`` next to it.

    World units = mm / ``scale_mm_per_unit``. ``masks="alpha"`` stores each mask as the PNG's alpha channel,
    ``"dir"`` as 0/255 PNGs in ``masks/`` (read back with ``masks_dir``). Intrinsics are top-level when all views
    share one K, else per frame. Images and masks are written first and the JSON last (atomically), so a JSON that
    exists always refers to complete files.
    """
    import cv2

    from opformer_mf.files import atomic_write_bytes

    if masks not in ("alpha", "dir"):
        raise ValueError(f"masks must be 'alpha' or 'dir', got {masks!r}")
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists (pass overwrite=True to replace it)")
    scale = _positive_scale(scale_mm_per_unit, str(path))
    views.validate()
    H, W = views.images.shape[1:3]

    def intr(K: np.ndarray) -> dict:
        return {"fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]) + 0.5,
                "cy": float(K[1, 2]) + 0.5, "w": int(W), "h": int(H)}  # fmt: skip

    shared = bool(np.all(views.K == views.K[0]))
    meta: dict = {"camera_model": "OPENCV", **(intr(views.K[0]) if shared else {"w": int(W), "h": int(H)}),
                  "note": f"written by opformer-mf; world units = mm / {scale}; OpenGL camera-to-world"}  # fmt: skip
    frames = []
    for i in range(len(views)):
        rel = f"images/{i:06d}.png"
        if masks == "alpha":
            rgba = np.concatenate([views.images[i], views.masks[i, ..., None].astype(np.uint8) * 255], axis=2)
            ok, buf = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
            if not ok:
                raise OSError(f"{path.parent / rel}: PNG encoding failed")
            atomic_write_bytes(path.parent / rel, buf.tobytes())
        else:
            write_png(path.parent / rel, views.images[i])
            write_png(path.parent / "masks" / f"{i:06d}.png", views.masks[i])
        c2w = invert_pose(views.T_cam_from_obj[i])
        c2w[:3, 3] /= scale
        fr = {"file_path": rel, "transform_matrix": (c2w @ _GL_FROM_CV).tolist()}
        if not shared:
            fr.update(intr(views.K[i]))
        frames.append(fr)
    meta["frames"] = frames
    atomic_write_json(path, meta)
    return path


# ----------------------------------------------------------------------------------------------------------------------
# COLMAP
# ----------------------------------------------------------------------------------------------------------------------
_PINHOLE_FAMILY = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}


def _import_pycolmap():
    try:
        import pycolmap
    except ImportError as e:
        raise ImportError("reading COLMAP models needs pycolmap: pip install 'opformer-mf[colmap]'") from e
    return pycolmap


def _colmap_model_dir(sparse_dir: Path) -> Path:
    """``sparse_dir`` itself, or its only numbered sub-model (COLMAP writes ``sparse/0``, ``sparse/1``, ...)."""
    if not sparse_dir.is_dir():
        raise FileNotFoundError(f"{sparse_dir}: COLMAP sparse folder not found")
    if any((sparse_dir / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
        return sparse_dir
    subs = sorted(p for p in sparse_dir.iterdir() if p.is_dir() and p.name.isdigit()
                  and any((p / f"cameras.{e}").is_file() for e in ("bin", "txt")))  # fmt: skip
    if len(subs) == 1:
        return subs[0]
    if subs:
        raise DataError(f"{sparse_dir}: holds {len(subs)} models ({', '.join(p.name for p in subs)}); SfM split the "
                        "capture; pass the one to use (usually the largest)")  # fmt: skip
    raise FileNotFoundError(f"{sparse_dir}: no COLMAP model (cameras.bin / cameras.txt) found")


def _colmap_K(cam, where: str, shift: float = -0.5) -> np.ndarray:
    model = cam.model_name
    extra = [float(cam.params[j]) for j in cam.extra_params_idxs()]
    if model not in _PINHOLE_FAMILY or any(v != 0.0 for v in extra):
        raise DataError(
            f"{where}: camera model {model} (distortion {extra}); only undistorted pinhole cameras are supported: run "
            "`colmap image_undistorter --image_path IMAGES --input_path SPARSE --output_path OUT --output_type COLMAP` "
            "and read OUT/sparse with OUT/images"
        )
    # COLMAP's pixel (u, v) has its centre at (u + 0.5, v + 0.5); OpenCV's at (u, v): shift -0.5 by default.
    K = make_K(cam.focal_length_x, cam.focal_length_y, cam.principal_point_x + shift, cam.principal_point_y + shift)
    try:
        return check_K(K, where)
    except ValueError as e:
        raise DataError(str(e)) from None


def read_colmap(sparse_dir: str | os.PathLike, images_dir: str | os.PathLike, masks_dir: str | os.PathLike | None,
                scale_mm_per_unit: float, obj_id: int = 1, max_views: int | None = None,
                image_scale: float = 1.0, pixel_center: str = "corner") -> PosedViews:
    """A COLMAP sparse model (binary or text; via pycolmap) and its images as PosedViews (mm, OpenCV).

    COLMAP is already OpenCV-convention world-to-camera; the world frame is the object frame and translations are
    multiplied by ``scale_mm_per_unit`` (SfM has no scale: required). Only registered images are read (in name
    order); image names are paths relative to ``images_dir``. Masks: ``masks_dir/{name}.png`` (COLMAP's own naming)
    or ``masks_dir/{stem}.png``; ``masks_dir=None`` takes the images' alpha channel. Cameras must be undistorted
    pinholes (distortion-model cameras with all-zero distortion are accepted); the principal point is shifted by
    -0.5 px to OpenCV pixel centres (``pixel_center="corner"``, COLMAP's convention and the default; "opencv" for a
    model whose intrinsics were written with OpenCV's centres). The poses are SfM's, so ``poses_estimated`` is True.
    """
    shift = _center_shift(pixel_center)
    pycolmap = _import_pycolmap()
    scale = _positive_scale(scale_mm_per_unit, str(sparse_dir))
    model_dir = _colmap_model_dir(Path(sparse_dir))
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise FileNotFoundError(f"{images_dir}: images folder not found")
    masks_dir = None if masks_dir is None else Path(masks_dir)
    if masks_dir is not None and not masks_dir.is_dir():
        raise FileNotFoundError(f"{masks_dir}: masks folder not found")
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises RuntimeError / ValueError for corrupt files
        raise DataError(f"{model_dir}: not a readable COLMAP model ({e})") from None
    reg = [rec.images[i] for i in rec.reg_image_ids()]
    if not reg:
        raise DataError(f"{model_dir}: the model has no registered images")
    n_unreg = rec.num_images() - len(reg)
    if n_unreg:
        log.warning("%s: %d images are not registered and are skipped", model_dir, n_unreg)
    frames: list[_Frame] = []
    Ks: dict[int, np.ndarray] = {}
    for image in sorted(reg, key=lambda im: im.name):
        where = f"{model_dir} image {image.image_id} ({image.name})"
        cam = rec.cameras[image.camera_id]
        if image.camera_id not in Ks:
            Ks[image.camera_id] = _colmap_K(cam, f"{model_dir} camera {image.camera_id}", shift)
        cfw = image.cam_from_world
        cfw = cfw() if callable(cfw) else cfw  # a method in pycolmap >= 3.12 / 4.x, a property before
        M = cfw.matrix()
        T = np.eye(4)
        T[:3, :] = np.asarray(M, dtype=np.float64)
        T = _pose(T[:3, :3], T[:3, 3] * scale, where)
        path = inside(images_dir, image.name)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: image not found ({where})")
        mask = None if masks_dir is None else _mask_in_dir(masks_dir, image.name, where)
        frames.append(_Frame(image=path, mask=mask, K=Ks[image.camera_id], T=T, size=(int(cam.width), int(cam.height))))
    frames = [frames[i] for i in _subsample(len(frames), max_views)]
    hint = "; give masks_dir" if masks_dir is None else ""
    return _load_frames(frames, image_scale, f"colmap:{model_dir}", obj_id, mask_hint=hint, poses_estimated=True)


def write_colmap(views: PosedViews, out_dir: str | os.PathLike, scale_mm_per_unit: float = 1.0, text: bool = False,
                 overwrite: bool = False) -> Path:
    """Write ``views`` as ``out_dir/{sparse/0, images, masks}`` (a COLMAP model without 3D points), atomically.

    World units = mm / ``scale_mm_per_unit``; one PINHOLE camera per distinct K; masks as ``masks/{name}.png``
    (COLMAP's naming). ``text=True`` writes ``cameras.txt`` / ``images.txt`` instead of the binary files.
    """
    pycolmap = _import_pycolmap()
    scale = _positive_scale(scale_mm_per_unit, str(out_dir))
    views.validate()
    H, W = views.images.shape[1:3]
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        rec = pycolmap.Reconstruction()
        cam_ids: dict[bytes, int] = {}
        for i in range(len(views)):
            K = views.K[i]
            key = K.tobytes()
            if key not in cam_ids:
                cam_ids[key] = len(cam_ids) + 1
                cam = pycolmap.Camera.create_from_model_name(cam_ids[key], "PINHOLE", float(K[0, 0]), W, H)
                cam.params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
                rec.add_camera_with_trivial_rig(cam)
            name = f"{i:06d}.png"
            write_png(tmp / "images" / name, views.images[i])
            write_png(tmp / "masks" / f"{name}.png", views.masks[i])
            T = views.T_cam_from_obj[i]
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3] / scale)
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=cam_ids[key], image_id=i + 1), pose)
        model = tmp / "sparse" / "0"
        model.mkdir(parents=True)
        (rec.write_text if text else rec.write)(str(model))
    return out_dir
