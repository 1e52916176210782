"""Object tables for synthetic training data: which objects exist, where their meshes come from, and the split.

Sources: procedural objects (``synthetic.procedural.make_object``: one seed and one shape family per object) or a
folder of meshes (GSO ``*/meshes/model.obj``, ShapeNet ``*/models/model_normalized.obj``, or a flat folder of mesh
files). Entries made by the first generator (``family`` empty) are rebuilt with ``make_textured_object``, as before.

The split is fixed by seeds and one family (documented in ``estimator/weights/MODEL_CARD.md``):

=========================  ===========================  ===============================================
objects                    procedural seeds             families
=========================  ===========================  ===============================================
training                   0 .. 999,999                 :data:`TRAIN_FAMILIES` (all but the held-out one)
validation, in-family      1,000,000 ..                 :data:`TRAIN_FAMILIES`
validation, held-out       1,500,000 ..                 :data:`HELD_OUT_FAMILY` only
occluders                  2,000,000 ..                 :data:`TRAIN_FAMILIES`
evaluation sets (BOP)      3,000,000 .. (x1000 + i)     ``make_textured_object`` (``benchmarks/eval_bop.py``)
evaluation, other objects  none (own seeds)             ``synthetic.outside_objects`` (``make_outside_bop.py``)
=========================  ===========================  ===============================================
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from opformer_mf.files import DataError
from opformer_mf.nocs import ObjectFrame
from opformer_mf.synthetic.procedural import FAMILIES
from opformer_mf.templates.mesh import MESH_SUFFIXES

__all__ = ["HELDOUT_OBJECT_SEED", "HELD_OUT_FAMILY", "OCCLUDER_SEED", "ObjectEntry",
           "SyntheticDataError", "TRAIN_FAMILIES", "VAL_OBJECT_SEED", "build_object_table", "find_meshes",
           "load_object_mesh", "mesh_cache_path", "read_mesh_cache", "write_mesh_cache"]

log = logging.getLogger(__name__)

VAL_OBJECT_SEED = 1_000_000
HELDOUT_OBJECT_SEED = 1_500_000
OCCLUDER_SEED = 2_000_000
HELD_OUT_FAMILY = "superquadric"  # never trained on; validated on its own ("heldout/" metrics)
TRAIN_FAMILIES = tuple(f for f in FAMILIES if f != HELD_OUT_FAMILY)


class SyntheticDataError(DataError):
    """A synthetic-data input (mesh folder, object table, data folder) is missing, corrupt or of another format."""


@dataclass
class ObjectEntry:
    index: int  # position in the table (= template file number)
    name: str
    source: str  # "procedural" | "mesh"
    family: str = ""  # procedural shape family (make_object); "" = the first generator (make_textured_object)
    seed: int = 0  # procedural seed / rng seed of the material and scale
    path: str = ""  # mesh file (source "mesh")
    diameter_mm: float = 0.0  # procedural: bounding-sphere diameter asked for; mesh: filled after loading
    scale: float = 1.0  # applied to a loaded mesh (mm after units="auto")
    center: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # normalisation frame (mm), filled at render
    radius: float = 0.0
    failed: str = ""  # why the object is unusable (unreadable mesh, ...); such objects are never sampled

    @property
    def frame(self) -> ObjectFrame:
        return ObjectFrame(np.asarray(self.center, np.float64), float(self.radius))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObjectEntry:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


def find_meshes(folder: str | os.PathLike) -> list[Path]:
    """Mesh files of a model folder: GSO (``*/meshes/model.obj``), ShapeNet (``*/models/model_normalized.obj``,
    also one category level deeper), else every mesh file directly in the folder (or one level down)."""
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: mesh folder not found")
    for pattern in ("*/meshes/model.obj", "*/models/model_normalized.obj", "*/*/models/model_normalized.obj"):
        found = sorted(root.glob(pattern))
        if found:
            return found
    found = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not found:
        found = sorted(p for p in root.glob("*/*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not found:
        raise SyntheticDataError(f"{root}: no meshes found (looked for GSO */meshes/model.obj, ShapeNet "
                             f"*/models/model_normalized.obj and {'/'.join(MESH_SUFFIXES)} files)")  # fmt: skip
    return found


def build_object_table(n_objects: int, meshes: str | os.PathLike | None = None, seed: int = 0,
                       diameter_mm: tuple[float, float] = (30.0, 400.0),
                       families: tuple[str, ...] | None = TRAIN_FAMILIES) -> list[ObjectEntry]:  # fmt: skip
    """Object table: ``n_objects`` procedural objects (seeds ``seed .. seed + n - 1``, each of a family drawn from
    ``families``; None = the first generator), or a random subset of ``n_objects`` meshes of ``meshes`` (all of
    them when n_objects <= 0 or exceeds the count). Diameters are log-uniform in ``diameter_mm``."""
    rng = np.random.default_rng([seed, 7])

    def diameter() -> float:
        return float(math.exp(rng.uniform(math.log(diameter_mm[0]), math.log(diameter_mm[1]))))

    if meshes is None:
        if n_objects < 1:
            raise ValueError("need --objects >= 1 for procedural objects")
        bad = [f for f in families or () if f not in FAMILIES]
        if bad:
            raise ValueError(f"unknown shape families {bad}; known: {', '.join(FAMILIES)}")
        out = []
        for i in range(n_objects):
            fam = families[int(rng.integers(len(families)))] if families else ""
            out.append(ObjectEntry(i, f"procedural_{fam + '_' if fam else ''}{seed + i}", "procedural", family=fam,
                                   seed=seed + i, diameter_mm=diameter()))  # fmt: skip
        return out
    paths = find_meshes(meshes)
    if 0 < n_objects < len(paths):
        paths = [paths[i] for i in sorted(rng.choice(len(paths), n_objects, replace=False))]
    root = Path(meshes)
    out = []
    for i, p in enumerate(paths):
        rel = p.relative_to(root)
        name = rel.parts[0] if len(rel.parts) > 1 else p.stem
        out.append(ObjectEntry(i, name, "mesh", seed=seed + i, path=str(p.resolve()), diameter_mm=diameter()))
    return out


def _vary_texture(tex: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-object "material": tint, contrast, gamma and sometimes desaturation of the albedo texture."""
    t = tex.astype(np.float32) / 255.0
    t = t * rng.uniform(0.75, 1.15, 3)[None, None]
    mean = t.mean()
    t = (t - mean) * rng.uniform(0.7, 1.3) + mean
    if rng.random() < 0.2:
        t = 0.5 * t + 0.5 * t.mean(-1, keepdims=True)
    t = np.clip(t, 0, 1) ** rng.uniform(0.7, 1.4)
    return np.clip(t * 255.0 + 0.5, 0, 255).astype(np.uint8)


