"""An object that renders RGB, depth and NOCS at any pose and camera: the CAD mesh or the NeRF of onboarding.

Pose refinement (``opformer_mf.estimator.refine``) renders the object at the current estimate and compares; it only
needs this protocol, so it works the same on a CAD mesh (through the project's GL renderer) and on the NeRF that
model-free onboarding trained. ``load_renderable`` opens either from a file; ``renderable_for_templates`` finds the
one a TemplateSet was made from (``source["object"]``, with fallbacks for sets written before that key existed).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np

from opformer_mf.files import DataError
from opformer_mf.geometry import check_K
from opformer_mf.nocs import ObjectFrame, object_frame_from_points

from .mesh import MESH_SUFFIXES, Mesh, load_mesh
from .template_set import OBJECT_KEY, TemplateSet

__all__ = ["MeshRenderable", "NerfRenderable", "RenderBatch", "Renderable", "RenderableError",
           "find_object_file", "load_renderable", "renderable_for_templates", "renderables_for"]  # fmt: skip

log = logging.getLogger(__name__)

_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's default container


class RenderableError(DataError):
    """An object file that cannot be rendered (not a NeRF or a mesh), or a TemplateSet without a known object."""


@dataclass
class RenderBatch:
    """B renders of one object. Background is black RGB, depth 0 and xyz 0."""

    rgb: np.ndarray  # [B, H, W, 3] uint8
    depth: np.ndarray  # [B, H, W] float32 camera z (mm), 0 = no surface
    xyz: np.ndarray  # [B, H, W, 3] float32 object coordinates (mm) of the surface, 0 where none
    mask: np.ndarray = field(init=False)  # [B, H, W] bool == depth > 0

    def __post_init__(self) -> None:
        self.mask = self.depth > 0

    def __len__(self) -> int:
        return len(self.depth)

    def nocs(self, frame: ObjectFrame) -> np.ndarray:
        """[B, H, W, 3] float32 NOCS in [0, 1] on the mask, 0 outside."""
        n = (self.xyz - frame.center.astype(np.float32)) * np.float32(0.5 / frame.radius) + np.float32(0.5)
        return (np.clip(n, 0.0, 1.0) * self.mask[..., None]).astype(np.float32)


@runtime_checkable
class Renderable(Protocol):
    """Renders one object (mm, OpenCV cameras). ``frame`` is its NOCS normalisation (centre, bounding radius)."""

    frame: ObjectFrame
    name: str

    def render(self, K: np.ndarray, poses: np.ndarray, width: int, height: int) -> RenderBatch:
        """K [3, 3] or [B, 3, 3]; poses [B, 4, 4] T_cam_from_obj (mm) -> B renders of width x height."""
        ...


def _check_batch(K: np.ndarray, poses: np.ndarray, width: int, height: int, where: str
                 ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    T = np.asarray(poses, np.float64)
    T = T[None] if T.shape == (4, 4) else T
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"{where}: poses must be finite [B, 4, 4], got shape {T.shape}")
    Ks = np.asarray(K, np.float64)
    Ks = np.broadcast_to(Ks, (len(T), 3, 3)) if Ks.shape == (3, 3) else Ks
    if Ks.shape != (len(T), 3, 3):
        raise ValueError(f"{where}: K must be [3, 3] or [{len(T)}, 3, 3], got {Ks.shape}")
    for k in Ks:
        check_K(k, f"{where}: K")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"{where}: bad image size {width}x{height}")
    return np.ascontiguousarray(Ks), T


class MeshRenderable:
    """A CAD mesh through the project's GL renderer (``templates.renderer``), one GL context per image size."""

    def __init__(self, mesh: Mesh, frame: ObjectFrame | None = None, light=None, max_contexts: int = 4) -> None:
        self.mesh = mesh
        self.frame = frame or object_frame_from_points(mesh.vertices)  # the CAD templates' frame (templates.cad)
        self.name = mesh.name or "mesh"
        self.light = light
        self.max_contexts = int(max_contexts)
        self._renderers: dict[tuple[int, int], object] = {}

    def _renderer(self, width: int, height: int):
        from .renderer import Renderer

        key = (int(width), int(height))
        r = self._renderers.pop(key, None)
        if r is None:
            r = Renderer(*key)
            while len(self._renderers) >= self.max_contexts:  # least recently used goes
                self._renderers.pop(next(iter(self._renderers))).close()
        self._renderers[key] = r
        return r

    def render(self, K: np.ndarray, poses: np.ndarray, width: int, height: int) -> RenderBatch:
        Ks, T = _check_batch(K, poses, width, height, f"{self.name}: render")
        out = self._renderer(width, height).render(self.mesh, Ks, T, light=self.light)
        return RenderBatch(out.rgb, out.depth, out.xyz)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


