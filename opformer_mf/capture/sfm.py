"""Structure from motion of the chosen frames with pycolmap: SIFT, sequential or exhaustive matching, incremental
mapping with one shared camera, undistortion to a pinhole camera.

Conventions at the boundary: COLMAP puts the centre of pixel (0, 0) at (0.5, 0.5); ours (OpenCV's) at (0, 0), so
the principal point loses half a pixel on the way out. COLMAP's ``cam_from_world`` is already an OpenCV camera
(x right, y down, z forward). Everything returned is in SfM units (arbitrary scale), world = COLMAP's frame.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opformer_mf.capture.frames import CaptureInputError
from opformer_mf.files import read_image
from opformer_mf.geometry import camera_centers, make_K

__all__ = ["SfmConfig", "SfmResult", "SfmError", "run_sfm"]

log = logging.getLogger(__name__)


class SfmError(CaptureInputError):
    """SfM could not reconstruct the capture (or too little of it); the message says what to change."""


@dataclass
class SfmConfig:
    # Phone video is already mostly corrected by the phone: SIMPLE_RADIAL suffices; OPENCV for wide-angle lenses.
    camera_model: str = "SIMPLE_RADIAL"
    camera_params: str = ""  # known intrinsics in COLMAP's order for camera_model, e.g. "f,cx,cy,k" (empty: estimate)
    max_num_features: int = 8192  # per image; 2048 is plenty for small test images
    max_image_size: int = 1600  # SIFT runs on images downscaled to this long side
    sift_peak_threshold: float | None = None  # lower finds more (weaker) features on small images; None: COLMAP's
    # Match all pairs up to this many frames, else sequentially (video order): sequential pairs barely link an
    # orbit's loops at different heights, the model drifts, and an object NeRF loses several dB to a pixel of drift
    # (BENCHMARKS.md, phone capture).
    exhaustive_max_images: int = 150
    sequential_overlap: int = 12  # sequential matching: each frame against its next `overlap` frames (+ quadratic)
    min_registered_ratio: float = 0.5  # fewer registered frames than this fraction is an error
    warn_registered_ratio: float = 0.9
    num_threads: int = -1  # -1: all cores
    seed: int = 0  # COLMAP's RANSAC and mapper PRNG, so that reruns give the same model
    ba_global_max_num_iterations: int = 50
    undistort: bool = True  # warp frames to a pinhole camera (the NeRF and templates assume one)
    quiet: bool = True  # silence COLMAP's own log below warnings


@dataclass
class SfmResult:
    T_cam_from_world: np.ndarray  # [N, 4, 4] float64, SfM units, registered frames in input order
    K: np.ndarray  # [3, 3] float64, OpenCV pixel centres; shared by all frames (pinhole after undistortion)
    width: int
    height: int
    image_index: np.ndarray  # [N] int64, index of each registered frame among the input frames
    image_names: list[str]  # [N] file names in the SfM image folder
    images: np.ndarray  # [N, H, W, 3] uint8, warped to the pinhole K when undistorted is True
    points: np.ndarray  # [P, 3] float64, sparse points, SfM units
    point_errors: np.ndarray  # [P] mean reprojection error of each point, pixels
    point_track_length: np.ndarray  # [P] int64, number of images that see each point
    point_colors: np.ndarray  # [P, 3] uint8
    n_input: int = 0
    mean_reprojection_error: float = float("nan")
    model_sizes: list[int] = field(default_factory=list)  # frames of the kept model, then frames only other models hold
    undistort_map: np.ndarray | None = field(default=None, repr=False)  # [H, W, 2] float32 input pixel per output
    camera_params: list[float] = field(default_factory=list)  # the estimated (distorted) camera, COLMAP's order
    camera_model: str = ""
    undistorted: bool = True
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def camera_centers(self) -> np.ndarray:
        """[N, 3] in the world (SfM) frame."""
        return camera_centers(self.T_cam_from_world)

    @property
    def n_registered(self) -> int:
        return len(self.T_cam_from_world)

    def undistort(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Warp an input frame (or a mask [H, W] bool, with ``nearest``) into the undistorted pinhole camera."""
        if image.dtype == bool:
            return _remap(image.astype(np.uint8), self.undistort_map, nearest=True) > 0
        return _remap(image, self.undistort_map, nearest)

    def summary(self) -> str:
        und = ", undistorted to PINHOLE" if self.undistorted else ""
        s = (f"SfM: registered {self.n_registered} / {self.n_input} frames, {len(self.points)} points, "
             f"mean reprojection error {self.mean_reprojection_error:.3f} px, camera {self.camera_model} "
             f"{[round(p, 4) for p in self.camera_params]} ({self.width}x{self.height}{und}), "
             f"{self.seconds:.1f} s")  # fmt: skip
        if len(self.model_sizes) > 1:
            s += f"; {len(self.model_sizes)} separate models {self.model_sizes}, kept the largest"
        return s


