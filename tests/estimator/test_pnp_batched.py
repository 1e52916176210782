"""Batched torch RANSAC PnP against the OpenCV path (estimator/pnp_batched.py)."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from opformer_mf.estimator.oracle import OracleProvider
from opformer_mf.estimator.pipeline import EstimatorConfig, PoseEstimator
from opformer_mf.estimator.pnp import PnPConfig, refine_on_inliers, solve_pnp_ransac
from opformer_mf.estimator.pnp_batched import (
    P3P_SAMPLE_SIZE,
    SAMPLE_SIZE,
    dlt6_poses,
    dlt6_poses_fast,
    draw_distinct_samples,
    refine_lm,
    refine_on_inliers_batched,
    resolve_backend,
    solve_pnp_ransac_batched,
)
from opformer_mf.geometry import make_K

K = make_K(600.0, 600.0, 209.5, 209.5)  # a 420 px crop camera


def _problem(seed: int, n: int = 300, inlier_ratio: float = 0.6, noise: float = 1.0):
    """Object of radius ~100 mm filling a 420 px crop; outliers uniform over the crop."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(450, 700)])
    X = rng.uniform(-70, 70, (n, 3))
    cam = X @ R.T + t
    uv = (cam @ K.T)[:, :2] / cam[:, 2:3] + rng.normal(0, noise, (n, 2))
    good = rng.random(n) < inlier_ratio
    uv[~good] = rng.uniform(0, 420, (int((~good).sum()), 2))
    return X, uv, R, t, good


def _planar_problem(seed: int, n: int = 200, inlier_ratio: float = 0.5, noise: float = 1.0):
    """A 140 mm square face (object z = 0) tilted 20-70 deg from facing the camera; outliers uniform over the crop."""
    rng = np.random.default_rng(seed)
    tilt, az = np.radians(rng.uniform(20, 70)), rng.uniform(0, 2 * np.pi)
    spin = Rotation.from_rotvec([0, 0, rng.uniform(0, 2 * np.pi)]).as_matrix()
    # diag(1, -1, -1): the face's normal (object +z) points at the camera
    R = Rotation.from_rotvec(tilt * np.array([np.cos(az), np.sin(az), 0.0])).as_matrix() @ spin @ np.diag([1.0, -1, -1])
    t = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(450, 700)])
    X = np.zeros((n, 3))
    X[:, :2] = rng.uniform(-70, 70, (n, 2))
    cam = X @ R.T + t
    uv = (cam @ K.T)[:, :2] / cam[:, 2:3] + rng.normal(0, noise, (n, 2))
    good = rng.random(n) < inlier_ratio
    uv[~good] = rng.uniform(0, 420, (int((~good).sum()), 2))
    return X, uv, R, t, good


def _rot_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def synthetic():
    probs = [_problem(s) for s in range(8)]
    cfg = PnPConfig()
    torch_res = solve_pnp_ransac_batched([(X, uv, K) for X, uv, *_ in probs], cfg)
    cv_res = [solve_pnp_ransac(X, uv, K, cfg) for X, uv, *_ in probs]
    return probs, torch_res, cv_res


def test_torch_and_opencv_recover_the_pose(synthetic):
    probs, torch_res, cv_res = synthetic
    for (X, uv, R, t, good), a, b in zip(probs, torch_res, cv_res):
        for r in (a, b):
            assert r.success, r.reason
            assert _rot_deg(R, r.R) < 0.5
            assert np.linalg.norm(r.t - t) < 0.01 * t[2]
        assert np.isfinite(a.mean_error_px) and a.mean_error_px < 3.0


def test_torch_and_opencv_agree_on_inliers(synthetic):
    probs, torch_res, cv_res = synthetic
    for (X, uv, R, t, good), a, b in zip(probs, torch_res, cv_res):
        ia, ib = np.zeros(len(X), bool), np.zeros(len(X), bool)
        ia[a.inliers], ib[b.inliers] = True, True
        assert (ia == ib).mean() >= 0.98
        assert (ia & good).sum() >= 0.95 * good.sum()  # the true inliers are found
        assert a.inliers.dtype == np.int64 and np.all(np.diff(a.inliers) > 0)


