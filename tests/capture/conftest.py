"""One synthetic phone orbit, reconstructed once per session and shared by the capture tests.

36 frames of 320 x 240 (two loops at rising height around a textured box on a textured table in a textured room),
CPU SIFT, exhaustive matching: about 20 s on two cores.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest


@dataclass
class OrbitCapture:
    orbit: object  # PhoneOrbit (ground truth)
    root: Path  # the orbit's folder (images/, video.mp4, gt/)
    out: Path  # run_capture's output folder
    result: object  # CaptureResult (user masks = the true masks, metric scale from the true size)
    sim: object  # Sim3 from the SfM world to the true world (mm), fitted on camera centres
    T_gt: np.ndarray  # [N, 4, 4] true T_cam_from_world of the registered frames


def capture_config():
    from opformer_mf.capture import CaptureConfig, SfmConfig

    # Small images: fewer but weaker features are worth keeping (peak threshold below COLMAP's 0.0067).
    return CaptureConfig(sfm=SfmConfig(max_num_features=1536, sift_peak_threshold=0.004))


@pytest.fixture(scope="session")
def orbit_capture(tmp_path_factory) -> OrbitCapture:
    pytest.importorskip("pycolmap")
    pytest.importorskip("moderngl")
    from opformer_mf.capture import align_cameras, run_capture
    from opformer_mf.synthetic.orbit import make_phone_orbit

    base = tmp_path_factory.mktemp("orbit")
    orbit = make_phone_orbit(base / "orbit", n_frames=36, loops=2, width=320, height=240, seed=0, radius_mm=300.0,
                             write_video=False)  # fmt: skip
    out = base / "capture"
    res = run_capture(orbit.out_dir / "images", out, object_size_mm=float(orbit.object_size.max()),
                      masks_dir=orbit.out_dir / "gt" / "masks", config=capture_config())  # fmt: skip
    frame_of_view = res.frames.source_index[res.sfm.image_index]
    T_gt = orbit.T_cam_from_world[frame_of_view]
    sim, _ = align_cameras(res.sfm.T_cam_from_world, T_gt)
    return OrbitCapture(orbit=orbit, root=orbit.out_dir, out=out, result=res, sim=sim, T_gt=T_gt)


@pytest.fixture(scope="session")
def degraded_masks(orbit_capture) -> np.ndarray:
    """The orbit's true masks with the derived masks' kinds of error: each shifted by up to 2 px and its lowest 4
    rows (the object's base, near the table) dropped. [N, H, W] bool."""
    rng = np.random.default_rng(0)
    masks = orbit_capture.orbit.masks
    out = np.empty_like(masks)
    for i, m in enumerate(masks):
        dy, dx = rng.integers(-2, 3, 2)
        d = np.roll(m, (int(dy), int(dx)), (0, 1))
        rows = np.nonzero(d.any(1))[0]
        if len(rows):
            d[rows.max() - 3 :] = False
        out[i] = d
    return out


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: minutes on a CPU; runs only with OPFORMER_SLOW_TESTS=1")
