"""Shared by the synthetic-data tests: one renderer per module, at the module's ``W`` x ``H``."""

import pytest

from opformer_mf.templates.renderer import Renderer, RendererError


@pytest.fixture(scope="module")
def renderer(request):
    try:
        r = Renderer(request.module.W, request.module.H)
    except RendererError as e:  # no EGL on this machine
        pytest.skip(f"no headless GL: {e}")
    yield r
    r.close()
