"""``opformer-mf bop synth``: meshes (files, folders, or procedural objects) -> a synthetic BOP test set."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

__all__ = ["make_synthetic_dataset"]


def make_synthetic_dataset(out_dir: str | Path, meshes: Sequence[str | Path] | None = None,
                           procedural: int | None = None, obj_ids: Sequence[int] | None = None,
                           overwrite: bool = False, **kw):
    """Render ``meshes`` (mesh files or folders of them; a BOP ``models/`` folder gives the ids) or ``procedural``
    procedurally textured objects into a BOP dataset at ``out_dir``; ``kw`` go to
    :func:`opformer_mf.synthetic.bop_synth.make_bop_synth`. Returns its BopSynthSummary (printable)."""
    from opformer_mf.synthetic.bop_synth import expand_mesh_paths, make_bop_synth, procedural_meshes
    from opformer_mf.workflows.checks import check_obj_id
    from opformer_mf.workflows.outputs import check_output_dir

    if (meshes is None) == (procedural is None):
        raise ValueError("give one of --meshes or --procedural")
    for o in obj_ids or ():
        check_obj_id(o, "--obj-ids")
    check_output_dir(out_dir, overwrite)
    if procedural is not None:
        mesh_list: list = procedural_meshes(procedural, seed=kw.get("seed", 0))
    else:
        mesh_list, found_ids = expand_mesh_paths(meshes)
        obj_ids = obj_ids if obj_ids is not None else found_ids
    return make_bop_synth(mesh_list, out_dir, obj_ids=obj_ids, overwrite=overwrite, **kw)
