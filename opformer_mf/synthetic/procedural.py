"""Procedurally generated textured objects: training data for unseen-object pose estimation, and test fixtures.

``make_textured_object`` is the first generator (five kinds, pattern textures); test sets and fixtures keep using
it so their objects stay the same. ``make_object`` is the training generator: the :data:`FAMILIES` (those five plus
revolved bottles / vases / cans / bowls / cups, bevelled extrusions, plates with holes, superquadrics, mugs with
handles, thin parts, deformed shapes and assemblies of several primitives) with textures from
``synthetic.textures`` (patterns, photographs, printed labels, flat colours).

Every object has a unique UV chart per surface patch (no mirrored or repeated texture), and a texture made of random
patterns plus random marks and glyphs, so that texture disambiguates geometric symmetries (a textured cylinder is not
rotationally symmetric) and gives feature matching something to hold on to.
"""

from __future__ import annotations

import numpy as np

from opformer_mf.templates.mesh import Mesh

KINDS = ("box", "cylinder", "blob", "torus", "composite")
PATTERNS = ("checker", "stripes", "noise", "blobs")
_DEFAULT_FACES = 8000


# --------------------------------------------------------------------------------------------------------------------
# parametric patches


def _grid(nu: int, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regular (nu+1)x(nv+1) grid on [0,1]^2: (s [N], t [N], faces [2 nu nv, 3]); CCW in (s, t)."""
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return s.reshape(-1), t.reshape(-1), faces


def _to_rect(s: np.ndarray, t: np.ndarray, rect: tuple[float, float, float, float], margin: float = 0.01) -> np.ndarray:
    """Map (s, t) in [0,1]^2 into the UV rectangle (u0, v0, u1, v1), inset by a margin against mip bleeding."""
    u0, v0, u1, v1 = rect
    mu, mv = min(margin, 0.25 * (u1 - u0)), min(margin, 0.25 * (v1 - v0))
    return np.stack([u0 + mu + s * (u1 - u0 - 2 * mu), v0 + mv + t * (v1 - v0 - 2 * mv)], 1)


# Outward-facing cube faces: (normal axis, sign, u axis, v axis) chosen so cross(u, v) = outward normal.
_CUBE_FACES = [
    (np.array([1, 0, 0]), np.array([0, 1, 0]), np.array([0, 0, 1])),
    (np.array([-1, 0, 0]), np.array([0, 0, 1]), np.array([0, 1, 0])),
    (np.array([0, 1, 0]), np.array([0, 0, 1]), np.array([1, 0, 0])),
    (np.array([0, -1, 0]), np.array([1, 0, 0]), np.array([0, 0, 1])),
    (np.array([0, 0, 1]), np.array([1, 0, 0]), np.array([0, 1, 0])),
    (np.array([0, 0, -1]), np.array([0, 1, 0]), np.array([1, 0, 0])),
]


def _cube(n: int, rects: list[tuple[float, float, float, float]] | None, margin: float = 0.01
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cube [-1,1]^3 as 6 separate n x n grids; face k gets UV rectangle rects[k] (default: 3x2 atlas)."""
    if rects is None:
        rects = [((k % 3) / 3, (k // 3) / 2, (k % 3 + 1) / 3, (k // 3 + 1) / 2) for k in range(6)]
    s, t, f = _grid(n, n)
    V, F, UV = [], [], []
    for k, (nrm, au, av) in enumerate(_CUBE_FACES):
        p = nrm[None] + (2 * s - 1)[:, None] * au[None] + (2 * t - 1)[:, None] * av[None]
        F.append(f + sum(len(x) for x in V))
        V.append(p.astype(np.float64))
        UV.append(_to_rect(s, t, rects[k], margin))
    return np.concatenate(V), np.concatenate(F), np.concatenate(UV)


def _box(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = max(1, int(round(np.sqrt(n_faces / 12))))
    v, f, uv = _cube(n, _sub_rects(rect, 3, 2))
    dims = rng.uniform(0.35, 1.0, size=3)
    return v * dims, f, uv


def _blob(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cube-sphere (no pole singularities, clean per-face UV charts) with smooth random radial bumps and stretch."""
    n = max(2, int(round(np.sqrt(n_faces / 12))))
    v, f, uv = _cube(n, _sub_rects(rect, 3, 2))
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    k = rng.integers(4, 9)
    centres = rng.normal(size=(k, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    amp = rng.uniform(-0.25, 0.35, size=k)
    width = rng.uniform(0.15, 0.6, size=k)
    r = 1.0 + (amp[None] * np.exp(-(1.0 - d @ centres.T) / width[None])).sum(1)
    stretch = rng.uniform(0.6, 1.0, size=3)
    return d * np.maximum(r, 0.3)[:, None] * stretch, f, uv


def _cylinder(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = max(8, int(round(np.sqrt(n_faces / 2))))
    radius, height = rng.uniform(0.3, 0.6), rng.uniform(0.6, 1.6)
    u0, v0, u1, v1 = rect
    split = v0 + 0.4 * (v1 - v0)
    # Side: seam column duplicated so the chart is a plain rectangle (top 60% of the chart).
    nu, nv = n, max(1, n // 2)
    s, t, f_side = _grid(nu, nv)
    ang = 2 * np.pi * s
    v_side = np.stack([radius * np.cos(ang), radius * np.sin(ang), height * (t - 0.5)], 1)
    uv_side = _to_rect(s, t, (u0, split, u1, v1))
    parts = [(v_side, f_side, uv_side)]
    # Caps: centre + rings (CCW seen from +z), planar disc UVs in the bottom-left / bottom-right cells.
    n_r = max(1, n // 4)
    seg = np.arange(nu)
    rr = np.repeat(np.arange(1, n_r + 1) / n_r, nu)
    aa = np.tile(2 * np.pi * seg / nu, n_r)
    x = np.concatenate([[0.0], rr * np.cos(aa)])
    y = np.concatenate([[0.0], rr * np.sin(aa)])
    tris = [np.stack([np.zeros(nu, np.int64), 1 + seg, 1 + (seg + 1) % nu], 1)]
    for ring in range(n_r - 1):
        a, b = 1 + ring * nu + seg, 1 + ring * nu + (seg + 1) % nu
        tris += [np.stack([a, a + nu, b + nu], 1), np.stack([a, b + nu, b], 1)]
    f_cap = np.concatenate(tris)
    for sign, cell in ((1.0, (u0, v0, 0.5 * (u0 + u1), split)), (-1.0, (0.5 * (u0 + u1), v0, u1, split))):
        v = np.stack([radius * x, radius * y, np.full_like(x, sign * height / 2)], 1)
        f = f_cap if sign > 0 else f_cap[:, ::-1]  # outward normal: +z on top, -z at the bottom
        uv = _to_rect(0.5 + 0.5 * x * sign, 0.5 + 0.5 * y, cell)  # mirrored at the bottom: reads right from outside
        parts.append((v, f, uv))
    return _concat(parts)


def _torus(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    nv = max(4, int(round(np.sqrt(n_faces / 4))))
    nu = 2 * nv
    R, r = 1.0, rng.uniform(0.25, 0.45)
    s, t, f = _grid(nu, nv)
    a, b = 2 * np.pi * s, 2 * np.pi * t
    v = np.stack([(R + r * np.cos(b)) * np.cos(a), (R + r * np.cos(b)) * np.sin(a), r * np.sin(b)], 1)
    return v, f, _to_rect(s, t, rect)


def _sub_rects(rect, cols: int, rows: int) -> list[tuple[float, float, float, float]]:
    u0, v0, u1, v1 = rect
    du, dv = (u1 - u0) / cols, (v1 - v0) / rows
    return [(u0 + (k % cols) * du, v0 + (k // cols) * dv, u0 + (k % cols + 1) * du, v0 + (k // cols + 1) * dv)
            for k in range(cols * rows)]


def _concat(parts):
    offs = np.cumsum([0] + [len(p[0]) for p in parts])
    return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] + o for p, o in zip(parts, offs[:-1])]),
            np.concatenate([p[2] for p in parts]))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


_BUILDERS = {"box": _box, "cylinder": _cylinder, "blob": _blob, "torus": _torus}


# --------------------------------------------------------------------------------------------------------------------
# textures


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """n distinct saturated colours [n,3] uint8 (hues spread with random offset) plus random light/dark accents."""
    import cv2

    hues = (rng.uniform(0, 180) + np.arange(n) * 180 / n + rng.uniform(-8, 8, n)) % 180
    hsv = np.stack([hues, rng.uniform(120, 255, n), rng.uniform(110, 255, n)], 1).astype(np.uint8)
    rgb = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]
    return rgb[rng.permutation(n)]


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 4, base: int = 4) -> np.ndarray:
    import cv2

    acc = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        g = base * 2**o
        grid = rng.random((g + 1, g + 1)).astype(np.float32)
        acc += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    acc /= total
    return (acc - acc.min()) / max(float(acc.max() - acc.min()), 1e-6)


def make_texture(rng: np.random.Generator, size: int = 512, pattern: str | None = None) -> np.ndarray:
    """[size, size, 3] uint8 random texture: a base pattern, random ellipses, strokes and glyphs, a colour gradient."""
    import cv2

    pattern = pattern or PATTERNS[rng.integers(len(PATTERNS))]
    if pattern not in PATTERNS:
        raise ValueError(f"pattern must be one of {PATTERNS}, got {pattern!r}")
    pal = _palette(rng, int(rng.integers(4, 8)))
    S = size
    yy, xx = np.mgrid[0:S, 0:S].astype(np.float32) / S
    if pattern == "checker":
        nx, ny = rng.integers(4, 14, size=2)
        cell = (np.floor(xx * nx) + 1000 * np.floor(yy * ny)).astype(np.int64)
        # Random colour per cell (not alternating) so the checker has no translational symmetry.
        lut = rng.integers(len(pal), size=int(cell.max()) + 1)
        img = pal[lut[cell]]
    elif pattern == "stripes":
        ang = rng.uniform(0, np.pi)
        freq = rng.uniform(6, 20)
        w = np.cos(ang) * xx + np.sin(ang) * yy
        w = w + 0.05 * _value_noise(rng, S, 2)  # wobbly stripes
        idx = np.floor(w * freq).astype(np.int64)
        lut = rng.integers(len(pal), size=int(idx.max() - idx.min()) + 1)
        img = pal[lut[idx - idx.min()]]
    elif pattern == "noise":
        n = _value_noise(rng, S, 5, base=int(rng.integers(3, 7)))
        stops = np.sort(rng.random(len(pal)))
        stops = (stops - stops.min()) / max(stops.max() - stops.min(), 1e-6)
        img = np.stack([np.interp(n, stops, pal[:, c].astype(np.float32)) for c in range(3)], -1)
    else:  # blobs on a base colour
        img = np.tile(pal[0], (S, S, 1))
    img = np.ascontiguousarray(img, dtype=np.uint8)

    # Random marks: ellipses, strokes and glyphs in palette colours (and black/white) break every symmetry.
    marks = np.concatenate([pal, [[20, 20, 20], [240, 240, 240]]])
    for _ in range(int(rng.integers(8, 20))):
        c = tuple(int(x) for x in marks[rng.integers(len(marks))])
        centre = (int(rng.integers(S)), int(rng.integers(S)))
        axes = (int(rng.integers(S // 40, S // 8)), int(rng.integers(S // 40, S // 8)))
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, c, -1, cv2.LINE_AA)
    for _ in range(int(rng.integers(4, 12))):
        c = tuple(int(x) for x in marks[rng.integers(len(marks))])
        p0 = (int(rng.integers(S)), int(rng.integers(S)))
        p1 = (int(rng.integers(S)), int(rng.integers(S)))
        cv2.line(img, p0, p1, c, int(rng.integers(1, max(2, S // 80))), cv2.LINE_AA)
    letters = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#&%@"
    for _ in range(int(rng.integers(6, 16))):
        c = tuple(int(x) for x in marks[rng.integers(len(marks))])
        text = "".join(letters[i] for i in rng.integers(len(letters), size=int(rng.integers(1, 4))))
        org = (int(rng.integers(S)), int(rng.integers(S)))
        cv2.putText(img, text, org, int(rng.integers(0, 8)), float(rng.uniform(0.4, 1.6)) * S / 512, c,
                    int(rng.integers(1, 4)), cv2.LINE_AA)
    # Low-frequency shading-like gradient (multiplicative) so flat regions are not perfectly uniform.
    grad = 0.8 + 0.4 * _value_noise(rng, S, 2, base=2)[..., None]
    return np.clip(img.astype(np.float32) * grad, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------------------------------
# public builders


def make_textured_object(seed: int, kind: str | None = None, size_mm: float = 100.0, faces_target: int | None = None,
                         texture_size: int = 512) -> Mesh:
    """A random textured object centred on its bbox centre, with bounding-sphere diameter `size_mm` (2 x radius).

    kind: "box", "cylinder", "blob" (bumpy stretched sphere), "torus", "composite" (two random primitives
    interpenetrating, e.g. a mug-like cylinder + torus); None picks one from the seed. faces_target: approximate
    triangle count (default ~8000).
    """
    rng = np.random.default_rng(seed)
    if kind is None:
        kind = KINDS[int(rng.integers(len(KINDS)))]
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    n_faces = int(faces_target or _DEFAULT_FACES)
    if n_faces < 12:
        raise ValueError(f"faces_target must be >= 12, got {faces_target}")
    if kind == "composite":
        v, f, uv = _composite_of(rng, n_faces, _BUILDERS)
    else:
        v, f, uv = _BUILDERS[kind](rng, n_faces)
    center = 0.5 * (v.min(0) + v.max(0))
    v = v - center
    v *= (size_mm / 2) / np.linalg.norm(v, axis=1).max()
    tex = make_texture(rng, texture_size)
    return Mesh(v, f, None, uv, tex, name=f"procedural_{kind}_{seed}")


def checker_colour(i: np.ndarray, j: np.ndarray, n_checks: int) -> np.ndarray:
    """Colour [.., 3] uint8 of checker cell (column i along u, row j along v, both from 0 at uv (0, 0)).

    Even cells are white; odd cells are red / green / blue / yellow by quadrant, so flips and rotations of the
    UV mapping are all detectable.
    """
    i, j = np.asarray(i), np.asarray(j)
    quad = (i >= n_checks // 2).astype(int) + 2 * (j >= n_checks // 2).astype(int)
    odd_cols = np.array([[220, 30, 30], [30, 200, 30], [30, 30, 220], [230, 210, 20]], np.uint8)
    out = odd_cols[quad]
    out[((i + j) % 2) == 0] = 255
    return out


def checker_colour_at_uv(uv: np.ndarray, n_checks: int = 8) -> np.ndarray:
    """Expected texture colour [N,3] uint8 at GL-convention uvs [N,2] of `make_checker_mesh`'s texture."""
    uv = np.asarray(uv, np.float64)
    i = np.clip(np.floor(uv[:, 0] * n_checks).astype(int), 0, n_checks - 1)
    j = np.clip(np.floor(uv[:, 1] * n_checks).astype(int), 0, n_checks - 1)
    return checker_colour(i, j, n_checks)


def make_checker_mesh(size_mm: float = 100.0, n_checks: int = 8, kind: str = "plane", texture_px: int = 512,
                      subdivisions: int = 1) -> Mesh:
    """Test fixture: a square plane (z = 0, x/y in [-size/2, size/2], uv = (x/size + 1/2, y/size + 1/2)) or a cube of
    side `size_mm` whose six faces each carry the whole texture; texture colours follow `checker_colour`."""
    if texture_px % n_checks:
        raise ValueError("texture_px must be a multiple of n_checks")
    c = texture_px // n_checks
    rows = np.arange(texture_px) // c
    cols = np.arange(texture_px) // c
    j = (n_checks - 1 - rows)[:, None]  # image row 0 is the top, i.e. v = 1
    i = cols[None, :]
    tex = checker_colour(np.broadcast_to(i, (texture_px, texture_px)), np.broadcast_to(j, (texture_px, texture_px)),
                         n_checks)
    if kind == "plane":
        s, t, f = _grid(subdivisions, subdivisions)
        v = np.stack([(s - 0.5) * size_mm, (t - 0.5) * size_mm, np.zeros_like(s)], 1)
        uv = np.stack([s, t], 1)
    elif kind == "box":
        v, f, uv = _cube(subdivisions, [(0.0, 0.0, 1.0, 1.0)] * 6, margin=0.0)
        v = v * (size_mm / 2)
    else:
        raise ValueError(f"kind must be 'plane' or 'box', got {kind!r}")
    return Mesh(v, f, None, uv, np.ascontiguousarray(tex), name=f"checker_{kind}")


# --------------------------------------------------------------------------------------------------------------------
# shape families of the training generator (make_object). Each builder: (rng, n_faces, rect) -> (v, f, uv), with the
# UVs of every surface patch inside ``rect`` of the texture atlas.

FAMILIES = KINDS + ("revolved", "extruded", "holed", "superquadric", "mug", "thin", "deformed", "assembly")


def _resample_polyline(p: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n + 1 points evenly spaced by arc length along the polyline p [m, 2] -> (points [n + 1, 2], arc fraction)."""
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], 1), t / max(s[-1], 1e-12)


def _revolve(profile: np.ndarray, n_faces: int, rect, a0: float = 0.0, a1: float = 2 * np.pi):
    """Surface of revolution about z of a profile polyline [m, 2] of (r >= 0, z); profiles that start and end on the
    axis give a closed solid. The outward side is on the right of the profile's direction (bottom -> out -> up)."""
    nv = max(4, int(round(np.sqrt(n_faces / 4))))
    nu = max(8, int(round(n_faces / (2 * nv))))
    pts, _ = _resample_polyline(np.asarray(profile, np.float64), nv)
    s, t, f = _grid(nu, nv)
    j = np.rint(t * nv).astype(np.int64)
    ang = a0 + (a1 - a0) * s
    r, z = pts[j, 0], pts[j, 1]
    v = np.stack([r * np.cos(ang), r * np.sin(ang), z], 1)
    return v, f, _to_rect(s, t, rect)


def _bottle_profile(rng: np.random.Generator) -> np.ndarray:
    R, H = rng.uniform(0.25, 0.5), rng.uniform(1.2, 2.2)
    shoulder, neck = rng.uniform(0.5, 0.75) * H, rng.uniform(0.2, 0.45) * R
    lip = rng.uniform(1.0, 1.25) * neck
    return np.array([[0, 0], [0.9 * R, 0], [R, 0.04 * H], [R, shoulder], [0.6 * R + 0.4 * neck, shoulder + 0.1 * H],
                     [neck, shoulder + 0.18 * H], [neck, 0.95 * H], [lip, 0.96 * H], [lip, H], [0, H]])  # fmt: skip


def _vase_profile(rng: np.random.Generator) -> np.ndarray:
    H = rng.uniform(0.8, 2.0)
    z = np.linspace(0, H, 9)
    r = np.clip(0.35 + np.cumsum(rng.normal(0, 0.08, 9)), 0.12, 0.7)
    return np.concatenate([[[0, 0]], np.stack([r, z], 1), [[0, H]]])


def _can_profile(rng: np.random.Generator) -> np.ndarray:
    R, H = rng.uniform(0.3, 0.7), rng.uniform(0.3, 1.8)
    e = rng.uniform(0.02, 0.08)
    return np.array([[0, 0], [R - e, 0], [R, e], [R, H - e], [R - e, H], [0, H]])


def _cup_profile(rng: np.random.Generator, bowl: bool) -> np.ndarray:
    """Open vessel with a wall: outer wall up, rim, inner wall down, inner floor back to the axis."""
    rb = rng.uniform(0.2, 0.4) if bowl else rng.uniform(0.3, 0.45)
    rt = rb * (rng.uniform(1.4, 2.2) if bowl else rng.uniform(0.95, 1.25))
    H = rng.uniform(0.3, 0.6) * rt if bowl else rng.uniform(1.0, 1.8) * rt
    w = rng.uniform(0.04, 0.1) * rt
    return np.array([[0, 0], [rb, 0], [rt, H], [rt - w, H], [rb - w * 0.8, w], [0, w]])


def _revolved(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)):
    """Bottles, vases, cans, bowls and cups (open, with a wall thickness)."""
    kind = int(rng.integers(5))
    prof = (_bottle_profile, _vase_profile, _can_profile)[kind](rng) if kind < 3 else _cup_profile(rng, kind == 3)
    return _revolve(prof, n_faces, rect)


def _section(rng: np.random.Generator, n: int) -> np.ndarray:
    """A closed cross-section [n, 2], counter-clockwise and star-shaped about the origin: rounded rectangle,
    regular polygon, star or ellipse."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    kind = int(rng.integers(4))
    if kind == 0:  # rounded rectangle (superellipse)
        w, h, p = rng.uniform(0.4, 1.0), rng.uniform(0.3, 1.0), rng.uniform(4, 12)
        c, s = np.cos(a), np.sin(a)
        r = (np.abs(c / w) ** p + np.abs(s / h) ** p) ** (-1 / p)
    elif kind == 1:  # regular polygon
        k = int(rng.integers(3, 9))
        r = np.cos(np.pi / k) / np.cos((a % (2 * np.pi / k)) - np.pi / k)
    elif kind == 2:  # star
        k = int(rng.integers(4, 8))
        r = 1.0 - rng.uniform(0.2, 0.45) * (0.5 + 0.5 * np.cos(k * a))
    else:
        r = 1.0 / np.sqrt((np.cos(a) / rng.uniform(0.5, 1)) ** 2 + (np.sin(a) / rng.uniform(0.3, 1)) ** 2)
    return np.stack([r * np.cos(a), r * np.sin(a)], 1)


def _cap(contour: np.ndarray, z: float, up: bool, rect) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle fan from the origin over a CCW contour [n, 2] at height z; normal +z when ``up``."""
    n = len(contour)
    v = np.concatenate([[[0.0, 0.0, z]], np.concatenate([contour, np.full((n, 1), z)], 1)])
    i = np.arange(n)
    f = np.stack([np.zeros(n, np.int64), 1 + i, 1 + (i + 1) % n], 1)
    span = max(np.abs(contour).max(), 1e-9)
    uv = _to_rect(0.5 + 0.5 * v[:, 0] / span * (1 if up else -1), 0.5 + 0.5 * v[:, 1] / span, rect)
    return v, (f if up else f[:, ::-1]), uv


def _ring_wall(rings: list[np.ndarray], rect, inward: bool = False):
    """Side wall through closed rings (each [n, 3], same n), as a grid with a duplicated seam column."""
    n, m = len(rings[0]), len(rings) - 1
    s, t, f = _grid(n, m)
    i = np.rint(s * n).astype(np.int64) % n
    j = np.rint(t * m).astype(np.int64)
    v = np.stack(rings)[j, i]
    return v, (f[:, ::-1] if inward else f), _to_rect(s, t, rect)


def _extruded(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)):
    """A cross-section extruded along z, with bevelled (inset) top and bottom edges."""
    n = max(12, int(round(np.sqrt(n_faces))))
    c = _section(rng, n)
    h = rng.uniform(0.3, 2.0)
    b = rng.uniform(0.0, 0.15) * min(h, 1.0)
    inset = 1.0 - rng.uniform(0.03, 0.15) if b > 0 else 1.0
    levels = [(inset, 0.0), (1.0, b), (1.0, h - b), (inset, h)]
    rings = [np.concatenate([c * sc, np.full((n, 1), z)], 1) for sc, z in levels]
    r = _sub_rects(rect, 2, 2)
    return _concat([_ring_wall(rings, (r[0][0], r[0][1], r[1][2], r[1][3])), _cap(c * inset, 0.0, False, r[2]),
                    _cap(c * inset, h, True, r[3])])  # fmt: skip


def _holed(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)):
    """A plate / block / ring with a through-hole (a CSG difference): outer and inner walls, two annular caps."""
    n = max(12, int(round(np.sqrt(n_faces / 2))))
    outer = _section(rng, n)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    hole = rng.uniform(0.25, 0.6) * np.min(np.linalg.norm(outer, axis=1))
    inner = np.stack([hole * np.cos(a), hole * np.sin(a)], 1) * rng.uniform(0.7, 1.0, 2)[None]
    h = rng.uniform(0.1, 1.2)
    r = _sub_rects(rect, 2, 2)

    def ring(c, z):
        return np.concatenate([c, np.full((n, 1), z)], 1)

    parts = [_ring_wall([ring(outer, 0), ring(outer, h)], r[0]), _ring_wall([ring(inner, 0), ring(inner, h)], r[1],
                                                                             inward=True)]  # fmt: skip
    for z, up, cell in ((0.0, False, r[2]), (h, True, r[3])):
        v, f, uv = _ring_wall([ring(inner, z), ring(outer, z)], cell, inward=up)
        parts.append((v, f, uv))
    return _concat(parts)


def _superquadric(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)):
    """Superellipsoid |x|^(2/e2) + |y|^(2/e2))^(e2/e1) + |z|^(2/e1) = 1 on a cube-sphere, stretched: cubes with
    round edges through ellipsoids to pinched, star-like bodies."""
    n = max(2, int(round(np.sqrt(n_faces / 12))))
    v, f, uv = _cube(n, _sub_rects(rect, 3, 2))
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    e1, e2 = rng.uniform(0.15, 2.2, 2)
    ax, ay, az = np.abs(d).T + 1e-12
    g = (ax ** (2 / e2) + ay ** (2 / e2)) ** (e2 / e1) + az ** (2 / e1)
    r = g ** (-e1 / 2)
    return d * r[:, None] * rng.uniform(0.35, 1.0, 3), f, uv


def _mug(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)):
    """A cup (revolved, open) with a handle: part of a torus whose ends sink into the wall (a CSG union)."""
    r0, r1 = _sub_rects(rect, 2, 1)
    prof = _cup_profile(rng, bowl=False)
    cup = _revolve(prof, int(0.75 * n_faces), r0)
    H, R = prof[2, 1], prof[2, 0]
    hr = rng.uniform(0.25, 0.4) * H  # handle radius
    tube = rng.uniform(0.05, 0.1) * H
    nv = max(4, int(round(np.sqrt(n_faces / 16))))
    s, t, f = _grid(2 * nv, nv)
    a = -0.5 * np.pi + np.pi * s * 1.1 - 0.05 * np.pi
    b = 2 * np.pi * t
    x = R + (hr + tube * np.cos(b)) * np.cos(a) - 0.3 * hr
    z = H / 2 + (hr + tube * np.cos(b)) * np.sin(a)
    y = tube * np.sin(b)
    return _concat([cup, (np.stack([x, y, z], 1), f, _to_rect(s, t, r1))])


def _thin(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)):
    """Thin parts: plates, discs, L-brackets and rods."""
    kind = int(rng.integers(4))
    if kind == 0:  # plate
        v, f, uv = _cube(max(1, int(round(np.sqrt(n_faces / 12)))), _sub_rects(rect, 3, 2))
        return v * np.array([rng.uniform(0.5, 1), rng.uniform(0.3, 1), rng.uniform(0.015, 0.06)]), f, uv
    if kind == 1:  # disc / coin / lid
        R, h = 1.0, rng.uniform(0.02, 0.12)
        return _revolve(np.array([[0, 0], [R, 0], [R, h], [0, h]]), n_faces, rect)
    if kind == 2:  # L-bracket: two plates meeting at an edge
        r0, r1 = _sub_rects(rect, 2, 1)
        nn = max(1, int(round(np.sqrt(n_faces / 24))))
        th, w, l1, l2 = rng.uniform(0.03, 0.08), rng.uniform(0.3, 0.8), rng.uniform(0.5, 1), rng.uniform(0.3, 1)
        a, fa, ua = _cube(nn, _sub_rects(r0, 3, 2))
        b, fb, ub = _cube(nn, _sub_rects(r1, 3, 2))
        a = a * np.array([l1, w, th]) + np.array([l1, 0, th])
        b = b * np.array([th, w, l2]) + np.array([th, 0, l2])
        return _concat([(a, fa, ua), (b, fb, ub)])
    R, L = rng.uniform(0.03, 0.08), rng.uniform(1.0, 2.0)  # rod / pen
    tip = rng.uniform(0, 0.15) * L
    return _revolve(np.array([[0, 0], [R, 0.02 * L], [R, L - tip], [0.3 * R, L], [0, L]]), n_faces, rect)


def _deform(rng: np.random.Generator, v: np.ndarray) -> np.ndarray:
    """Smooth random deformation: taper, twist and bend along the longest axis, plus low-frequency radial noise."""
    axis = int(np.argmax(np.ptp(v, axis=0)))
    perm = [(axis + 1) % 3, (axis + 2) % 3, axis]
    p = v[:, perm].copy()
    z = p[:, 2]
    zn = (z - z.min()) / max(float(np.ptp(z)), 1e-9)
    p[:, :2] *= (1.0 + rng.uniform(-0.5, 0.4) * (zn - 0.5))[:, None]  # taper
    tw = rng.uniform(-0.8, 0.8) * zn  # twist (radians)
    c, s = np.cos(tw), np.sin(tw)
    p[:, 0], p[:, 1] = c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]
    p[:, 0] += rng.uniform(-0.3, 0.3) * float(np.ptp(z)) * (zn - 0.5) ** 2  # bend
    k = rng.normal(size=(3, 3)) * 1.5
    p += 0.04 * np.ptp(p, axis=0).max() * np.sin(p @ k + rng.uniform(0, 2 * np.pi, 3))
    out = np.empty_like(p)
    out[:, perm] = p
    return out