def load_object_mesh(entry: ObjectEntry, diameter_mm: tuple[float, float] = (30.0, 400.0)):
    """The entry's Mesh in mm. Procedural: ``make_object(seed, family)`` (``make_textured_object`` for entries of the
    first generator) at the entry's diameter, with a varied texture.
    Mesh files: ``load_mesh(units="auto")``, rescaled to the entry's diameter when its size is outside the range
    (ShapeNet's unit-size models, broken units); records ``scale`` / ``diameter_mm`` on the entry."""
    from opformer_mf.synthetic.procedural import make_object, make_textured_object
    from opformer_mf.templates.mesh import Mesh, load_mesh

    rng = np.random.default_rng([entry.seed, 11])
    if entry.source == "procedural":
        faces = int(rng.integers(2000, 9000))
        if entry.family:
            m = make_object(entry.seed, entry.family, size_mm=entry.diameter_mm, faces_target=faces, texture_size=512)
        else:
            m = make_textured_object(entry.seed, size_mm=entry.diameter_mm, faces_target=faces, texture_size=512)
        return Mesh(m.vertices, m.faces, None, m.uvs, _vary_texture(m.texture, rng), name=m.name)
    if entry.source != "mesh":
        raise SyntheticDataError(f"object {entry.index}: unknown source {entry.source!r}")
    mesh = load_mesh(entry.path, units="auto")
    d = 2.0 * mesh.bounding_radius()
    lo, hi = diameter_mm
    scale = entry.scale if entry.scale != 1.0 else (1.0 if lo <= d <= hi else entry.diameter_mm / d)
    if scale != 1.0:
        S = np.diag([scale, scale, scale, 1.0])
        mesh = mesh.transformed(S)
    entry.scale = float(scale)
    entry.diameter_mm = float(2.0 * mesh.bounding_radius())
    return mesh


def mesh_cache_path(root: str | os.PathLike, index: int) -> Path:
    """``<root>/obj_XXXXXX.npz``; ``root`` is a data folder's ``meshes/``."""
    return Path(root) / f"obj_{index:06d}.npz"


def write_mesh_cache(path: Path, mesh) -> None:
    """The built mesh (mm, after scaling / material variation) as a plain .npz, written atomically."""
    import io

    from opformer_mf.files import atomic_write_bytes

    arrays = {"vertices": mesh.vertices, "faces": mesh.faces}
    for k in ("vertex_colors", "uvs", "texture"):
        if getattr(mesh, k) is not None:
            arrays[k] = getattr(mesh, k)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def read_mesh_cache(path: Path):
    """Mesh from :func:`write_mesh_cache`, or None when the file is unreadable (the caller rebuilds it)."""
    from opformer_mf.templates.mesh import Mesh

    try:
        with np.load(path, allow_pickle=False) as z:
            return Mesh(z["vertices"], z["faces"], z["vertex_colors"] if "vertex_colors" in z else None,
                        z["uvs"] if "uvs" in z else None, z["texture"] if "texture" in z else None,
                        name=path.stem)  # fmt: skip
    except (OSError, ValueError, KeyError) as e:
        log.warning("%s: unreadable mesh cache (%s); rebuilding the mesh", path, e)
        return None
