"""The BOP evaluation harness on a tiny generated test set: the three methods write valid BOP results that the
toolkit-equivalent scorer reads, and the retrieval baseline's geometry (crop rotation + depth from box size) is
right."""

import numpy as np
import pytest

from opformer_mf.bop.dataset import BopDataset
from opformer_mf.bop.results import default_detections_file, parse_result_filename, read_pose_csv
from opformer_mf.estimator.checkpoint import save_model
from opformer_mf.workflows.evaluation import (
    METHOD_NAMES,
    cad_templates_for_dataset,
    evaluate_methods,
    image_detections,
    load_template_sets,
    retrieval_pose,
)
from opformer_mf.estimator.model import OPFormer
from opformer_mf.estimator.training.loop import model_preset
from opformer_mf.geometry import crop_camera, make_K, rotation_angle_deg
from opformer_mf.synthetic.bop_synth import make_bop_synth, procedural_meshes
from opformer_mf.templates.renderer import Renderer

W, H = 160, 120
TOOLKIT_KEYS = ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
                "bop19_average_recall_mspd", "n_targets", "per_object", "recalls")  # fmt: skip


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalbop")
    ds_dir = root / "synth"
    meshes = procedural_meshes(2, seed=5, texture_size=64)
    make_bop_synth(meshes, ds_dir, n_scenes=1, images_per_scene=2, objects_per_image=2, width=W, height=H,
                   max_instances=1, depth_range_mm=(350.0, 550.0), seed=3, progress=False)  # fmt: skip
    tdirs = cad_templates_for_dataset(ds_dir, root / "tcache", level=0, size=56)
    import torch

    torch.manual_seed(1)  # not the harness's random-init seed (0): the "random" baseline is another network
    weights = save_model(root / "tiny.safetensors", OPFormer(model_preset("tiny", 112)))
    return ds_dir, tdirs, weights, root


def test_template_cache_reused(setup):
    ds_dir, tdirs, _, root = setup
    assert sorted(tdirs) == [1, 2]
    stamp = {o: (d / "templates.json").stat().st_mtime_ns for o, d in tdirs.items()}
    again = cad_templates_for_dataset(ds_dir, root / "tcache", level=0, size=56)
    assert again == tdirs and all((d / "templates.json").stat().st_mtime_ns == stamp[o] for o, d in again.items())
    ts = load_template_sets(tdirs)
    assert [len(t) for t, _ in ts] == [12, 12] and ts[0][0].size == (56, 56)
    assert all(len(t.source["model_sha256"]) == 16 for t, _ in ts)  # the cache key


@pytest.mark.parametrize("detections", ["gt", "default"])
def test_all_methods_write_valid_bop_results(setup, tmp_path, detections):
    ds_dir, tdirs, weights, _ = setup
    res = evaluate_methods(ds_dir, tdirs, weights, ("model", "retrieval", "random"), detections=detections,
                           out_dir=tmp_path, device="cpu")  # fmt: skip
    assert set(res) == {"model", "retrieval", "random"}
    for m, r in res.items():
        name = parse_result_filename(r["result_csv"])
        assert (name.method, name.dataset, name.split) == (METHOD_NAMES[m], "synth", "test")
        assert "_" not in name.method
        est = read_pose_csv(r["result_csv"])  # the reader checks rotations, ids and per-image times
        assert np.isfinite(est.t).all() and (est.t[:, 2] > 0).all()
        for k in TOOLKIT_KEYS:
            assert k in r, (m, k)
        assert r["n_targets"] > 0 and 0.0 <= r["bop19_average_recall"] <= 1.0
        assert (tmp_path / (name.result_name + ".scores.json")).is_file()
    a, b = read_pose_csv(res["model"]["result_csv"]), read_pose_csv(res["random"]["result_csv"])
    assert len(a) != len(b) or not np.allclose(np.c_[a.R.reshape(-1, 9), a.t], np.c_[b.R.reshape(-1, 9), b.t])
    # Retrieval gives a pose for every detection that reached the voting, so at least one per GT target here.
    est = read_pose_csv(res["retrieval"]["result_csv"])
    if detections == "gt":
        assert len(est) == res["retrieval"]["n_targets"]
    else:
        assert len(est) >= 1