def _deformed(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1)):
    """A box, cylinder, revolved, extruded or holed shape, tapered, twisted, bent and dented."""
    base = (_box, _cylinder, _revolved, _extruded, _holed)[int(rng.integers(5))]
    v, f, uv = base(rng, n_faces, rect)
    return _deform(rng, v), f, uv


_PRIMITIVES = {"box": _box, "cylinder": _cylinder, "blob": _blob, "torus": _torus, "revolved": _revolved,
               "extruded": _extruded, "holed": _holed, "superquadric": _superquadric, "thin": _thin}  # fmt: skip


def _assembly(rng: np.random.Generator, n_faces: int, rect=(0, 0, 1, 1), parts: tuple[str, ...] | None = None):
    """Two or three primitives interpenetrating (a CSG union): lamps, tools, toys. ``parts``: allowed primitives."""
    names = list(parts or ("box", "cylinder", "revolved", "extruded", "holed", "thin"))
    k = int(rng.integers(2, 4))
    cells = _sub_rects(rect, k, 1)
    out = []
    for i in range(k):
        v, f, uv = _PRIMITIVES[names[int(rng.integers(len(names)))]](rng, n_faces // k, cells[i])
        v = v - 0.5 * (v.min(0) + v.max(0))
        if i:
            v = (v @ _random_rotation(rng).T) * rng.uniform(0.35, 0.8)
            d = rng.normal(size=3)
            v = v + d / np.linalg.norm(d) * rng.uniform(0.4, 0.8) * np.abs(out[0][0]).max()
        out.append((v, f, uv))
    return _concat(out)


def _composite_of(rng: np.random.Generator, n_faces: int, builders: dict) -> tuple[np.ndarray, ...]:
    k1, k2 = rng.choice(list(builders), size=2)
    a = builders[k1](rng, n_faces // 2, (0.0, 0.0, 0.5, 1.0))
    b = builders[k2](rng, n_faces // 2, (0.5, 0.0, 1.0, 1.0))
    R = _random_rotation(rng)
    scale = rng.uniform(0.4, 0.8)
    offset = rng.normal(size=3)
    offset *= rng.uniform(0.5, 0.9) / np.linalg.norm(offset)
    b = ((b[0] @ R.T) * scale + offset, b[1], b[2])
    return _concat([a, b])


_FAMILY_BUILDERS = {**_PRIMITIVES, "mug": _mug, "deformed": _deformed, "assembly": _assembly}


def family_geometry(rng: np.random.Generator, family: str, n_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw geometry of one family member: (vertices [V, 3], faces [F, 3], uvs [V, 2]), arbitrary scale."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if family == "composite":
        return _composite_of(rng, n_faces, _BUILDERS)
    return _FAMILY_BUILDERS[family](rng, n_faces)


def make_object(seed: int, family: str | None = None, size_mm: float = 100.0, faces_target: int | None = None,
                texture_size: int = 512, families: tuple[str, ...] = FAMILIES, texture: str | None = None) -> Mesh:
    """A textured object of the training generator: shape from ``family`` (None: drawn from ``families`` by the
    seed), texture from ``synthetic.textures.surface_texture`` (procedural patterns, photographs, printed labels,
    flat colours or a mix; ``texture`` forces one kind). Centred on its bbox centre, bounding-sphere diameter
    ``size_mm``; the mesh name records the family (``procedural_<family>_<seed>``)."""
    from opformer_mf.synthetic.textures import surface_texture

    rng = np.random.default_rng([seed, 101])
    if family is None:
        if not families:
            raise ValueError("make_object: no family to draw from")
        family = families[int(rng.integers(len(families)))]
    n_faces = int(faces_target or _DEFAULT_FACES)
    if n_faces < 12:
        raise ValueError(f"faces_target must be >= 12, got {faces_target}")
    v, f, uv = family_geometry(rng, family, n_faces)
    v = v - 0.5 * (v.min(0) + v.max(0))
    v *= (size_mm / 2) / np.linalg.norm(v, axis=1).max()
    tex = surface_texture(rng, texture_size, kind=texture)
    return Mesh(v, f.astype(np.int64), None, uv, tex, name=f"procedural_{family}_{seed}")
