"""Model-free onboarding folders for a BOP dataset that has models: ``onboarding_static/obj_{id:06d}_up`` / ``_down``.

``opformer-mf bop synth`` writes test scenes and models only; the model-free track needs each object's static
onboarding sequences too. This renders them from the dataset's own ``models/obj_{id:06d}.ply`` with the synthetic
phone capture (random backgrounds, up and down hemispheres), so a generated dataset can be run in both tracks.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

__all__ = ["add_onboarding_static"]


def add_onboarding_static(dataset_dir: str | os.PathLike, obj_ids: Sequence[int] | None = None, n_views: int = 24,
                          size: int = 128, seed: int = 0, overwrite: bool = False) -> list[Path]:
    """Write ``n_views`` up + ``n_views`` down views of ``size`` x ``size`` px for each object (default: every object
    of ``models/models_info.json``) under ``dataset_dir/onboarding_static``. Returns the written folders.

    Each object's folders are renamed into place only when both are complete; existing ones raise FileExistsError
    unless ``overwrite``.
    """
    from opformer_mf.bop.dataset import BopDataset
    from opformer_mf.synthetic.capture import make_synthetic_capture
    from opformer_mf.templates.mesh import load_mesh
    from opformer_mf.templates.renderer import Renderer

    ds = BopDataset(dataset_dir)
    ids = [int(o) for o in (obj_ids if obj_ids is not None else sorted(ds.models_info(eval=False)))]
    base = ds.root / "onboarding_static"
    base.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    renderer = Renderer(size, size)
    try:
        for o in ids:
            names = [f"obj_{o:06d}_up", f"obj_{o:06d}_down"]
            if not overwrite and any((base / n).exists() for n in names):
                raise FileExistsError(f"{base}: onboarding folders of object {o} exist (pass overwrite=True)")
            mesh = load_mesh(ds.model_path(o, eval=False))
            with tempfile.TemporaryDirectory(dir=base, prefix=".capture-") as tmp:
                cap = make_synthetic_capture(mesh, Path(tmp) / "cap", obj_id=o, n_up=n_views, n_down=n_views,
                                             width=size, height=size, n_heldout=0, seed=int(seed) * 1000 + o,
                                             renderer=renderer)  # fmt: skip
                for n, src in zip(names, (cap.up_dir, cap.down_dir)):
                    if (base / n).exists():
                        shutil.rmtree(base / n)
                    os.replace(src, base / n)
                    written.append(base / n)
    finally:
        renderer.close()
    return written
