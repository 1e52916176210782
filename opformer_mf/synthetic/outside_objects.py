"""Evaluation-only objects made another way than the training generator (issue 21): never train on them.

Each object is 2-4 ``trimesh.creation`` primitives (capsules, cones, annuli, tori, boxes) at random sizes and
orientations, each centred on a surface point of the parts before it (so the parts touch or interpenetrate) and
concatenated; every part is subdivided uniformly (no T-junctions) to a common edge length, so the object has roughly
2-10k faces; then the whole is bent by a smooth random displacement field (a sum of four sinusoids of wavelength
0.6-2 object sizes, amplitude 1-4 % each) and a taper, scaled to a bounding-sphere diameter of 40-250 mm
(log-uniform) and centred on its bounding box.

Appearance: about one in four is textureless (one flat vertex colour); the others carry a texture through a box
(tri-planar) UV atlas: each face goes to one of six charts by its dominant normal axis and sign, projected along that
axis (not mirrored, so printed text reads right from outside), with a 3 x 2 cell atlas. Textures are checkerboards,
stripes at a random angle, printed labels (words in OpenCV's Hershey fonts, drawn with ``cv2.putText``) or a stripe /
checker band under a label. The shapes differ from ``synthetic.procedural``'s families (no parametric patches, no
revolved profiles, no superquadrics) and the textures use none of ``synthetic.textures``' photographs or words.
No symmetries are declared: the multi-part, deformed shapes are asymmetric.
"""

from __future__ import annotations

import numpy as np

from opformer_mf.templates.mesh import Mesh

__all__ = ["PRIMITIVES", "outside_objects"]

PRIMITIVES = ("capsule", "cone", "annulus", "torus", "box")
TEXTURES = ("checker", "stripes", "label", "band")
_WORDS = ("KEEP DRY", "FRAGILE", "Batch 7731", "Model X-20", "THIS SIDE UP", "24 V DC", "Handle with care", "No. 4",
          "ACME", "Serial", "ZINC", "Rev B", "LOT 88", "250 W", "ISO 9001", "Danger", "OPEN", "Part 1138", "Gizmo",
          "HEAVY", "ohm", "Qty 12", "Nord", "Kappa", "Tool kit", "PUSH", "Zebra", "Delta 5")  # fmt: skip


def _primitive(rng: np.random.Generator, kind: str):
    """One part at unit scale (about 0.2-1), centred on its own origin."""
    import trimesh.creation as tc

    u = rng.uniform
    if kind == "capsule":
        return tc.capsule(height=u(0.3, 1.0), radius=u(0.1, 0.3), count=[12, 12])
    if kind == "cone":
        return tc.cone(radius=u(0.15, 0.45), height=u(0.3, 1.0), sections=16)
    if kind == "annulus":
        r = u(0.1, 0.3)
        return tc.annulus(r_min=r, r_max=r + u(0.08, 0.25), height=u(0.06, 0.35), sections=24)
    if kind == "torus":
        return tc.torus(u(0.2, 0.45), u(0.05, 0.14), major_sections=24, minor_sections=10)
    if kind == "box":
        return tc.box(extents=u(0.12, 0.9, 3))
    raise ValueError(f"primitive must be one of {PRIMITIVES}, got {kind!r}")


