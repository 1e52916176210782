import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import bop_toolkit_oracle as oracle
from bop_test_utils import gt_records
from opformer_mf.bop.analytic import SphereRenderer
from opformer_mf.bop.dataset import BopDataset
from opformer_mf.bop.errors import mspd as our_mspd
from opformer_mf.bop.errors import prepare_model
from opformer_mf.bop.evaluate import CORRECT_TH_MSPD, EvalOptions, evaluate, format_table
from opformer_mf.files import BopFormatError, read_json as load_json
from opformer_mf.bop.results import PoseEstimates, write_pose_csv


def _csv(tmp_path, recs, name="opf_spheres-test.csv"):
    p = tmp_path / name
    write_pose_csv(p, PoseEstimates.from_records(recs))
    return p


def _ren(world):
    return SphereRenderer(world.radii)


def test_gt_as_estimates_scores_one(sphere_world, tmp_path):
    p = _csv(tmp_path, gt_records(sphere_world))
    r19 = evaluate(sphere_world.root, "test", p, "bop19", True, _ren(sphere_world), tmp_path / "s19.json")
    for k in ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
              "bop19_average_recall_mspd"):
        assert r19[k] == 1.0, k
    assert r19["bop19_average_time_per_image"] == 0.25
    assert all(v["ar"] == 1.0 for v in r19["per_object"].values()) and set(r19["per_object"]) == {"1", "2", "3", "4"}
    assert load_json(tmp_path / "s19.json")["bop19_average_recall"] == 1.0
    r24 = evaluate(sphere_world.root, "test", p, "bop24")
    for k in ("bop24_mAP", "bop24_mAP_mssd", "bop24_mAP_mspd", "bop24_mAP_mssd_mm"):
        assert r24[k] == 1.0, k
    table = format_table(r19)
    assert "100.00" in table and "AR_VSD" in table and "\n     3 " in table
    assert "AP_MSSD" in format_table(r24)


def test_constructed_recall_fractions(sphere_world, tmp_path):
    """Shift 1 of the N target estimates sideways by 0.12 x diameter: AR_MSSD is an exact fraction."""
    ds = BopDataset(sphere_world.root)
    targets = ds.targets_bop19()
    recs = gt_records(sphere_world)
    key = {(r["scene_id"], r["im_id"], r["obj_id"]): r for r in recs}
    first = targets[0]
    r = key[(first.scene_id, first.im_id, first.obj_id)]
    assert first.inst_count == 1
    diam = ds.models_info()[first.obj_id].diameter
    t_gt = r["t"].copy()
    r["t"] = r["t"] + np.array([0.12 * diam, 0.0, 0.0])
    n = sum(t.inst_count for t in targets)
    res = evaluate(sphere_world.root, "test", _csv(tmp_path, recs), "bop19", use_vsd=False)
    assert res["n_targets"] == n
    assert res["recalls"]["mssd"] == pytest.approx([(n - 1) / n] * 2 + [1.0] * 8, abs=1e-15)
    assert res["bop19_average_recall_mssd"] == pytest.approx((2 * (n - 1) / n + 8) / 10, abs=1e-15)
    # MSPD of the shifted estimate, from the error function; recall is (n-1)/n below it and 1 above.
    m = prepare_model(first.obj_id, ds.model(first.obj_id).vertices, ds.models_info()[first.obj_id])
    K = ds.scene("test", first.scene_id).cameras[first.im_id].K
    e = our_mspd(r["R"], r["t"], r["R"], t_gt, K, m) * 640.0 / sphere_world.width
    expected = np.mean([1.0 if e < th else (n - 1) / n for th in CORRECT_TH_MSPD])
    assert res["bop19_average_recall_mspd"] == pytest.approx(expected, abs=1e-15)
    # The toolkit scales MSPD by 640 / image width: scoring as if the images were 640 px wide changes the factor
    # from 3.2 to 1 for every pair (the GT estimates stay at 0 px).
    e640 = e * sphere_world.width / 640.0
    res640 = evaluate(sphere_world.root, "test", _csv(tmp_path, recs), "bop19", use_vsd=False,
                      options=EvalOptions(im_width=640))
    expected640 = np.mean([1.0 if e640 < th else (n - 1) / n for th in CORRECT_TH_MSPD])
    assert res640["bop19_average_recall_mspd"] == pytest.approx(expected640, abs=1e-15)
    assert expected640 != expected
    assert res["bop19_average_recall"] is None and res["bop19_average_recall_vsd"] is None
    assert res["bop19_average_recall_mssd_mspd"] == pytest.approx((res["bop19_average_recall_mssd"] +
                                                                   res["bop19_average_recall_mspd"]) / 2)