def test_low_inlier_ratio_still_recovers_the_pose():
    probs = [_problem(s, inlier_ratio=0.35, noise=2.0) for s in range(100, 106)]
    res = solve_pnp_ransac_batched([(X, uv, K) for X, uv, *_ in probs], PnPConfig())
    for (X, uv, R, t, good), r in zip(probs, res):
        # At 2 px noise / 14 px threshold a small object's pose is loosely pinned (a pose a few degrees off can explain
        # one more match than the true one, for OpenCV too), so the test is on what RANSAC maximises.
        assert r.success and r.num_inliers >= 0.97 * good.sum()
        assert _rot_deg(R, r.R) < 5.0 and np.linalg.norm(r.t - t) < 0.03 * t[2]


def test_degenerate_problems_fail_cleanly_and_alone():
    X, uv, R, t, _ = _problem(11)
    line = np.linspace(0, 1, 50)[:, None] * np.array([[100.0, 20.0, -30.0]])
    cam = line @ R.T + t
    line_uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
    nan_uv = uv.copy()
    nan_uv[3, 1] = np.nan
    probs = [(X, uv, K), (line, line_uv, K), (X[:3], uv[:3], K), (X, nan_uv, K),
             (np.zeros((0, 3)), np.zeros((0, 2)), K),
             (np.repeat(X[:1], 30, 0), np.repeat(uv[:1], 30, 0), K)]  # fmt: skip
    res = solve_pnp_ransac_batched(probs, PnPConfig())
    assert res[0].success and _rot_deg(R, res[0].R) < 0.5
    for r, word in zip(res[1:], ["collinear", "only 3", "non-finite", "only 0", "collinear"]):
        assert not r.success and word in r.reason
        assert r.R.shape == (3, 3) and r.t.shape == (3,) and r.num_inliers == 0
    with pytest.raises(ValueError):
        solve_pnp_ransac_batched([(X, uv[:10], K)])


def test_pure_outliers_fail_and_tiny_problems_are_solved():
    rng = np.random.default_rng(3)
    X = rng.uniform(-70, 70, (200, 3))
    uv = rng.uniform(0, 420, (200, 2))
    Xs, uvs, Rs, ts, _ = _problem(4, n=5, inlier_ratio=1.0, noise=0.0)
    cfg = PnPConfig(min_inliers=60)
    for minimal in ("p3p", "dlt6"):  # 5 points: P3P samples them, DLT-6 hands them to OpenCV
        res = solve_pnp_ransac_batched([(X, uv, K), (Xs, uvs, K), (Xs[:4], uvs[:4], K)],
                                       dataclasses.replace(cfg, min_inliers=4), minimal=minimal)  # fmt: skip
        assert res[1].success and _rot_deg(Rs, res[1].R) < 1e-3 and res[1].num_inliers == 5
        assert res[2].success and _rot_deg(Rs, res[2].R) < 1e-3  # 4 points: the minimum
    res = solve_pnp_ransac_batched([(X, uv, K)], cfg)
    assert not res[0].success and "no pose" in res[0].reason


def test_seeded_runs_are_reproducible_and_independent_of_the_batch():
    X, uv, *_ = _problem(5, inlier_ratio=0.25, noise=3.0)  # hard: the answer depends on the samples drawn
    other = _problem(9)
    a = solve_pnp_ransac_batched([(X, uv, K)], PnPConfig(seed=7))[0]
    b, c, _ = solve_pnp_ransac_batched([(X, uv, K), (X, uv, K), other[:2] + (K,)], PnPConfig(seed=7))
    for r in (b, c):
        assert np.array_equal(a.inliers, r.inliers) and np.allclose(a.R, r.R, atol=1e-9) and np.allclose(a.t, r.t)


@pytest.mark.parametrize("size", [P3P_SAMPLE_SIZE, SAMPLE_SIZE])
def test_samples_are_distinct_and_in_range(size):
    n = torch.tensor([size, 7, 300])
    hyp = 12000 // size  # 40 draws per index of the 300
    idx = draw_distinct_samples(n, hyp, size, torch.Generator().manual_seed(0))
    assert idx.shape == (3, hyp, size)
    s = idx.sort(-1).values
    assert (s[..., 1:] != s[..., :-1]).all()
    assert (idx >= 0).all() and (idx < n[:, None, None]).all()
    assert set(idx[1].flatten().tolist()) == set(range(7))  # every index reachable
    counts = torch.bincount(idx[2].flatten(), minlength=300).double()
    assert counts.std() / counts.mean() < 0.2  # roughly uniform


