"""`opformer-mf bop synth` then `opformer-mf bop evaluate` on its ground truth: the two ends of a BOP run."""

import json

import pytest

from opformer_mf.bop.dataset import BopDataset
from opformer_mf.bop.results import write_pose_csv
from opformer_mf.cli import main


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    out = tmp_path_factory.mktemp("bop") / "synth"
    assert main(["bop", "synth", "--procedural", "2", "--out", str(out), "--scenes", "1", "--images-per-scene", "2",
                 "--objects-per-image", "2", "2", "--width", "160", "--height", "120", "--seed", "1"]) == 0  # fmt: skip
    return out


def _gt_records(root, shift_mm=0.0):
    ds = BopDataset(root)
    recs = []
    for sid in ds.scene_ids("test"):
        scene = ds.scene("test", sid)
        for im, gts in scene.gts.items():
            for g in gts:
                recs.append({"scene_id": sid, "im_id": im, "obj_id": g.obj_id, "score": 1.0, "R": g.R,
                             "t": g.t + [shift_mm, 0, 0], "time": 0.5})  # fmt: skip
    return recs


def test_evaluate_gt_scores_one(synth, tmp_path, capsys):
    csv = tmp_path / "gt_synth-test.csv"
    write_pose_csv(csv, _gt_records(synth))
    out = tmp_path / "scores.json"
    assert main(["bop", "evaluate", "--dataset", str(synth), "--results", str(csv), "--out", str(out)]) == 0
    s = json.loads(out.read_text())
    assert s["bop19_average_recall"] == pytest.approx(1.0)
    assert s["bop19_average_recall_vsd"] == pytest.approx(1.0)
    assert "AR_VSD" in capsys.readouterr().out
    assert main(["bop", "evaluate", "--dataset", str(synth), "--results", str(csv), "--task", "detection",
                 "--out", str(out)]) == 0  # fmt: skip
    assert json.loads(out.read_text())["bop24_mAP"] == pytest.approx(1.0)


def test_evaluate_offset_lowers_mssd(synth, tmp_path):
    csv = tmp_path / "shifted_synth-test.csv"
    write_pose_csv(csv, _gt_records(synth, shift_mm=1e4))  # beyond every threshold
    out = tmp_path / "scores.json"
    assert main(["bop", "evaluate", "--dataset", str(synth), "--results", str(csv), "--no-vsd", "--out", str(out)]) == 0
    s = json.loads(out.read_text())
    assert s["bop19_average_recall_mssd"] == 0.0 and s["bop19_average_recall"] is None


def test_evaluate_bad_file_name(synth, tmp_path, capsys):
    csv = tmp_path / "bad_name.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    assert main(["bop", "evaluate", "--dataset", str(synth), "--results", str(csv)]) == 2
    assert "bad_name" in capsys.readouterr().err


def test_evaluate_refuses_another_datasets_results(synth, tmp_path, capsys):
    csv = tmp_path / "gt_lmo-test.csv"
    write_pose_csv(csv, _gt_records(synth))
    assert main(["bop", "evaluate", "--dataset", str(synth), "--results", str(csv), "--no-vsd"]) == 2
    err = capsys.readouterr().err
    assert "'lmo'" in err and "'synth'" in err and "\n" not in err.strip()
    assert not list(tmp_path.glob("*scores*"))


def test_evaluate_warns_when_no_row_is_a_target(synth, tmp_path, capsys, caplog):
    recs = _gt_records(synth)
    for r in recs:
        r["scene_id"] = 99  # no such scene: no row is a target
    csv = tmp_path / "off_synth-test.csv"
    write_pose_csv(csv, recs)
    out = tmp_path / "scores.json"
    with caplog.at_level("WARNING"):
        assert main(["bop", "evaluate", "--dataset", str(synth), "--results", str(csv), "--no-vsd", "--out",
                     str(out)]) == 0  # fmt: skip
    assert "none of its" in caplog.text
    assert json.loads(out.read_text())["bop19_average_recall_mssd"] == 0.0
    out.unlink()
    assert main(["bop", "evaluate", "--dataset", str(synth), "--results", str(csv), "--no-vsd", "--out", str(out),
                 "--strict"]) == 2  # fmt: skip
    assert "--strict" in capsys.readouterr().err and not out.exists()