def _pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise ImportError("SfM needs pycolmap: pip install 'opformer-mf[colmap]' (or pip install pycolmap)") from None
    # Importing pycolmap installs glog's crash handler on SIGTERM, which prints a C++ stack dump; give SIGTERM back
    # to Python's handler (or the default), so that a terminated capture exits as Python would.
    with contextlib.suppress(ValueError, TypeError):  # ValueError: not the main thread
        signal.signal(signal.SIGTERM, signal.getsignal(signal.SIGTERM))
    return pycolmap


@contextlib.contextmanager
def _native_stderr_to(path: Path | None):
    """Send what native code writes to the process's stderr (COLMAP's glog lines) to ``path`` instead.

    Python's own ``sys.stderr`` is flushed before and after, so its messages keep their place on the terminal.
    """
    if path is None:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(path, "ab") as f:
            os.dup2(f.fileno(), 2)
            try:
                yield
            finally:
                sys.stderr.flush()
                os.dup2(saved, 2)
    finally:
        os.close(saved)


def _silence(pycolmap, quiet: bool) -> None:
    if quiet:
        # glog: 0 INFO, 1 WARNING, 2 ERROR. COLMAP is very chatty at INFO.
        pycolmap.logging.minloglevel = 1


def _pinhole_and_maps(cam, undistort: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """OpenCV K of the output camera and the remap from its pixels to the input's (None: no undistortion needed).

    The output keeps the input's size, focal length and principal point, so a frame and its user mask stay aligned
    with no crop bookkeeping; a few pixels at the corners may fall outside the input (black, mask False). The warp
    uses COLMAP's own projection (``img_from_cam``), exact for every camera model.
    """
    p = {name: float(v) for name, v in zip(cam.params_info.split(", "), cam.params)}
    fx = p.get("f", p.get("fx"))
    fy = p.get("f", p.get("fy"))
    cx, cy = p["cx"], p["cy"]
    K = make_K(fx, fy, cx - 0.5, cy - 0.5)  # COLMAP pixel centres (0.5, 0.5) -> OpenCV's (0, 0)
    if not undistort or cam.model_name in ("SIMPLE_PINHOLE", "PINHOLE"):
        if cam.model_name not in ("SIMPLE_PINHOLE", "PINHOLE"):
            log.warning("keeping the distorted %s camera (undistort=False): K ignores its distortion", cam.model_name)
        return K, None
    W, H = int(cam.width), int(cam.height)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / fx, (v - K[1, 2]) / fy, np.ones_like(u)], -1).reshape(-1, 3)
    src = np.asarray(cam.img_from_cam(rays, check_cheirality=False), np.float64) - 0.5
    return K, src.reshape(H, W, 2).astype(np.float32)


