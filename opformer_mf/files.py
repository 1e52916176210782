"""The one I/O stack: atomic outputs with the user's umask, checked image decoding, JSON, safe dataset paths.

Files come from users and are untrusted: an image's size and header are checked before its pixels are decoded, and
paths taken from a dataset's JSON must stay inside the dataset. Every error is a `DataError` (a ValueError) whose
message names the file and the problem; each format has its subclass.
"""

from __future__ import annotations

import contextlib
import gzip
import io
import json
import os
import shutil
import tempfile
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Iterator

import numpy as np

__all__ = [
    "BopFormatError", "DataError", "ImageError", "JsonError", "MAX_FILE_BYTES", "MAX_IMAGE_PIXELS", "atomic_dir",
    "atomic_write_bytes", "atomic_write_json", "atomic_write_text", "dumps_json_lines", "image_size", "inside",
    "join_inside", "read_depth_mm", "read_depth_raw", "read_image", "read_json", "read_mask", "read_png16",
    "read_safetensors_header", "safe_relpath", "write_png", "write_png16",
]

# Decoding a hostile PNG can allocate gigabytes: the header is read first and anything larger is refused.
MAX_IMAGE_PIXELS = 120_000_000  # about 11k x 11k
MAX_FILE_BYTES = 512 * 2**20


class DataError(ValueError):
    """Bad input data; the message names the file and the problem."""


class ImageError(DataError):
    """An image file that cannot be used: unreadable header, too large, wrong size or pixel type."""


class JsonError(DataError):
    """A JSON file that does not parse."""


class BopFormatError(DataError):
    """A BOP file that parses but whose content is malformed."""


# ----------------------------------------------------------------------------------------------------------------------
# Atomic outputs
# ----------------------------------------------------------------------------------------------------------------------
def _umask() -> int:
    """The process umask, read without changing it where the kernel tells (os.umask would race other threads)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    old = os.umask(0o022)
    os.umask(old)
    return old


@contextlib.contextmanager
def atomic_dir(final: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary directory next to ``final``; on success rename it into place.

    On error the temporary directory is removed and an existing ``final`` is left untouched, so a failed run never
    leaves a half-written output. Only a directory is ever replaced: a regular file at ``final`` is an error.
    """
    final = Path(final)
    if final.exists() and not final.is_dir():
        raise FileExistsError(f"{final}: exists and is not a folder; choose another output path")
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final}: output folder exists (pass --overwrite to replace it)")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write to a temp file in the same folder, fsync, give it the umask's mode, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it 0600
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def dumps_json_lines(content: Any) -> str:
    """JSON with one top-level entry per line and numeric keys in numeric order (the BOP toolkit's layout)."""

    def key(k: Any) -> tuple:
        s = str(k)
        return (0, int(s), "") if s.isdigit() else (1, 0, s)

    if isinstance(content, dict):
        items = sorted(content.items(), key=lambda kv: key(kv[0]))
        body = ",\n".join(f'  "{k}": {json.dumps(v, sort_keys=True)}' for k, v in items)
        return "{\n" + body + ("\n" if items else "") + "}"
    if isinstance(content, list):
        body = ",\n".join(f"  {json.dumps(e, sort_keys=True)}" for e in content)
        return "[\n" + body + ("\n" if content else "") + "]"
    return json.dumps(content, sort_keys=True)


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2, lines: bool = False) -> None:
    """JSON written atomically; ``lines``: the BOP layout of `dumps_json_lines`; a ``.gz`` name is gzipped."""
    text = dumps_json_lines(obj) if lines else json.dumps(obj, indent=indent)
    if Path(path).name.endswith(".gz"):
        atomic_write_bytes(path, gzip.compress(text.encode("utf-8")))
    else:
        atomic_write_text(path, text)


