"""CAD onboarding end to end: mesh file -> `opformer-mf templates from-mesh` -> TemplateSet on disk."""

import numpy as np
import pytest
import trimesh

from opformer_mf.cli import main
from opformer_mf.geometry import backproject_depth, transform_points, invert_pose
from opformer_mf.templates.cad import templates_from_mesh
from opformer_mf.synthetic.procedural import make_textured_object
from opformer_mf.templates.template_set import TemplateSet


@pytest.fixture(scope="module")
def box_ply(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "box.ply"
    m = trimesh.creation.box(extents=(80.0, 50.0, 30.0))
    m.visual.vertex_colors = np.tile([200, 120, 40, 255], (len(m.vertices), 1)).astype(np.uint8)
    m.export(path)
    return path


def test_from_mesh_cli_writes_valid_set(tmp_path, box_ply, capsys):
    out = tmp_path / "tpl"
    assert main(["templates", "from-mesh", str(box_ply), "--out", str(out), "--obj-id", "5", "--level", "0",
                 "--size", "112"]) == 0  # fmt: skip
    assert "wrote 12 templates" in capsys.readouterr().out
    ts = TemplateSet.load(out)
    assert len(ts) == 12 and ts.obj_id == 5 and ts.size == (112, 112)
    assert (out / "contact_sheet.png").stat().st_size > 1000
    assert ts.source["type"] == "cad"
    np.testing.assert_allclose(ts.frame.center, 0.0, atol=1e-6)
    assert ts.frame.radius == pytest.approx(np.linalg.norm([40, 25, 15]), rel=1e-6)
    # NOCS decoded to object coordinates agrees with back-projected depth (through the stored pose and K).
    for i in (0, 5):
        pts_cam, vu = backproject_depth(ts.depth[i], ts.K[i])
        pts_obj = transform_points(invert_pose(ts.poses[i]), pts_cam)
        nocs_pts = ts.object_points(i)[vu[:, 0], vu[:, 1]]
        assert np.median(np.linalg.norm(pts_obj - nocs_pts, axis=1)) < 0.2
        assert np.abs(pts_obj).max(0) == pytest.approx([40, 25, 15], abs=1.5)


def test_procedural_templates_cover_views():
    mesh = make_textured_object(seed=3)
    ts = templates_from_mesh(mesh, level=0, size=84, progress=False)
    fg = ts.mask.reshape(len(ts), -1).mean(1)
    assert (fg > 0.15).all()  # the object fills a good part of every template
    assert ts.rgb[ts.mask].std() > 10  # textured, not flat


@pytest.mark.parametrize("content,match", [
    (None, "not found"),
    (b"this is not a mesh at all", "mesh"),
    (b"ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n",
     "empty"),
])  # fmt: skip
def test_bad_mesh_is_a_clear_error_and_writes_nothing(tmp_path, capsys, content, match):
    path = tmp_path / "m.ply"
    if content is not None:
        path.write_bytes(content)
    out = tmp_path / "out"
    assert main(["templates", "from-mesh", str(path), "--out", str(out), "--level", "0", "--size", "56"]) == 2
    err = capsys.readouterr().err
    assert "m.ply" in err and match in err.lower()
    assert not out.exists()


def test_metres_mesh_asks_for_units(tmp_path, capsys):
    path = tmp_path / "small.ply"
    trimesh.creation.box(extents=(0.08, 0.05, 0.03)).export(path)
    out = tmp_path / "out"
    assert main(["templates", "from-mesh", str(path), "--out", str(out), "--level", "0", "--size", "56"]) == 2
    assert "--units" in capsys.readouterr().err and not out.exists()
    assert main(["templates", "from-mesh", str(path), "--out", str(out), "--level", "0", "--size", "56",
                 "--units", "m"]) == 0  # fmt: skip
    assert TemplateSet.load(out).frame.radius == pytest.approx(np.linalg.norm([40, 25, 15]), rel=1e-6)


def test_existing_output_is_refused(tmp_path, box_ply, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    assert main(["templates", "from-mesh", str(box_ply), "--out", str(out), "--level", "0", "--size", "56"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "precious"