def _remap(image: np.ndarray, map_xy: np.ndarray | None, nearest: bool = False) -> np.ndarray:
    import cv2

    if map_xy is None:
        return image
    if image.shape[:2] != map_xy.shape[:2]:
        raise ValueError(f"image of {image.shape[1]}x{image.shape[0]} does not match the SfM camera "
                         f"{map_xy.shape[1]}x{map_xy.shape[0]}")  # fmt: skip
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(image, map_xy[..., 0], map_xy[..., 1], interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _extract_and_match(pycolmap, db: Path, image_dir: Path, names: list[str], cfg: SfmConfig,
                       log_path: Path | None) -> str:
    """SIFT features of ``names`` into the database ``db``, then matched exhaustively or sequentially (returned)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    if cfg.camera_params:
        reader.camera_params = cfg.camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    extraction.num_threads = cfg.num_threads
    extraction.max_image_size = cfg.max_image_size
    extraction.sift.max_num_features = cfg.max_num_features
    if cfg.sift_peak_threshold is not None:
        extraction.sift.peak_threshold = cfg.sift_peak_threshold
    with _native_stderr_to(log_path):
        pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extraction,
                                  device=pycolmap.Device.cpu)  # fmt: skip

    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = cfg.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = cfg.seed
    how = "exhaustive" if len(names) <= cfg.exhaustive_max_images else "sequential"
    with _native_stderr_to(log_path):
        if how == "exhaustive":
            pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification,
                                      device=pycolmap.Device.cpu)  # fmt: skip
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = cfg.sequential_overlap
            pairing.quadratic_overlap = True
            pairing.loop_detection = False  # needs a vocabulary tree file, which cannot be downloaded here
            pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                      verification_options=verification, device=pycolmap.Device.cpu)  # fmt: skip
    return how


def run_sfm(image_dir: str | os.PathLike, work_dir: str | os.PathLike, image_names: list[str] | None = None,
            config: SfmConfig | None = None, name: str | None = None, log_path: str | os.PathLike | None = None
            ) -> SfmResult:
    """Reconstruct the images of ``image_dir`` (in the order of ``image_names``, else sorted) into ``work_dir``.

    ``work_dir`` receives COLMAP's database and sparse models; it must be empty or new. The frames are returned
    undistorted to a pinhole camera of the same size (``SfmResult.undistort`` warps masks the same way).
    ``name``: what error messages call the input (default ``image_dir``; the capture passes the user's video, not
    its temporary frame folder). ``log_path``: COLMAP's own log lines go to this file instead of the terminal.
    Raises SfmError when no model is found or too few frames register.
    """
    pycolmap = _pycolmap()
    cfg = config or SfmConfig()
    _silence(pycolmap, cfg.quiet)
    image_dir, work_dir = Path(image_dir), Path(work_dir)
    name = name or str(image_dir)
    log_path = Path(log_path) if log_path is not None else None
    t0 = time.perf_counter()
    names = list(image_names) if image_names is not None else sorted(p.name for p in image_dir.iterdir() if p.is_file())
    if len(names) < 3:
        raise SfmError(f"{name}: {len(names)} images; SfM needs at least 3 (and a good capture 30 or more)")
    work_dir.mkdir(parents=True, exist_ok=True)
    if any(work_dir.iterdir()):
        raise FileExistsError(f"{work_dir}: SfM work folder is not empty")
    db = work_dir / "database.db"
    pycolmap.set_random_seed(cfg.seed)

    how = _extract_and_match(pycolmap, db, image_dir, names, cfg, log_path)
    t_match = time.perf_counter()

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.num_threads
    opts.random_seed = cfg.seed
    opts.mapper.random_seed = cfg.seed
    opts.triangulation.random_seed = cfg.seed
    opts.min_model_size = max(3, min(10, len(names) // 4))
    opts.ba_global_max_num_iterations = cfg.ba_global_max_num_iterations
    opts.ba_refine_principal_point = False
    sparse = work_dir / "sparse"
    sparse.mkdir()
    with _native_stderr_to(log_path):
        models = pycolmap.incremental_mapping(db, image_dir, sparse, options=opts)
    if not models:
        raise SfmError(f"{name}: SfM found no model among {len(names)} frames: too few matches between frames "
                       "(textureless or shiny scene, motion blur, too little overlap, or a camera that only rotates "
                       "in place). Capture a textured scene, move around the object slowly")  # fmt: skip
    ranked = sorted(models.values(), key=lambda m: m.num_reg_images(), reverse=True)
    rec = ranked[0]
    # Other models count only for the frames the largest one lacks (COLMAP may also keep small overlapping ones).
    in_best = {img.name for img in rec.images.values() if img.has_pose}
    sizes = [len(in_best)]
    for m in ranked[1:]:
        extra = {img.name for img in m.images.values() if img.has_pose} - in_best
        if extra:
            sizes.append(len(extra))
    warnings: list[str] = []
    if len(sizes) > 1:
        warnings.append(f"SfM split the capture into {len(sizes)} models of {sizes} frames; kept the largest "
                        f"({sizes[0]} frames). The others lost track (fast motion or a textureless stretch)")
    n_reg = rec.num_reg_images()
    if n_reg < cfg.min_registered_ratio * len(names):
        raise SfmError(f"{name}: SfM registered only {n_reg} of {len(names)} frames (need "
                       f"{cfg.min_registered_ratio:.0%}); model sizes {sizes}. Move more slowly or add texture")
    if n_reg < cfg.warn_registered_ratio * len(names):
        warnings.append(f"only {n_reg} of {len(names)} frames registered")
    if len(rec.cameras) != 1:
        raise SfmError(f"{name}: expected one shared camera, the model has {len(rec.cameras)}")
    cam = rec.cameras[next(iter(rec.cameras))]
    cam_model, cam_params = str(cam.model_name), [float(p) for p in cam.params]
    mre = float(rec.compute_mean_reprojection_error())
    undistorted = cfg.undistort and cam_model not in ("SIMPLE_PINHOLE", "PINHOLE")
    K, map_xy = _pinhole_and_maps(cam, undistorted)

    index_of = {n: i for i, n in enumerate(names)}
    reg = sorted((index_of[img.name], img) for img in rec.images.values() if img.has_pose)
    T = np.zeros((len(reg), 4, 4))
    for j, (_, img) in enumerate(reg):
        T[j, :3, :] = img.cam_from_world().matrix()
        T[j, 3, 3] = 1.0
    images = np.stack([_remap(read_image(image_dir / img.name), map_xy) for _, img in reg])
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
    err = np.array([p.error for p in pts], np.float64)
    tl = np.array([p.track.length() for p in pts], np.int64)
    col = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    res = SfmResult(
        T_cam_from_world=T, K=K, width=int(cam.width), height=int(cam.height),
        image_index=np.array([i for i, _ in reg], np.int64), image_names=[img.name for _, img in reg], images=images,
        points=xyz, point_errors=err, point_track_length=tl, point_colors=col, n_input=len(names),
        mean_reprojection_error=mre, model_sizes=sizes, undistort_map=map_xy, camera_params=cam_params,
        camera_model=cam_model, undistorted=undistorted, warnings=warnings, seconds=time.perf_counter() - t0,
    )  # fmt: skip
    for w in warnings:
        log.warning("%s", w)
    log.info("%s (%s matching %.1f s)", res.summary(), how, t_match - t0)
    return res