@pytest.mark.parametrize("solver", [dlt6_poses, dlt6_poses_fast])
def test_dlt6_is_exact_without_noise(solver):
    Xs, ms, Rs, ts = [], [], [], []
    for s in range(50):
        X, uv, R, t, _ = _problem(s, n=6, inlier_ratio=1.0, noise=0.0)
        Xs.append(X), ms.append((uv - K[:2, 2]) / np.diag(K)[:2]), Rs.append(R), ts.append(t)
    R6, t6, ok = solver(torch.tensor(np.array(Xs)), torch.tensor(np.array(ms)))
    assert ok.all()
    assert np.allclose(R6.numpy(), np.array(Rs), atol=1e-7) and np.allclose(t6.numpy(), np.array(ts), atol=1e-5)
    # coplanar first four points (fast solver) / coplanar six (both): not ok, never NaN
    Xp = torch.tensor(np.array(Xs))
    Xp[..., 2] = 0.0
    R6, t6, ok = solver(Xp, torch.tensor(np.array(ms)))
    assert torch.isfinite(R6).all() and torch.isfinite(t6).all()
    if solver is dlt6_poses_fast:
        assert not ok.any()


def test_planar_and_non_planar_problems_match_opencv_sqpnp():
    """One batch of tilted planes (where DLT-6 is degenerate) and general point sets, 50 % inliers, 1 px noise: both
    backends recover every pose, their rotations agree to 0.5 deg and their inlier sets to 2 %."""
    probs = [_planar_problem(s) for s in range(6)] + [_problem(s, inlier_ratio=0.5) for s in range(20, 24)]
    cfg = PnPConfig()
    res = solve_pnp_ransac_batched([(X, uv, K) for X, uv, *_ in probs], cfg)
    for k, ((X, uv, R, t, good), a) in enumerate(zip(probs, res)):
        b = solve_pnp_ransac(X, uv, K, cfg)
        for r in (a, b):
            assert r.success, (k, r.reason)
            assert _rot_deg(R, r.R) < 2.0 and np.linalg.norm(r.t - t) < 0.01 * t[2], k
        assert _rot_deg(a.R, b.R) < 0.5, k
        ia, ib = np.isin(np.arange(len(X)), a.inliers), np.isin(np.arange(len(X)), b.inliers)
        assert (ia == ib).mean() >= 0.98 and (ia & good).sum() >= 0.95 * good.sum(), k


def test_dlt6_cannot_pose_a_plane():
    """Why P3P is the default: every 6-point DLT sample of a planar set is rank deficient."""
    X, uv, R, t, _ = _planar_problem(2)
    cfg = PnPConfig(iterations=200)
    bad = solve_pnp_ransac_batched([(X, uv, K)], cfg, minimal="dlt6")[0]
    good = solve_pnp_ransac_batched([(X, uv, K)], cfg)[0]
    assert not (bad.success and _rot_deg(R, bad.R) < 5.0)
    assert good.success and _rot_deg(R, good.R) < 2.0
    with pytest.raises(ValueError):
        solve_pnp_ransac_batched([(X, uv, K)], cfg, minimal="epnp")


class _SyncCounter(torch.overrides.TorchFunctionMode):
    """Counts the calls that make a CUDA host sync (value reads, device -> host copies, data-dependent shapes,
    LAPACK wrappers that check errors on the host): a CPU stand-in for torch.cuda.set_sync_debug_mode."""

    SYNCS = {"item", "tolist", "cpu", "__bool__", "__int__", "__float__", "__index__", "nonzero", "masked_select",
             "unique", "bincount", "inv", "solve", "cholesky", "eigh", "eigvalsh", "svd", "det", "lstsq"}  # fmt: skip

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", "")
        if name in ("__getitem__", "__setitem__"):
            idx = args[1] if isinstance(args[1], tuple) else (args[1],)
            if any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in idx):
                self.calls.append("bool index")
        elif name in self.SYNCS:
            self.calls.append(name)
        return func(*args, **(kwargs or {}))


