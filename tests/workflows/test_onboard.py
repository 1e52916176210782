"""Model-free onboarding through the CLI: synthetic capture -> `opformer-mf onboard` -> NeRF TemplateSet + report."""

import json

import numpy as np
import pytest

from opformer_mf.cli import main
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.synthetic.capture import make_synthetic_capture
from opformer_mf.templates.template_set import TemplateSet


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("cap") / "capture"
    make_synthetic_capture(make_textured_object(seed=3, kind="blob"), root, n_up=16, n_down=16, width=64, height=64,
                           n_heldout=4, seed=0)  # fmt: skip
    return root


def test_onboard_cli_writes_nerf_templates(capture, tmp_path, capsys):
    out = tmp_path / "onb"
    rc = main(["onboard", "--bop-onboarding", str(capture), "--obj-id", "1", "--out", str(out), "--preset", "tiny",
               "--device", "cpu", "--level", "0", "--size", "56"])  # fmt: skip
    assert rc == 0
    summary = capsys.readouterr().out
    assert "held-out PSNR" in summary
    ts = TemplateSet.load(out / "templates")
    assert len(ts) == 12 and ts.source["type"] == "nerf"
    assert (ts.mask.reshape(12, -1).mean(1) > 0.05).all()
    # NOCS decoded with the set's own frame agrees with back-projected depth (same writer as CAD).
    from opformer_mf.geometry import backproject_depth, invert_pose, transform_points

    pts, vu = backproject_depth(ts.depth[0], ts.K[0])
    obj = transform_points(invert_pose(ts.poses[0]), pts)
    assert np.median(np.linalg.norm(obj - ts.object_points(0)[vu[:, 0], vu[:, 1]], axis=1)) < 0.5
    q = json.loads((out / "quality.json").read_text())
    assert q["psnr"] > 18.0 and q["depth_mae_pct_diameter"] < 8.0 and q["mask_iou"] > 0.8
    assert (out / "contact_sheet.png").is_file() and (out / "heldout.png").is_file()
    # Running again without --overwrite refuses and keeps the templates.
    assert main(["onboard", "--bop-onboarding", str(capture), "--obj-id", "1", "--out", str(out), "--preset", "tiny",
                 "--device", "cpu", "--level", "0", "--size", "56"]) == 2  # fmt: skip
    assert "--overwrite" in capsys.readouterr().err and TemplateSet.load(out / "templates")


def test_onboard_needs_scale_for_transforms(tmp_path, capsys):
    (tmp_path / "transforms.json").write_text("{}")
    assert main(["onboard", "--transforms", str(tmp_path / "transforms.json"), "--out", str(tmp_path / "o")]) == 2
    assert "--scale-mm" in capsys.readouterr().err


def test_onboard_cli_time_budget(capture, tmp_path, capsys, monkeypatch):
    import opformer_mf.nerf.trainer as trainer

    clock = iter(range(10**9))  # a clock that reads 10 ms later at every look: the budget ends after ~100 steps
    monkeypatch.setattr(trainer, "_clock", lambda: 0.01 * next(clock))
    out = tmp_path / "onb"
    rc = main(["onboard", "--bop-onboarding", str(capture), "--obj-id", "1", "--out", str(out), "--preset", "tiny",
               "--device", "cpu", "--level", "0", "--size", "28", "--steps", "1000000",
               "--max-seconds", "2"])  # fmt: skip
    assert rc == 0
    assert "stopped by time" in capsys.readouterr().out
    q = json.loads((out / "quality.json").read_text())
    assert q["train"]["stopped_by"] == "time" and 50 < q["train"]["steps"] < 1000 and q["train"]["seconds"] >= 2.0
    assert q["nerf_config"]["max_seconds"] == 2.0
    assert (out / "nerf" / "checkpoints" / f"step_{q['train']['steps']:07d}.pt").is_file()


def test_pixel_center_and_camera_opt_reach_the_reader_and_the_config(tmp_path):
    """onboard's --pixel-center restates K for the reader (corner: centres at u + 0.5, so cx, cy - 0.5), and
    --camera-opt / --no-camera-opt set the NeRF's camera refinement."""
    from opformer_mf.workflows.onboard import ViewSource, nerf_config

    cap = make_synthetic_capture(make_textured_object(seed=4, faces_target=400, texture_size=32), tmp_path / "cap",
                                 n_up=2, n_down=2, width=32, height=32, n_heldout=0)  # fmt: skip
    K_cv = ViewSource(bop_onboarding=cap.root, pixel_center="opencv").read().K
    K_corner = ViewSource(bop_onboarding=cap.root, pixel_center="corner").read().K
    np.testing.assert_allclose(K_corner[:, :2, 2], K_cv[:, :2, 2] - 0.5)
    np.testing.assert_allclose(K_corner[:, :2, :2], K_cv[:, :2, :2])
    assert nerf_config("tiny", device="cpu", camera_opt="off").camera_opt == "off"
    assert nerf_config("tiny", device="cpu", camera_opt="on").camera_opt == "on"
    assert nerf_config("tiny", device="cpu").camera_opt == "auto"


def test_a_budget_error_leaves_no_half_made_output(capture, tmp_path, monkeypatch):
    """A BudgetError (raised after set-up, before training) leaves no new folder behind and an existing one as it
    was, through onboard_views and the CLI (which says in one line what budget is needed)."""
    import opformer_mf.nerf.trainer as trainer
    from opformer_mf.nerf.config import NerfConfig
    from opformer_mf.workflows.onboard import ViewSource, onboard_views

    monkeypatch.setattr(trainer._Run, "warm_up", lambda self: 0.5)  # the warm-up measured 0.5 s a step
    views = ViewSource(bop_onboarding=capture).read()
    cfg = NerfConfig.preset("tiny", device="cpu", max_seconds=1.0, min_steps=50)
    new = tmp_path / "deep" / "new"
    with pytest.raises(trainer.BudgetError, match="give at least"):
        onboard_views(views, new, config=cfg, level=0, size=28, progress=False)
    assert not new.exists()
    old = tmp_path / "old"
    (old / "notes").mkdir(parents=True)
    (old / "notes" / "mine.txt").write_text("keep")
    before = sorted(str(p.relative_to(old)) for p in old.rglob("*"))
    with pytest.raises(trainer.BudgetError):
        onboard_views(views, old, config=cfg, level=0, size=28, progress=False)
    assert sorted(str(p.relative_to(old)) for p in old.rglob("*")) == before
    assert (old / "notes" / "mine.txt").read_text() == "keep"
    out = tmp_path / "cli"
    rc = main(["onboard", "--bop-onboarding", str(capture), "--obj-id", "1", "--out", str(out), "--preset", "tiny",
               "--device", "cpu", "--level", "0", "--size", "28", "--max-seconds", "1"])  # fmt: skip
    assert rc == 2 and not out.exists()