def test_estimates_for_absent_objects_are_ignored(sphere_world, tmp_path, caplog):
    recs = gt_records(sphere_world)
    base19 = evaluate(sphere_world.root, "test", _csv(tmp_path, recs), "bop19", use_vsd=False)
    base24 = evaluate(sphere_world.root, "test", _csv(tmp_path, recs), "bop24")
    s, im = 1, 0
    absent = sorted(set(sphere_world.radii) - {g.obj_id for g in sphere_world.scene_gt[s][im]})
    assert absent, "fixture should leave an object out of image (1, 0)"
    extra = [dict(scene_id=s, im_id=im, obj_id=absent[0], score=0.99, R=np.eye(3), t=np.array([0, 0, 700.0]),
                  time=0.25),
             dict(scene_id=s, im_id=im, obj_id=99, score=0.99, R=np.eye(3), t=np.array([0, 0, 700.0]), time=0.25)]
    with caplog.at_level(logging.WARNING, logger="opformer_mf.bop.evaluate"):
        r19 = evaluate(sphere_world.root, "test", _csv(tmp_path, recs + extra), "bop19", use_vsd=False)
    assert "99" in caplog.text  # unknown object id: logged and skipped
    r24 = evaluate(sphere_world.root, "test", _csv(tmp_path, recs + extra), "bop24")
    assert r19["bop19_average_recall_mssd"] == base19["bop19_average_recall_mssd"] == 1.0
    assert r24["bop24_mAP"] == base24["bop24_mAP"] == 1.0
    assert r24["n_estimates_evaluated"] == base24["n_estimates_evaluated"]


def test_detection_ignores_low_visibility_gts(sphere_world, tmp_path):
    low = [(s, im, gi) for s, ims in sphere_world.scene_gt_info.items() for im, infos in ims.items()
           for gi, inf in enumerate(infos) if inf.visib_fract < 0.1]
    assert low, "fixture should contain a hidden instance"
    recs = gt_records(sphere_world)
    is_low = {(s, im, sphere_world.scene_gt[s][im][gi].obj_id) for s, im, gi in low}
    without = [r for r in recs if (r["scene_id"], r["im_id"], r["obj_id"]) not in is_low]
    r_with = evaluate(sphere_world.root, "test", _csv(tmp_path, recs), "bop24")
    r_without = evaluate(sphere_world.root, "test", _csv(tmp_path, without), "bop24")
    # Missing a hidden GT costs nothing, and detecting it earns nothing: both are perfect.
    assert r_with["bop24_mAP"] == r_without["bop24_mAP"] == 1.0
    assert r_with["n_gt_visible"] == r_with["n_gt"] - len(low)
    # Control: the same estimates scored with visib_gt_min=0 semantics would not be perfect without them.
    # (BOP19 uses the inst_count most visible GTs instead, so the hidden ones are not targets there either.)
    r19 = evaluate(sphere_world.root, "test", _csv(tmp_path, without), "bop19", use_vsd=False)
    assert r19["bop19_average_recall_mssd"] == 1.0


def test_false_positive_lowers_ap_by_hand_computed_amount(sphere_world, tmp_path):
    recs = gt_records(sphere_world)
    # The GT estimates all have score 1; add one wrong estimate of object 3 with a higher score in an image where
    # object 3 is visible. AP for object 3 = FP first: precision at full recall = n/(n+1) for every recall point
    # except r = 0 ... all points get max precision over rec >= r = n / (n + 1) (the first point has rec 0).
    vis = [(s, im, g) for s, ims in sphere_world.scene_gt.items() for im, gts in ims.items()
           for gi, g in enumerate(gts) if g.obj_id == 3 and sphere_world.scene_gt_info[s][im][gi].visib_fract >= 0.1]
    s, im, g = vis[0]
    fp = dict(scene_id=s, im_id=im, obj_id=3, score=2.0, R=g.R, t=g.t + np.array([0, 0, 500.0]), time=0.25)
    r = evaluate(sphere_world.root, "test", _csv(tmp_path, recs + [fp]), "bop24")
    n = r["per_object"]["3"]["n_gt"]
    # points: (0, 0), then (k/n, k/(k+1)) for k = 1..n: interpolated precision at recall r is max over k >= ceil(r n)
    # of k/(k+1) = n/(n+1) for every r > 0, and also for r = 0.
    assert r["per_object"]["3"]["ap_mssd"] == pytest.approx(n / (n + 1), abs=1e-12)
    assert r["per_object"]["1"]["ap_mssd"] == 1.0


def _noisy_estimates(world, rng):
    recs = []
    for s, ims in world.scene_gt.items():
        for im, gts in ims.items():
            for g in gts:
                if rng.random() < 0.85:
                    R = Rotation.from_rotvec(rng.normal(0, 0.15, 3)).as_matrix() @ g.R
                    t = g.t + rng.normal(0, [4.0, 4.0, 12.0])
                    recs.append(dict(scene_id=s, im_id=im, obj_id=g.obj_id, score=float(np.round(rng.random(), 1)),
                                     R=R, t=t))
                if rng.random() < 0.3:  # duplicate with another score
                    recs.append(dict(scene_id=s, im_id=im, obj_id=g.obj_id, score=float(np.round(rng.random(), 1)),
                                     R=g.R, t=g.t + rng.normal(0, 8.0, 3)))
            for _ in range(int(rng.integers(0, 3))):  # false positives, possibly of absent objects
                o = int(rng.choice(sorted(world.radii)))
                recs.append(dict(scene_id=s, im_id=im, obj_id=o, score=float(np.round(rng.random(), 1)),
                                 R=Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(),
                                 t=np.array([rng.uniform(-80, 80), rng.uniform(-60, 60), rng.uniform(600, 1000)])))
    t_im = {}
    for r in recs:
        r["time"] = t_im.setdefault((r["scene_id"], r["im_id"]), float(rng.uniform(0.1, 1.0)))
    return recs


