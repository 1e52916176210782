"""Renderable objects (CAD mesh, NeRF): renders match their sources, files are told apart, TemplateSets find theirs."""

import json
import zipfile

import numpy as np
import pytest
import torch
import trimesh
from torch import nn

from opformer_mf.geometry import look_at, make_K
from opformer_mf.nerf import NerfConfig, NerfModel
from opformer_mf.nocs import ObjectFrame
from opformer_mf.templates.cad import templates_from_mesh
from opformer_mf.templates.mesh import load_mesh
from opformer_mf.templates.renderable import (
    MeshRenderable,
    NerfRenderable,
    Renderable,
    RenderableError,
    find_object_file,
    load_renderable,
    renderable_for_templates,
    renderables_for,
)
from opformer_mf.templates.renderer import Renderer
from opformer_mf.templates.template_set import TemplateSet

K = make_K(90.0, 90.0, 31.5, 23.5)
FRAME = ObjectFrame(center=np.array([10.0, -5.0, 3.0]), radius=50.0)


@pytest.fixture(scope="module")
def box_ply(tmp_path_factory):
    """A coloured cylinder (PLY), centred on its bounding box."""
    path = tmp_path_factory.mktemp("mesh") / "cylinder.ply"
    m = trimesh.creation.cylinder(radius=30.0, height=70.0, sections=24)
    m.visual.vertex_colors = (np.abs(m.vertices) / 35.0 * 255).clip(0, 255).astype(np.uint8)
    m.export(path)
    return path


def _poses():
    return np.stack([look_at(np.array([0.0, -300.0, 120.0]), np.zeros(3)),
                     look_at(np.array([250.0, 100.0, -90.0]), np.array([5.0, 0.0, 0.0]))])  # fmt: skip


def test_mesh_renderable_is_the_project_renderer(box_ply):
    mesh = load_mesh(box_ply)
    obj = load_renderable(box_ply)
    assert isinstance(obj, MeshRenderable) and isinstance(obj, Renderable)
    np.testing.assert_allclose(obj.frame.center, 0.0, atol=1e-6)  # the CAD templates' frame: bbox centre
    poses = _poses()
    rb = obj.render(K, poses, 64, 48)
    with Renderer(64, 48) as r:
        ref = r.render(mesh, K, poses)
    assert rb.rgb.shape == (2, 48, 64, 3) and rb.mask.any(axis=(1, 2)).all()
    np.testing.assert_array_equal(rb.depth, ref.depth)
    np.testing.assert_array_equal(rb.rgb, ref.rgb)
    np.testing.assert_allclose(rb.nocs(obj.frame), np.clip(ref.nocs(obj.frame.center, obj.frame.radius), 0, 1),
                               atol=1e-6)  # fmt: skip
    obj.close()


class _Sphere(nn.Module):
    """Solid sphere of radius 0.6 (normalised frame) with colour = position."""

    def density(self, x):
        return torch.where(x.norm(dim=-1) < 0.6, 5e3, 0.0)

    def forward(self, x, d):
        return self.density(x), (x * 0.5 + 0.5).clamp(0, 1)


def test_nerf_renderable_renders_the_templates_surface():
    model = NerfModel(NerfConfig.preset("tiny", render_steps=512, device="cpu"), FRAME)
    model.field = _Sphere()
    obj = NerfRenderable(model, frame=FRAME)
    T = look_at(FRAME.center + np.array([0.0, -160.0, 60.0]), FRAME.center)
    rb = obj.render(K, T[None], 64, 48)
    ref = model.render(K, T, 64, 48, surface="median")
    np.testing.assert_array_equal(rb.depth[0], ref["depth"])
    np.testing.assert_array_equal(rb.xyz[0], ref["xyz"])
    hit = ref["depth"] > 0
    assert hit.sum() > 300 and (rb.rgb[0][~hit] == 0).all() and (rb.rgb[0][hit] == ref["rgb"][hit]).all()
    # surface points lie on the 30 mm sphere about the frame centre
    r = np.linalg.norm(rb.xyz[0][hit] - FRAME.center, axis=1)
    assert np.abs(r - 30.0).max() < 1.0