def test_retrieval_translation_close_to_gt_depth(setup, tmp_path):
    """With GT boxes, whatever template wins the vote, depth from the box size is within ~15 % of GT (median) and
    the centre lies on the right ray: a check of the crop camera and size-ratio geometry."""
    ds_dir, tdirs, weights, _ = setup
    res = evaluate_methods(ds_dir, tdirs, weights, ("retrieval",), detections="gt", out_dir=tmp_path, device="cpu",
                           use_vsd=False)  # fmt: skip
    est = read_pose_csv(res["retrieval"]["result_csv"])
    ds = BopDataset(ds_dir)
    rel, ang = [], []
    for k in range(len(est)):
        rec = ds.scene("test", int(est.scene_id[k])).image(int(est.im_id[k]))
        gts = [(g, i) for g, i in zip(rec.gts, rec.gt_infos) if g.obj_id == est.obj_id[k]]
        assert len(gts) == 1
        g, info = gts[0]
        if info.visib_fract < 0.9:  # an occluded box is smaller than the object: depth would be biased far
            continue
        rel.append(abs(est.t[k, 2] - g.t[2]) / g.t[2])
        cos = est.t[k] @ g.t / (np.linalg.norm(est.t[k]) * np.linalg.norm(g.t))
        ang.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    assert len(rel) >= 1
    assert np.median(rel) < 0.15, rel
    assert max(ang) < 4.0, ang  # the box centre is near the projected object centre


def test_retrieval_exact_when_test_pose_is_a_template_pose(setup):
    """Oracle case: the object shown exactly as template v, but off the optical axis. Retrieval of v must give its
    rotation back up to the box-centre offset (a few degrees), much better than the template's raw rotation (which
    ignores the crop rotation) or a neighbouring template; the depth is within a few percent."""
    ds_dir, tdirs, _, _ = setup
    (ts, _), *_ = load_template_sets({1: tdirs[1]})
    K = make_K(300.0, 300.0, 159.5, 119.5)
    v = 3
    R_v = ts.poses[v, :3, :3]
    c = ts.frame.center
    # Crop rotation for a ray towards pixel (60, 40): build it as crop_camera does, from a dummy box there.
    ray_crop = crop_camera(K, np.array([50.0, 30.0, 21.0, 21.0]), size=112)
    Rc = ray_crop.R_crop_from_cam
    z = 900.0
    T_gt = np.eye(4)
    T_gt[:3, :3] = Rc.T @ R_v
    T_gt[:3, 3] = Rc.T @ (np.array([0.0, 0.0, z]) - R_v @ c)
    from opformer_mf.templates.mesh import load_mesh

    mesh = load_mesh(BopDataset(ds_dir).model_path(1, eval=False))
    with Renderer(W * 2, H * 2) as r:
        depth = r.render_depth(mesh, make_K(300.0, 300.0, 159.5, 119.5), T_gt[None])[0]
    vv, uu = np.nonzero(depth > 0)
    assert len(uu) and uu.min() > 0 and vv.min() > 0
    box = [float(uu.min()), float(vv.min()), float(uu.max() - uu.min() + 1), float(vv.max() - vv.min() + 1)]
    T = retrieval_pose(ts, v, K, box, crop_size=112)
    err_v = rotation_angle_deg(T[:3, :3], T_gt[:3, :3])
    naive = rotation_angle_deg(R_v, T_gt[:3, :3])
    nb = ts.neighbours[v][0]
    err_nb = rotation_angle_deg(retrieval_pose(ts, nb, K, box, crop_size=112)[:3, :3], T_gt[:3, :3])
    assert naive > 15.0  # the test is off-axis enough to need the crop rotation
    assert err_v < 3.0 and err_v < naive / 4 and err_v < err_nb / 4, (err_v, naive, err_nb)
    assert abs(T[2, 3] - T_gt[2, 3]) / T_gt[2, 3] < 0.05
    assert np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) < 0.05 * z


def test_gt_and_default_detections(setup):
    ds_dir, _, _, _ = setup
    ds = BopDataset(ds_dir)
    assert default_detections_file(ds.root, "synth", "test").name == "gtjitter_synth-test.json"
    rec = ds.scene("test", 0).image(0)
    dets = image_detections(rec, "gt")
    assert len(dets) == sum(i.px_count_visib > 0 for i in rec.gt_infos)
    for d in dets:
        assert d.mask.shape == (H, W) and d.mask.any() and len(d.bbox) == 4
    with pytest.raises(ValueError, match="detections"):
        image_detections(rec, "oracle")


