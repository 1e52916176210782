"""`opformer-mf bop run` on a generated BOP dataset (2 objects with onboarding folders, 4 test images, 160 x 120):
both tracks end to end, kill-and-resume, 2 gloo ranks against 1, and the one-line errors of bad inputs.

The network is a random-init tiny OPFormer saved to a file (the pipeline, not the accuracy, is under test); torch runs
on one thread so that separate processes compute bit-identical poses.
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from opformer_mf.bop.results import read_pose_csv
from opformer_mf.cli import main
from opformer_mf.estimator.checkpoint import save_model
from opformer_mf.estimator.model import OPFormer, model_preset
from opformer_mf.synthetic.bop_onboarding import add_onboarding_static
from opformer_mf.synthetic.bop_synth import make_bop_synth, procedural_meshes
from opformer_mf.workflows.bop_run import BopRunConfig, BopRunError, run_bop
from opformer_mf.workflows.bop_run.journal import read_journals

CSV = "opformer_synth-test.csv"


@pytest.fixture(scope="module", autouse=True)
def one_thread(one_torch_thread):
    yield


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("boprun")
    ds = root / "synth"
    make_bop_synth(procedural_meshes(2, seed=5, texture_size=64), ds, n_scenes=1, images_per_scene=4,
                   objects_per_image=2, width=160, height=120, max_instances=1, depth_range_mm=(350.0, 550.0), seed=3,
                   progress=False)  # fmt: skip
    add_onboarding_static(ds, n_views=8, size=64)
    torch.manual_seed(1)
    weights = save_model(root / "tiny.safetensors", OPFormer(model_preset("tiny", 112)))
    return ds, weights, root


def _cfg(data, out, **kw) -> BopRunConfig:
    ds, weights, _ = data
    base = dict(onboarding="models", weights=weights, device="cpu", level=0, template_size=56, preset="tiny",
                nerf_steps=60, progress=False, overlay_images=4)  # fmt: skip
    return BopRunConfig(ds, out, **{**base, **kw})


def _rows(path: Path) -> list[str]:
    """The CSV's lines without the time column (the only one that differs between runs)."""
    return [line.rsplit(",", 1)[0] for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def models_run(data):
    out = data[2] / "run_models"
    return out, run_bop(_cfg(data, out))


def _check_run(out: Path, s: dict, task: str = "bop19") -> None:
    est = read_pose_csv(out / CSV, check_name=True)  # the project's checks: name, rotations, one time per image
    assert s["rows"] == len(est) > 0 and s["images_ok"] == 4 and s["objects_ok"] == 2
    assert not s["images_failed"] and not s["objects_failed"]
    key = "bop19_average_recall" if task == "bop19" else "bop24_mAP"
    assert 0.0 <= s["scores"][key] <= 1.0 and (out / f"scores_{task}.json").is_file()
    assert json.loads((out / "summary.json").read_text())["csv"] == str(out / CSV)
    png = (out / "overlays.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    t = s["times"]
    assert t["onboarding per object"]["n"] == 2 and t["estimation per image"]["n"] == 4
    assert t["estimation per image"]["p90_s"] >= t["estimation per image"]["median_s"] > 0
    assert sorted(s["onboarding_s_per_object"]) == ["1", "2"]
    # time column = estimation wall time + the detection time of the file (0 in generated datasets)
    recs = {(r["scene_id"], r["im_id"]): r for r in read_journals(out / "journal") if r["kind"] == "image"}
    for s_id, i_id, tm in zip(est.scene_id, est.im_id, est.time):
        r = recs[(int(s_id), int(i_id))]
        assert tm == pytest.approx(r["est_s"] + r["det_s"])


def test_models_track_end_to_end(models_run):
    out, s = models_run
    _check_run(out, s)
    assert s["onboarding"] == "models" and s["task"] == "localization"
    # localization: at most inst_count poses per target (scene, image, object)
    targets = json.loads((Path(s["dataset"]) / "test_targets_bop19.json").read_text())
    est = read_pose_csv(out / CSV)
    for t in targets:
        sel = (est.im_id == t["im_id"]) & (est.obj_id == t["obj_id"])
        assert sel.sum() <= t["inst_count"]


def test_static_track_end_to_end(data):
    out = data[2] / "run_static"
    s = run_bop(_cfg(data, out, onboarding="static"))
    _check_run(out, s)
    assert (out / "objects" / "obj_000001" / "nerf").is_dir()
    q = json.loads((out / "objects" / "obj_000002" / "quality.json").read_text())
    assert q["templates"] == 12 and q["train"]["steps"] == 60


def test_detection_task_reuses_onboarded_objects(data, models_run):
    out = data[2] / "run_det"
    shutil.copytree(models_run[0] / "objects", out / "objects")
    marker = out / "objects" / "obj_000001" / "onboarding.json"
    stamp = marker.stat().st_mtime_ns
    s = run_bop(_cfg(data, out, task="detection", det_score_threshold=0.3))
    _check_run(out, s, task="bop24")
    assert marker.stat().st_mtime_ns == stamp  # complete templates were not redone
    assert not [r for r in read_journals(out / "journal") if r["kind"] == "object"]
    dets = json.loads(next((data[0] / "default_detections").glob("*.json")).read_text())
    est = read_pose_csv(out / CSV)
    for im in range(4):
        assert (est.im_id == im).sum() <= sum(d["image_id"] == im and d["score"] >= 0.3 for d in dets)


class _Stop(BaseException):
    """Stands for a kill: not an Exception, so no per-item handler catches it."""


def _stop_at(kind: str, n: int):
    seen = []

    def hook(k, key):
        if k == kind:
            seen.append(key)
            if len(seen) == n:
                raise _Stop(f"stopped after {kind} {key}")

    return hook


def test_kill_and_resume_gives_the_same_csv(data, models_run):
    out = data[2] / "run_resume"
    with pytest.raises(_Stop):
        run_bop(_cfg(data, out, on_item=_stop_at("object", 1)))
    assert not (out / CSV).exists()
    marker = out / "objects" / "obj_000001" / "onboarding.json"
    stamp = marker.stat().st_mtime_ns
    with pytest.raises(_Stop):
        run_bop(_cfg(data, out, on_item=_stop_at("image", 2)))
    with open(out / "journal" / "rank0.jsonl", "ab") as f:  # a record cut off by the kill
        f.write(b'{"key": "image:0:3", "kind": "ima')
    s = run_bop(_cfg(data, out))
    assert _rows(out / CSV) == _rows(models_run[0] / CSV)
    assert marker.stat().st_mtime_ns == stamp and s["images_this_session"] == 2
    recs = list(read_journals(out / "journal"))
    assert sorted(r["obj_id"] for r in recs if r["kind"] == "object") == [1, 2]  # each object onboarded once
    assert sorted(r["im_id"] for r in recs if r["kind"] == "image") == [0, 1, 2, 3]  # each image estimated once
    # killed after the last image (before or during the CSV write): a restart only rewrites the CSV
    (out / CSV).unlink()
    s = run_bop(_cfg(data, out))
    assert s["images_this_session"] == 0 and _rows(out / CSV) == _rows(models_run[0] / CSV)


def test_two_gloo_ranks_give_the_csv_of_one(data, models_run):
    ds, weights, root = data
    out = root / "run_2ranks"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", "-m",
           "opformer_mf.cli", "bop", "run", "--dataset", str(ds), "--out", str(out), "--onboarding", "models",
           "--weights", str(weights), "--device", "cpu", "--level", "0", "--size", "56"]  # fmt: skip
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert _rows(out / CSV) == _rows(models_run[0] / CSV)
    assert sorted(f.name for f in (out / "journal").iterdir()) == ["rank0.jsonl", "rank1.jsonl"]
    for f in (out / "journal").iterdir():
        kinds = [json.loads(line)["kind"] for line in f.read_text().splitlines()]
        assert kinds.count("object") == 1 and kinds.count("image") == 2  # objects and images were shared out


def _one_line_error(argv, capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("opformer-mf: error: ") and "\n" not in err
    return err


def test_bad_inputs_fail_in_one_line_before_any_work(data, models_run, tmp_path, capsys):
    ds, weights, _ = data
    out = tmp_path / "run"
    base = ["bop", "run", "--out", str(out), "--onboarding", "models", "--weights", str(weights), "--device", "cpu"]
    (tmp_path / "notbop").mkdir()
    assert "not a BOP dataset" in _one_line_error(base + ["--dataset", str(tmp_path / "notbop")], capsys)
    assert "[7]" in _one_line_error(base + ["--dataset", str(ds), "--objects", "1,7"], capsys)
    other = tmp_path / "gtjitter_ycbv-test.json"
    shutil.copy(next((ds / "default_detections").glob("*.json")), other)
    assert "'ycbv'" in _one_line_error(base + ["--dataset", str(ds), "--detections", str(other)], capsys)
    foreign = json.loads(other.read_text())
    for d in foreign:
        d["category_id"] += 20
    (tmp_path / "dets.json").write_text(json.dumps(foreign))
    err = _one_line_error(base + ["--dataset", str(ds), "--detections", str(tmp_path / "dets.json")], capsys)
    assert "another dataset" in err
    assert not out.exists()  # nothing was written
    # The same errors on a finished run folder leave it usable: the next good command just finishes it again.
    done = tmp_path / "done"
    shutil.copytree(models_run[0], done)
    with pytest.raises(BopRunError, match="object id"):
        run_bop(_cfg(data, done, objects=(1, 9)))
    with pytest.raises(BopRunError, match="other settings"):
        run_bop(_cfg(data, done, method="other"))
    s = run_bop(_cfg(data, done))
    assert s["images_this_session"] == 0 and _rows(done / CSV) == _rows(models_run[0] / CSV)
    assert np.isclose(s["scores"]["bop19_average_recall"], models_run[1]["scores"]["bop19_average_recall"])


def test_failing_object_and_image_are_counted_not_fatal(data, tmp_path):
    ds = tmp_path / "synth"
    shutil.copytree(data[0], ds, ignore=shutil.ignore_patterns("onboarding_static"))
    (ds / "models" / "obj_000002.ply").unlink()  # object 2 cannot be onboarded (models_eval/ still scores it)
    (ds / "test" / "000000" / "rgb" / "000001.png").write_bytes(b"not a png")
    out = tmp_path / "run"
    s = run_bop(dataclasses.replace(_cfg(data, out), dataset=ds))
    assert list(s["objects_failed"]) == ["2"] and "obj_000002.ply" in s["objects_failed"]["2"]
    assert list(s["images_failed"]) == ["0/1"] and s["images_ok"] == 3
    est = read_pose_csv(out / CSV)
    assert set(est.obj_id.tolist()) <= {1} and 1 not in est.im_id.tolist()
    assert s["scores"]["n_targets"] > 0
    # failures are journaled: a restart does not retry them unless asked to
    again = run_bop(dataclasses.replace(_cfg(data, out), dataset=ds))
    assert again["images_this_session"] == 0 and list(again["images_failed"]) == ["0/1"]


def test_depth_refinement_runs_on_the_test_images_depth(data, models_run):
    """--refine depth: each image's coarse poses go through ICP against the models' renders; the journal says so."""
    out = data[2] / "run_refine"
    shutil.copytree(models_run[0] / "objects", out / "objects")
    s = run_bop(_cfg(data, out, refine="depth", max_images=2, use_vsd=False))
    assert s["images_ok"] == 2 and not s["images_failed"]
    recs = [r for r in read_journals(out / "journal") if r["kind"] == "image"]
    assert recs and all(r["refine"]["mode"] == "depth" for r in recs if r["n_dets"])
    assert sum(r["refine"]["instances"] for r in recs if r["n_dets"]) > 0
    with pytest.raises(ValueError, match="refine"):
        _cfg(data, out, refine="banana")
