"""PosedViews: posed, masked images of one object, the input of model-free onboarding.

Every reader (BOP onboarding, transforms.json, COLMAP, phone capture) produces this, in millimetres and OpenCV
cameras, and every check on it runs before training starts so bad input fails fast with a message naming the view.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from opformer_mf.files import DataError
from opformer_mf.geometry import camera_centers, check_K, check_pose

__all__ = ["PosedViews", "PosedViewsError"]


class PosedViewsError(DataError):
    pass


@dataclass
class PosedViews:
    images: np.ndarray  # [N, H, W, 3] uint8
    masks: np.ndarray  # [N, H, W] bool
    K: np.ndarray  # [N, 3, 3] float64
    T_cam_from_obj: np.ndarray  # [N, 4, 4] float64, mm
    names: list[str] = field(default_factory=list)  # per view: where it came from (file path), for messages
    obj_id: int = 1
    source: str = ""  # e.g. "bop-onboarding:/data/hope/onboarding_static/obj_000001_up"
    # [N, H, W, 3 or 4] uint8 or None: the scene behind the object in each view where known (a capture's derived
    # masks come with the layered scene's table and room; alpha 0 where no view sees it); NeRF training then trusts
    # the image over the mask near its edges
    backgrounds: np.ndarray | None = None
    # True when the poses (and K) were estimated rather than measured (SfM, a phone capture, transforms.json): NeRF
    # onboarding then refines the cameras by default (NerfConfig.camera_opt)
    poses_estimated: bool = False

    def __len__(self) -> int:
        return len(self.images)

    def name(self, i: int) -> str:
        return self.names[i] if i < len(self.names) else f"view {i}"

    def subset(self, idx) -> "PosedViews":
        idx = np.asarray(idx)
        return PosedViews(
            images=self.images[idx], masks=self.masks[idx], K=self.K[idx], T_cam_from_obj=self.T_cam_from_obj[idx],
            names=[self.name(int(i)) for i in idx], obj_id=self.obj_id, source=self.source,
            backgrounds=None if self.backgrounds is None else self.backgrounds[idx],
            poses_estimated=self.poses_estimated,
        )  # fmt: skip

    @property
    def camera_centers(self) -> np.ndarray:
        """[N, 3] camera centres in the object frame, mm."""
        return camera_centers(self.T_cam_from_obj)

    def validate(self, min_fg_fraction: float = 1e-4, max_fg_fraction: float = 0.98, min_views: int = 1,
                 check_masks: bool = True) -> None:
        """Raise PosedViewsError (a ValueError) on the first problem found, naming the view.

        The one check of posed views, shared by the readers, capture and NeRF onboarding (``validate_views``). Also
        accepts what duck-typed callers hand in: ``images``/``masks`` as lists of per-view arrays (sizes may differ
        when K is per view), and one K [3, 3] for equally sized images. ``check_masks=False`` skips the mask
        contents (dtype and shape are still checked): unmasked captures carry all-True masks that supervise nothing.
        """
        src = self.source or "PosedViews"
        images = _as_list(self.images, "images")
        masks = _as_list(self.masks, "masks")
        if isinstance(self.images, np.ndarray) and (self.images.ndim != 4 or self.images.shape[-1] != 3):
            raise PosedViewsError(f"{src}: images must be uint8 [N, H, W, 3], got {self.images.dtype} "
                                  f"{self.images.shape}")  # fmt: skip
        n = len(images)
        if n == 0:
            raise PosedViewsError(f"{src}: no views")
        if n < min_views:
            raise PosedViewsError(f"{src}: need at least {min_views} views, got {n}")
        if len(masks) != n:
            raise PosedViewsError(f"{src}: {n} images but {len(masks)} masks")
        T = np.asarray(self.T_cam_from_obj)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise PosedViewsError(f"{src}: T_cam_from_obj must be [N, 4, 4], got shape {T.shape}")
        if len(T) != n:
            raise PosedViewsError(f"{src}: {n} images but {len(T)} poses (T_cam_from_obj)")
        K = np.asarray(self.K)
        if K.shape == (3, 3):
            per_view_K = False
        elif K.ndim == 3 and K.shape[1:] == (3, 3):
            if len(K) != n:
                raise PosedViewsError(f"{src}: {n} images but {len(K)} intrinsics (K)")
            per_view_K = True
        else:
            raise PosedViewsError(f"{src}: K must be [N, 3, 3] (or one [3, 3]), got shape {K.shape}")
        sizes = []
        for i, (img, m) in enumerate(zip(images, masks)):
            where = self.name(i)
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise PosedViewsError(f"{where}: image must be uint8 [H, W, 3], got {img.dtype} {img.shape}")
            if m.dtype != np.bool_:
                raise PosedViewsError(f"{where}: mask must be bool, got {m.dtype}")
            if m.shape != img.shape[:2]:
                raise PosedViewsError(f"{where}: mask shape {m.shape} differs from image shape {img.shape[:2]}")
            sizes.append(img.shape[:2])
        if not per_view_K and len(set(sizes)) > 1:
            j = next(i for i, s in enumerate(sizes) if s != sizes[0])
            raise PosedViewsError(
                f"images differ in size ({self.name(0)} is {sizes[0][1]}x{sizes[0][0]}, {self.name(j)} is "
                f"{sizes[j][1]}x{sizes[j][0]}) but a single K was given: give one K per view"
            )
        for i in range(n):
            where = self.name(i)
            Ki = K[i] if per_view_K else K
            try:
                check_K(Ki, f"{where}: K")
                check_pose(T[i], f"{where}: T_cam_from_obj")
            except PosedViewsError:
                raise
            except ValueError as e:
                raise PosedViewsError(str(e)) from None
            H, W = sizes[i]
            if not (0 <= Ki[0, 2] <= W and 0 <= Ki[1, 2] <= H):
                raise PosedViewsError(f"{where}: principal point {Ki[:2, 2].tolist()} lies outside the {W}x{H} image")
            if not check_masks:
                continue
            frac = float(masks[i].mean())
            if not masks[i].any() or frac < min_fg_fraction:
                raise PosedViewsError(f"{where}: mask is empty")
            if frac > max_fg_fraction:
                raise PosedViewsError(
                    f"{where}: mask covers {frac:.1%} of the image (all foreground?); onboarding needs background "
                    "around the object to learn empty space"
                )
        # Object in front of every camera: its centre (origin, roughly) must have positive depth.
        z = T[:, 2, 3]
        if (z <= 0).any():
            i = int(np.nonzero(z <= 0)[0][0])
            raise PosedViewsError(f"{self.name(i)}: the object origin is behind the camera (t_z = {z[i]:.1f} mm); "
                                  "poses must be T_cam_from_obj in OpenCV convention")
        dist = np.linalg.norm(T[:, :3, 3], axis=1)
        if np.median(dist) < 20.0:
            raise PosedViewsError(
                f"{src}: cameras are a median {np.median(dist):.3g} units from the object; "
                "poses look like metres, not millimetres (give the reader a scale)"
            )


def _as_list(arr, what: str) -> list[np.ndarray]:
    """[N, ...] array or list of per-view arrays -> list of arrays."""
    if isinstance(arr, np.ndarray):
        return [arr[i] for i in range(arr.shape[0])] if arr.ndim >= 1 else []
    if isinstance(arr, (list, tuple)):
        return [np.asarray(a) for a in arr]
    raise PosedViewsError(f"views.{what} must be a numpy array or a list of arrays, got {type(arr).__name__}")