def test_cli_table_and_json(setup, tmp_path, capsys):
    import importlib.util
    import json
    from pathlib import Path

    ds_dir, _, weights, root = setup
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "eval_bop.py"
    spec = importlib.util.spec_from_file_location("eval_bop", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "out"
    rc = mod.main(["--dataset", str(ds_dir), "--weights", str(weights), "--level", "0", "--template-size", "56",
                   "--templates", "cad", "--detections", "both", "--methods", "model,retrieval", "--no-vsd",
                   "--device", "cpu", "--template-cache", str(root / "tcache"), "--out", str(out)])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "retrieval  default  cad" in text and "VSD skipped" in text
    res = json.loads((out / "eval_bop.json").read_text())
    assert [(r["method"], r["detections"]) for r in res["rows"]] == [
        ("model", "gt"), ("retrieval", "gt"), ("model", "default"), ("retrieval", "default")]
    for r in res["rows"]:
        assert r["AR_VSD"] is None and 0.0 <= r["AR"] <= 1.0 and Path(r["result_csv"]).is_file()
        assert Path(r["result_csv"]).parent == out / "cad" / r["detections"]
    assert res["complete"] is True
    # A rerun with the same settings reuses every finished pass (an interrupted evaluation resumes) and scores the same.
    rc = mod.main(["--dataset", str(ds_dir), "--weights", str(weights), "--level", "0", "--template-size", "56",
                   "--templates", "cad", "--detections", "both", "--methods", "model,retrieval", "--no-vsd",
                   "--device", "cpu", "--template-cache", str(root / "tcache"), "--out", str(out)])  # fmt: skip
    assert rc == 0
    assert capsys.readouterr().out.count("reused") == 2
    again = json.loads((out / "eval_bop.json").read_text())
    assert [r["AR"] for r in again["rows"]] == [r["AR"] for r in res["rows"]]


def test_eval_bop_set_reads_nested_fields_by_type():
    """eval_bop --set FIELD=VALUE: nested fields by dots, values read as the field's type, bad ones one clear error."""
    import importlib.util
    from pathlib import Path

    from opformer_mf.estimator.pipeline import EstimatorConfig

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "eval_bop.py"
    spec = importlib.util.spec_from_file_location("eval_bop", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cfg = EstimatorConfig()
    for s in ("crop_pad=1.4", "match.threshold=0.1", "match.use_neighbours=false", "match.min_matches=64",
              "pnp.reprojection_error=20", "classic.feature=orb", "template_size=none"):
        cfg = mod._with_setting(cfg, s)
    assert cfg.crop_pad == 1.4 and cfg.match.threshold == 0.1 and cfg.match.use_neighbours is False
    assert cfg.match.min_matches == 64 and cfg.pnp.reprojection_error == 20.0 and cfg.classic.feature == "orb"
    assert cfg.template_size is None and EstimatorConfig().match.threshold != 0.1  # copies: the default is untouched
    for bad, msg in (("nope=1", "FIELD one of"), ("crop_pad", "FIELD=VALUE"), ("crop_pad.x=1", "no sub-fields"),
                     ("match.threshold=high", "float"), ("match.use_neighbours=maybe", "true or false"),
                     ("match.threshold=2", "threshold")):
        with pytest.raises(ValueError, match=msg):
            mod._with_setting(cfg, bad)
    with pytest.raises(SystemExit):  # the CLI: an argparse error, before any work
        mod.main(["--dataset", "x", "--weights", "w", "--out", "o", "--set", "nope=1"])


def test_nerf_templates_are_made_once_per_model(setup, tmp_path, monkeypatch):
    """A second call finds the complete NeRF TemplateSets of the same models and onboards nothing again."""
    import opformer_mf.workflows.onboard as onboard
    from opformer_mf.workflows.evaluation import nerf_templates_for_dataset

    ds_dir, _, _, _ = setup
    kw = dict(level=0, size=32, obj_ids=[1], preset="tiny", device="cpu", capture_size=48, n_views=12, steps=150)
    first = nerf_templates_for_dataset(ds_dir, tmp_path / "nerf", **kw)
    assert first[1].is_dir()

    def fail(*a, **k):
        raise AssertionError("onboarded again")

    monkeypatch.setattr(onboard, "onboard_views", fail)
    assert nerf_templates_for_dataset(ds_dir, tmp_path / "nerf", **kw) == first
