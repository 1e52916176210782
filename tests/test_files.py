"""The one I/O stack: modes follow the umask, a file is never replaced by a folder, errors share one root."""

import json
import os
import stat

import numpy as np
import pytest

from opformer_mf import files
from opformer_mf.files import BopFormatError, DataError, ImageError, JsonError


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_outputs_get_the_users_umask(tmp_path, umask_022):
    files.atomic_write_json(tmp_path / "a.json", {"x": 1})
    files.write_png(tmp_path / "a.png", np.zeros((4, 5, 3), np.uint8))
    with files.atomic_dir(tmp_path / "out") as d:
        files.write_png16(d / "n.png", np.zeros((4, 5), np.uint16))
    assert _mode(tmp_path / "a.json") == 0o644 and _mode(tmp_path / "a.png") == 0o644
    assert _mode(tmp_path / "out") == 0o755 and _mode(tmp_path / "out" / "n.png") == 0o644
    os.umask(0o077)
    files.atomic_write_bytes(tmp_path / "private", b"x")
    assert _mode(tmp_path / "private") == 0o600


def test_a_regular_file_is_never_replaced_by_an_output_folder(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("keep me")
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match="not a folder"):
            with files.atomic_dir(f, overwrite=overwrite):
                pass
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    with pytest.raises(FileExistsError, match="--overwrite"):
        with files.atomic_dir(tmp_path):
            pass


def test_failed_output_folder_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with files.atomic_dir(tmp_path / "out") as d:
            (d / "half").write_text("x")
            raise RuntimeError("stage failed")
    assert list(tmp_path.iterdir()) == []


def test_json_layouts_and_gzip_round_trip(tmp_path):
    obj = {"10": [1], "2": {"b": 1, "a": 2}}
    files.atomic_write_json(tmp_path / "a.json", obj, lines=True)
    text = (tmp_path / "a.json").read_text()
    assert text.splitlines()[1].startswith('  "2"') and json.loads(text) == obj  # numeric key order, one per line
    files.atomic_write_json(tmp_path / "b.json.gz", obj)
    assert files.read_json(tmp_path / "b.json.gz") == obj
    (tmp_path / "c.json").write_text("{nope")
    with pytest.raises(JsonError, match="c.json: cannot parse"):
        files.read_json(tmp_path / "c.json")
    with pytest.raises(FileNotFoundError, match="d.json"):
        files.read_json(tmp_path / "d.json")


def test_errors_share_one_root_and_name_the_file(tmp_path):
    assert all(issubclass(e, DataError) for e in (ImageError, JsonError, BopFormatError))
    p = tmp_path / "mesh.png"
    p.write_bytes(b"not an image at all")
    with pytest.raises(ImageError, match="mesh.png: unreadable image header"):
        files.read_image(p)
    files.write_png(p, np.zeros((3, 4, 3), np.uint8))
    with pytest.raises(ImageError, match="expected a 16-bit PNG"):
        files.read_png16(p)
    with pytest.raises(DataError, match="leaves the dataset"):
        files.inside(tmp_path, "../x")


def test_safetensors_header_names_the_file_and_the_problem(tmp_path):
    from safetensors.numpy import save_file

    from opformer_mf.files import read_safetensors_header

    p = tmp_path / "a.safetensors"
    save_file({"x": np.zeros(2, np.float32)}, str(p), metadata={"format": "fmt-a", "format_version": "2"})
    assert read_safetensors_header(p, "fmt-a", 2)["format"] == "fmt-a"
    with pytest.raises(DataError, match=r"a\.safetensors: not a fmt-b file \(header format 'fmt-a'"):
        read_safetensors_header(p, "fmt-b", 2)
    with pytest.raises(DataError, match="format version '2'; this code reads version 3"):
        read_safetensors_header(p, "fmt-a", 3)
    (tmp_path / "b.safetensors").write_bytes(b"\x00" * 16)
    with pytest.raises(DataError, match="b.safetensors: not a readable safetensors file"):
        read_safetensors_header(tmp_path / "b.safetensors", "fmt-a", 2)
    with pytest.raises(FileNotFoundError):
        read_safetensors_header(tmp_path / "c.safetensors", "fmt-a", 2)
