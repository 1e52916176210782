"""Surface textures for synthetic objects and backgrounds: procedural patterns, photographs, printed labels, flat
colours, and mixes of them in bands (a label on a can, a photo print on a box).

Photographs come from scikit-image's bundled sample images (``skimage/data/*.png|jpg``, found with
``importlib.resources``; nothing is downloaded). Without scikit-image, :func:`photos` returns no image (one warning)
and photo textures fall back to procedural ones; :func:`require_photos` raises instead, for runs that must have them
(``pip install 'opformer-mf[train]'``).
"""

from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np

from opformer_mf.files import DataError

__all__ = ["TEXTURE_KINDS", "PhotosMissingError", "flat_texture", "label_texture", "photo_crop", "photo_texture",
           "photos", "require_photos", "surface_texture"]

log = logging.getLogger(__name__)

TEXTURE_KINDS = ("procedural", "photo", "label", "flat", "mixed")
_KIND_WEIGHTS = (0.25, 0.2, 0.2, 0.15, 0.2)
_WORDS = ("ORGANIC", "FRESH", "MILK", "TEA", "COFFEE", "NET WT", "500 g", "250 ml", "SOAP", "CLEAN", "RICE", "PASTA",
          "Best before", "Ingredients:", "sugar, salt", "MADE IN", "Lot 0421", "NEW", "EXTRA", "Classic", "TOY",
          "Age 3+", "CAUTION", "100%", "Vitamin C", "Shampoo", "Original", "SPORT", "recycle",
          "www.example.com")  # fmt: skip


class PhotosMissingError(DataError, ImportError):
    """scikit-image (the source of the sample photographs) is not installed."""


@lru_cache(maxsize=1)
def _photo_files() -> tuple[str, ...]:
    import importlib.resources as resources

    try:
        root = resources.files("skimage") / "data"
    except ModuleNotFoundError:
        return ()
    return tuple(sorted(str(p) for p in root.iterdir() if p.name.lower().endswith((".png", ".jpg", ".jpeg"))))


@lru_cache(maxsize=1)
def photos() -> tuple[np.ndarray, ...]:
    """scikit-image's sample photographs as RGB uint8 arrays (grey ones as grey RGB; images under 64 px dropped);
    empty (with one warning) when scikit-image is missing."""
    import cv2

    out = []
    for f in _photo_files():
        img = cv2.imread(f, cv2.IMREAD_COLOR)
        if img is not None and min(img.shape[:2]) >= 64:
            out.append(np.ascontiguousarray(img[..., ::-1]))
    if not out:
        log.warning("no sample photographs (scikit-image not installed): photo textures and backgrounds fall back "
                    "to procedural ones")  # fmt: skip
    return tuple(out)


def require_photos() -> tuple[np.ndarray, ...]:
    """:func:`photos`, or :class:`PhotosMissingError` naming the package to install."""
    p = photos()
    if not p:
        raise PhotosMissingError("photo textures need scikit-image's bundled sample images: pip install "
                                 "'opformer-mf[train]' (or scikit-image)")  # fmt: skip
    return p


def photo_crop(rng: np.random.Generator, width: int, height: int) -> np.ndarray | None:
    """A random crop (30-100 % of the shorter side, random flip / rotation, colour cast) of a random photograph,
    resized to [height, width, 3] uint8; None without photographs."""
    import cv2

    lib = photos()
    if not lib:
        return None
    img = lib[int(rng.integers(len(lib)))]
    h, w = img.shape[:2]
    s = int(min(h, w) * rng.uniform(0.3, 1.0))
    y0, x0 = int(rng.integers(h - s + 1)), int(rng.integers(w - s + 1))
    crop = np.rot90(img[y0 : y0 + s, x0 : x0 + s], int(rng.integers(4)))
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    out = cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=cv2.INTER_AREA)
    return np.clip(out.astype(np.float32) * rng.uniform(0.8, 1.15, 3), 0, 255).astype(np.uint8)