def test_saved_nerf_is_loaded_as_a_nerf(tmp_path):
    model = NerfModel(NerfConfig.preset("tiny", device="cpu"), FRAME)
    model.save(tmp_path / "nerf.pt")
    obj = load_renderable(tmp_path / "nerf.pt", device="cpu", frame=FRAME)
    assert isinstance(obj, NerfRenderable) and obj.frame is FRAME
    rb = obj.render(K, _poses()[:1], 16, 12)
    assert rb.rgb.shape == (1, 12, 16, 3) and rb.depth.dtype == np.float32


@pytest.mark.parametrize("kind", ["text", "zip", "torch", "dir"])
def test_a_file_that_is_neither_is_one_clear_error(tmp_path, kind):
    p = tmp_path / "object.pt"
    if kind == "text":
        p.write_text("hello")
    elif kind == "zip":
        with zipfile.ZipFile(p, "w") as z:
            z.writestr("a.txt", "x")
    elif kind == "torch":
        torch.save({"format": "something-else", "w": torch.zeros(2)}, p)
    else:
        p.mkdir()
    with pytest.raises(RenderableError, match="not a NeRF or a mesh"):
        load_renderable(p, device="cpu")
    with pytest.raises(FileNotFoundError):
        load_renderable(tmp_path / "missing.ply")


def test_template_set_finds_its_object(tmp_path, box_ply):
    mesh = load_mesh(box_ply)
    ts = templates_from_mesh(mesh, level=0, size=28, source=str(box_ply), progress=False)
    ts.save(tmp_path / "cad")
    loaded = TemplateSet.load(tmp_path / "cad")
    assert loaded.directory == tmp_path / "cad" and find_object_file(loaded) == box_ply  # from source["from"]
    obj = renderable_for_templates(loaded)
    assert isinstance(obj, MeshRenderable) and np.allclose(obj.frame.center, loaded.frame.center)

    # onboarding's layout: OUT/nerf/nerf.pt next to OUT/templates, recorded relative to the set
    out = tmp_path / "onboard"
    (out / "nerf").mkdir(parents=True)
    NerfModel(NerfConfig.preset("tiny", device="cpu"), FRAME).save(out / "nerf" / "nerf.pt")
    nts = ts.with_object(out / "nerf" / "nerf.pt")
    nts.source["type"] = "nerf"
    nts.save(out / "templates")
    meta = json.loads((out / "templates" / "templates.json").read_text())
    assert meta["source"]["object"] == "../nerf/nerf.pt"
    assert find_object_file(TemplateSet.load(out / "templates")).resolve() == (out / "nerf" / "nerf.pt").resolve()
    # a set written before source["object"] existed still finds onboarding's NeRF
    del meta["source"]["object"]
    (out / "templates" / "templates.json").write_text(json.dumps(meta))
    old = TemplateSet.load(out / "templates")
    assert find_object_file(old) == out / "nerf" / "nerf.pt"
    assert isinstance(renderable_for_templates(old, device="cpu"), NerfRenderable)
    # and a set whose object is gone says so
    (out / "nerf" / "nerf.pt").unlink()
    with pytest.raises(RenderableError, match="--object FILE"):
        renderable_for_templates(TemplateSet.load(out / "templates"))


def test_renderables_for_an_images_template_sets(tmp_path, box_ply):
    ts = templates_from_mesh(load_mesh(box_ply), obj_id=3, level=0, size=28, source=str(box_ply), progress=False)
    lost = templates_from_mesh(load_mesh(box_ply), obj_id=4, level=0, size=28, source="gone.ply", progress=False)
    objs = renderables_for({3: ts, 4: lost})  # the set whose object is gone is left out (its poses stay coarse)
    assert set(objs) == {3} and isinstance(objs[3], MeshRenderable)
    assert isinstance(renderables_for({4: lost}, object_file=box_ply)[4], MeshRenderable)  # --object FILE
    with pytest.raises(RenderableError, match="one object file for 2 template sets"):
        renderables_for({3: ts, 4: lost}, object_file=box_ply)
    (tmp_path / "x.txt").write_text("no")
    with pytest.raises(RenderableError, match="not a NeRF or a mesh"):
        renderables_for({4: lost}, object_file=tmp_path / "x.txt")