# ----------------------------------------------------------------------------------------------------------------------
# JSON and paths
# ----------------------------------------------------------------------------------------------------------------------
def read_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """Load ``.json`` or ``.json.gz``; FileNotFoundError / JsonError name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} not found")
    try:
        if path.name.endswith(".gz"):
            with gzip.open(path, "rt", encoding="utf-8") as f:
                return json.load(f)
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError, EOFError, gzip.BadGzipFile) as e:
        raise JsonError(f"{path}: cannot parse {what}: {e}") from None


def inside(root: str | os.PathLike, rel: str) -> Path:
    """``root / rel`` resolved, refusing paths that leave ``root`` (absolute paths, ``..``, symlinks out)."""
    root = Path(root).resolve()
    p = (root / rel).resolve()
    if p != root and root not in p.parents:
        raise DataError(f"{rel}: path leaves the dataset folder {root}")
    return p


def safe_relpath(rel: str | os.PathLike, what: str = "path") -> Path:
    """A relative path from a JSON file or user input, checked lexically: no absolute path, drive or '..'."""
    s = os.fspath(rel)
    if not isinstance(s, str) or s == "":
        raise DataError(f"{what}: empty path")
    if "\x00" in s:
        raise DataError(f"{what}: NUL byte in path {s!r}")
    posix, win = PurePosixPath(s), PureWindowsPath(s)
    if posix.is_absolute() or win.is_absolute() or win.drive or s.startswith(("/", "\\")):
        raise DataError(f"{what}: absolute path {s!r} is not allowed inside a dataset")
    parts = [p for p in s.replace("\\", "/").split("/") if p not in ("", ".")]
    if any(p == ".." for p in parts):
        raise DataError(f"{what}: path {s!r} contains '..'")
    return Path(*parts) if parts else Path(".")


def join_inside(root: str | os.PathLike, *parts: str | os.PathLike, what: str = "path") -> Path:
    """``root / parts`` after checking every part with `safe_relpath` (symlinked folders of a dataset are allowed)."""
    out = Path(root)
    for p in parts:
        out = out / safe_relpath(p, what)
    return out


# ----------------------------------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------------------------------
def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) from the file header only (no pixel decoding)."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found")
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except Exception as e:  # PIL raises many types for corrupt headers
        raise ImageError(f"{path}: unreadable image header: {e}") from None


def _read_checked(path: Path, expect_wh: tuple[int, int] | None) -> bytes:
    """The file's bytes, once its size, header and pixel count are checked (one read: no check-then-use race)."""
    from PIL import Image

    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found")
    n = path.stat().st_size
    if n == 0:
        raise ImageError(f"{path}: empty file")
    if n > MAX_FILE_BYTES:
        raise ImageError(f"{path}: file is {n} bytes, larger than the {MAX_FILE_BYTES} byte limit")
    data = path.read_bytes()
    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = int(im.size[0]), int(im.size[1])
    except Exception as e:  # PIL raises many types for corrupt headers
        raise ImageError(f"{path}: unreadable image header: {e}") from None
    if w <= 0 or h <= 0 or w * h > MAX_IMAGE_PIXELS:
        raise ImageError(f"{path}: image size {w}x{h} exceeds the {MAX_IMAGE_PIXELS} pixel limit")
    if expect_wh is not None and (w, h) != tuple(expect_wh):
        raise ImageError(f"{path}: image is {w}x{h}, expected {expect_wh[0]}x{expect_wh[1]}")
    return data


def _decode_bytes(path: Path, data: bytes) -> np.ndarray:
    import cv2

    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise ImageError(f"{path}: corrupt or unsupported image")
    return arr


def _load(path: str | os.PathLike, expect_wh: tuple[int, int] | None = None) -> np.ndarray:
    path = Path(path)
    return _decode_bytes(path, _read_checked(path, expect_wh))