def photo_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """One photograph, or a collage of 2-4 in a grid; procedural when there are none."""
    n = int(rng.choice([1, 2, 4], p=[0.5, 0.3, 0.2]))
    if not photos():
        from opformer_mf.synthetic.procedural import make_texture

        return make_texture(rng, size)
    if n == 1:
        return photo_crop(rng, size, size)
    cols = 2
    rows = n // cols
    tiles = [photo_crop(rng, size // cols, size // rows) for _ in range(n)]
    img = np.concatenate([np.concatenate(tiles[r * cols : (r + 1) * cols], 1) for r in range(rows)], 0)
    return np.ascontiguousarray(np.pad(img, ((0, size - img.shape[0]), (0, size - img.shape[1]), (0, 0)), "edge"))


def _colour(rng: np.random.Generator) -> tuple[int, int, int]:
    import cv2

    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(0, 255), rng.uniform(30, 255)]]], np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def flat_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A single colour with a faint grain (textureless objects, BOP's hard case)."""
    img = np.empty((size, size, 3), np.float32)
    img[:] = _colour(rng)
    img += rng.normal(0, 1.5, (size, size, 1)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def label_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A printed label: a background colour, a band of another, lines of text in several fonts and sizes, a
    barcode, simple logo shapes and sometimes a small photograph."""
    import cv2

    S = size
    img = np.empty((S, S, 3), np.uint8)
    img[:] = _colour(rng)
    y0, y1 = sorted(rng.integers(0, S, 2))
    if y1 - y0 > S // 8:
        img[y0:y1] = _colour(rng)
    ink = [(15, 15, 15), (245, 245, 245), _colour(rng)]
    for _ in range(int(rng.integers(3, 9))):
        text = _WORDS[int(rng.integers(len(_WORDS)))]
        scale = float(rng.uniform(0.5, 2.2)) * S / 512
        org = (int(rng.integers(0, S // 2)), int(rng.integers(S // 10, S)))
        cv2.putText(img, text, org, int(rng.choice([0, 1, 2, 3, 4, 6, 7])), scale, ink[int(rng.integers(3))],
                    max(1, int(round(scale * 2))), cv2.LINE_AA)  # fmt: skip
    if rng.random() < 0.6:  # barcode
        x, y, h = int(rng.integers(0, S // 2)), int(rng.integers(0, S - S // 6)), S // 8
        bx = x
        while bx < min(S, x + S // 3):
            w = int(rng.integers(1, 5)) * max(1, S // 256)
            if rng.random() < 0.5:
                img[y : y + h, bx : bx + w] = 10
            bx += w
    for _ in range(int(rng.integers(0, 4))):  # logos
        c, r = (int(rng.integers(S)), int(rng.integers(S))), int(rng.integers(S // 30, S // 8))
        if rng.random() < 0.5:
            cv2.circle(img, c, r, _colour(rng), -1, cv2.LINE_AA)
        else:
            pts = (np.array(c) + r * rng.normal(size=(3, 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], _colour(rng), cv2.LINE_AA)
    if rng.random() < 0.4:
        pw = int(rng.integers(S // 6, S // 2))
        pc = photo_crop(rng, pw, pw)
        if pc is not None:
            x, y = int(rng.integers(S - pw + 1)), int(rng.integers(S - pw + 1))
            img[y : y + pw, x : x + pw] = pc
    return img


def surface_texture(rng: np.random.Generator, size: int = 512, kind: str | None = None) -> np.ndarray:
    """[size, size, 3] uint8 texture of a random kind (:data:`TEXTURE_KINDS`; ``mixed`` = 2-3 horizontal bands of
    the other kinds, which the revolved and extruded families wrap around their side like labels)."""
    from opformer_mf.synthetic.procedural import make_texture

    if kind is None:
        kind = TEXTURE_KINDS[int(rng.choice(len(TEXTURE_KINDS), p=_KIND_WEIGHTS))]
    if kind == "procedural":
        return make_texture(rng, size)
    if kind == "photo":
        return photo_texture(rng, size)
    if kind == "label":
        return label_texture(rng, size)
    if kind == "flat":
        return flat_texture(rng, size)
    if kind != "mixed":
        raise ValueError(f"texture kind must be one of {TEXTURE_KINDS}, got {kind!r}")
    cuts = np.sort(rng.integers(size // 6, size - size // 6, int(rng.integers(1, 3))))
    edges = [0, *cuts.tolist(), size]
    img = np.empty((size, size, 3), np.uint8)
    for a, b in zip(edges[:-1], edges[1:]):
        sub = TEXTURE_KINDS[int(rng.integers(4))]
        img[a:b] = surface_texture(rng, size, sub)[a:b]
    return img
