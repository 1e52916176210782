"""Object tables and scenes: the fixed split (training families never include the held-out one; seed ranges), log-
uniform sizes, the first generator's tables, and the renderer's optional Blinn-Phong highlight."""

import numpy as np
import pytest

from opformer_mf.synthetic.objects import HELD_OUT_FAMILY, TRAIN_FAMILIES, build_object_table, load_object_mesh


def test_object_table_split_and_sizes():
    table = build_object_table(200, seed=0, diameter_mm=(30.0, 400.0))
    fams = {e.family for e in table}
    assert HELD_OUT_FAMILY not in TRAIN_FAMILIES and HELD_OUT_FAMILY not in fams and len(fams) >= 8
    d = np.array([e.diameter_mm for e in table])
    assert d.min() >= 30 and d.max() <= 400 and np.median(d) < 150  # log-uniform: median ~110 mm
    assert [e.seed for e in table] == list(range(200))
    held = build_object_table(3, seed=1_500_000, families=(HELD_OUT_FAMILY,))
    assert {e.family for e in held} == {HELD_OUT_FAMILY}
    legacy = build_object_table(2, seed=5, families=None)
    assert all(e.family == "" for e in legacy)
    m = load_object_mesh(legacy[0])
    assert m.name.startswith("procedural_") and 2 * m.bounding_radius() == pytest.approx(legacy[0].diameter_mm)
    with pytest.raises(ValueError, match="families"):
        build_object_table(2, families=("teapot",))


def test_specular_highlight_is_off_by_default_and_brightens_when_on():
    from opformer_mf.geometry import make_K
    from opformer_mf.synthetic.procedural import make_object
    from opformer_mf.templates.renderer import Light, Renderer

    mesh = make_object(0, "superquadric", size_mm=100, faces_target=2000, texture="flat", texture_size=32)
    K = make_K(150.0, 150.0, 47.5, 47.5)
    T = np.eye(4)
    T[2, 3] = 300.0
    with Renderer(96, 96) as r:
        base = r.render(mesh, K, T[None]).rgb[0].astype(int)
        off = r.render(mesh, K, T[None], light=Light(specular=0.0)).rgb[0].astype(int)
        on = r.render(mesh, K, T[None], light=Light(specular=0.8, shininess=20.0)).rgb[0].astype(int)
    assert np.array_equal(base, off)
    assert on.max() > base.max() + 30 and (on >= base).all()
