"""`opformer-mf capture` as a recipe: the mask-field preset follows the NeRF preset, warnings are said once, and the
arguments are checked before the capture starts (SfM replaced by a stub: no pycolmap needed)."""

import logging
from types import SimpleNamespace

import pytest

import opformer_mf.capture.pipeline as pipeline
from opformer_mf.cli import main
from opformer_mf.nerf.config import PRESETS
from opformer_mf.nerf.object_masks import MASK_PRESETS
from opformer_mf.workflows.capture import mask_preset_for


def test_mask_preset_follows_the_nerf_preset_and_the_machine():
    assert mask_preset_for("tiny") == "tiny"  # the CPU one
    for name in PRESETS:
        assert mask_preset_for(name) in MASK_PRESETS
        assert mask_preset_for(name) == (name if name in MASK_PRESETS else "default")
        assert mask_preset_for(name, "cpu") == (name if name in MASK_PRESETS else "tiny")


def test_no_preset_on_a_cpu_is_the_cpu_preset_with_its_expected_time(caplog):
    """onboard / capture without --preset on a machine without CUDA train the CPU preset and say how long it takes;
    a GPU preset named there is a warning with its time."""
    import logging

    from opformer_mf.nerf.config import CPU_PRESET
    from opformer_mf.workflows.onboard import nerf_config

    with caplog.at_level(logging.INFO):
        cfg = nerf_config(None, device="cpu")
    assert cfg.preset_name == CPU_PRESET and cfg.device == "cpu"
    assert any("expected" in r.getMessage() and CPU_PRESET in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.INFO):
        cfg = nerf_config("fast", steps=50, device="cpu")
    assert cfg.preset_name == "fast" and cfg.steps == 50
    warn = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert warn and "GPU preset 'fast' on a CPU" in warn[0].getMessage() and "--preset cpu" in warn[0].getMessage()


def test_capture_warnings_are_logged_once(tmp_path, monkeypatch, caplog, capsys):
    msg = "only 7 of 9 frames registered"

    def fake_run_capture(input, out_dir, **kw):
        logging.getLogger("opformer_mf.capture.sfm").warning("%s", msg)  # where SfM says it
        return SimpleNamespace(masks=None, units="sfm", warnings=[msg], summary=lambda: "stub capture")

    monkeypatch.setattr(pipeline, "run_capture", fake_run_capture)
    with caplog.at_level(logging.WARNING):
        assert main(["capture", str(tmp_path), "--out", str(tmp_path / "cap"), "--poses-only"]) == 0
    assert caplog.text.count(msg) == 1
    assert "stub capture" in capsys.readouterr().out


@pytest.mark.parametrize("extra, word", [(["--size", "50"], "--size"), (["--obj-id", "-1"], "--obj-id"),
                                         (["--device", "banana"], "--device")])  # fmt: skip
def test_capture_arguments_checked_first(tmp_path, monkeypatch, capsys, extra, word):
    def no_work(*a, **k):
        raise AssertionError("the capture started before its arguments were checked")

    monkeypatch.setattr(pipeline, "run_capture", no_work)
    assert main(["capture", str(tmp_path), "--out", str(tmp_path / "cap")] + extra) == 2
    assert word in capsys.readouterr().err and not (tmp_path / "cap").exists()