class NerfRenderable:
    """A trained ``NerfModel`` (onboarding's ``nerf.pt``) with the templates' surface: the median termination depth.

    ``frame``: the NOCS frame of the object's TemplateSet (``templates_from_nerf`` estimates it from the density, which
    takes a density-grid pass); estimated here the same way when not given.
    """

    def __init__(self, model, frame: ObjectFrame | None = None, name: str = "nerf") -> None:
        self.model = model
        self.frame = frame or model.estimate_object_frame()
        self.name = name

    def render(self, K: np.ndarray, poses: np.ndarray, width: int, height: int) -> RenderBatch:
        from .from_nerf import SURFACE

        Ks, T = _check_batch(K, poses, width, height, f"{self.name}: render")
        B, H, W = len(T), int(height), int(width)
        rgb = np.empty((B, H, W, 3), np.uint8)
        depth = np.empty((B, H, W), np.float32)
        xyz = np.empty((B, H, W, 3), np.float32)
        for i in range(B):  # the NeRF renders one camera at a time; masking on its device
            r = self.model.render_tensors(Ks[i], T[i], W, H, surface=SURFACE)
            hit = (r["depth"] > 0)[..., None]
            rgb[i] = (r["rgb"] * hit).cpu().numpy()  # black background, as the CAD renders and the templates
            depth[i] = r["depth"].cpu().numpy()
            xyz[i] = r["xyz"].cpu().numpy()
        return RenderBatch(rgb, depth, xyz)


# --------------------------------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------------------------------
def _not_renderable(path: Path, why: str = "") -> RenderableError:
    return RenderableError(f"{path}: not a NeRF or a mesh{' (' + why + ')' if why else ''}; expected onboarding's "
                           f"nerf.pt or a mesh file ({' '.join(MESH_SUFFIXES)})")  # fmt: skip


def load_renderable(path: str | os.PathLike, device: str = "auto", frame: ObjectFrame | None = None,
                    units: str = "mm") -> Renderable:  # fmt: skip
    """A NeRF file saved by onboarding (``NerfModel.save``) or a mesh (``load_mesh``, in ``units``) as a Renderable.

    Raises RenderableError (a DataError) when the file is neither, FileNotFoundError when it is missing, and the
    mesh loader's MeshError for a mesh file it cannot read.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: object file not found")
    if not path.is_file():
        raise _not_renderable(path, "a directory")
    with open(path, "rb") as f:
        head = f.read(4)
    if path.suffix.lower() in MESH_SUFFIXES:
        return MeshRenderable(load_mesh(path, units=units), frame=frame)
    if head != _ZIP_MAGIC:
        raise _not_renderable(path)
    import torch

    from opformer_mf.devices import resolve_device
    from opformer_mf.nerf.model import NerfModel

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a zip that is not a torch file, or one with objects weights_only refuses
        raise _not_renderable(path, f"torch.load: {str(e).strip().splitlines()[0][:120]}") from None
    try:
        model = NerfModel.from_payload(payload, str(path))
    except ValueError:
        raise _not_renderable(path, "a torch file without an opformer-mf NeRF") from None
    model = model.to(resolve_device(device)).eval()
    return NerfRenderable(model, frame=frame, name=path.name)


def find_object_file(ts: TemplateSet) -> Path | None:
    """The object file a TemplateSet was made from, or None when it is not recorded and not found.

    ``source["object"]`` first (a relative path is taken against the set's directory). Sets written before that key:
    a CAD set's ``source["from"]`` when it names a mesh file, a NeRF set's ``../nerf/nerf.pt`` (onboarding's layout).
    """
    src = ts.source or {}
    base = Path(ts.directory) if ts.directory is not None else None

    def resolve(v) -> list[Path]:
        if not isinstance(v, str) or not v:
            return []
        p = Path(v)
        return [p] if p.is_absolute() or base is None else [base / p, p]

    cands = resolve(src.get(OBJECT_KEY))
    if src.get("type") == "cad":
        cands += [p for p in resolve(src.get("from")) if p.suffix.lower() in MESH_SUFFIXES]
    if src.get("type") == "nerf" and base is not None:
        cands.append(base.parent / "nerf" / "nerf.pt")
    return next((p for p in cands if p.is_file()), None)


def renderable_for_templates(ts: TemplateSet, device: str = "auto") -> Renderable:
    """The Renderable of the object a TemplateSet came from, in the set's NOCS frame (RenderableError if unknown)."""
    p = find_object_file(ts)
    if p is None:
        where = ts.directory or f"TemplateSet of object {ts.obj_id}"
        raise RenderableError(f"{where}: the object it was made from is not recorded or not found "
                              f"(source {ts.source}); pass the object file (--object FILE)")  # fmt: skip
    log.info("object %d: rendering %s", ts.obj_id, p)
    return load_renderable(p, device=device, frame=ts.frame)


def renderables_for(sets: Mapping[int, TemplateSet], object_file: str | os.PathLike | None = None,
                    device: str = "auto") -> dict[int, Renderable]:  # fmt: skip
    """{obj_id: Renderable} for the objects of an image's TemplateSets (what ``refine`` takes).

    ``object_file`` (``--object FILE``) is the object of the only set; without it each set's recorded object is used,
    and a set whose object cannot be found is left out with a warning (its poses then stay coarse). Errors of an
    explicit ``object_file`` (missing, not a NeRF or a mesh) raise.
    """
    if object_file is not None:
        if len(sets) != 1:
            raise RenderableError(f"--object {object_file}: one object file for {len(sets)} template sets (objects "
                                  f"{sorted(sets)}); refinement then renders the objects the sets record")  # fmt: skip
        (oid, ts), = sets.items()
        return {int(oid): load_renderable(object_file, device=device, frame=ts.frame)}
    out: dict[int, Renderable] = {}
    for oid, ts in sets.items():
        try:
            out[int(oid)] = renderable_for_templates(ts, device=device)
        except (RenderableError, FileNotFoundError, ValueError) as e:
            log.warning("object %d is not refined: %s", oid, e)
    return out