def test_no_host_sync_per_problem_or_hypothesis():
    # hard problems (10 % inliers): every round runs, so the count is the worst case
    probs = [(X, uv, K) for X, uv, *_ in (_problem(s, n=60, inlier_ratio=0.1) for s in range(12))]
    calls = {}
    for name, (n_probs, iters, rs) in {"one round": (12, 200, None), "one round, 3x": (4, 600, None),
                                       "2 rounds": (12, 200, 100), "4 rounds": (12, 400, 100)}.items():  # fmt: skip
        with _SyncCounter() as c:
            solve_pnp_ransac_batched(probs[:n_probs], PnPConfig(iterations=iters), round_size=rs)
        calls[name] = c.calls
    # the result copy, plus one "which problems are still active" test per extra round; nothing per hypothesis
    assert calls["one round"] == ["cpu"] and calls["one round, 3x"] == ["cpu"]
    assert sorted(calls["2 rounds"]) == ["bool index", "cpu"]
    assert sorted(calls["4 rounds"]) == ["bool index"] * 3 + ["cpu"]


def test_lm_converges_from_a_perturbed_pose():
    X, uv, R, t, _ = _problem(8, n=100, inlier_ratio=1.0, noise=0.0)
    R0 = Rotation.from_rotvec([0.03, -0.02, 0.02]).as_matrix() @ R
    t0 = t + np.array([5.0, -4.0, 15.0])
    f = lambda a: torch.from_numpy(np.asarray(a, np.float64))[None]  # noqa: E731
    R1, t1 = refine_lm(f(R0), f(t0), f(X), f(uv), torch.ones(1, 100, dtype=torch.bool), f(K), iterations=15)
    assert np.allclose(R1[0].numpy(), R, atol=1e-8) and np.allclose(t1[0].numpy(), t, atol=1e-5)


def test_backend_selection():
    assert resolve_backend("auto", "cpu") == "opencv"
    assert resolve_backend("auto", torch.device("cuda", 0)) == "torch"
    assert resolve_backend("opencv", "cuda") == "opencv"
    with pytest.raises(ValueError):
        PnPConfig(backend="ceres")
    est = PoseEstimator(provider=OracleProvider(), crop_size=56)
    assert est.pnp_backend == "opencv"
    cfg = dataclasses.replace(EstimatorConfig(crop_size=56), pnp=PnPConfig(backend="torch"))
    assert PoseEstimator(provider=OracleProvider(), config=cfg).pnp_backend == "torch"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA")
def test_cuda_matches_cpu(synthetic):
    probs, torch_res, _ = synthetic
    res = solve_pnp_ransac_batched([(X, uv, K) for X, uv, *_ in probs], PnPConfig(), device="cuda")
    for (X, uv, R, t, good), a, b in zip(probs, res, torch_res):
        assert a.success and _rot_deg(R, a.R) < 0.5 and np.linalg.norm(a.t - t) < 0.01 * t[2]
        ia, ib = np.zeros(len(X), bool), np.zeros(len(X), bool)
        ia[a.inliers], ib[b.inliers] = True, True
        assert (ia == ib).mean() >= 0.98


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA")
def test_cuda_host_syncs_are_per_round_not_per_hypothesis():
    import warnings

    probs = [(X, uv, K) for X, uv, *_ in (_problem(s, n=60, inlier_ratio=0.1) for s in range(12))]
    solve_pnp_ransac_batched(probs, PnPConfig(), device="cuda")  # warm-up: allocator, pinned pool, kernels
    torch.cuda.synchronize()

    def count(iterations: int, round_size: int) -> int:
        torch.cuda.set_sync_debug_mode("warn")
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                res = solve_pnp_ransac_batched(probs, PnPConfig(iterations=iterations), device="cuda",
                                               round_size=round_size)  # fmt: skip
        finally:
            torch.cuda.set_sync_debug_mode(0)
        assert len(res) == len(probs)
        return sum("synchroniz" in str(w.message).lower() for w in caught)

    # 10% inliers: no early stop, so both run 4 rounds; twice the hypotheses per round must not add syncs. The H200
    # run of 2026-12-12 saw 20 for 4 rounds (a handful per round: stop test, refinement, result copy), so the bound
    # is per round, loose enough for other torch versions, and far below one per hypothesis (400-800 here).
    small, large = count(400, 100), count(800, 200)
    assert large == small, (small, large)
    assert small <= 8 * 4, small


