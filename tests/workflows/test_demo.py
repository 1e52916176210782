"""The README's main job, `opformer-mf demo`, in a reduced form (the full run is the README command itself)."""

import json

from opformer_mf.cli import main
from opformer_mf.templates.template_set import TemplateSet


def test_demo_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--level", "0", "--size", "112", "--no-nerf", "--device", "cpu"])
    text = capsys.readouterr().out
    assert "CAD: 12 templates" in text and "estimate" in text and "demo finished" in text
    assert len(TemplateSet.load(out / "templates_cad")) == 12
    est = json.loads((out / "estimate.json").read_text())
    assert "weights" in est and "success" in est
    # A failed estimate is said at the end and is a non-zero exit.
    assert rc == (0 if est["success"] else 1)
    assert ("FAILED" in text.splitlines()[-1]) == (not est["success"])
    assert (out / "estimate_overlay.png").is_file()  # the truth is drawn even when the estimate failed
    assert (out / "test_image.png").is_file() and (out / "templates_cad.png").is_file()
    assert main(["demo", "--out", str(out), "--no-nerf"]) == 2  # existing output refused
