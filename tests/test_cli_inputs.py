"""Bad input is refused before any work, in one line, and a failed or interrupted command leaves nothing behind.

Everything runs in-process through ``cli.main`` on tiny inputs (a 28 px, 12-view TemplateSet; no model is built:
the checks come first).
"""

import json
import os
import signal

import numpy as np
import pytest

from opformer_mf.cli import build_parser, main
from opformer_mf.devices import DeviceError, resolve_device
from opformer_mf.files import write_png
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.templates.cad import templates_from_mesh
from opformer_mf.workflows.estimate import parse_K
from opformer_mf.workflows.outputs import Terminated, output_dir, sigterm_as_interrupt


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip()
    assert err.startswith("opformer-mf: error:") and "\n" not in err, err
    for w in words:
        assert w in err, (w, err)
    return err


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    ts = templates_from_mesh(make_textured_object(seed=1), obj_id=4, level=0, size=28, progress=False)
    ts.save(d / "tpl")
    write_png(d / "img.png", np.zeros((48, 64, 3), np.uint8))
    return d


# ------------------------------------------------------------------------------------------------------------------
# estimate
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bbox, obj, words", [
    ("1,2,3", None, ["--bbox", "four numbers"]),
    ("1,2,3,x", None, ["four numbers"]),
    ("10,10,-5,8", None, ["positive"]),
    ("10,10,0,8", None, ["positive"]),
    ("64,10,5,5", None, ["outside"]),
    ("-20,-20,10,10", None, ["outside"]),
    ("10,10,20,20", "42", ["--obj-id 42", "4"]),
])  # fmt: skip
def test_estimate_bad_box_or_object_exits_nonzero_and_writes_nothing(tiny_set, tmp_path, capsys, bbox, obj, words):
    out = tmp_path / "poses.json"
    argv = ["estimate", "--templates", str(tiny_set / "tpl"), "--image", str(tiny_set / "img.png"),
            "--K", "50,50,31.5,23.5", f"--bbox={bbox}", "--out", str(out), "--random-init", "--device", "cpu"]
    if obj is not None:
        argv += ["--obj-id", obj]
    assert main(argv) == 2
    _one_line_error(capsys, *words)
    assert list(tmp_path.iterdir()) == []


def test_K_from_bop_scene_camera(tmp_path):
    cams = {"0": {"cam_K": [100, 0, 30, 0, 110, 20, 0, 0, 1], "depth_scale": 0.1},
            "3": {"cam_K": [200, 0, 31, 0, 210, 21, 0, 0, 1], "depth_scale": 0.1}}  # fmt: skip
    p = tmp_path / "scene_camera.json"
    p.write_text(json.dumps(cams))
    K = parse_K(str(p), im_id=3)
    assert K[0, 0] == 200 and K[1, 1] == 210 and K[0, 2] == 31 and K.dtype == np.float64
    with pytest.raises(ValueError, match="--im-id"):
        parse_K(str(p))
    with pytest.raises(ValueError, match="no image 7"):
        parse_K(str(p), im_id=7)
    one = tmp_path / "one" / "scene_camera.json"
    one.parent.mkdir()
    one.write_text(json.dumps({"5": cams["0"]}))
    assert parse_K(str(one))[0, 0] == 100  # one image: no --im-id needed


# ------------------------------------------------------------------------------------------------------------------
# --device
# ------------------------------------------------------------------------------------------------------------------
def test_resolve_device():
    import torch

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("banana", "", "mps"):
        with pytest.raises(DeviceError, match="--device"):
            resolve_device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(DeviceError, match="CUDA is not available"):
            resolve_device("cuda")


