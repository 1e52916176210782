import gzip
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from opformer_mf.files import BopFormatError, JsonError
from opformer_mf.bop.results import (
    CSV_HEADER,
    PoseEstimates,
    counts_to_rle_string,
    make_detection,
    parse_result_filename,
    read_detections_json,
    read_pose_csv,
    result_filename,
    rle_decode,
    rle_encode,
    rle_string_to_counts,
    top_per_image,
    write_detections_json,
    write_pose_csv,
)


def _est(rng, n=6):
    R = Rotation.random(n, random_state=5).as_matrix()
    t = rng.uniform(-200, 900, (n, 3))
    sc = np.array([1, 1, 1, 2, 2, 2])[:n]
    im = np.array([0, 0, 1, 3, 3, 3])[:n]
    time = np.array([0.5, 0.5, 0.25, 1.5, 1.5, 1.5])[:n]
    return PoseEstimates(sc, im, rng.integers(1, 4, n), rng.uniform(0, 1, n), R, t, time)


def test_csv_round_trip_is_exact(tmp_path, rng):
    est = _est(rng)
    p = tmp_path / "mymethod_ycbv-test.csv"
    write_pose_csv(p, est)
    back = read_pose_csv(p)
    assert p.read_text().splitlines()[0] == CSV_HEADER
    for f in ("scene_id", "im_id", "obj_id", "score", "R", "t", "time"):
        assert np.array_equal(getattr(back, f), getattr(est, f)), f


def _write(tmp_path, lines, name="m_ds-test.csv"):
    p = tmp_path / name
    p.write_text("\n".join([CSV_HEADER] + lines) + "\n")
    return p


R_ID = "1 0 0 0 1 0 0 0 1"


def test_malformed_rows_name_the_line(tmp_path):
    p = _write(tmp_path, [f"1,0,2,0.5,{R_ID},0 0 500,0.1", f"1,0,2,0.5,{R_ID},0 0 500"])
    with pytest.raises(BopFormatError, match=r":3: .*7 comma-separated"):
        read_pose_csv(p)
    p = _write(tmp_path, [f"1,x,2,0.5,{R_ID},0 0 500,0.1"])
    with pytest.raises(BopFormatError, match=r":2: bad"):
        read_pose_csv(p)
    p = _write(tmp_path, [f"1,0,2,0.5,1 0 0 0 1 0 0 0,0 0 500,0.1"])
    with pytest.raises(BopFormatError, match=r":2: R has 8 values"):
        read_pose_csv(p)
    p = _write(tmp_path, [f"1,0,2,0.5,{R_ID},0 0 nan,0.1"])
    with pytest.raises(BopFormatError, match=r"non-finite"):
        read_pose_csv(p)


def test_non_rotation_is_rejected(tmp_path):
    p = _write(tmp_path, [f"1,0,2,0.5,1 0 0 0 1 0 0 0 -1,0 0 500,0.1"])  # reflection, det -1
    with pytest.raises(BopFormatError, match="not a rotation"):
        read_pose_csv(p)
    p = _write(tmp_path, [f"1,0,2,0.5,1.1 0 0 0 1 0 0 0 1,0 0 500,0.1"])
    with pytest.raises(BopFormatError, match="not a rotation"):
        read_pose_csv(p)
    # 6-digit rounding of a real rotation is within tolerance.
    R = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    p = _write(tmp_path, [f"1,0,2,0.5,{' '.join(f'{v:.6f}' for v in R.reshape(9))},0 0 500,0.1"])
    assert len(read_pose_csv(p)) == 1


def test_differing_times_within_an_image(tmp_path):
    p = _write(tmp_path, [f"1,0,2,0.5,{R_ID},0 0 500,0.1", f"1,0,3,0.5,{R_ID},0 0 500,0.2"])
    with pytest.raises(BopFormatError, match="running time for scene 1 and image 0"):
        read_pose_csv(p)
    p = _write(tmp_path, [f"1,0,2,0.5,{R_ID},0 0 500,0.1", f"1,0,3,0.5,{R_ID},0 0 500,0.1005"])
    assert len(read_pose_csv(p)) == 2  # the toolkit tolerates 1 ms


def test_header_is_optional(tmp_path):
    p = tmp_path / "m_ds-test.csv"
    p.write_text(f"1,0,2,0.5,{R_ID},0 0 500,0.1\n")
    assert len(read_pose_csv(p)) == 1


def test_file_name_rule(tmp_path, rng):
    r = parse_result_filename("/x/cnos-fastsam_ycbv-test.csv")
    assert (r.method, r.dataset, r.split, r.split_type, r.ext) == ("cnos-fastsam", "ycbv", "test", None, "csv")
    assert parse_result_filename("m_tless-test-primesense.csv").split_type == "primesense"
    assert parse_result_filename("m_lmo-test_16ab01bd.csv").optional_id == "16ab01bd"
    for bad in ("results.csv", "my_method_ycbv-test.csv", "m_ycbv.csv", "m_ycbv-.csv"):
        with pytest.raises(ValueError, match="does not follow"):
            parse_result_filename(bad)
    assert result_filename("opf", "hopev2", "test") == "opf_hopev2-test.csv"
    with pytest.raises(ValueError):
        result_filename("my_method", "ycbv", "test")
    with pytest.raises(ValueError):
        write_pose_csv(tmp_path / "results.csv", _est(rng))
    with pytest.raises(ValueError, match="does not follow"):
        read_pose_csv(tmp_path / "results.csv", check_name=True)