def read_image(path: str | os.PathLike, expect_wh: tuple[int, int] | None = None) -> np.ndarray:
    """RGB uint8 [H, W, 3] (grey images are expanded; 16-bit images keep their high byte)."""
    import cv2

    img = _load(path, expect_wh)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise ImageError(f"{path}: unsupported pixel type {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise ImageError(f"{path}: unsupported channel count {img.shape[2]}")


def read_mask(path: str | os.PathLike, expect_wh: tuple[int, int] | None = None) -> np.ndarray:
    """Bool [H, W]: any non-zero pixel is foreground (BOP masks are 0/255; 0/1 masks work too)."""
    img = _load(path, expect_wh)
    if img.ndim == 3:
        img = img.max(axis=2)
    return img > 0


def read_png16(path: str | os.PathLike) -> np.ndarray:
    """A 16-bit PNG exactly as stored: uint16 [H, W] or [H, W, 3] in RGB order (OpenCV reads BGR)."""
    img = _load(path)
    if img.dtype != np.uint16:
        raise ImageError(f"{path}: expected a 16-bit PNG, got {img.dtype}")
    if img.ndim == 3:
        img = img[..., ::-1]
    return np.ascontiguousarray(img)


def read_depth_raw(path: str | os.PathLike, expect_wh: tuple[int, int] | None = None) -> np.ndarray:
    """Raw depth values [H, W] (uint16 PNG or float TIFF), single channel, not yet scaled."""
    im = _load(path, expect_wh)
    if im.ndim == 3:
        if im.shape[2] != 1:
            raise ImageError(f"{path}: depth image has {im.shape[2]} channels, expected 1")
        im = im[:, :, 0]
    return im


def read_depth_mm(path: str | os.PathLike, depth_scale: float, expect_wh: tuple[int, int] | None = None
                  ) -> np.ndarray:
    """float32 depth [H, W] in mm; the BOP toolkit's arithmetic: float32(raw) * depth_scale in float32."""
    d = read_depth_raw(path, expect_wh).astype(np.float32)
    d *= np.float32(depth_scale)
    return d


def read_safetensors_header(path: str | os.PathLike, fmt: str, version: str | int,
                            error: type[Exception] = DataError, what: str | None = None) -> dict[str, str]:
    """The string metadata of a safetensors file whose ``format`` is ``fmt`` and ``format_version`` is ``version``;
    a missing file is FileNotFoundError, an unreadable file or another format / version one ``error`` naming it
    (``what``: the kind of file, for the message).
    Reads the header only (safetensors parses no tensor data to open a file)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        with safe_open(str(path), framework="np") as f:
            meta = f.metadata() or {}
    except Exception as e:
        raise error(f"{path}: not a readable safetensors file ({e})") from None
    if meta.get("format") != fmt:
        raise error(f"{path}: not {what or 'a ' + fmt + ' file'} (header format {meta.get('format')!r}, "
                    f"expected {fmt!r})")
    if meta.get("format_version") != str(version):
        raise error(f"{path}: format version {meta.get('format_version')!r}; this code reads version {version}")
    return meta


def _write_cv2_png(path: Path, img: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def write_png(path: str | os.PathLike, img: np.ndarray) -> None:
    """uint8 RGB [H, W, 3], grey [H, W] or bool mask (written 0/255), atomically."""
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.dtype != np.uint8:
        raise TypeError(f"write_png expects uint8 or bool, got {img.dtype}")
    _write_cv2_png(Path(path), np.ascontiguousarray(img[..., ::-1]) if img.ndim == 3 else img)


def write_png16(path: str | os.PathLike, img: np.ndarray) -> None:
    """uint16 [H, W] (depth) or [H, W, 3] (RGB order, NOCS) PNG, atomically."""
    img = np.asarray(img)
    if img.dtype != np.uint16:
        raise TypeError(f"write_png16 expects uint16, got {img.dtype}")
    _write_cv2_png(Path(path), np.ascontiguousarray(img[..., ::-1]) if img.ndim == 3 else img)
