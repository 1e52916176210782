"""``opformer-mf templates from-mesh``: a CAD mesh file -> a TemplateSet directory and its contact sheet."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["CadTemplatesResult", "templates_from_mesh_file"]


@dataclass
class CadTemplatesResult:
    out_dir: Path
    contact_sheet: Path
    n_templates: int
    seconds: float


def templates_from_mesh_file(mesh_path: str | Path, out_dir: str | Path, obj_id: int = 1, level: int = 1,
                             size: int = 420, units: str = "mm", overwrite: bool = False) -> CadTemplatesResult:
    """Render ``mesh_path`` at the icosphere views of ``level`` into ``out_dir`` (+ ``contact_sheet.png`` in it).

    The object id, the size, the output folder (never a regular file, even with ``overwrite``) are checked before
    the mesh is read; the TemplateSet is written atomically.
    """
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.templates.contact_sheet import save_contact_sheet
    from opformer_mf.templates.mesh import load_mesh
    from opformer_mf.workflows.checks import check_obj_id, check_template_size
    from opformer_mf.workflows.outputs import check_output_dir

    check_obj_id(obj_id)
    check_template_size(size)
    out = check_output_dir(out_dir, overwrite, what="output directory")
    t0 = time.perf_counter()
    mesh = load_mesh(mesh_path, units=units)
    ts = templates_from_mesh(mesh, obj_id=obj_id, level=level, size=size, source=str(mesh_path))
    ts.save(out, overwrite=overwrite)
    sheet = save_contact_sheet(ts, out / "contact_sheet.png")
    return CadTemplatesResult(out_dir=out, contact_sheet=sheet, n_templates=len(ts), seconds=time.perf_counter() - t0)
