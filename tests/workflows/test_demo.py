"""The README's main job, `opformer-mf demo`, in a reduced form (the full run is the README command itself)."""

import json

from opformer_mf.cli import main
from opformer_mf.templates.template_set import TemplateSet


def test_demo_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--level", "0", "--size", "112", "--no-nerf", "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "CAD: 12 templates" in text and "estimate" in text and "demo finished" in text
    assert len(TemplateSet.load(out / "templates_cad")) == 12
    est = json.loads((out / "estimate.json").read_text())
    assert "weights" in est and "success" in est
    assert (out / "test_image.png").is_file() and (out / "templates_cad.png").is_file()
    assert main(["demo", "--out", str(out), "--no-nerf"]) == 2  # existing output refused