def _device_inputs(problems, B: int, N: int):
    """The driver's padded device inputs: problems first, then copies of problem 0; padding points invalid."""
    pts = np.zeros((B, N, 6))
    for b in range(B):
        X, uv = problems[b if b < len(problems) else 0][:2]
        pts[b, : len(X), :3], pts[b, : len(X), 3:5], pts[b, : len(X), 5] = X, uv, 1.0
    return torch.from_numpy(pts), torch.from_numpy(np.stack([K] * B))


def test_padding_problems_and_points_changes_no_result():
    """What the CUDA graph path relies on: a problem's result does not depend on padding rows or padding points."""
    from opformer_mf.estimator.pnp_batched import _DeviceOptions, _solve_device, sample_uniforms

    probs = [_problem(s, n=n, inlier_ratio=0.4) for s, n in ((3, 90), (4, 130), (5, 70))]
    o = _DeviceOptions(size=P3P_SAMPLE_SIZE, solver="p3p", gn=0, thr=14.0, min_inl=4, refine=True, k_lo=8,
                       lo_iterations=(4, 2), confidence=0.99)  # fmt: skip
    u = sample_uniforms(300, P3P_SAMPLE_SIZE, "cpu", torch.Generator().manual_seed(0))
    tight = _solve_device(*_device_inputs(probs, 3, 130), [300], o, uniforms=u)
    padded = _solve_device(*_device_inputs(probs, 8, 192), [300], o, uniforms=u)
    assert tight.shape == (3, 15 + 130) and padded.shape == (8, 15 + 192)
    torch.testing.assert_close(padded[:3, :15], tight[:, :15], atol=1e-9, rtol=1e-9)
    assert torch.equal(padded[:3, 15 : 15 + 130], tight[:, 15:]) and not padded[:3, 15 + 130 :].any()
    # the uniforms are exactly those a seeded generator would draw in the sampler itself
    n = torch.tensor([90, 130])
    a = draw_distinct_samples(n, 300, P3P_SAMPLE_SIZE, torch.Generator().manual_seed(0))
    assert torch.equal(a, draw_distinct_samples(n, 300, P3P_SAMPLE_SIZE, uniforms=u))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA")
def test_cuda_graph_equals_eager():
    from opformer_mf.estimator import pnp_batched

    probs = [(X, uv, K) for X, uv, *_ in (_problem(s, n=50 + 20 * s, inlier_ratio=0.4) for s in range(11))]
    eager = solve_pnp_ransac_batched(probs, PnPConfig(), device="cuda", cuda_graph=False)
    pnp_batched._GRAPHS.clear()
    graph = solve_pnp_ransac_batched(probs, PnPConfig(), device="cuda", cuda_graph=True)
    assert len(pnp_batched._GRAPHS) == 1 and next(iter(pnp_batched._GRAPHS.values())) is not None, "not captured"
    again = solve_pnp_ransac_batched(probs, PnPConfig(), device="cuda", cuda_graph=True)  # a replay
    for a, b, c in zip(eager, graph, again):
        assert a.success and b.success and c.success
        assert np.allclose(a.R, b.R, atol=1e-9) and np.allclose(a.t, b.t, atol=1e-6)
        assert np.array_equal(a.inliers, b.inliers) and np.array_equal(b.inliers, c.inliers)


