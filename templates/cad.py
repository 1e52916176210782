"""CAD onboarding: a mesh -> a TemplateSet rendered at icosphere viewpoints."""

from __future__ import annotations

import logging
import time

import numpy as np
from tqdm.auto import tqdm

from opformer_mf.nocs import object_frame_from_points
from opformer_mf.templates.mesh import Mesh
from opformer_mf.templates.renderer import Light, Renderer
from opformer_mf.templates.template_set import TemplateSet
from opformer_mf.templates.views import template_cameras

__all__ = ["templates_from_mesh"]

log = logging.getLogger(__name__)


def templates_from_mesh(mesh: Mesh, obj_id: int = 1, level: int = 1, size: int = 420, source: str = "",
                        renderer: Renderer | None = None, light: Light | None = None, batch: int = 42,
                        progress: bool = True) -> TemplateSet:
    """Render RGB, depth, mask and NOCS of ``mesh`` (mm) at the icosphere views of ``level``."""
    frame = object_frame_from_points(mesh.vertices)
    K, poses, vertex = template_cameras(frame, level, size)
    renderer = renderer or Renderer(size, size)
    n = len(poses)
    rgb = np.zeros((n, size, size, 3), np.uint8)
    depth = np.zeros((n, size, size), np.float32)
    nocs = np.zeros((n, size, size, 3), np.float32)
    t0 = time.perf_counter()
    with tqdm(total=n, desc="templates", unit="view", disable=not progress) as bar:
        for s in range(0, n, batch):
            out = renderer.render(mesh, K, poses[s : s + batch], light=light)
            k = len(out.rgb)
            rgb[s : s + k], depth[s : s + k] = out.rgb, out.depth
            nocs[s : s + k] = np.clip(out.nocs(frame.center, frame.radius), 0.0, 1.0)
            bar.update(k)
    log.info("rendered %d templates at %d px in %.2f s", n, size, time.perf_counter() - t0)
    mask = depth > 0
    return TemplateSet(
        obj_id=obj_id, rgb=rgb, depth=depth, mask=mask, nocs=nocs * mask[..., None], K=np.repeat(K[None], n, 0),
        poses=poses, frame=frame, level=level, view_vertex=vertex,
        source={"type": "cad", "from": str(source)},
        render_settings={"renderer": "moderngl", "size": size, "light": "default" if light is None else "custom",
                         "distance_radii": float(np.linalg.norm(poses[0, :3, 3]) / frame.radius)},
    )  # fmt: skip
