"""Surface textures: every kind gives an RGB image; photographs come from scikit-image's bundled samples and fall
back to procedural textures (or a clear error when required) without it."""

import numpy as np
import pytest

from opformer_mf.synthetic import textures
from opformer_mf.synthetic.textures import TEXTURE_KINDS, PhotosMissingError, surface_texture


@pytest.mark.parametrize("kind", TEXTURE_KINDS)
def test_every_kind_is_an_rgb_texture(kind):
    t = surface_texture(np.random.default_rng(4), 96, kind)
    assert t.shape == (96, 96, 3) and t.dtype == np.uint8
    if kind == "flat":
        assert t.reshape(-1, 3).std(0).max() < 4  # one colour (a faint grain)
    else:
        assert t.reshape(-1, 3).std(0).max() > 8


def test_photos_come_from_scikit_image():
    pytest.importorskip("skimage")
    lib = textures.photos()
    assert len(lib) >= 10 and all(p.ndim == 3 and p.shape[2] == 3 and p.dtype == np.uint8 for p in lib)
    crop = textures.photo_crop(np.random.default_rng(0), 50, 40)
    assert crop.shape == (40, 50, 3)


def test_without_scikit_image_photos_fall_back_or_fail_clearly(monkeypatch):
    monkeypatch.setattr(textures, "photos", lambda: ())
    assert textures.photo_crop(np.random.default_rng(0), 32, 32) is None
    t = textures.photo_texture(np.random.default_rng(0), 64)
    assert t.shape == (64, 64, 3)  # a procedural texture instead
    with pytest.raises(PhotosMissingError, match="scikit-image"):
        textures.require_photos()
