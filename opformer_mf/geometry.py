"""Cameras, poses, icosphere viewpoints and perspective crops.

Conventions (docs/CONVENTIONS.md): millimetres, OpenCV cameras (x right, y down, z forward), poses are
``T_cam_from_obj`` 4x4 float64. Pixel (u, v) with integer u (column) and v (row) is the ray ``K^-1 [u, v, 1]``
(OpenCV pixel centres).
Everything here is numpy float64: these are small arrays where exactness matters more than speed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = [
    "make_K",
    "rescale_K",
    "K_to_fxfycxcy",
    "check_K",
    "check_pose",
    "invert_pose",
    "camera_centers",
    "transform_points",
    "project",
    "backproject",
    "backproject_depth",
    "fibonacci_sphere",
    "look_at",
    "Icosphere",
    "icosphere",
    "viewpoint_poses",
    "CropCamera",
    "crop_camera",
    "warp_to_crop",
    "pose_from_crop",
    "pose_to_crop",
    "random_rotation",
    "rotation_angle_deg",
    "perturb_poses",
]


# --------------------------------------------------------------------------------------------------------------------
# Intrinsics and poses
# --------------------------------------------------------------------------------------------------------------------
def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole intrinsics [3, 3] float64."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def rescale_K(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """Intrinsics ([3, 3] or [N, 3, 3]) of an image resized by (sx, sy) under OpenCV pixel centres:
    u' = sx (u + 0.5) - 0.5."""
    sy = sx if sy is None else sy
    A = np.array([[sx, 0.0, 0.5 * (sx - 1.0)], [0.0, sy, 0.5 * (sy - 1.0)], [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, dtype=np.float64)


def K_to_fxfycxcy(K: np.ndarray) -> tuple[float, float, float, float]:
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def check_K(K: np.ndarray, where: str = "K") -> np.ndarray:
    """Validate a pinhole K (finite, positive focal lengths, last row 0 0 1); returns it as float64 [3, 3]."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{where}: intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{where}: intrinsics contain NaN or inf: {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{where}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{where}: last row of K must be [0, 0, 1], got {K[2].tolist()}")
    return K


def check_pose(T: np.ndarray, where: str = "pose", tol: float = 1e-4) -> np.ndarray:
    """Validate a rigid 4x4 transform (finite, orthonormal rotation with det +1); returns float64 [4, 4]."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{where}: pose must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{where}: pose contains NaN or inf")
    R = T[:3, :3]
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: rotation is not orthonormal with det +1 (|R R^T - I| = {err:.2e}, "
                         f"det = {np.linalg.det(R):.4f})")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{where}: last row of a pose must be [0, 0, 0, 1]")
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms [..., 4, 4]."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def camera_centers(T_cam_from_x: np.ndarray) -> np.ndarray:
    """Poses [N, 4, 4] -> the cameras' centres [N, 3] in the frame x they map from (-R^T t)."""
    T = np.asarray(T_cam_from_x, dtype=np.float64)
    return -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])


def fibonacci_sphere(n: int) -> np.ndarray:
    """[n, 3] quasi-uniform unit vectors (the Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z, phi = 1.0 - 2.0 * k / n, np.pi * (1.0 + 5.0**0.5) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T [4, 4] to points [N, 3]."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points [N, 3] (z > 0) -> pixels [N, 2] (u, v)."""
    p = np.asarray(points_cam, dtype=np.float64) @ np.asarray(K, dtype=np.float64).T
    return p[:, :2] / p[:, 2:3]


