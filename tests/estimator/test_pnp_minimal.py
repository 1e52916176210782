"""P3P (Lambda Twist) and P3P + 4th point (estimator/pnp_minimal.py) on exact synthetic samples."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from opformer_mf.estimator.pnp_minimal import bearings, p3p4_poses, p3p_lambda_twist


def _samples(n: int, seed: int, planar: bool, points: int = 4):
    """n random poses of 100-140 mm point sets at 300-900 mm; planar: every point on the object's z = 0 plane."""
    rng = np.random.default_rng(seed)
    R = torch.tensor(Rotation.random(n, random_state=seed).as_matrix())
    t = torch.tensor(np.stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(300, 900, n)], 1))
    X = torch.tensor(rng.uniform(-70, 70, (n, points, 3)))
    if planar:
        X[..., 2] = 0.0
    p = X @ R.transpose(-1, -2) + t[:, None]
    keep = (p[..., 2] > 50).all(1)  # every point well in front of the camera
    return X[keep], (p[..., :2] / p[..., 2:])[keep], R[keep], t[keep]


def _well_spread(X: torch.Tensor) -> torch.Tensor:
    """Samples whose first three points make a triangle with all angles > ~3 deg (P3P is ill-posed near a line)."""
    d12, d13 = X[:, 0] - X[:, 1], X[:, 0] - X[:, 2]
    sin = torch.linalg.cross(d12, d13).norm(dim=-1) / (d12.norm(dim=-1) * d13.norm(dim=-1))
    d23 = X[:, 1] - X[:, 2]
    sin2 = torch.linalg.cross(d12, d23).norm(dim=-1) / (d12.norm(dim=-1) * d23.norm(dim=-1))
    return (sin > 0.05) & (sin2 > 0.05)


def test_p3p_finds_the_true_pose_among_its_solutions():
    for planar in (False, True):
        X, m, R, t = _samples(4000, 1 + planar, planar)
        Rs, ts, ok = p3p_lambda_twist(X[:, :3], bearings(m[:, :3]))
        assert Rs.shape == (len(X), 4, 3, 3) and ts.shape == (len(X), 4, 3) and ok.shape == (len(X), 4)
        assert torch.isfinite(Rs).all() and torch.isfinite(ts).all()
        err = (Rs - R[:, None]).flatten(-2).abs().amax(-1) + (ts - t[:, None]).abs().amax(-1) / 1000.0
        found = torch.where(ok, err, torch.inf).amin(1) < 1e-7
        spread = _well_spread(X)
        assert found[spread].all(), f"planar={planar}: missed {int((~found[spread]).sum())} of {int(spread.sum())}"
        assert found.float().mean() > 0.995
        # every reported solution is a rotation that puts the three points on their rays, in front
        y = bearings(m[:, :3])
        cam = torch.einsum("bkij,bnj->bkni", Rs, X[:, :3]) + ts[:, :, None]
        on_ray = torch.linalg.cross(cam, y[:, None].expand_as(cam)).norm(dim=-1) / cam.norm(dim=-1)
        assert (on_ray[ok] < 1e-6).all() and (cam[..., 2][ok] > 0).all()
        orth = (Rs.transpose(-1, -2) @ Rs - torch.eye(3, dtype=Rs.dtype)).flatten(-2).abs().amax(-1)
        assert (orth[ok] < 1e-6).all() and (torch.linalg.det(Rs[ok]) > 0.999).all()


def test_p3p4_picks_the_true_solution_planar_or_not():
    for planar in (False, True):
        X, m, R, t = _samples(3000, 7 + planar, planar)
        R4, t4, ok = p3p4_poses(X, m)
        spread = _well_spread(X)
        good = ok & ((R4 - R).flatten(-2).abs().amax(-1) < 1e-6) & ((t4 - t).abs().amax(-1) < 1e-3)
        assert good[spread].float().mean() > 0.998, planar


def test_collinear_and_coincident_samples_give_no_solution():
    X, m, _, _ = _samples(50, 3, planar=False)
    line = X.clone()
    line[:, 2] = 0.3 * line[:, 0] + 0.7 * line[:, 1]  # third point on the segment of the first two
    same = X.clone()
    same[:, 1] = same[:, 0]
    for bad in (line, same):
        R, t, ok = p3p_lambda_twist(bad[:, :3], bearings(m[:, :3]))
        assert not ok.any() and torch.isfinite(R).all() and torch.isfinite(t).all()
        R, t, ok = p3p4_poses(bad, m)
        assert not ok.any() and torch.isfinite(R).all() and torch.isfinite(t).all()