def test_tensor_op_cholesky_equals_lapack():
    """The 6x6 solve the CUDA graph captures (Cholesky in tensor ops) = LAPACK's; non-SPD systems are flagged."""
    from opformer_mf.estimator.pnp_batched import _solve_spd

    g = torch.Generator().manual_seed(0)
    J = torch.randn(50, 40, 6, generator=g, dtype=torch.float64)
    A = J.transpose(1, 2) @ J + 1e-3 * torch.eye(6, dtype=torch.float64)
    A[0] = 1e-12 * torch.eye(6, dtype=torch.float64)  # an LM system with no points: still solvable
    b = torch.randn(50, 6, generator=g, dtype=torch.float64)
    x1, ok1 = _solve_spd(A, b, tensor_ops=False)
    x2, ok2 = _solve_spd(A, b, tensor_ops=True)
    assert ok1.all() and ok2.all()
    torch.testing.assert_close(x2, x1, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close((A @ x2[..., None])[..., 0], b, rtol=1e-8, atol=1e-9)
    bad = A.clone()
    bad[3] = -torch.eye(6, dtype=torch.float64)
    assert not _solve_spd(bad, b, tensor_ops=True)[1][3] and _solve_spd(bad, b, tensor_ops=True)[1][4]


# ---- Triton kernels (estimator/_triton_pnp.py) against their torch twins ---------------------------------------
_TRITON_SCRIPT = r"""
import sys
import numpy as np
import torch
sys.path.insert(0, {tests!r})
from test_pnp_batched import K, _planar_problem, _problem
from opformer_mf.estimator import _triton_pnp as tp
from opformer_mf.estimator import pnp_batched as pb
from opformer_mf.estimator.pnp import PnPConfig
from opformer_mf.estimator.pnp_minimal import p3p4_poses

probs = [_problem(0, n=70), _problem(1, n=50, inlier_ratio=0.3), _planar_problem(2, n=40), _problem(3, n=9)]
B, N, H = len(probs), 72, 96
pts = torch.zeros(B, N, 6, dtype=torch.float64)
for b, (X, uv, *_) in enumerate(probs):
    pts[b, : len(X), :3], pts[b, : len(X), 3:5], pts[b, : len(X), 5] = torch.from_numpy(X), torch.from_numpy(uv), 1
Kt = torch.from_numpy(np.stack([K] * B)).contiguous()
n, vt = (pts[..., 5] > 0).sum(1), pts[..., 5] > 0
xh = torch.cat([pts[..., 3:5], torch.ones_like(pts[..., :1])], -1) @ torch.linalg.inv(Kt).transpose(-1, -2)
m = (xh[..., :2] / xh[..., 2:3]).contiguous()
u = pb.sample_uniforms(H, 4, "cpu", torch.Generator().manual_seed(0))
active = torch.tensor([0, 1, 3])  # a round's subset of the problems

# one round of hypotheses: same samples, poses, inlier counts and MSAC costs
R, t, ok, cnt, cost = tp.hypotheses(pts, m, Kt, n, active, u, 14.0)
idx = pb.draw_distinct_samples(n[active], H, 4, uniforms=u)
ai = active[:, None, None]
R0, t0, ok0 = p3p4_poses(pts[..., :3][ai, idx], m[ai, idx])
cnt0, cost0 = pb.score_hypotheses(R0, t0, pts[active, :, :3], pts[active, :, 3:5], vt[active], Kt[active], 14.0)
assert torch.equal(ok, ok0) and ok.float().mean() > 0.5, (ok.float().mean(), (ok != ok0).sum())
assert (R - R0)[ok].abs().max() < 1e-8 and (t - t0)[ok].abs().max() < 1e-5
assert (cnt - cnt0)[ok].abs().max() <= 1 and (cnt != cnt0)[ok].float().mean() < 0.01
assert ((cost - cost0)[ok].abs() / cost0[ok].clamp_min(1.0)).max() < 1e-4

# the LO stage: refits of perturbed poses, with empty slots, as the torch driver's
o = pb._DeviceOptions(size=4, solver="p3p", gn=0, thr=14.0, min_inl=4, refine=True, k_lo=3, lo_iterations=(4, 2),
                      confidence=0.99)
from scipy.spatial.transform import Rotation
rng = np.random.default_rng(1)  # 3 candidates per problem: its true pose, 1-3 deg and 2-6 mm off
Rc = torch.from_numpy(np.stack([Rotation.from_rotvec(rng.normal(0, 0.03, 3)).as_matrix() @ probs[c // 3][2]
                                for c in range(B * 3)]))
tc = torch.from_numpy(np.stack([probs[c // 3][3] + rng.normal(0, 3.0, 3) for c in range(B * 3)]))
cand = torch.ones(B * 3, dtype=torch.bool)
cand[[2, 7]] = False
Rc[~cand], tc[~cand] = torch.eye(3, dtype=torch.float64), 0.0
for rounds in ((4, 2), (0,), None):
    o2 = pb.dataclasses.replace(o, refine=rounds is not None, lo_iterations=rounds or (4, 2))
    Ra, ta, ia, ma = tp.local_optimisation(pts, Kt, Rc, tc, cand, 3, 14.0, 4, rounds)
    Rb, tb, ib, mb = pb._local_optimisation(pts[..., :3], pts[..., 3:5], vt, Kt, Rc, tc, cand, o2)
    assert torch.equal(torch.isinf(ma), torch.isinf(mb)) and torch.isinf(ma[[2, 7]]).all()
    fin = torch.isfinite(mb)
    assert fin.sum() >= 6, fin
    assert (Ra - Rb).abs().max() < 1e-7 and (ta - tb).abs().max() < 1e-4, ((Ra - Rb).abs().max(), (ta - tb).abs().max())
    assert (ia != ib).sum() <= 2 and ((ma - mb)[fin].abs() / mb[fin]).max() < 1e-6

# the whole RANSAC, several rounds (adaptive stop) and one
P = [(X, uv, K) for X, uv, *_ in probs]
cfg = PnPConfig(seed=3, iterations=96)
for rs in (32, None):
    a = pb.solve_pnp_ransac_batched(P, cfg, round_size=rs, kernels="torch")
    b = pb.solve_pnp_ransac_batched(P, cfg, round_size=rs, kernels="triton")
    for x, y in zip(a, b):
        assert x.success == y.success and x.reason == y.reason, (x.reason, y.reason)
        if x.success:
            assert np.abs(x.R - y.R).max() < 1e-7 and np.abs(x.t - y.t).max() < 1e-4
            assert np.array_equal(x.inliers, y.inliers)
print("TRITON-PNP-OK")
"""


_LOOP_PROBE = r"""
import torch, triton, triton.language as tl
@triton.jit
def k(x_ptr, n):
    acc = tl.zeros([], tl.float32)
    for i in range(0, n):
        acc += tl.load(x_ptr + i)
    tl.store(x_ptr, acc)
k[(1,)](torch.ones(3), 3)
print("LOOP-OK")
"""


@pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="needs the triton package (CPU interpreter)")
def test_triton_kernels_in_interpreter_match_torch():
    """Sampling, P3P, scoring and the LO refits of the Triton kernels, run by Triton's CPU interpreter."""
    env = {**os.environ, "TRITON_INTERPRET": "1"}
    probe = subprocess.run([sys.executable, "-c", _LOOP_PROBE], env=env, capture_output=True, text=True, timeout=120)
    if "LOOP-OK" not in probe.stdout:  # seen with triton 3.6 + numpy 2 (the compiled kernels are fine there)
        pytest.skip("this triton's CPU interpreter cannot run a loop with a runtime bound: "
                    + probe.stderr.strip().splitlines()[-1][:200])  # fmt: skip
    script = _TRITON_SCRIPT.format(tests=str(Path(__file__).parent))
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=900)
    assert "TRITON-PNP-OK" in r.stdout, r.stdout[-2000:] + r.stderr[-4000:]