def test_write_refuses_inconsistent_times_and_bad_rotations(tmp_path, rng):
    est = _est(rng)
    est.time[1] = 9.0
    with pytest.raises(ValueError, match="running time"):
        write_pose_csv(tmp_path / "m_ds-test.csv", est)
    est = _est(rng)
    est.R[2] *= 2
    with pytest.raises(ValueError, match="not a rotation"):
        write_pose_csv(tmp_path / "m_ds-test.csv", est)


def test_top_per_image_keeps_toolkit_order(rng):
    est = PoseEstimates(np.array([1, 2, 1, 1, 2]), np.array([0, 0, 0, 0, 0]), np.ones(5), np.array([0.1, 0.9, 0.5, 0.5, 0.2]),
                        np.tile(np.eye(3), (5, 1, 1)), np.zeros((5, 3)), np.zeros(5))
    # image (1, 0) first (first appearance), by score desc with ties in file order, then image (2, 0)
    assert top_per_image(est, 100).tolist() == [2, 3, 0, 1, 4]
    assert top_per_image(est, 2).tolist() == [2, 3, 1, 4]


@pytest.mark.parametrize("shape", [(1, 1), (5, 7), (32, 17), (0, 4)])
def test_rle_round_trip(rng, shape):
    for p in (0.0, 0.3, 1.0):
        m = rng.random(shape) < p
        rle = rle_encode(m)
        assert rle["size"] == list(shape)
        assert sum(rle["counts"]) == m.size
        assert np.array_equal(rle_decode(rle), m)
        assert rle_string_to_counts(counts_to_rle_string(rle["counts"])) == rle["counts"]


def test_rle_is_column_major_and_starts_with_background():
    m = np.zeros((3, 4), bool)
    m[0, 1] = True  # column-major index 3
    assert rle_encode(m)["counts"] == [3, 1, 8]
    m = np.zeros((3, 4), bool)
    m[0, 0] = m[1, 0] = True
    assert rle_encode(m)["counts"] == [0, 2, 10]
    assert rle_decode({"counts": [0, 2, 10], "size": [3, 4]}).tolist() == m.tolist()
    with pytest.raises(BopFormatError, match="sum to"):
        rle_decode({"counts": [3, 1, 7], "size": [3, 4]})


def test_detections_json_round_trip(tmp_path, rng):
    masks = [rng.random((12, 9)) < 0.4 for _ in range(3)]
    dets = [make_detection(1, 0, 5, 0.9, masks[0], time=0.3), make_detection(1, 0, 2, 0.4, masks[1], time=0.3),
            make_detection(2, 7, 5, 0.8, masks[2], time=0.1), make_detection(2, 8, 1, 0.5, bbox=(1, 2, 3, 4))]
    p = tmp_path / "cnos_ycbv-test.json"
    write_detections_json(p, dets)
    raw = json.loads(p.read_text())
    assert set(raw[0]) == {"scene_id", "image_id", "category_id", "score", "bbox", "time", "segmentation"}
    back = read_detections_json(p)
    assert [(d.scene_id, d.im_id, d.obj_id, d.score, d.time) for d in back] == \
        [(d.scene_id, d.im_id, d.obj_id, d.score, d.time) for d in dets]
    for d, m in zip(back[:3], masks):
        assert np.array_equal(d.with_mask().mask, m)
    ys, xs = np.nonzero(masks[0])
    assert tuple(back[0].bbox) == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
    gz = tmp_path / "cnos_ycbv-test.json.gz"
    gz.write_bytes(gzip.compress(p.read_bytes()))
    assert len(read_detections_json(gz)) == 4


def test_detections_json_errors(tmp_path):
    p = tmp_path / "d.json"
    p.write_text(json.dumps([{"scene_id": 1, "image_id": 0, "score": 0.5, "bbox": [0, 0, 1, 1]}]))
    with pytest.raises(BopFormatError, match="entry 0: missing category_id"):
        read_detections_json(p)
    p.write_text(json.dumps([{"scene_id": 1, "image_id": 0, "category_id": 3, "score": 0.5, "bbox": [0, 0, 1, 1],
                              "segmentation": {"counts": [5, 1], "size": [2, 2]}}]))
    with pytest.raises(BopFormatError, match="sum to 6"):
        read_detections_json(p)
    p.write_text("[{]")
    with pytest.raises(JsonError, match="cannot parse"):
        read_detections_json(p)


def test_default_detections_file_wants_exactly_one(tmp_path):
    from opformer_mf.bop.results import default_detections_file

    d = tmp_path / "default_detections"
    with pytest.raises(BopFormatError, match="no default detections"):
        default_detections_file(tmp_path, "ycbv", "test")
    (d / "task1").mkdir(parents=True)
    (d / "task1" / "cnos_ycbv-test.json").write_text("[]")
    (d / "cnos_lmo-test.json").write_text("[]")  # another dataset: not a candidate
    assert default_detections_file(tmp_path, "ycbv", "test").name == "cnos_ycbv-test.json"
    (d / "sam6d_ycbv-test_1.json").write_text("[]")
    with pytest.raises(BopFormatError, match="2 default detection files"):
        default_detections_file(tmp_path, "ycbv", "test")
