"""Procedural objects: every shape family builds a valid textured mesh of the asked size, deterministically; the
first generator (make_textured_object, used by the evaluation sets) still makes the objects it made."""

import numpy as np
import pytest

from opformer_mf.synthetic.procedural import FAMILIES, KINDS, family_geometry, make_object, make_textured_object


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_builds_a_valid_mesh_of_the_asked_size(family):
    m = make_object(11, family, size_mm=250.0, faces_target=1500, texture_size=64)
    assert m.name == f"procedural_{family}_11"
    assert np.isfinite(m.vertices).all() and m.faces.min() >= 0 and m.faces.max() < len(m.vertices)
    assert 2 * m.bounding_radius() == pytest.approx(250.0, rel=1e-6)
    assert np.abs(0.5 * (m.vertices.min(0) + m.vertices.max(0))).max() < 1e-6  # centred on its bbox centre
    assert m.uvs.shape == (len(m.vertices), 2) and (m.uvs >= 0).all() and (m.uvs <= 1).all()
    assert m.texture.shape == (64, 64, 3) and m.texture.dtype == np.uint8
    assert (m.face_areas() > 0).mean() > 0.9  # few degenerate triangles (poles of revolved profiles)
    again = make_object(11, family, size_mm=250.0, faces_target=1500, texture_size=64)
    assert np.array_equal(again.vertices, m.vertices) and np.array_equal(again.texture, m.texture)


def test_families_differ_in_shape_and_seeds_pick_families():
    ext = {f: np.ptp(family_geometry(np.random.default_rng(3), f, 800)[0], axis=0) for f in FAMILIES}
    assert len({tuple(np.round(e / e.max(), 3)) for e in ext.values()}) == len(FAMILIES)
    fams = {make_object(s, faces_target=200, texture_size=16).name.split("_")[1] for s in range(60)}
    assert len(fams) >= 8  # the seed draws the family
    only = {make_object(s, faces_target=200, texture_size=16, families=("mug", "thin")).name.split("_")[1]
            for s in range(20)}  # fmt: skip
    assert only == {"mug", "thin"}
    with pytest.raises(ValueError, match="family"):
        make_object(0, "teapot")


def test_thin_and_holed_parts_are_thin_or_have_a_hole():
    rng = np.random.default_rng(0)
    thin = [np.sort(np.ptp(family_geometry(np.random.default_rng(s), "thin", 600)[0], axis=0)) for s in range(12)]
    assert sum(t[0] < 0.2 * t[2] for t in thin) >= 8
    v, f, _ = family_geometry(rng, "holed", 600)
    r = np.linalg.norm(v[:, :2], axis=1)
    assert r.min() > 0.05 * r.max()  # no vertex on the axis: the hole goes through


def test_first_generator_is_unchanged():
    kinds = [make_textured_object(s, size_mm=90, faces_target=200, texture_size=32).name.split("_")[1]
             for s in range(12)]
    assert kinds == ["composite", "blob", "composite", "composite", "torus", "torus", "blob", "composite", "torus",
                     "blob", "torus", "box"]  # fmt: skip
    assert set(kinds) <= set(KINDS) and KINDS == FAMILIES[: len(KINDS)]
