"""Procedurally generated textured objects: training data for unseen-object pose estimation, and test fixtures.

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
        k1, k2 = rng.choice(list(_BUILDERS), size=2)
        a = _BUILDERS[k1](rng, n_faces // 2, (0.0, 0.0, 0.5, 1.0))
        b = _BUILDERS[k2](rng, n_faces // 2, (0.5, 0.0, 1.0, 1.0))
        R = _random_rotation(rng)
        scale = rng.uniform(0.4, 0.8)
        offset = rng.normal(size=3)
        offset *= rng.uniform(0.5, 0.9) / np.linalg.norm(offset)
        b = ((b[0] @ R.T) * scale + offset, b[1], b[2])
        v, f, uv = _concat([a, b])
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