def test_kernel_choice_and_fallback(monkeypatch, caplog):
    from opformer_mf.estimator import pnp_batched

    cpu = torch.device("cpu")
    assert pnp_batched._resolve_kernels("auto", cpu, "p3p", 0) == "torch"
    assert pnp_batched._resolve_kernels("triton", cpu, "p3p", 0) == "triton"
    with pytest.raises(ValueError, match="kernels"):
        pnp_batched._resolve_kernels("cuda", cpu, "p3p", 0)
    with pytest.raises(ValueError, match="p3p"):
        solve_pnp_ransac_batched([(np.zeros((8, 3)), np.zeros((8, 2)), K)], minimal="dlt6", kernels="triton")
    # "auto" that picked Triton whose kernels then fail: a warning, and the torch twin's answer
    probs = [(X, uv, K) for X, uv, *_ in (_problem(s, n=60) for s in range(2))]
    ref = solve_pnp_ransac_batched(probs, PnPConfig(seed=0), kernels="torch")
    monkeypatch.setattr(pnp_batched, "_resolve_kernels", lambda *a: "triton")
    import opformer_mf.estimator as estimator_pkg

    # the import fails, as without triton (also where an earlier test imported the module)
    monkeypatch.setitem(sys.modules, "opformer_mf.estimator._triton_pnp", None)
    monkeypatch.delattr(estimator_pkg, "_triton_pnp", raising=False)
    with caplog.at_level("WARNING"):
        got = solve_pnp_ransac_batched(probs, PnPConfig(seed=0), kernels="auto")
    assert "Triton kernels failed" in caplog.text
    for a, b in zip(ref, got):
        assert a.success and b.success and np.allclose(a.R, b.R) and np.array_equal(a.inliers, b.inliers)
    with pytest.raises(ImportError):  # asked for explicitly: the error, not a silent fallback
        solve_pnp_ransac_batched(probs, PnPConfig(seed=0), kernels="triton")
    pnp_batched._TRITON_FAILED.clear()