@pytest.mark.parametrize("device", ["banana", "cuda"])
def test_device_checked_before_any_work(tiny_set, tmp_path, capsys, monkeypatch, device):
    import torch

    if device == "cuda" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    import opformer_mf.templates.cad as cad
    import opformer_mf.workflows.estimate as est

    def no_work(*a, **k):
        raise AssertionError("work started before the device was checked")

    monkeypatch.setattr(cad, "templates_from_mesh", no_work)
    monkeypatch.setattr(est, "estimate_image", no_work)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--device", device, "--no-nerf"]) == 2
    _one_line_error(capsys, "--device")
    assert not out.exists()
    assert main(["estimate", "--templates", str(tiny_set / "tpl"), "--image", str(tiny_set / "img.png"), "--K",
                 "50,50,31.5,23.5", "--bbox", "1,1,5,5", "--out", str(tmp_path / "p.json"), "--device", device]) == 2
    _one_line_error(capsys, "--device")
    assert main(["onboard", "--bop-onboarding", str(tmp_path / "nowhere"), "--out", str(tmp_path / "onb"),
                 "--device", device]) == 2  # fmt: skip
    _one_line_error(capsys, "--device")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_verbose_after_the_subcommand(tmp_path):
    p = build_parser()
    assert p.parse_args(["demo", "-v"]).verbose is True
    assert p.parse_args(["-v", "demo"]).verbose is True
    assert p.parse_args(["demo"]).verbose is False
    assert p.parse_args(["bop", "evaluate", "--dataset", "d", "--results", "r", "-v"]).verbose is True


# ------------------------------------------------------------------------------------------------------------------
# interrupted / failed runs
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("how, rc", [("ctrl-c", 130), ("sigterm", 143)])
def test_interrupted_demo_leaves_no_folder(tmp_path, capsys, monkeypatch, how, rc):
    import opformer_mf.templates.cad as cad

    def interrupted(*a, **k):
        if how == "sigterm":
            os.kill(os.getpid(), signal.SIGTERM)  # the handler raises at the next bytecode
        raise KeyboardInterrupt

    monkeypatch.setattr(cad, "templates_from_mesh", interrupted)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--device", "cpu", "--no-nerf", "--level", "0", "--size", "28"]) == rc
    assert ("terminated" if how == "sigterm" else "interrupted") in capsys.readouterr().err
    assert not out.exists()


def test_sigterm_becomes_an_interrupt_and_the_handler_comes_back():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Terminated):
        with sigterm_as_interrupt():
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler runs between bytecodes
                pass
    assert signal.getsignal(signal.SIGTERM) == before


def test_output_dir_removes_only_what_it_made(tmp_path):
    made = tmp_path / "made"
    with pytest.raises(RuntimeError):
        with output_dir(made):
            (made / "sub").mkdir(parents=True)
            (made / "sub" / "f.txt").write_text("x")
            raise RuntimeError("boom")
    assert not made.exists()
    resumable = tmp_path / "resumable"
    with pytest.raises(KeyboardInterrupt):
        with output_dir(resumable, keep_partial=True):
            (resumable / "ckpt").mkdir(parents=True)
            (resumable / "ckpt" / "step_1.pt").write_bytes(b"x")
            raise KeyboardInterrupt
    assert (resumable / "ckpt" / "step_1.pt").is_file()  # a checkpoint to resume from stays
    empty = tmp_path / "empty"
    with pytest.raises(KeyboardInterrupt):
        with output_dir(empty, keep_partial=True):
            (empty / "nerf").mkdir(parents=True)
            raise KeyboardInterrupt
    assert not empty.exists()
    before = tmp_path / "before"
    before.mkdir()
    with pytest.raises(RuntimeError):
        with output_dir(before):
            raise RuntimeError("boom")
    assert before.is_dir()  # not ours: left alone


# ------------------------------------------------------------------------------------------------------------------
# templates from-mesh
# ------------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    write_png(d / "photo.png", np.full((8, 8, 3), 90, np.uint8))
    (d / "photo.obj").write_bytes((d / "photo.png").read_bytes())
    (d / "tri.obj").write_text("mtllib tri.mtl\nv 0 0 0\nv 50 0 0\nv 0 50 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl m\n"
                               "f 1/1 2/2 3/3\n")  # fmt: skip
    (d / "tri.mtl").write_text("newmtl m\nmap_Kd broken.png\n")
    (d / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"not really a png")
    return d


