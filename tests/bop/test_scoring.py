import numpy as np

import bop_toolkit_oracle as oracle
from opformer_mf.bop.scoring import (
    MatchInput,
    detection_scores,
    interpolated_ap,
    localization_scores,
    match_greedy,
    mean_ap,
    rank_in_group,
)


def _mi(gt_group, gt_obj, est_group, est_obj, score, pairs, valid=None, visib=None):
    gt_group = np.asarray(gt_group)
    return MatchInput(gt_group, np.asarray(gt_obj),
                      np.ones(len(gt_group), bool) if valid is None else np.asarray(valid),
                      np.ones(len(gt_group)) if visib is None else np.asarray(visib, float), np.asarray(est_group),
                      np.asarray(est_obj), np.asarray(score, float), np.asarray([p[0] for p in pairs]),
                      np.asarray([p[1] for p in pairs]))


def test_greedy_matching_by_score_then_lowest_error():
    # One image/object group, 2 estimates x 2 GTs. est0 (score .9) errors [.10, .05], est1 (score .5) [.02, .50]
    m = _mi([0, 0], [1, 1], [0, 0], [1, 1], [0.9, 0.5], [(0, 0), (0, 1), (1, 0), (1, 1)])
    err = np.array([0.10, 0.05, 0.02, 0.50])
    gt_m, est_m = match_greedy(m, err, np.array([0.2, 0.03, 0.05]))
    assert gt_m[:, 0].tolist() == [1, 0] and est_m[:, 0].tolist() == [1, 0]  # est0 -> GT1, est1 -> GT0
    assert gt_m[:, 1].tolist() == [1, -1] and est_m[:, 1].tolist() == [-1, 0]  # .05 >= .03: est0 unmatched
    assert gt_m[:, 2].tolist() == [1, -1]  # error == threshold is not a match (strict <)


def test_ties_pick_lowest_gt_and_invalid_gts_are_skipped():
    m = _mi([0, 0, 0], [1, 1, 1], [0], [1], [1.0], [(0, 0), (0, 1), (0, 2)])
    gt_m, _ = match_greedy(m, np.array([0.3, 0.1, 0.1]), np.array([0.5]))
    assert gt_m[:, 0].tolist() == [-1, 0, -1]
    m.gt_valid = np.array([True, False, True])
    gt_m, _ = match_greedy(m, np.array([0.3, 0.1, 0.1]), np.array([0.5]))
    assert gt_m[:, 0].tolist() == [-1, -1, 0]


def test_equal_scores_keep_file_order():
    assert rank_in_group(np.array([0, 0, 1, 0]), np.array([0.5, 0.5, 0.1, 0.7])).tolist() == [1, 2, 0, 0]
    m = _mi([0], [1], [0, 0], [1, 1], [0.5, 0.5], [(0, 0), (1, 0)])
    gt_m, est_m = match_greedy(m, np.array([0.2, 0.1]), np.array([0.3]))
    assert est_m[:, 0].tolist() == [0, -1]  # the first of two equally scored estimates wins


def test_greedy_matches_oracle_on_random_groups(rng):
    for _ in range(30):
        n_gt, n_est = int(rng.integers(1, 5)), int(rng.integers(1, 6))
        err = rng.uniform(0, 1, (n_est, n_gt))
        err[rng.random((n_est, n_gt)) < 0.2] = np.inf
        score = np.round(rng.uniform(0, 1, n_est), 1)  # ties on purpose
        valid = rng.random(n_gt) < 0.8
        pairs = [(e, g) for e in range(n_est) for g in range(n_gt)]
        m = _mi(np.zeros(n_gt, int), np.ones(n_gt, int), np.zeros(n_est, int), np.ones(n_est, int), score, pairs, valid)
        ths = np.array([0.2, 0.5, 0.8])
        gt_m, _ = match_greedy(m, err.reshape(-1), ths)
        for j, th in enumerate(ths):
            errs = [{"est_id": e, "score": score[e], "errors": {g: err[e, g] for g in range(n_gt)}}
                    for e in range(n_est)]
            ref = {mt["gt_id"]: mt["est_id"] for mt in oracle.match_poses(errs, th, list(valid))}
            assert {g: int(e) for g, e in enumerate(gt_m[:, j]) if e >= 0} == ref


