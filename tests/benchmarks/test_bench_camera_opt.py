"""`benchmarks/bench_camera_opt.py`: the pose residuals it scores camera refinement with."""

from __future__ import annotations

import numpy as np

from bench_scripts import load_script

from opformer_mf.geometry import perturb_poses


def _ring(n: int = 12, distance: float = 300.0) -> tuple[np.ndarray, np.ndarray]:
    """n cameras on a ring looking at the origin (OpenCV: +z forward), and their K [n, 3, 3]."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for i, a in enumerate(np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)):
        c = np.array([np.cos(a), np.sin(a), 0.4]) * distance  # camera centre
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the object frame
        T[i, :3, :3], T[i, :3, 3] = R, -R @ c
    K = np.tile(np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]), (n, 1, 1))
    return T, K


def test_pose_residuals_ignore_a_common_motion_and_see_one_view_off():
    pose_residuals = load_script("bench_camera_opt").pose_residuals
    T, K = _ring()
    same = pose_residuals(T, K, T, K, radius=50.0)
    assert same["reprojection_px"]["max"] < 1e-6 and same["rotation_deg"]["max"] < 1e-6

    # every camera seen from an object frame turned by 5 deg and moved by 20 mm: the gauge, not an error
    G = np.eye(4)
    G[:3, :3] = perturb_poses(np.eye(4)[None], 5.0, 0.0, np.random.default_rng(0))[0][:3, :3]
    G[:3, 3] = [20.0, -5.0, 7.0]
    moved = pose_residuals(T @ G, K, T, K, radius=50.0)
    assert moved["reprojection_px"]["max"] < 1e-6 and moved["centre_mm"]["max"] < 1e-6
    assert np.allclose(moved["gauge"], G, atol=1e-9)  # what moves exact held-out poses into the trained frame

    # one view off by 1 deg: its error shows (the gauge fit spreads a twelfth of it over the others)
    off = T.copy()
    off[3] = perturb_poses(T[3:4], 1.0, 0.0, np.random.default_rng(1))[0]
    r = pose_residuals(off, K, T, K, radius=50.0)
    assert 0.8 < r["rotation_deg"]["max"] < 1.0 and r["rotation_deg"]["median"] < 0.15
    assert r["reprojection_px"]["max"] > 5.0  # ~600 px * 1 deg

    # a pure roll of one view (about its optical axis) is told apart from a pan
    roll = T.copy()
    Rz = np.array([[np.cos(0.02), -np.sin(0.02), 0.0], [np.sin(0.02), np.cos(0.02), 0.0], [0.0, 0.0, 1.0]])
    roll[5, :3, :] = Rz @ roll[5, :3, :]
    r = pose_residuals(roll, K, T, K, radius=50.0)
    assert 1.0 < r["roll_deg"]["max"] < 1.2 and r["pan_tilt_deg"]["max"] < 0.2  # 0.02 rad = 1.15 deg
