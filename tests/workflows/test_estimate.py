"""`opformer-mf estimate` end to end with a tiny model file: inputs parsed, poses JSON and overlay written."""

import json

import numpy as np
import pytest

from opformer_mf.cli import main
from opformer_mf.estimator.checkpoint import save_model
from opformer_mf.estimator.model import OPFormer
from opformer_mf.estimator.build import SHIPPED_WEIGHTS
from opformer_mf.workflows.estimate import parse_K
from opformer_mf.estimator.training.loop import model_preset
from opformer_mf.files import write_png
from opformer_mf.geometry import look_at, make_K
from opformer_mf.templates.cad import templates_from_mesh
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.templates.renderer import Renderer


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("est")
    mesh = make_textured_object(seed=2)
    ts = templates_from_mesh(mesh, obj_id=3, level=0, size=112, progress=False)
    ts.save(d / "tpl")
    K = make_K(300.0, 300.0, 159.5, 119.5)
    T = look_at([0, -500, 250], [0, 0, 0])
    out = Renderer(320, 240).render(mesh, K, T[None])
    write_png(d / "img.png", out.rgb[0])
    v, u = np.nonzero(out.mask[0])
    box = [u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1]
    torch_model = OPFormer(model_preset("tiny", 112))
    save_model(d / "tiny.safetensors", torch_model, {"trained_on": "nothing (test)"})
    return d, K, box


def test_estimate_cli_writes_poses_and_overlay(scene, capsys):
    d, K, box = scene
    dets = [{"obj_id": 3, "bbox": [float(v) for v in box]}, {"obj_id": 3, "bbox": [5000, 5000, 10, 10]},
            {"obj_id": 99, "bbox": [float(v) for v in box]}]  # fmt: skip
    (d / "dets.json").write_text(json.dumps(dets))
    out = d / "poses.json"
    argv = ["estimate", "--templates", str(d / "tpl"), "--image", str(d / "img.png"), "--K", "300,300,159.5,119.5",
            "--detections", str(d / "dets.json"), "--out", str(out), "--weights", str(d / "tiny.safetensors"),
            "--device", "cpu"]  # fmt: skip
    assert main(argv) == 1  # detections without a pose: a failure unless allowed
    assert "--allow-failures" in capsys.readouterr().err
    assert main(argv + ["--allow-failures"]) == 0
    res = json.loads(out.read_text())
    assert len(res["poses"]) == 3
    assert not res["poses"][1]["success"] and "outside" in res["poses"][1]["reason"]
    assert not res["poses"][2]["success"]
    assert (d / "poses_overlay.png").is_file()
    assert "poses estimated" in capsys.readouterr().out


def test_estimate_K_from_bop_scene_camera(scene, capsys):
    """--K takes a BOP scene_camera.json as bop synth writes it; --im-id picks the image's camera."""
    d, K, box = scene
    cams = {"0": {"cam_K": [1.0, 0, 0, 0, 1, 0, 0, 0, 1], "depth_scale": 0.1},
            "1": {"cam_K": K.reshape(-1).tolist(), "depth_scale": 0.1}}  # fmt: skip
    (d / "scene_camera.json").write_text(json.dumps(cams))
    out = d / "p_cam.json"
    argv = ["estimate", "--templates", str(d / "tpl"), "--image", str(d / "img.png"), "--K",
            str(d / "scene_camera.json"), "--bbox", ",".join(str(v) for v in box), "--out", str(out), "--weights",
            str(d / "tiny.safetensors"), "--device", "cpu", "--allow-failures"]  # fmt: skip
    assert main(argv) == 2 and "--im-id" in capsys.readouterr().err and not out.exists()
    assert main(argv + ["--im-id", "1"]) == 0
    np.testing.assert_allclose(json.loads(out.read_text())["K"], K)
    assert "loading the model and embedding the templates" in capsys.readouterr().out


def test_estimate_without_shipped_weights_says_what_to_do(scene, capsys):
    d, K, box = scene
    if SHIPPED_WEIGHTS.is_file():
        pytest.skip("a model is shipped")
    rc = main(["estimate", "--templates", str(d / "tpl"), "--image", str(d / "img.png"), "--K", "300,300,159.5,119.5",
               "--bbox", ",".join(str(v) for v in box), "--out", str(d / "p2.json"), "--device", "cpu"])  # fmt: skip
    assert rc == 2 and "--random-init" in capsys.readouterr().err


