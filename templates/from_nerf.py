"""NeRF -> TemplateSet: the model-free path writes exactly the format the CAD path writes.

Depth is the NeRF's median termination depth, where a ray's transmittance crosses 0.5 (camera z, mm; 0 where it does
not, i.e. opacity <= 0.5), the mask is depth > 0, and NOCS comes from those surface points through the object frame
estimated from the density. The median is the sharper surface: its held-out depth error is lower than the
expected termination depth's (BENCHMARKS.md, NeRF onboarding).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator

import numpy as np
from tqdm.auto import tqdm

from opformer_mf.nocs import ObjectFrame
from opformer_mf.templates.template_set import TemplateSet
from opformer_mf.templates.views import template_cameras

__all__ = ["templates_from_nerf", "render_stacks", "render_views", "views_per_call"]

log = logging.getLogger(__name__)


SURFACE = "median"  # which termination depth templates (and their quality report) hold; see the module notes


def render_views(model, K: np.ndarray, poses: np.ndarray, width: int, height: int, progress: bool = False,
                 desc: str = "render") -> dict[str, np.ndarray]:
    """Render the NeRF at poses [N, 4, 4] (K [3, 3] or [N, 3, 3]): stacked rgb, mask, depth (mm), xyz (mm), with
    the templates' surface (``SURFACE``), several views per render call (:func:`render_stacks`)."""
    outs: dict[str, list[np.ndarray]] = {k: [] for k in ("rgb", "mask", "depth", "xyz")}
    for _, _, r in render_stacks(model, K, poses, width, height, progress, desc):
        for k in outs:
            outs[k].append(r[k].cpu().numpy())
    return {k: np.concatenate(v) for k, v in outs.items()}


def views_per_call(model, width: int, height: int) -> int:
    """How many views of width x height one render call marches together: as many as fit in the model's
    ``render_chunk_rays`` (at least one). Fewer, larger calls cost fewer marching rounds, each a host sync."""
    return max(1, int(model.config.render_chunk_rays) // (width * height))


def render_stacks(model, K: np.ndarray, poses: np.ndarray, width: int, height: int, progress: bool = False,
                  desc: str = "render") -> Iterator[tuple[int, int, dict]]:
    """(start, end, ``NerfModel.render_tensors`` of views start..end-1 on the model's device), in order, with
    ``views_per_call`` views a call. A device that runs out of memory for a stack gets half as many views a call
    from then on (one at the least), logged, instead of failing the run: the renders are the same either way."""
    import torch  # noqa: PLC0415

    K = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(poses), 3, 3))
    per_call, s = views_per_call(model, width, height), 0
    with tqdm(total=len(poses), desc=desc, unit="view", disable=not progress) as bar:
        while s < len(poses):
            e = min(len(poses), s + per_call)
            try:
                r = model.render_tensors(K[s:e], poses[s:e], width, height, surface=SURFACE)
            except torch.OutOfMemoryError:
                if per_call == 1:
                    raise
                per_call //= 2
                log.warning("NeRF render: out of device memory for %d views of %dx%d a call; going on with %d",
                            e - s, width, height, per_call)  # fmt: skip
                torch.cuda.empty_cache()
                continue
            yield s, e, r
            bar.update(e - s)
            s = e


def templates_from_nerf(model, obj_id: int = 1, level: int = 1, size: int = 420, frame: ObjectFrame | None = None,
                        source: str = "", progress: bool = True) -> TemplateSet:
    """Render the icosphere templates of a trained NerfModel (frame estimated from its density unless given)."""
    t0 = time.perf_counter()
    frame = frame or model.estimate_object_frame()
    K, poses, vertex = template_cameras(frame, level, size)
    n = len(poses)
    rgb = np.empty((n, size, size, 3), np.uint8)
    depth = np.empty((n, size, size), np.float32)
    nocs = np.empty((n, size, size, 3), np.float32)
    # NOCS, masking and the black background on the model's device, a stack of templates per render call: the host
    # only receives the final arrays (on the host these passes cost seconds for 162 templates at 420 px)
    centre, scale = None, 1.0 / (2.0 * frame.radius)
    for s, e, r in render_stacks(model, K, poses, size, size, progress, "templates"):
        if centre is None:
            centre = r["xyz"].new_tensor(np.asarray(frame.center, np.float64))
        d = r["depth"]
        hit = (d > 0)[..., None]
        depth[s:e] = d.cpu().numpy()
        rgb[s:e] = (r["rgb"] * hit).cpu().numpy()  # black background, as CAD templates
        nocs[s:e] = (((r["xyz"] - centre) * scale + 0.5).clamp(0.0, 1.0) * hit).cpu().numpy()
    mask = depth > 0
    return TemplateSet(
        obj_id=obj_id, rgb=rgb, depth=depth, mask=mask, nocs=nocs, K=np.repeat(K[None], n, 0), poses=poses,
        frame=frame, level=level, view_vertex=vertex, source={"type": "nerf", "from": str(source)},
        render_settings={"renderer": "nerf", "size": size, "depth": "median termination (transmittance crosses 0.5)",
                         "seconds": round(time.perf_counter() - t0, 3)},
    )  # fmt: skip