@pytest.mark.skipif(not torch.cuda.is_available() or importlib.util.find_spec("triton") is None,
                    reason="CUDA and triton")  # fmt: skip
def test_cuda_triton_kernels_match_torch_kernels():
    from opformer_mf.estimator import pnp_batched

    probs = [(X, uv, K) for X, uv, *_ in (_problem(s, n=50 + 20 * s, inlier_ratio=0.4) for s in range(11))]
    probs += [(X, uv, K) for X, uv, *_ in (_planar_problem(s) for s in range(3))]
    ref = solve_pnp_ransac_batched(probs, PnPConfig(), device="cuda", kernels="torch")
    pnp_batched._GRAPHS.clear()
    for graph in (False, True, True):  # eager, capture, replay
        got = solve_pnp_ransac_batched(probs, PnPConfig(), device="cuda", kernels="triton", cuda_graph=graph)
        for a, b in zip(ref, got):
            assert a.success and b.success
            assert np.allclose(a.R, b.R, atol=1e-7) and np.allclose(a.t, b.t, atol=1e-4)
            assert len(np.setxor1d(a.inliers, b.inliers)) <= 1
    assert any(g is not None for g in pnp_batched._GRAPHS.values()), "not captured"


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])  # fmt: skip
def test_batched_refit_matches_opencv_refit(device):
    """refine_on_inliers_batched (the pipeline's refit on all kept templates, torch backend) against the OpenCV LM of
    refine_on_inliers: perturbed starting poses of noisy problems with outliers, of several sizes, one planar, one
    with too few inliers to refit (it must come back unchanged)."""
    probs, R0, t0 = [], [], []
    rng = np.random.default_rng(5)
    for seed in range(6):
        X, uv, R, t, _ = _problem(seed, n=40 + 50 * seed, inlier_ratio=0.5) if seed != 3 else _planar_problem(seed)[:5]
        probs.append((X, uv, K))
        R0.append(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix() @ R)
        t0.append(t + rng.normal(0, 2.0, 3))
    X, uv, R, t, _ = _problem(9, n=30)
    probs.append((X, rng.uniform(0, 420, uv.shape), K))  # no inliers: unchanged
    R0.append(R)
    t0.append(t)
    out = refine_on_inliers_batched(probs, np.stack(R0), np.stack(t0), 14.0, min_inliers=6, device=device)
    for (X, uv, _), Ri, ti, (R, t, inl, err) in zip(probs, R0, t0, out):
        R_ref, t_ref, inl_ref, err_ref = refine_on_inliers(X, uv, K, Ri, ti, 14.0, min_inliers=6)
        np.testing.assert_allclose(R, R_ref, atol=1e-6)
        np.testing.assert_allclose(t, t_ref, atol=1e-3)
        assert len(set(inl.tolist()) ^ set(inl_ref.tolist())) <= 1
        if len(inl_ref):
            assert abs(err - err_ref) < 1e-3
    np.testing.assert_array_equal(out[-1][0], R0[-1])
    assert len(out[-1][2]) < 6
