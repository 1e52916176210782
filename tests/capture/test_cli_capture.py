"""`opformer-mf capture` end to end without masks: derived masks -> object NeRF -> templates, through the CLI.

SfM is the session's shared reconstruction (conftest.py; ``reconstruct`` is replaced by a copy of its result without
masks), so this costs the tiny mask field, a short tiny object NeRF and 12 small templates.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

import opformer_mf.capture.pipeline as pipeline
from opformer_mf.cli import main

pytest.importorskip("pycolmap")


def test_capture_cli_without_masks_makes_templates(orbit_capture, tmp_path, monkeypatch, capsys):
    def without_masks(*a, **k):
        r = copy.copy(orbit_capture.result)
        r.masks, r.mask_source, r.nerf_box, r.out_dir, r.warnings = None, "none", None, None, list(r.warnings)
        return r

    monkeypatch.setattr(pipeline, "reconstruct", without_masks)
    out = tmp_path / "cap"
    size = float(orbit_capture.orbit.object_size.max())
    rc = main(["capture", str(orbit_capture.root / "images"), "--out", str(out), "--object-size-mm", str(size),
               "--preset", "tiny", "--steps", "150", "--level", "0", "--size", "56"])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "masks: nerf" in printed and "templates: 12 views" in printed
    rep = json.loads((out / "capture.json").read_text())
    assert rep["mask_source"] == "nerf" and rep["units"] == "mm"
    for png in ("masks_overview.png", "cameras_overview.png"):
        assert (out / png).is_file()
    from opformer_mf.templates.template_set import TemplateSet

    ts = TemplateSet.load(out / "onboarding_result" / "templates")
    assert len(ts) == 12 and ts.source["type"] == "nerf"
    assert ts.mask.any(axis=(1, 2)).all()  # the object is in every template
    # NOCS spans the object: the frame's sphere holds it, and a template sees a good part of the unit cube
    assert 0.0 <= ts.nocs[ts.mask].min() and ts.nocs[ts.mask].max() <= 1.0
    assert np.ptp(ts.nocs[ts.mask], axis=0).min() > 0.3
    assert (out / "onboarding_result" / "contact_sheet.png").is_file()
