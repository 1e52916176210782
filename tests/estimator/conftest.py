"""Shared by the estimator tests: one 640 x 480 renderer per module (headless GL context)."""

import pytest

from opformer_mf.templates.renderer import Renderer


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(640, 480)
    yield r
    r.close()