def test_estimate_defaults_to_the_shipped_model(scene):
    """Without --weights the shipped model runs (its 224 px network gets the 112 px templates resampled)."""
    d, K, box = scene
    if not SHIPPED_WEIGHTS.is_file():
        pytest.skip("no model shipped")
    out = d / "p3.json"
    rc = main(["estimate", "--templates", str(d / "tpl"), "--image", str(d / "img.png"), "--K", "300,300,159.5,119.5",
               "--bbox", ",".join(str(v) for v in box), "--out", str(out), "--device", "cpu"])  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["weights"].endswith(SHIPPED_WEIGHTS.name) and len(res["poses"]) == 1


def test_shipped_model_file_and_card_agree():
    """The model card names the shipped file's SHA-256 and the file is a small-preset model under 15 MB."""
    import hashlib

    from opformer_mf.estimator.checkpoint import read_model_meta

    if not SHIPPED_WEIGHTS.is_file():
        pytest.skip("no model shipped")
    assert SHIPPED_WEIGHTS.stat().st_size < 15e6
    header = read_model_meta(SHIPPED_WEIGHTS)
    assert header["includes_backbone"] and header["meta"]["preset"] == "small"
    card = (SHIPPED_WEIGHTS.parent / "MODEL_CARD.md").read_text()
    assert hashlib.sha256(SHIPPED_WEIGHTS.read_bytes()).hexdigest() in card


def test_parse_K(tmp_path):
    np.testing.assert_allclose(parse_K("1,2,3,4"), make_K(1, 2, 3, 4))
    (tmp_path / "cam.json").write_text(json.dumps({"cam_K": [5, 0, 1, 0, 6, 2, 0, 0, 1]}))
    np.testing.assert_allclose(parse_K(str(tmp_path / "cam.json")), make_K(5, 6, 1, 2))
    with pytest.raises(ValueError, match="NaN"):
        parse_K("nan,1,1,1")


def test_estimate_refines_with_depth_and_reports_bad_depth(scene, tmp_path, capsys):
    """--refine depth: poses JSON records the refinement and a refine overlay is written; a depth of another size
    is one error after the coarse poses are written; --depth without --depth-scale is refused before any work."""
    import trimesh

    from opformer_mf.files import write_png16

    d, K, box = scene
    mesh = make_textured_object(seed=2)
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(tmp_path / "obj.ply")
    T = look_at([0, -500, 250], [0, 0, 0])
    depth = Renderer(320, 240).render(mesh, K, T[None]).depth[0]
    write_png16(tmp_path / "depth.png", np.round(depth / 0.1).astype(np.uint16))
    write_png16(tmp_path / "small.png", np.zeros((10, 10), np.uint16))
    base = ["estimate", "--templates", str(d / "tpl"), "--image", str(d / "img.png"), "--K", "300,300,159.5,119.5",
            "--bbox", ",".join(str(float(v)) for v in box), "--weights", str(d / "tiny.safetensors"),
            "--device", "cpu", "--allow-failures", "--object", str(tmp_path / "obj.ply")]  # fmt: skip
    out = tmp_path / "poses.json"
    assert main(base + ["--out", str(out), "--refine", "depth", "--depth", str(tmp_path / "depth.png")]) == 2
    assert "--depth-scale" in capsys.readouterr().err and not out.exists()
    args = base + ["--out", str(out), "--refine", "depth", "--depth", str(tmp_path / "depth.png"),
                   "--depth-scale", "0.1"]  # fmt: skip
    assert main(args) == 0
    res = json.loads(out.read_text())
    assert res["refine"]["mode"] == "depth" and res["refine"]["requested"] == "depth"
    assert "refine" in res["poses"][0] and (tmp_path / "poses_refine_overlay.png").is_file()
    bad = tmp_path / "bad.json"
    assert main(base + ["--out", str(bad), "--refine", "auto", "--depth", str(tmp_path / "small.png"),
                        "--depth-scale", "0.1"]) == 2  # fmt: skip
    assert "small.png: is 10x10 but the image is 320x240" in capsys.readouterr().err
    res = json.loads(bad.read_text())  # the coarse poses are written all the same
    assert len(res["poses"]) == 1 and "10x10" in res["refine"]["error"]


def test_estimate_matcher_is_passed_and_recorded(scene, tmp_path):
    d, K, box = scene
    out = tmp_path / "poses.json"
    argv = ["estimate", "--templates", str(d / "tpl"), "--image", str(d / "img.png"), "--K", "300,300,159.5,119.5",
            "--bbox", ",".join(str(float(v)) for v in box), "--weights", str(d / "tiny.safetensors"),
            "--device", "cpu", "--allow-failures", "--out", str(out), "--matcher", "classic"]  # fmt: skip
    assert main(argv) == 0
    res = json.loads(out.read_text())
    assert res["matcher"] == "classic"
    assert all(p["matcher"] == "classic" for p in res["poses"] if p["success"])
    with pytest.raises(SystemExit):
        main(argv[:-1] + ["banana"])