def backproject(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels [N, 2] with z-depth [N] (mm) -> camera-frame points [N, 3]."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    fx, fy, cx, cy = K_to_fxfycxcy(K)
    x = (uv[:, 0] - cx) / fx * z
    y = (uv[:, 1] - cy) / fy * z
    return np.stack([x, y, z], axis=-1)


def backproject_depth(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth image [H, W] (mm, 0 = none) -> (points [M, 3] camera frame, pixel indices [M, 2] as (v, u))."""
    v, u = np.nonzero(depth > 0)
    pts = backproject(np.stack([u, v], axis=-1), depth[v, u], K)
    return pts, np.stack([v, u], axis=-1)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_cam_from_world [4, 4] of an OpenCV camera at ``eye`` looking at ``target``.

    The camera's -y axis (image up) is aligned as well as possible with ``up``. When the viewing direction is
    (anti)parallel to ``up``, a fixed fallback up (world y) is used so the rule is deterministic.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    z = target - eye
    n = np.linalg.norm(z)
    if n < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    if np.linalg.norm(np.cross(z, up)) < 1e-6:
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)  # right = forward x up; then y = forward x right points down (OpenCV)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=0)  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation [3, 3] drawn uniformly from SO(3) (a normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def perturb_poses(T_cam_from_obj: np.ndarray, deg: float, mm: float, rng: np.random.Generator) -> np.ndarray:
    """Poses [N, 4, 4] with the error of an estimated camera: each turned by exactly ``deg`` degrees about a random
    axis and moved by exactly ``mm`` in a random direction, both in the camera frame (T' = [R | t] T). Test captures
    with known pose noise (camera refinement's check) are made with it."""
    import cv2

    out = np.array(T_cam_from_obj, dtype=np.float64).reshape(-1, 4, 4)
    for T in out:
        ax = rng.normal(size=3)
        R = cv2.Rodrigues(ax * (np.deg2rad(deg) / np.linalg.norm(ax)))[0]
        d = rng.normal(size=3)
        T[:3, :3], T[:3, 3] = R @ T[:3, :3], R @ T[:3, 3] + mm * d / np.linalg.norm(d)
    return out


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, degrees.

    atan2 of the angle's sine (from the skew part) and cosine (from the trace), not arccos of the cosine alone, whose
    error near 0 degrees is ~1e-6 degrees in float64 (arccos is flat there)."""
    D = np.asarray(R_a, np.float64).T @ np.asarray(R_b, np.float64)
    s = 0.5 * np.linalg.norm([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    c = (np.trace(D) - 1.0) / 2.0
    return float(np.degrees(np.arctan2(s, c)))


# --------------------------------------------------------------------------------------------------------------------
# Icosphere viewpoints
# --------------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Icosphere:
    """Vertices of a subdivided icosahedron (unit norm) and their one-ring neighbours.

    The first 12 vertices are the icosahedron's own (5 neighbours each); every later vertex has 6.
    """

    level: int
    vertices: np.ndarray  # [N, 3] float64, unit norm
    neighbours: tuple[tuple[int, ...], ...]  # N entries of 5 or 6 vertex indices

    def __len__(self) -> int:
        return len(self.vertices)

    def neighbour_array(self) -> np.ndarray:
        """[N, 6] int64, padded with -1 for the 12 degree-5 vertices."""
        out = -np.ones((len(self.vertices), 6), dtype=np.int64)
        for i, nb in enumerate(self.neighbours):
            out[i, : len(nb)] = nb
        return out


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    p = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0],
         [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
         [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], dtype=np.float64)  # fmt: skip
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
         [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
         [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
         [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)  # fmt: skip
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


@lru_cache(maxsize=8)
def icosphere(level: int) -> Icosphere:
    """Icosphere of ``level`` 0-3 (12 / 42 / 162 / 642 vertices), deterministic vertex order."""
    if not 0 <= level <= 5:
        raise ValueError(f"icosphere level must be in 0..5, got {level}")
    verts, faces = _icosahedron()
    verts = list(verts)
    for _ in range(level):
        midpoint: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in midpoint:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                midpoint[key] = len(verts) - 1
            return midpoint[key]

        new_faces = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new_faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = np.array(new_faces, dtype=np.int64)
    V = np.array(verts)
    nbrs: list[set[int]] = [set() for _ in range(len(V))]
    for a, b, c in faces:
        nbrs[a] |= {b, c}
        nbrs[b] |= {a, c}
        nbrs[c] |= {a, b}
    return Icosphere(level=level, vertices=V, neighbours=tuple(tuple(sorted(n)) for n in nbrs))


def viewpoint_poses(level: int, distance_mm: float, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_cam_from_obj [N, 4, 4] of cameras on the icosphere vertices at ``distance_mm`` looking at the object origin.

    Up-vector rule: the image's up direction follows the object's +z where possible (``look_at``'s fallback at the
    poles), so templates are upright for objects modelled z-up, as BOP models are.
    """
    ico = icosphere(level)
    return np.stack([look_at(v * distance_mm, np.zeros(3), up) for v in ico.vertices])


# --------------------------------------------------------------------------------------------------------------------
# Perspective crops: a detection box becomes a virtual pinhole camera of S x S pixels
# --------------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CropCamera:
    """A virtual camera that looks at the centre of a detection box.

    ``R_crop_from_cam`` rotates the original camera so its optical axis passes through the box centre (no
    translation: same optical centre), and ``K`` is chosen so the box (enlarged by ``pad``) fills ``size`` pixels.
    Pixels map between the two images by the homography ``H_crop_from_orig = K @ R @ K_orig^-1``.
    """

    K: np.ndarray  # [3, 3] intrinsics of the crop
    R_crop_from_cam: np.ndarray  # [3, 3]
    K_orig: np.ndarray  # [3, 3]
    size: int

    @property
    def H_crop_from_orig(self) -> np.ndarray:
        return self.K @ self.R_crop_from_cam @ np.linalg.inv(self.K_orig)

    def orig_to_crop(self, uv: np.ndarray) -> np.ndarray:
        return _apply_h(self.H_crop_from_orig, uv)

    def crop_to_orig(self, uv: np.ndarray) -> np.ndarray:
        return _apply_h(np.linalg.inv(self.H_crop_from_orig), uv)


def _apply_h(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    p = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ H.T
    return p[:, :2] / p[:, 2:3]


def crop_camera(K: np.ndarray, bbox_xywh: np.ndarray, size: int = 420, pad: float = 1.2) -> CropCamera:
    """Virtual camera for a detection box ``(x, y, w, h)`` in pixels of the camera ``K``.

    The new optical axis goes through the box centre; the focal length is set so that the angular extent of the
    box's larger side, times ``pad``, spans ``size`` pixels. The principal point is the crop centre
    ((size - 1) / 2 under OpenCV pixel centres).
    """
    K = check_K(K)
    x, y, w, h = (float(v) for v in bbox_xywh)
    if not (np.isfinite([x, y, w, h]).all() and w > 0 and h > 0):
        raise ValueError(f"crop_camera: invalid box (x, y, w, h) = {bbox_xywh}")
    # Box corners/centre in OpenCV pixel coordinates: pixel i covers [i - 0.5, i + 0.5].
    cu, cv_ = x + w / 2.0 - 0.5, y + h / 2.0 - 0.5
    Kinv = np.linalg.inv(K)
    z = Kinv @ np.array([cu, cv_, 1.0])
    z /= np.linalg.norm(z)
    # Keep the crop's x axis close to the camera's x axis (rotation about the axis is minimal).
    x_axis = np.array([1.0, 0.0, 0.0]) - z * z[0]
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z, x_axis)
    R = np.stack([x_axis, y_axis, z])  # crop_from_cam
    # Angular half-extent of the box seen from the new axis: project its corners into the rotated normalised plane.
    corners = np.array([[x - 0.5, y - 0.5], [x + w - 0.5, y - 0.5], [x - 0.5, y + h - 0.5], [x + w - 0.5, y + h - 0.5]])
    rays = (np.concatenate([corners, np.ones((4, 1))], axis=1) @ Kinv.T) @ R.T
    xy = rays[:, :2] / rays[:, 2:3]
    half = np.abs(xy).max() * pad
    f = (size / 2.0) / half
    c = (size - 1) / 2.0
    return CropCamera(K=make_K(f, f, c, c), R_crop_from_cam=R, K_orig=K, size=int(size))


def warp_to_crop(image: np.ndarray, crop: CropCamera, interpolation: int | None = None) -> np.ndarray:
    """Resample an image [H, W, ...] into the crop's S x S pixels (OpenCV's pixel centres match ours)."""
    import cv2

    if interpolation is None:
        interpolation = cv2.INTER_LINEAR
    return cv2.warpPerspective(
        image, crop.H_crop_from_orig, (crop.size, crop.size), flags=interpolation, borderMode=cv2.BORDER_CONSTANT
    )


def pose_to_crop(T_cam_from_obj: np.ndarray, crop: CropCamera) -> np.ndarray:
    """Pose in the original camera -> pose in the crop camera."""
    T = np.eye(4)
    T[:3, :3] = crop.R_crop_from_cam
    return T @ T_cam_from_obj


def pose_from_crop(T_crop_from_obj: np.ndarray, crop: CropCamera) -> np.ndarray:
    """Pose estimated in the crop camera -> pose in the original camera (inverse of ``pose_to_crop``)."""
    T = np.eye(4)
    T[:3, :3] = crop.R_crop_from_cam.T
    return T @ T_crop_from_obj