def test_recall_and_ar_are_exact_fractions():
    # 4 valid GTs of object 1 (4 images), 1 invalid GT; per-pair errors; thresholds .1, .2, .3
    m = _mi([0, 1, 2, 3, 4], [1, 1, 1, 1, 2], [0, 1, 2, 3], [1, 1, 1, 1], [1, 1, 1, 1],
            [(0, 0), (1, 1), (2, 2), (3, 3)], valid=[True, True, True, True, False])
    err = np.array([0.05, 0.15, 0.25, 0.9])
    gt_m, _ = match_greedy(m, err, np.array([0.1, 0.2, 0.3]))
    sc = localization_scores(m, gt_m, [1, 2])
    assert sc.recall.tolist() == [1 / 4, 2 / 4, 3 / 4]
    assert float(np.mean(sc.recall)) == (1 / 4 + 2 / 4 + 3 / 4) / 3
    assert sc.n_targets == 4 and sc.obj_targets == {1: 4, 2: 0}
    assert sc.obj_recall[2].tolist() == [0.0, 0.0, 0.0]


def test_ap_equals_hand_computed_101_point_interpolation():
    # Ranked detections TP, FP, TP for 4 GTs: (rec, pre) = (.25, 1), (.25, .5), (.5, 2/3).
    rec = np.array([0.25, 0.25, 0.5])
    pre = np.array([1.0, 0.5, 2 / 3])
    expected = (26 * 1.0 + 25 * (2 / 3)) / 101  # r = 0..0.25 -> 1; r = 0.26..0.50 -> 2/3; r > 0.5 -> 0
    assert abs(interpolated_ap(rec, pre) - expected) < 1e-12
    assert abs(oracle.calc_ap(rec, pre) - expected) < 1e-12
    assert interpolated_ap(np.array([]), np.array([])) == 0.0


def test_ap_matches_calc_ap_on_random_curves(rng):
    for _ in range(50):
        n = int(rng.integers(1, 30))
        n_gt = int(rng.integers(1, 20))
        tp = rng.random(n) < 0.6
        tpc = np.minimum(np.cumsum(tp), n_gt)
        rec = tpc / float(n_gt)
        pre = tpc / np.arange(1, n + 1)
        assert abs(interpolated_ap(rec, pre) - oracle.calc_ap(rec, pre)) < 1e-12


def test_detection_ignores_low_visibility_gt_and_its_match():
    # Object 1: GT0 visible (image 0), GT1 visib .05 (image 1). Estimates: e0 (score .9) -> GT0 (TP),
    # e1 (.8) -> GT1 (ignored), e2 (.7) unmatched (FP) in image 0.
    m = _mi([0, 1], [1, 1], [0, 1, 0], [1, 1, 1], [0.9, 0.8, 0.7], [(0, 0), (1, 1), (2, 0)], visib=[0.5, 0.05])
    err = np.array([0.01, 0.01, 0.02])
    _, est_m = match_greedy(m, err, np.array([0.1]))
    assert est_m[:, 0].tolist() == [0, 1, -1]
    sc = detection_scores(m, est_m, np.arange(3), [1], 0.1)
    assert sc.obj_targets == {1: 1}
    # Kept: TP (rec 1, pre 1), FP (rec 1, pre .5) -> AP 1. Counting e1 as a FP instead would not change AP here,
    # so also check a case where it would: put the ignored estimate first.
    assert sc.obj_ap[1].tolist() == [1.0]
    m.est_score = np.array([0.8, 0.9, 0.7])
    sc = detection_scores(m, est_m, np.arange(3), [1], 0.1)
    assert sc.obj_ap[1].tolist() == [1.0]  # would be 0.5 if the match to the ignored GT counted as a FP
    m.gt_visib = np.array([0.5, 0.5])  # now GT1 counts: TP, TP at ranks 1, 2 of 3
    sc = detection_scores(m, est_m, np.arange(3), [1], 0.1)
    assert sc.obj_targets == {1: 2} and sc.obj_ap[1].tolist() == [1.0]
    m.gt_visib = np.array([0.5, 0.05])
    m.est_score = np.array([0.7, 0.8, 0.9])  # FP first: (rec 0, pre 0), then TP (rec 1, pre .5)
    sc = detection_scores(m, est_m, np.arange(3), [1], 0.1)
    assert abs(sc.obj_ap[1][0] - 0.5) < 1e-12


def test_mean_ap_skips_objects_without_gt():
    from opformer_mf.bop.scoring import APScores

    s = APScores({1: np.array([0.2, 0.4]), 2: np.array([0.0, 0.0]), 3: np.array([1.0, 1.0])}, {1: 3, 2: 0, 3: 1})
    total, per = mean_ap(s)
    assert set(per) == {1, 3} and abs(per[1] - 0.3) < 1e-12 and per[3] == 1.0
    assert abs(total - 0.65) < 1e-12
