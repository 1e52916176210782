"""`benchmarks/bench_nerf.py`: `--replot` (a saved bench_nerf.json drawn again, nothing run) and the capture's pose noise."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from bench_scripts import load_script

from opformer_mf.files import read_image


def _bench_nerf():
    return load_script("bench_nerf")


def _results() -> dict:
    """Two curves (one whose final evaluation comes after its last point), one onboarding run."""
    pts = [{"seconds": t, "psnr": p} for t, p in ((2.0, 20.0), (5.0, 26.0), (10.0, 30.5))]
    return {
        "env": {"device": "cuda", "gpu": "Some GPU"},
        "capture": {"views": 16, "heldout": 2, "size": 64, "outside": True},
        "curves": {"fast": {"points": pts, "final": {"psnr": 33.0}, "train_stats": {"seconds": 14.0}},
                   "tiny": {"points": pts[:2], "final": {"psnr": 26.0}, "train_stats": {"seconds": 5.0}}},
        "onboarding": [{"preset": "fast", "train_stats": {"seconds": 8.0}, "quality": {"psnr": 29.0}}],
    }  # fmt: skip


def _replot(mod, monkeypatch, src: Path, out: Path) -> int:
    monkeypatch.setattr(sys, "argv", ["bench_nerf.py", "--replot", str(src), "--out", str(out)])
    return mod.main()


def test_replot_writes_a_drawn_png(tmp_path, monkeypatch):
    mod = _bench_nerf()
    src = tmp_path / "bench_nerf.json"
    src.write_text(json.dumps(_results()))
    assert _replot(mod, monkeypatch, src, tmp_path / "out") == 0
    img = read_image(tmp_path / "out" / "psnr_vs_time.png")
    assert img.shape == (600, 960, 3)
    assert (img.min(axis=2) < 250).mean() > 0.01  # drawn on, not a blank canvas
    blue = np.all(np.abs(img.astype(int) - (31, 119, 180)) < 20, axis=2)  # the first curve's colour
    assert blue.sum() > 200
    assert mod.plot_title(_results()) == ("Some GPU: capture of 16 views + 2 held-out at 64 px, headlight, "
                                          "K half a pixel off")  # fmt: skip


def test_curve_ends_at_its_final_evaluation():
    mod = _bench_nerf()
    fast, tiny = (mod.curve_xy(c) for c in _results()["curves"].values())
    np.testing.assert_array_equal(fast[-2:], [[10.0, 30.5], [14.0, 33.0]])
    assert len(tiny) == 2 and tiny[-1].tolist() == [5.0, 26.0]  # final == last evaluation: not drawn twice
    assert mod.curve_xy({"points": []}).shape == (0, 2)


def test_replot_refuses_a_json_with_nothing_to_draw(tmp_path, monkeypatch):
    mod = _bench_nerf()
    src = tmp_path / "cli_only.json"
    src.write_text(json.dumps({"env": {"device": "cuda"}, "curves": {}, "onboarding": []}))
    with pytest.raises(SystemExit, match="cli_only.json: no curves"):
        _replot(mod, monkeypatch, src, tmp_path / "out")
    assert not (tmp_path / "out" / "psnr_vs_time.png").exists()
    with pytest.raises(SystemExit, match="missing.json"):
        _replot(mod, monkeypatch, tmp_path / "missing.json", tmp_path / "out")


def test_pose_noise_turns_and_moves_the_onboarding_poses_only(tmp_path):
    from opformer_mf.geometry import look_at, rotation_angle_deg

    T = look_at(np.array([250.0, -100.0, 120.0]), np.zeros(3))
    entry = [{"obj_id": 1, "cam_R_m2c": T[:3, :3].reshape(-1).tolist(), "cam_t_m2c": T[:3, 3].tolist()}]
    for part in ("onboarding_static/obj_000001_up", "heldout"):
        (tmp_path / part).mkdir(parents=True)
        (tmp_path / part / "scene_gt.json").write_text(json.dumps({"0": entry, "1": entry}))
    _bench_nerf().perturb_onboarding_poses(tmp_path, 0.3, 2.0)
    moved = json.loads((tmp_path / "onboarding_static/obj_000001_up/scene_gt.json").read_text())
    Rs = [np.reshape(moved[k][0]["cam_R_m2c"], (3, 3)) for k in ("0", "1")]
    for R in Rs:
        assert abs(rotation_angle_deg(R, T[:3, :3]) - 0.3) < 1e-6
    assert rotation_angle_deg(Rs[0], Rs[1]) > 1e-3  # each view its own error
    assert json.loads((tmp_path / "heldout" / "scene_gt.json").read_text()) == {"0": entry, "1": entry}
