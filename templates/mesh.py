"""Triangle meshes for the CAD renderer: the `Mesh` container and a checked loader (OBJ/MTL, PLY incl. BOP, GLB/GLTF).

Everything downstream (renderer, NOCS, metrics) assumes millimetres in the object frame, so the loader is strict about
units and about inputs that would otherwise render as nothing or as garbage (NaNs, empty or degenerate geometry).
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opformer_mf.files import DataError
from opformer_mf.geometry import fibonacci_sphere

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")  # the mesh files load_mesh reads
DEFAULT_GREY = 0.7  # albedo of meshes that carry neither texture nor colours
_METRES_DIAGONAL_MM = 5.0  # a bbox diagonal below this (in "mm") is almost surely a model in metres
_MAX_ATLAS_SIDE = 8192


class MeshError(DataError):
    """A mesh file or array that cannot be used; the message names the file and the problem."""


class MeshFileNotFoundError(MeshError, FileNotFoundError):
    """The mesh file does not exist (also a FileNotFoundError, so either except clause catches it)."""


@dataclass(eq=False)  # eq=False: identity semantics and hashable, which the renderer's GPU cache relies on
class Mesh:
    vertices: np.ndarray  # [V, 3] float32 mm, object frame
    faces: np.ndarray  # [F, 3] int32
    vertex_colors: np.ndarray | None = None  # [V, 3] float32 in [0, 1]
    uvs: np.ndarray | None = None  # [V, 2] float32, OpenGL convention (v up, (0, 0) = bottom-left of the texture)
    texture: np.ndarray | None = None  # [H, W, 3] uint8, row 0 = top of the image
    name: str = ""
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        where = self.name or "mesh"
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise MeshError(f"{where}: vertices must be [V, 3], got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise MeshError(f"{where}: faces must be [F, 3] triangles, got {self.faces.shape}")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise MeshError(f"{where}: face indices out of range [0, {len(self.vertices)})")
        V = len(self.vertices)
        if self.vertex_colors is not None:
            self.vertex_colors = np.ascontiguousarray(self.vertex_colors, dtype=np.float32)
            if self.vertex_colors.shape != (V, 3):
                raise MeshError(f"{where}: vertex_colors must be [{V}, 3], got {self.vertex_colors.shape}")
        if self.uvs is not None:
            self.uvs = np.ascontiguousarray(self.uvs, dtype=np.float32)
            if self.uvs.shape != (V, 2):
                raise MeshError(f"{where}: uvs must be [{V}, 2], got {self.uvs.shape}")
        if self.texture is not None:
            self.texture = np.ascontiguousarray(self.texture)
            if self.texture.dtype != np.uint8 or self.texture.ndim != 3 or self.texture.shape[2] != 3:
                raise MeshError(f"{where}: texture must be [H, W, 3] uint8, got {self.texture.shape} "
                                f"{self.texture.dtype}")  # fmt: skip
        if (self.texture is None) != (self.uvs is None):
            raise MeshError(f"{where}: texture and uvs must be given together")

    # -- geometry helpers (cached: meshes are treated as immutable once built) --
    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    @property
    def is_textured(self) -> bool:
        return self.texture is not None and self.uvs is not None

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """(min [3], max [3]) float64 mm."""
        v = self.vertices.astype(np.float64)
        return v.min(0), v.max(0)

    def bbox_center(self) -> np.ndarray:
        """Centre of the axis-aligned 3D bounding box, [3] float64 mm (the NOCS centre)."""
        lo, hi = self.bbox()
        return 0.5 * (lo + hi)

    def bounding_radius(self) -> float:
        """Max distance of a vertex from the bbox centre, mm (the NOCS radius)."""
        d = self.vertices.astype(np.float64) - self.bbox_center()
        return float(np.sqrt((d * d).sum(1).max()))

    def diameter(self) -> float:
        """Max vertex-vertex distance, mm (BOP's object diameter). Exact; see `mesh_diameter`."""
        if "diameter" not in self._cache:
            self._cache["diameter"] = mesh_diameter(self.vertices)
        return self._cache["diameter"]

    def face_areas(self) -> np.ndarray:
        """[F] float64 mm^2."""
        v = self.vertices.astype(np.float64)
        tri = v[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def albedo_vertex_colors(self) -> np.ndarray:
        """Per-vertex albedo [V, 3] float32 for untextured rendering (uniform grey when the mesh has none)."""
        if self.vertex_colors is not None:
            return self.vertex_colors
        return np.full((self.num_vertices, 3), DEFAULT_GREY, np.float32)

    def transformed(self, T: np.ndarray) -> Mesh:
        """Copy with vertices mapped by a 4x4 similarity/rigid transform (x' = R x + t)."""
        T = np.asarray(T, np.float64)
        v = self.vertices.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        return Mesh(v, self.faces.copy(), self.vertex_colors, self.uvs, self.texture, name=self.name)


# --------------------------------------------------------------------------------------------------------------------
# diameter


def _max_pair_dist2(a: np.ndarray, b: np.ndarray, block: int = 2048) -> tuple[float, int, int]:
    """Max squared distance between rows of a [N,3] and b [M,3] (float64), blocked so memory stays ~block*M."""
    best, bi, bj = -1.0, 0, 0
    bn = (b * b).sum(1)
    for s in range(0, len(a), block):
        blk = a[s : s + block]
        d2 = (blk * blk).sum(1)[:, None] + bn[None, :] - 2.0 * blk @ b.T
        k = int(np.argmax(d2))
        i, j = divmod(k, len(b))
        if d2[i, j] > best:
            best, bi, bj = float(d2[i, j]), s + i, j
    # The dot-product form loses a little precision; recompute the winner directly.
    return float(((a[bi] - b[bj]) ** 2).sum()), bi, bj


def mesh_diameter(vertices: np.ndarray, exact_limit: int = 2048, leaf: int = 16) -> float:
    """Max distance between two vertices, mm. Exact.

    Small inputs: blocked all-pairs. Large inputs: the diameter is attained between convex-hull vertices, so keep only
    those; take a lower bound from extreme points along 128 directions; then a level-synchronous branch and bound over
    pairs of implicit k-d tree boxes (vectorised, one numpy pass per level), exact all-pairs on the surviving leaves.
    Near-spheres, where almost every antipodal pair is near-diametral, stay ~n^1.5 instead of n^2.
    """
    v = np.asarray(vertices, np.float64)
    if len(v) < 2:
        return 0.0
    if len(v) > exact_limit:
        try:
            from scipy.spatial import ConvexHull

            v = v[ConvexHull(v).vertices]
        except Exception:  # flat / degenerate point sets: Qhull refuses them; keep all points
            pass
    if len(v) <= exact_limit:
        return float(np.sqrt(_max_pair_dist2(v, v)[0]))

    # Lower bound from extremes along quasi-uniform directions (Fibonacci sphere).
    proj = v @ fibonacci_sphere(128).T
    ext = np.unique(np.concatenate([proj.argmax(0), proj.argmin(0)]))
    best2 = _max_pair_dist2(v[ext], v[ext])[0]

    # Implicit k-d tree: at level l, node k holds bounds[l][k]:bounds[l][k+1] of the permuted points.
    n = len(v)
    depth = int(np.ceil(np.log2(n / leaf)))
    pts = v.copy()
    bounds = [np.array([0, n])]
    for _ in range(depth):
        b = bounds[-1]
        mids = (b[:-1] + b[1:]) // 2
        for s, m, e in zip(b[:-1], mids, b[1:]):
            blk = pts[s:e]
            ax = int(np.argmax(np.ptp(blk, axis=0)))
            pts[s:e] = blk[np.argpartition(blk[:, ax], m - s)]
        nb = np.empty(2 * len(b) - 1, np.int64)
        nb[0::2], nb[1::2] = b, mids
        bounds.append(nb)
    lo = [np.minimum.reduceat(pts, b[:-1], axis=0) for b in bounds]
    hi = [np.maximum.reduceat(pts, b[:-1], axis=0) for b in bounds]

    def ub2(level: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        span = np.maximum(hi[level][i] - lo[level][j], hi[level][j] - lo[level][i])
        return (span * span).sum(1)

    I = np.zeros(1, np.int64)
    J = np.zeros(1, np.int64)
    for level in range(1, depth + 1):
        ci = np.stack([2 * I, 2 * I, 2 * I + 1, 2 * I + 1], 1).reshape(-1)
        cj = np.stack([2 * J, 2 * J + 1, 2 * J, 2 * J + 1], 1).reshape(-1)
        keep = ci <= cj  # unordered pairs; self-pairs yield 3 children
        I, J = ci[keep], cj[keep]
        u = ub2(level, I, J)
        # Cheap lower bound: first points of each surviving pair.
        first = bounds[level][:-1]
        d = pts[first[I]] - pts[first[J]]
        best2 = max(best2, float((d * d).sum(1).max()))
        keep = u > best2
        I, J = I[keep], J[keep]
        if len(I) == 0:
            return float(np.sqrt(best2))

    # Exact on surviving leaf pairs, most promising first, pruning with the improving bound.
    b = bounds[depth]
    sizes = np.diff(b)
    Lmax = int(sizes.max())
    idx = b[:-1, None] + np.minimum(np.arange(Lmax)[None], sizes[:, None] - 1)  # pad by repeating the last point
    leaf_pts = pts[idx]  # [n_leaves, Lmax, 3]
    u = ub2(depth, I, J)
    order = np.argsort(-u)
    I, J, u = I[order], J[order], u[order]
    chunk = max(1, 2**20 // (Lmax * Lmax))
    for s in range(0, len(I), chunk):
        if u[s] <= best2:
            break
        a, c = leaf_pts[I[s : s + chunk]], leaf_pts[J[s : s + chunk]]
        d2 = ((a[:, :, None, :] - c[:, None, :, :]) ** 2).sum(-1)
        best2 = max(best2, float(d2.max()))
    return float(np.sqrt(best2))


# --------------------------------------------------------------------------------------------------------------------
# loading


@dataclass
class _Part:
    """One piece of a scene in the object frame, before merging."""

    vertices: np.ndarray  # [V,3] float64
    faces: np.ndarray  # [F,3] int64
    colors: np.ndarray | None = None  # [V,3] float32
    uvs: np.ndarray | None = None  # [V,2] float64
    image: np.ndarray | None = None  # [H,W,3] uint8
    flat: np.ndarray | None = None  # [3] float32 material colour of an untextured material


def _pil_to_rgb(img, path: Path) -> np.ndarray:
    try:
        from PIL import Image

        if not isinstance(img, Image.Image):
            img = Image.fromarray(np.asarray(img))
        if img.mode in ("I;16", "I;16B", "I", "F"):  # 16-bit / float greyscale: scale to 8 bit first
            arr = np.asarray(img, dtype=np.float64)
            arr = arr / max(float(arr.max()), 1.0) * 255.0
            img = Image.fromarray(arr.astype(np.uint8))
        return np.ascontiguousarray(np.asarray(img.convert("RGB"), dtype=np.uint8))
    except Exception as e:  # pragma: no cover - defensive
        raise MeshError(f"{path}: texture image could not be decoded ({e})") from e


def _material_image_and_color(material) -> tuple[object | None, np.ndarray | None]:
    """(PIL image or None, RGB factor [3] in [0,1] or None) of a trimesh material.

    glTF (PBR): the base colour factor multiplies the texture, per the spec. OBJ (simple): Kd is ignored when map_Kd
    is present (exporters such as Blender write Kd 0.8 next to a texture that is meant as is) and is the flat colour
    otherwise.
    """
    if material is None:
        return None, None
    if hasattr(material, "baseColorFactor"):
        image = getattr(material, "baseColorTexture", None)
        bcf = material.baseColorFactor
        factor = None
        if bcf is not None:
            factor = np.asarray(bcf, np.float64)[:3]
            factor = factor / 255.0 if np.asarray(bcf).dtype == np.uint8 or factor.max() > 1.0 else factor
        return image, factor
    image = getattr(material, "image", None)
    diffuse = getattr(material, "diffuse", None)
    if image is not None or diffuse is None:
        return image, None
    return None, np.asarray(diffuse, np.float64)[:3] / 255.0


def _part_from_trimesh(g, path: Path) -> _Part:
    from trimesh.visual import ColorVisuals
    from trimesh.visual.texture import TextureVisuals

    vertices = np.asarray(g.vertices, np.float64)
    faces = np.asarray(g.faces, np.int64).reshape(-1, 3)
    part = _Part(vertices, faces)
    vis = g.visual
    if isinstance(vis, TextureVisuals):
        image, factor = _material_image_and_color(getattr(vis, "material", None))
        uv = None if vis.uv is None else np.asarray(vis.uv, np.float64)
        if image is not None and uv is not None and uv.shape == (len(vertices), 2):
            rgb = _pil_to_rgb(image, path)
            if factor is not None and not np.allclose(factor, 1.0):
                rgb = np.clip(rgb.astype(np.float32) * factor[None, None].astype(np.float32), 0, 255).astype(np.uint8)
            part.uvs, part.image = uv, rgb
        elif factor is not None:
            part.flat = factor.astype(np.float32)
    elif isinstance(vis, ColorVisuals) and vis.kind is not None:
        if vis.kind == "face":
            # Exact face colours: give every face its own three vertices.
            fc = np.asarray(vis.face_colors, np.float32)[:, :3] / 255.0
            part.vertices = vertices[faces].reshape(-1, 3)
            part.faces = np.arange(3 * len(faces), dtype=np.int64).reshape(-1, 3)
            part.colors = np.repeat(fc, 3, axis=0)
        else:
            part.colors = np.asarray(vis.vertex_colors, np.float32)[:, :3] / 255.0
    return part


_IMAGE_MAGIC = ((b"\x89PNG\r\n\x1a\n", "PNG"), (b"\xff\xd8\xff", "JPEG"), (b"GIF8", "GIF"), (b"II*\x00", "TIFF"),
                (b"MM\x00*", "TIFF"), (b"RIFF", "RIFF (WebP?)"))  # a picture renamed to a mesh's extension


def _referenced_textures(path: Path, head: bytes) -> list[str]:
    """Texture file names a PLY/OBJ says it uses, so a missing one is an error rather than a grey model."""
    ext = path.suffix.lower()
    names: list[str] = []
    if ext == ".ply":
        end = head.find(b"end_header")
        header = head[: end if end >= 0 else len(head)].decode("latin-1", "replace")
        names += re.findall(r"(?im)^comment\s+texturefile\s+(.+?)\s*$", header)
    elif ext == ".obj":
        for mtl in re.findall(rb"(?m)^mtllib\s+(.+?)\s*$", head):
            mtl_path = path.parent / mtl.decode("utf-8", "replace")
            if not mtl_path.is_file():
                names.append(str(mtl_path.name))
                continue
            text = mtl_path.read_bytes()[: 4 * 2**20].decode("utf-8", "replace")
            names += [m.split()[-1] for m in re.findall(r"(?m)^\s*map_Kd\s+(.+?)\s*$", text)]
    return names


def _flat_colors(p: _Part) -> np.ndarray:
    """[V,3] float32: the part's material colour (or grey) at every vertex."""
    c = p.flat if p.flat is not None else np.full(3, DEFAULT_GREY)
    return np.tile(np.asarray(c, np.float32).reshape(1, 3), (len(p.vertices), 1))


def _merge_parts(
    parts: list[_Part], path: Path
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Concatenate parts: one texture kept as is, several packed into an atlas, else baked to vertex colours."""
    offs = np.cumsum([0] + [len(p.vertices) for p in parts])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offs[:-1])])
    textured = [p for p in parts if p.image is not None]
    if not textured:
        if all(p.colors is None and p.flat is None for p in parts):
            return vertices, faces, None, None, None
        cols = [p.colors if p.colors is not None else _flat_colors(p) for p in parts]
        return vertices, faces, np.concatenate(cols).astype(np.float32), None, None

    # Instanced nodes and shared materials arrive as copies: identify images by content.
    canon: dict[tuple, np.ndarray] = {}
    for p in textured:
        key = (p.image.shape, hashlib.blake2b(p.image.tobytes(), digest_size=16).digest())
        p.image = canon.setdefault(key, p.image)
    if len(parts) == len(textured) and len(canon) == 1:
        return vertices, faces, None, np.concatenate([p.uvs for p in parts]), textured[0].image

    # Several materials. Pack into an atlas when every part is texture- or flat-coloured and UVs do not wrap.
    packable = all(p.colors is None for p in parts) and all(
        p.uvs.min() >= -1e-3 and p.uvs.max() <= 1 + 1e-3 for p in textured
    )
    if packable:
        atlas = _pack_atlas(parts)
        if atlas is not None:
            return vertices, faces, None, atlas[0], atlas[1]
    warnings.warn(f"{path}: {len(parts)} parts with different materials could not be packed; baking to vertex colours")
    cols = []
    for p in parts:
        if p.image is not None:
            cols.append(_sample_bilinear(p.image, p.uvs))
        elif p.colors is not None:
            cols.append(p.colors)
        else:
            cols.append(_flat_colors(p))
    return vertices, faces, np.concatenate(cols).astype(np.float32), None, None


def _sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Colours [N,3] float32 in [0,1] of an image (row 0 = top) at GL-convention UVs (repeat wrapping)."""
    H, W = image.shape[:2]
    x = (uv[:, 0] % 1.0) * W - 0.5
    y = ((1.0 - uv[:, 1]) % 1.0) * H - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    img = image.astype(np.float32) / 255.0

    def at(yy, xx):
        return img[np.clip(yy, 0, H - 1), np.clip(xx, 0, W - 1)]

    return ((at(y0, x0) * (1 - fx) + at(y0, x0 + 1) * fx) * (1 - fy)
            + (at(y0 + 1, x0) * (1 - fx) + at(y0 + 1, x0 + 1) * fx) * fy).astype(np.float32)  # fmt: skip


def _pack_atlas(parts: list[_Part]) -> tuple[np.ndarray, np.ndarray] | None:
    """Shelf-pack part textures (and 4x4 swatches for flat materials) into one image; returns (uvs [V,2], atlas)."""
    pad = 2
    tiles: list[np.ndarray] = []
    tile_of: list[int] = []  # tile index of each part; parts sharing an image share its tile
    seen: dict[int, int] = {}
    for p in parts:
        if p.image is not None:
            if id(p.image) not in seen:
                seen[id(p.image)] = len(tiles)
                tiles.append(p.image)
            tile_of.append(seen[id(p.image)])
        else:
            flat = p.flat if p.flat is not None else np.full(3, DEFAULT_GREY)
            tile_of.append(len(tiles))
            tiles.append(np.tile((np.asarray(flat) * 255 + 0.5).astype(np.uint8), (4, 4, 1)))
    area = sum((t.shape[0] + 2 * pad) * (t.shape[1] + 2 * pad) for t in tiles)
    width = min(_MAX_ATLAS_SIDE, max(max(t.shape[1] for t in tiles) + 2 * pad, int(np.sqrt(area) * 1.2)))
    order = sorted(range(len(tiles)), key=lambda i: -tiles[i].shape[0])
    pos = [None] * len(tiles)
    x = y = shelf_h = 0
    for i in order:
        h, w = tiles[i].shape[:2]
        if w + 2 * pad > width:
            return None
        if x + w + 2 * pad > width:
            x, y, shelf_h = 0, y + shelf_h, 0
        pos[i] = (y + pad, x + pad)
        x += w + 2 * pad
        shelf_h = max(shelf_h, h + 2 * pad)
    height = y + shelf_h
    if height > _MAX_ATLAS_SIDE:
        return None
    atlas = np.zeros((height, width, 3), np.uint8)
    for t, (r0, c0) in zip(tiles, pos):
        h, w = t.shape[:2]
        # Edge-replicate into the padding so linear/mip filtering does not bleed neighbours in.
        atlas[r0 - pad : r0 + h + pad, c0 - pad : c0 + w + pad] = np.pad(t, ((pad, pad), (pad, pad), (0, 0)),
                                                                         mode="edge")  # fmt: skip
    uvs = []
    for p, ti in zip(parts, tile_of):
        (r0, c0), (h, w) = pos[ti], tiles[ti].shape[:2]
        if p.image is not None:
            uv = np.clip(p.uvs, 0.0, 1.0)
            u = (c0 + uv[:, 0] * w) / width
            v = 1.0 - (r0 + (1.0 - uv[:, 1]) * h) / height
        else:
            u = np.full(len(p.vertices), (c0 + w / 2) / width)
            v = np.full(len(p.vertices), 1.0 - (r0 + h / 2) / height)
        uvs.append(np.stack([u, v], 1))
    return np.concatenate(uvs), atlas


_UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def load_mesh(path: str | os.PathLike, units: str = "mm", max_bytes: int = 512 * 2**20) -> Mesh:
    """Load a triangle mesh in millimetres.

    Formats: OBJ (+MTL + texture), PLY (vertex/face colours; BOP's `comment TextureFile` + `texture_u/v`), GLB/GLTF
    (scene flattened with its node transforms; one material keeps its texture, several are packed into an atlas or,
    failing that, baked to vertex colours), and whatever else trimesh reads (STL, OFF, ...; grey).

    units: "mm" (default; a model whose bbox diagonal is < 5 is rejected as probably metres), "m", "cm", or "auto"
    (diagonal < 5 -> metres, else millimetres). Degenerate (zero-area) faces are dropped, unreferenced vertices removed.
    Meshes with neither texture nor colours get a uniform grey (DEFAULT_GREY) as vertex colours.
    Raises MeshError (MeshFileNotFoundError for a missing file), naming the file and the problem.
    """
    path = Path(path)
    if units not in (*_UNIT_SCALE, "auto"):
        raise MeshError(f"{path}: units must be one of mm, cm, m, auto; got {units!r}")
    if not path.exists():
        raise MeshFileNotFoundError(f"{path}: mesh file not found")
    if not path.is_file():
        raise MeshError(f"{path}: not a regular file")
    size = path.stat().st_size
    if size > max_bytes:
        raise MeshError(f"{path}: file is {size / 2**20:.1f} MiB, over the {max_bytes / 2**20:.0f} MiB limit "
                        "(max_bytes)")  # fmt: skip
    if size == 0:
        raise MeshError(f"{path}: empty file")
    with open(path, "rb") as f:
        head = f.read(1 << 20)
    for magic, kind in _IMAGE_MAGIC:
        if head.startswith(magic):
            raise MeshError(f"{path}: not a mesh (the file is a {kind} image)")

    import trimesh

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = trimesh.load_scene(str(path), process=False)
    except Exception as e:
        raise MeshError(f"{path}: not a readable mesh ({type(e).__name__}: {e})") from e

    geoms = scene.dump()
    meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
    if not meshes:
        kinds = sorted({type(g).__name__ for g in geoms})
        if any(isinstance(g, trimesh.PointCloud) for g in geoms):
            raise MeshError(f"{path}: holds a point cloud without faces, not a mesh")
        raise MeshError(f"{path}: empty mesh (no triangles found{'; got ' + ', '.join(kinds) if kinds else ''})")
    parts = [_part_from_trimesh(g, path) for g in meshes if len(g.faces) and len(g.vertices)]
    if not parts:
        raise MeshError(f"{path}: empty mesh (0 faces)")

    referenced = _referenced_textures(path, head)
    if referenced and not any(p.image is not None for p in parts):
        found = [n for n in referenced if (path.parent / n).is_file()]
        if found:
            raise MeshError(f"{path}: texture {', '.join(str(path.parent / n) for n in found)} could not be decoded "
                            "(corrupt or not an image)")  # fmt: skip
        raise MeshError(f"{path}: references texture/material {', '.join(referenced)} that could not be loaded "
                        "(missing file?)")  # fmt: skip

    vertices, faces, colors, uvs, texture = _merge_parts(parts, path)

    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices).all(1)).sum())
        raise MeshError(f"{path}: {bad} vertices are NaN or infinite")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise MeshError(f"{path}: face indices out of range")

    # Zero-area faces render nothing and break normals; drop them, but refuse a mesh that is only those.
    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    diag = float(np.linalg.norm(vertices[faces.ravel()].max(0) - vertices[faces.ravel()].min(0)))
    keep = area2 > (1e-10 * max(diag, 1e-30)) ** 2
    if not keep.any():
        raise MeshError(f"{path}: all {len(faces)} faces have zero area")
    if not keep.all():
        log.info("%s: dropped %d zero-area faces", path, int((~keep).sum()))
        faces = faces[keep]

    # Remove unreferenced vertices so the bbox / NOCS frame is that of the visible surface.
    used = np.unique(faces.ravel())
    if len(used) < len(vertices):
        remap = np.full(len(vertices), -1, np.int64)
        remap[used] = np.arange(len(used))
        vertices, faces = vertices[used], remap[faces]
        colors = None if colors is None else colors[used]
        uvs = None if uvs is None else uvs[used]

    diag = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    if units == "auto":
        units = "m" if diag < _METRES_DIAGONAL_MM else "mm"
        log.info("%s: units=auto picked %s (bbox diagonal %.4g in file units)", path, units, diag)
    elif units == "mm" and diag < _METRES_DIAGONAL_MM:
        raise MeshError(
            f"{path}: bounding-box diagonal is {diag:.4g}, which in millimetres is implausibly small; "
            f"the model is probably in metres: pass --units m (units='m') or --units auto"
        )
    vertices = vertices * _UNIT_SCALE[units]
    if np.abs(vertices).max() > 1e7:
        raise MeshError(f"{path}: coordinates up to {np.abs(vertices).max():.3g} mm; not a plausible object model")

    if colors is None and texture is None:
        colors = np.full((len(vertices), 3), DEFAULT_GREY, np.float32)
    return Mesh(vertices, faces, colors, uvs, texture, name=path.name)
