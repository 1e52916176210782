"""Helpers shared by the tests in tests/bop."""

from __future__ import annotations

from opformer_mf.bop.analytic import SphereWorld


def gt_records(world: SphereWorld, time: float = 0.25) -> list[dict]:
    """One estimate per GT instance, equal to it (score 1)."""
    out = []
    for s, ims in world.scene_gt.items():
        for im, gts in ims.items():
            for g in gts:
                out.append(dict(scene_id=s, im_id=im, obj_id=g.obj_id, score=1.0, R=g.R.copy(), t=g.t.copy(),
                                time=time))
    return out