def _shape(rng: np.random.Generator, faces_target: int) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3] float64 at unit scale, faces [F, 3]) of one multi-part, deformed object."""
    import trimesh

    from opformer_mf.geometry import random_rotation

    parts = []
    for k in range(int(rng.integers(2, 5))):
        p = _primitive(rng, PRIMITIVES[int(rng.integers(len(PRIMITIVES)))])
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        if parts:  # centred on a surface point of an earlier part
            prev = parts[int(rng.integers(len(parts)))]
            T[:3, 3] = prev.vertices[int(rng.integers(len(prev.vertices)))]
        p.apply_transform(T)
        parts.append(p)
    # Subdivide the coarsest part (longest edge) while the face budget allows: even edges over the object.
    while True:
        total = sum(len(p.faces) for p in parts)
        order = np.argsort([-p.edges_unique_length.max() for p in parts])
        k = next((int(k) for k in order if total + 3 * len(parts[k].faces) <= faces_target), None)
        if k is None:
            break
        parts[k] = parts[k].subdivide()
    mesh = trimesh.util.concatenate(parts)
    v = np.asarray(mesh.vertices, np.float64)
    v -= 0.5 * (v.min(0) + v.max(0))
    size = float(np.linalg.norm(v, axis=1).max())
    for _ in range(4):  # smooth displacement field
        w = rng.normal(size=3)
        w *= 2 * np.pi / (np.linalg.norm(w) * size * rng.uniform(0.6, 2.0))
        d = rng.normal(size=3)
        v += (rng.uniform(0.01, 0.04) * size * d / np.linalg.norm(d)) * np.sin(v @ w + rng.uniform(0, 2 * np.pi))[:, None]
    ax = int(rng.integers(3))
    taper = 1.0 + rng.uniform(-0.25, 0.25) * v[:, ax] / size
    for a in range(3):
        if a != ax:
            v[:, a] *= taper
    return v, np.asarray(mesh.faces, np.int64)


def _box_uv(vertices: np.ndarray, faces: np.ndarray, margin: float = 0.02
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tri-planar atlas: (vertices [V', 3], faces [F, 3], uvs [V', 2]) with vertices split between the six charts."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    axis = np.abs(n).argmax(1)
    chart = 2 * axis + (n[np.arange(len(n)), axis] < 0)
    key = faces.reshape(-1) * 6 + np.repeat(chart, 3)
    uniq, inv = np.unique(key, return_inverse=True)
    vid, ch = uniq // 6, uniq % 6
    p = vertices[vid]
    lo, ext = vertices.min(0), max(float(np.ptp(vertices, 0).max()), 1e-9)
    a = ch // 2
    i, j = (a + 1) % 3, (a + 2) % 3
    s = (p[np.arange(len(p)), i] - lo[i]) / ext
    t = (p[np.arange(len(p)), j] - lo[j]) / ext
    s = np.where(ch % 2 == 1, 1.0 - s, s)  # the negative side, seen from outside, runs the other way
    col, row = ch % 3, ch // 3
    uv = np.stack([(col + margin + s * (1 - 2 * margin)) / 3.0, (row + margin + t * (1 - 2 * margin)) / 2.0], 1)
    return p, inv.reshape(-1, 3), uv


def _colour(rng: np.random.Generator) -> tuple[int, int, int]:
    import cv2

    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(40, 230), rng.uniform(50, 250)]]], np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def _pattern(rng: np.random.Generator, size: int, kind: str) -> np.ndarray:
    ys, xs = np.mgrid[0:size, 0:size]
    a, b = np.array(_colour(rng), np.uint8), np.array(_colour(rng), np.uint8)
    if kind == "checker":
        cell = int(rng.integers(max(2, size // 64), max(3, size // 10)))
        sel = ((xs // cell + ys // cell) % 2).astype(bool)
    else:
        ang = rng.uniform(0, np.pi)
        period = rng.uniform(size / 50, size / 8)
        sel = np.sin(2 * np.pi * (xs * np.cos(ang) + ys * np.sin(ang)) / period) > rng.uniform(-0.5, 0.5)
    return np.where(sel[..., None], a, b).astype(np.uint8)


def _label(rng: np.random.Generator, img: np.ndarray) -> None:
    """Words in Hershey fonts, a few per atlas cell (so every chart shows some print)."""
    import cv2

    S = img.shape[0]
    cw, chh = S // 3, S // 2
    ink = [(20, 20, 20), (240, 240, 240), _colour(rng)]
    for c in range(6):
        x0, y0 = (c % 3) * cw, (c // 3) * chh
        for _ in range(int(rng.integers(2, 5))):
            scale = float(rng.uniform(0.4, 1.3)) * S / 512
            org = (x0 + int(rng.integers(0, cw // 3)), y0 + int(rng.integers(chh // 6, chh)))
            font = int(rng.choice([0, 1, 2, 3, 4, 5, 6, 7])) | (16 if rng.random() < 0.3 else 0)
            cv2.putText(img, _WORDS[int(rng.integers(len(_WORDS)))], org, font, scale, ink[int(rng.integers(3))],
                        max(1, round(scale * rng.uniform(1, 3))), cv2.LINE_AA)  # fmt: skip


def _texture(rng: np.random.Generator, size: int) -> np.ndarray:
    kind = TEXTURES[int(rng.integers(len(TEXTURES)))]
    if kind in ("checker", "stripes"):
        return _pattern(rng, size, kind)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = _colour(rng)
    if kind == "band":
        y0, y1 = sorted(rng.integers(0, size, 2))
        img[y0:y1] = _pattern(rng, size, "checker" if rng.random() < 0.5 else "stripes")[y0:y1]
    _label(rng, img)
    return img


def outside_objects(n: int, seed: int = 0, size_mm: tuple[float, float] = (40.0, 250.0),
                    faces: tuple[int, int] = (3000, 10000), texture_size: int = 512,
                    textureless_fraction: float = 0.25) -> list[Mesh]:
    """n evaluation-only meshes (mm, origin at the bbox centre) as the module docstring describes; seeded."""
    if n < 1:
        raise ValueError(f"outside_objects: n must be >= 1, got {n}")
    if not 0 < size_mm[0] <= size_mm[1]:
        raise ValueError(f"outside_objects: size_mm must be 0 < min <= max, got {size_mm}")
    if not 100 <= faces[0] <= faces[1]:
        raise ValueError(f"outside_objects: faces must be 100 <= min <= max, got {faces}")
    if texture_size < 16:
        raise ValueError(f"outside_objects: texture_size must be >= 16, got {texture_size}")
    out = []
    for i, ss in enumerate(np.random.SeedSequence(int(seed)).spawn(int(n))):
        rng = np.random.default_rng(ss)
        v, f = _shape(rng, int(rng.integers(faces[0], faces[1] + 1)))
        diameter = float(np.exp(rng.uniform(np.log(size_mm[0]), np.log(size_mm[1]))))
        v = v - 0.5 * (v.min(0) + v.max(0))
        v *= 0.5 * diameter / np.linalg.norm(v, axis=1).max()
        name = f"outside_{seed}_{i}"
        if rng.random() < textureless_fraction:
            colour = np.array(_colour(rng), np.float32) / 255.0
            out.append(Mesh(v, f, vertex_colors=np.tile(colour, (len(v), 1)), name=name))
        else:
            vv, ff, uv = _box_uv(v, f)
            out.append(Mesh(vv, ff, uvs=uv, texture=_texture(rng, texture_size), name=name))
    return out