def _oracle_inputs(world, task):
    ds = BopDataset(world.root)
    tfile = "test_targets_bop19.json" if task == "bop19" else "test_targets_bop24.json"
    targets = load_json(world.root / tfile)
    sg, si, sk, depth = {}, {}, {}, {}
    for s in ds.scene_ids("test"):
        sc = ds.scene("test", s)
        sg[s] = {im: [{"obj_id": g.obj_id, "R": g.R, "t": g.t} for g in gts] for im, gts in sc.gts.items()}
        si[s] = {im: [{"visib_fract": i.visib_fract} for i in infos] for im, infos in sc.gt_infos.items()}
        sk[s] = {im: c.K for im, c in sc.cameras.items()}
        depth[s] = {im: sc.image(im).load_depth() for im in sc.im_ids}
    raw_info = {int(k): v for k, v in load_json(world.root / "models_eval" / "models_info.json").items()}
    pts = {o: ds.model(o).vertices for o in raw_info}
    return targets, sg, si, sk, raw_info, pts, depth


@pytest.mark.parametrize("task", ["bop19", "bop24"])
@pytest.mark.parametrize("world_name", ["sphere_world", "sphere_world_multi"])
def test_matches_the_toolkit_oracle_on_noisy_estimates(request, tmp_path, task, world_name):
    sphere_world = request.getfixturevalue(world_name)
    if world_name == "sphere_world_multi":
        assert max(t["inst_count"] for t in load_json(sphere_world.root / "test_targets_bop19.json")) > 1
    rng = np.random.default_rng(7 if task == "bop19" else 8)
    recs = _noisy_estimates(sphere_world, rng)
    p = _csv(tmp_path, recs)
    ren = _ren(sphere_world)
    ours = evaluate(sphere_world.root, "test", p, task, use_vsd=(task == "bop19"), depth_renderer=ren)
    targets, sg, si, sk, infos, pts, depth = _oracle_inputs(sphere_world, task)
    est = [dict(r, R=np.asarray(r["R"]), t=np.asarray(r["t"])) for r in recs]
    ref = oracle.evaluate(task, targets, sg, si, sk, est, infos, pts, sphere_world.width, depth,
                          ren if task == "bop19" else None)
    if task == "bop19":
        for k in ("vsd", "mssd", "mspd"):
            assert ours[f"bop19_average_recall_{k}"] == pytest.approx(ref[k], abs=1e-12), k
            for o, row in ours["per_object"].items():
                assert row[f"ar_{k}"] == pytest.approx(ref[k + "_obj"][int(o)], abs=1e-12)
        assert 0.05 < ours["bop19_average_recall"] < 0.95  # a non-trivial case
    else:
        for k in ("mssd", "mspd", "mssd_mm"):
            assert ours[f"bop24_mAP_{k}"] == pytest.approx(ref[k], abs=1e-12), k
            per_object = {int(o): row[f"ap_{k}"] for o, row in ours["per_object"].items()}
            assert per_object == pytest.approx(ref[k + "_obj"], abs=1e-12)
        assert 0.05 < ours["bop24_mAP"] < 0.95


def test_bad_inputs(sphere_world, tmp_path):
    recs = gt_records(sphere_world)
    p = _csv(tmp_path, recs)
    with pytest.raises(ValueError, match="does not follow"):
        evaluate(sphere_world.root, "test", _csv(tmp_path, recs, "results.csv"), "bop19", use_vsd=False)
    with pytest.raises(ValueError, match="split 'test' but split 'val'"):
        evaluate(sphere_world.root, "val", p, "bop19", use_vsd=False)
    with pytest.raises(ValueError, match="depth_renderer"):
        evaluate(sphere_world.root, "test", p, "bop19", use_vsd=True)
    with pytest.raises(ValueError, match="unknown task"):
        evaluate(sphere_world.root, "test", p, "bop42")
    with pytest.raises(FileNotFoundError, match="test_targets_bop19_missing.json"):
        evaluate(sphere_world.root, "test", p, "bop19", use_vsd=False,
                 options=EvalOptions(targets_filename="test_targets_bop19_missing.json"))
    lines = p.read_text().splitlines()
    head, row = lines[0], lines[1].split(",")
    row2 = list(row)
    row2[2] = "3" if row[2] != "3" else "1"
    row2[6] = str(float(row[6]) + 1.0)  # same image, different time
    bad = tmp_path / "bad_spheres-test.csv"
    bad.write_text("\n".join([head, ",".join(row), ",".join(row2)]) + "\n")
    with pytest.raises(BopFormatError, match="running time"):
        evaluate(sphere_world.root, "test", bad, "bop19", use_vsd=False)