@pytest.mark.parametrize("extra, words", [
    (["--size", "7"], ["--size 7", "multiple of 14"]),
    (["--size", "100"], ["--size 100", "multiple of 14"]),
    (["--obj-id", "-3"], ["--obj-id -3", "positive"]),
    (["--obj-id", "0"], ["--obj-id 0"]),
])  # fmt: skip
def test_from_mesh_refuses_bad_size_and_id(meshes, tmp_path, capsys, extra, words):
    out = tmp_path / "tpl"
    assert main(["templates", "from-mesh", str(meshes / "tri.obj"), "--out", str(out), "--level", "0"] + extra) == 2
    _one_line_error(capsys, *words)
    assert not out.exists()


def test_from_mesh_names_what_is_wrong_with_the_file(meshes, tmp_path, capsys):
    assert main(["templates", "from-mesh", str(meshes / "photo.obj"), "--out", str(tmp_path / "a"), "--level", "0",
                 "--size", "28"]) == 2  # fmt: skip
    _one_line_error(capsys, "photo.obj", "not a mesh", "PNG")
    assert main(["templates", "from-mesh", str(meshes / "tri.obj"), "--out", str(tmp_path / "b"), "--level", "0",
                 "--size", "28"]) == 2  # fmt: skip
    _one_line_error(capsys, "broken.png", "could not be decoded")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_overwrite_never_deletes_a_file(tiny_set, tmp_path, capsys):
    precious = tmp_path / "notes.txt"
    precious.write_text("keep me")
    mesh = tmp_path / "m.ply"
    import trimesh

    trimesh.creation.box(extents=(40.0, 30.0, 20.0)).export(mesh)
    assert main(["templates", "from-mesh", str(mesh), "--out", str(precious), "--level", "0", "--size", "28",
                 "--overwrite"]) == 2  # fmt: skip
    _one_line_error(capsys, "not a folder")
    assert precious.read_text() == "keep me"
    assert main(["demo", "--out", str(precious), "--overwrite", "--device", "cpu", "--no-nerf"]) == 2
    _one_line_error(capsys, "not a folder")
    assert precious.read_text() == "keep me"
    # An existing folder: the message uses the CLI's words.
    assert main(["templates", "from-mesh", str(mesh), "--out", str(tiny_set / "tpl"), "--level", "0"]) == 2
    err = _one_line_error(capsys, "--overwrite")
    assert "overwrite=True" not in err


def test_parser_reads_presets_lazily():
    """The preset choices come from the preset tables, and building the parser imports no torch."""
    import subprocess
    import sys

    from opformer_mf.nerf.config import PRESETS

    code = ("import sys\nfrom opformer_mf.cli import build_parser\nbuild_parser()\n"
            "assert 'torch' not in sys.modules, 'the parser imported torch'\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    act = next(a for a in build_parser()._subparsers._group_actions[0].choices["onboard"]._actions
               if a.dest == "preset")
    assert sorted(act.choices) == sorted(PRESETS) and "banana" not in act.choices


def test_train_commands_hand_their_arguments_to_the_training_parsers(capsys):
    """`opformer-mf train` / `train-data` are the training modules' own CLIs (same options as `python -m`)."""
    for cmd, opt in (("train", "--data"), ("train-data", "--objects")):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert f"opformer-mf {cmd}" in out and opt in out
    with pytest.raises(SystemExit) as e:
        main(["train-data", "--out", "x"])
    assert e.value.code == 2 and "--objects" in capsys.readouterr().err


def test_train_takes_v_before_or_after_and_reports_bad_data_in_one_line(tmp_path, capsys):
    for argv in (["-v", "train", "--data", str(tmp_path / "none")], ["train", "-v", "--data", str(tmp_path / "none")]):
        with pytest.raises(FileNotFoundError, match="index.json"):  # -v: the traceback is not hidden
            main(argv)
    assert main(["train", "--data", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "index.json" in err[0] and err[0].startswith("opformer-mf: error:")
