"""Pictures a person checks at a glance: contact sheets of a TemplateSet (RGB | depth | NOCS per view, with column
titles), titled image grids, colour scales and caption bands. Text is drawn with Pillow's TrueType default font."""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from opformer_mf.files import write_png

__all__ = ["font", "colorize_depth", "colorize_error", "contact_sheet", "save_contact_sheet", "titled_grid",
           "colour_scale", "caption_band", "draw_text"]  # fmt: skip

BACKGROUND = 32  # grey of the sheet behind the images
TEXT = (235, 235, 235)


def colorize_depth(depth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Depth [H, W] mm -> uint8 RGB [H, W, 3] (near = bright), black where there is no surface."""
    import cv2

    mask = depth > 0 if mask is None else mask
    out = np.zeros((*depth.shape, 3), np.uint8)
    if mask.any():
        d = depth[mask]
        lo, hi = np.percentile(d, 1), np.percentile(d, 99)
        norm = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
        gray = ((1.0 - norm) * 255).astype(np.uint8)
        col = cv2.applyColorMap(gray, cv2.COLORMAP_TURBO)[..., ::-1]
        out[mask] = col[mask]
    return out


def colorize_error(err: np.ndarray, vmax: float, mask: np.ndarray | None = None) -> np.ndarray:
    """An error map [H, W] (0 .. ``vmax``, clipped) -> uint8 RGB [H, W, 3] in the inferno colour map (see
    ``colour_scale``), black outside ``mask``."""
    import cv2

    g = (np.clip(np.nan_to_num(err) / max(float(vmax), 1e-12), 0, 1) * 255).astype(np.uint8)
    out = cv2.applyColorMap(g, cv2.COLORMAP_INFERNO)[..., ::-1].copy()
    if mask is not None:
        out[~mask] = 0
    return out


def font(px: int):
    """Pillow's bundled scalable font at ``px`` pixels (its fixed bitmap font before Pillow 10.1)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=px)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def draw_text(img: np.ndarray, xy: tuple[int, int], text: str, px: int = 14, colour=TEXT, anchor: str = "la"
              ) -> np.ndarray:
    """Copy of ``img`` [H, W, 3] uint8 with ``text`` at ``xy`` (Pillow anchor, e.g. "la" left-top, "ma" centre-top)."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8))
    ImageDraw.Draw(im).text(xy, text, fill=tuple(colour), font=font(px), anchor=anchor)
    return np.asarray(im).copy()


def caption_band(width: int, lines: Sequence[str], px: int = 14, colours: Sequence | None = None) -> np.ndarray:
    """A dark band [h, width, 3] holding ``lines`` of text (one colour per line, default light grey)."""
    pad = max(3, px // 3)
    h = pad + len(lines) * (px + pad)
    band = np.full((h, width, 3), BACKGROUND, np.uint8)
    for k, line in enumerate(lines):
        col = colours[k] if colours is not None else TEXT
        band = draw_text(band, (pad, pad + k * (px + pad)), line, px, col)
    return band


def colour_scale(width: int, vmax: float, label: str, px: int = 13) -> np.ndarray:
    """A horizontal bar [h, width, 3] of ``colorize_error``'s colours from 0 to ``vmax``, with tick labels."""
    pad = 6
    bar_h = max(10, px)
    bar_w = max(8, width - 2 * pad)
    ramp = colorize_error(np.tile(np.linspace(0, vmax, bar_w)[None], (bar_h, 1)), vmax)
    img = np.full((bar_h + 2 * px + 3 * pad, width, 3), BACKGROUND, np.uint8)
    img[pad : pad + bar_h, pad : pad + bar_w] = ramp
    y = pad + bar_h + pad // 2
    img = draw_text(img, (pad, y), "0", px)
    img = draw_text(img, (pad + bar_w // 2, y), f"{vmax / 2:.3g}", px, anchor="ma")
    img = draw_text(img, (pad + bar_w, y), f"{vmax:.3g}", px, anchor="ra")
    return draw_text(img, (width // 2, y + px + pad // 2), label, px, anchor="ma")


def titled_grid(rows: Sequence[Sequence[np.ndarray]], titles: Sequence[str], cell: int, px: int = 14,
                gap: int = 4) -> np.ndarray:
    """Images ``rows[r][c]`` ([h, w, 3] uint8, resized to ``cell`` x ``cell``) in a grid, ``titles[c]`` above each
    column."""
    import cv2

    n_cols = len(titles)
    head = px + 2 * gap
    W = n_cols * (cell + gap) + gap
    sheet = np.full((head + len(rows) * (cell + gap), W, 3), BACKGROUND, np.uint8)
    for c, t in enumerate(titles):
        sheet = draw_text(sheet, (gap + c * (cell + gap) + cell // 2, gap), t, px, anchor="ma")
    for r, row in enumerate(rows):
        for c, img in enumerate(row):
            interp = cv2.INTER_AREA if img.shape[0] > cell else cv2.INTER_NEAREST
            y, x = head + r * (cell + gap), gap + c * (cell + gap)
            sheet[y : y + cell, x : x + cell] = cv2.resize(np.ascontiguousarray(img), (cell, cell),
                                                           interpolation=interp)  # fmt: skip
    return sheet


def contact_sheet(rgb: np.ndarray, depth: np.ndarray, nocs: np.ndarray, mask: np.ndarray, cell: int = 96,
                  columns: int | None = None) -> np.ndarray:
    """[N, H, W, ...] views -> one uint8 image: each cell holds RGB | depth | NOCS of a view, side by side, with the
    view's index on it and the column titles above."""
    import cv2

    n = len(rgb)
    columns = columns or int(np.ceil(np.sqrt(n / 3.0) * 1.2)) or 1
    rows = int(np.ceil(n / columns))
    gap = 4
    px = max(11, min(16, cell // 7))
    head = px + 2 * gap
    cw = 3 * cell + gap
    sheet = np.full((head + rows * (cell + gap) + gap, columns * cw + gap, 3), BACKGROUND, np.uint8)
    for c in range(columns):
        for k, title in enumerate(("RGB", "depth (near = bright)" if cell >= 120 else "depth", "NOCS")):
            sheet = draw_text(sheet, (gap + c * cw + k * cell + cell // 2, gap), title, px, anchor="ma")

    def one(i: int) -> None:  # each view fills its own cell; numpy and OpenCV release the GIL
        r, c = divmod(i, columns)
        y, x = head + r * (cell + gap), gap + c * cw
        nocs8 = (np.clip(nocs[i], 0, 1) * 255).astype(np.uint8) * mask[i][..., None]
        for k, img in enumerate((rgb[i], colorize_depth(depth[i], mask[i]), nocs8)):
            sheet[y : y + cell, x + k * cell : x + (k + 1) * cell] = cv2.resize(
                img, (cell, cell), interpolation=cv2.INTER_AREA
            )

    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
        list(ex.map(one, range(n)))
    # View indices in one pass (one Pillow round trip instead of one per view).
    from PIL import Image, ImageDraw

    im = Image.fromarray(sheet)
    draw = ImageDraw.Draw(im)
    fnt = font(max(10, px - 2))
    for i in range(n):
        r, c = divmod(i, columns)
        draw.text((gap + c * cw + 3, head + r * (cell + gap) + 2), str(i), fill=TEXT, font=fnt)
    return np.asarray(im).copy()


def save_contact_sheet(templates, path: str | Path, cell: int = 96) -> Path:
    """Write the contact sheet of a TemplateSet to ``path`` (PNG)."""
    sheet = contact_sheet(templates.rgb, templates.depth, templates.nocs, templates.mask, cell=cell)
    write_png(path, sheet)
    return Path(path)
