"""Per-object onboarding of a run into ``RUN_DIR/objects/obj_{id:06d}/``: NeRF + TemplateSet from the object's
``onboarding_static`` sequences (model-free track) or CAD templates from ``models/`` (model-based track).

An object is done when its ``onboarding.json`` marker (written last, atomically) records the run's template settings
and its TemplateSet loads and validates; it is then never redone. Anything else in its folder is what a killed
session left (a NeRF half trained) and is removed first, so an object's templates do not depend on when the run
was interrupted.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import Any

from opformer_mf.files import atomic_write_json, read_json
from opformer_mf.templates.template_set import TemplateSet

from .config import BopRunConfig
from opformer_mf.distributed import Ranks
from .journal import Journal, object_key
from .plan import RunPlan

__all__ = ["object_dir", "template_settings", "load_complete", "onboarding_todo", "onboard_objects"]

log = logging.getLogger(__name__)

MARKER = "onboarding.json"


def object_dir(out: Path, obj_id: int) -> Path:
    return Path(out) / "objects" / f"obj_{int(obj_id):06d}"


def template_settings(cfg: BopRunConfig) -> dict[str, Any]:
    s: dict[str, Any] = {"onboarding": cfg.onboarding, "level": cfg.level, "template_size": cfg.template_size}
    if cfg.onboarding == "static":
        s.update(preset=cfg.preset, nerf_steps=cfg.nerf_steps, max_views=cfg.max_views)
    return s


def load_complete(cfg: BopRunConfig, obj_id: int) -> TemplateSet | None:
    """The object's TemplateSet when its onboarding is complete and valid for these settings, else None."""
    d = object_dir(cfg.out, obj_id)
    marker = d / MARKER
    if not marker.is_file():
        return None
    try:
        if read_json(marker).get("settings") != template_settings(cfg):
            log.info("object %d: templates made with other settings; onboarding again", obj_id)
            return None
        ts = TemplateSet.load(d / "templates")
    except (OSError, ValueError) as e:  # TemplateSetError / DataError are ValueErrors
        log.warning("object %d: onboarded templates unusable (%s); onboarding again", obj_id, e)
        return None
    return ts if int(ts.obj_id) == int(obj_id) else None


def _onboard_static(cfg: BopRunConfig, plan: RunPlan, obj_id: int, d: Path, device: str) -> dict[str, Any]:
    from opformer_mf.readers import read_bop_onboarding
    from opformer_mf.workflows.onboard import nerf_config, onboard_views

    views = read_bop_onboarding(plan.ds.root, obj_id, max_views=cfg.max_views)
    config = nerf_config(cfg.preset, cfg.nerf_steps, device=device)
    res = onboard_views(views, d, config=config, level=cfg.level, size=cfg.template_size, overwrite=True,
                        progress=False)  # fmt: skip
    return {"views": len(views), "templates": len(res.templates), "nerf_s": res.seconds_train,
            "templates_s": res.seconds_templates}  # fmt: skip


def _onboard_models(cfg: BopRunConfig, plan: RunPlan, obj_id: int, d: Path, renderers: dict) -> dict[str, Any]:
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.templates.contact_sheet import save_contact_sheet
    from opformer_mf.templates.mesh import load_mesh
    from opformer_mf.templates.renderer import Renderer

    if "r" not in renderers:
        renderers["r"] = Renderer(cfg.template_size, cfg.template_size)
    path = plan.ds.model_path(obj_id, eval=False)
    t0 = time.perf_counter()
    ts = templates_from_mesh(load_mesh(path), obj_id=obj_id, level=cfg.level, size=cfg.template_size,
                             source=str(path), renderer=renderers["r"], progress=False)  # fmt: skip
    ts.save(d / "templates", overwrite=True)
    save_contact_sheet(ts, d / "contact_sheet.png")
    return {"templates": len(ts), "templates_s": time.perf_counter() - t0}


def _onboard_one(cfg: BopRunConfig, plan: RunPlan, obj_id: int, device: str, renderers: dict) -> dict[str, Any]:
    d = object_dir(cfg.out, obj_id)
    if d.exists():  # left by a killed session: start the object afresh
        shutil.rmtree(d)
    d.mkdir(parents=True)
    t0 = time.perf_counter()
    if cfg.onboarding == "static":
        info = _onboard_static(cfg, plan, obj_id, d, device)
    else:
        info = _onboard_models(cfg, plan, obj_id, d, renderers)
    info["seconds"] = time.perf_counter() - t0
    atomic_write_json(d / MARKER, {"settings": template_settings(cfg), **info})
    return info


def onboarding_todo(cfg: BopRunConfig, plan: RunPlan, done: dict[str, dict]
                    ) -> tuple[dict[int, TemplateSet], list[int]]:
    """(the complete TemplateSets, the objects still to onboard). ``done``: the journals' latest records; an object
    journaled as failed is not retried unless ``cfg.retry_failed``. Every rank lists this before any rank onboards,
    so that all of them shard the same list."""
    complete: dict[int, TemplateSet] = {}
    todo = []
    for o in plan.obj_ids:
        ts = load_complete(cfg, o)
        if ts is not None:
            complete[o] = ts
            continue
        rec = done.get(object_key(o))
        if rec is not None and rec.get("status") == "failed" and not cfg.retry_failed:
            continue
        todo.append(o)
    return complete, todo


def onboard_objects(cfg: BopRunConfig, plan: RunPlan, ranks: Ranks, journal: Journal, todo: list[int],
                    device: str) -> None:
    """Onboard this rank's share of ``todo``; a failing object is journaled with its reason and the run goes on."""
    renderers: dict = {}
    try:
        for o in ranks.shard(todo):
            log.info("onboarding object %d (%s)", o, cfg.onboarding)
            try:
                info = _onboard_one(cfg, plan, o, device, renderers)
                journal.append(object_key(o), {"kind": "object", "obj_id": o, "status": "ok", **info})
            except Exception as e:  # one object must not stop the run: it is journaled and counted
                log.warning("object %d: onboarding failed: %s: %s", o, type(e).__name__, e)
                journal.append(object_key(o), {"kind": "object", "obj_id": o, "status": "failed",
                                               "reason": f"{type(e).__name__}: {e}"})  # fmt: skip
            if cfg.on_item is not None:
                cfg.on_item("object", o)
    finally:
        if "r" in renderers:
            renderers["r"].close()
