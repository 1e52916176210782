"""BOP result files: the pose CSV (6D localization / detection), 2D detection JSON and uncompressed COCO RLE.

Checks follow bop_toolkit_lib.inout (load_bop_results, check_consistent_timings, parse_result_filename) plus a
rotation check: 7 comma-separated fields per line, R orthonormal within `rot_tol`, one running time per image
(estimates of one image may differ by at most 1 ms), file name `{method}_{dataset}-{split}.csv`.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from opformer_mf.files import BopFormatError, atomic_write_json, atomic_write_text, read_json

log = logging.getLogger(__name__)

CSV_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
TIME_TOLERANCE_S = 0.001  # bop_toolkit check_consistent_timings
DEFAULT_ROT_TOL = 1e-3  # max |R R^T - I|; results are often written with ~6 significant digits


# ---------------------------------------------------------------------------------------------------------------------
# File names
# ---------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ResultName:
    result_name: str  # file name without extension
    method: str
    dataset: str
    split: str
    split_type: str | None
    optional_id: str | None
    ext: str


def parse_result_filename(path: str | os.PathLike) -> ResultName:
    """Toolkit rules: `{method}_{dataset}-{split}[-{split_type}][_{optional_id}].{ext}`; method has no '_',
    dataset and split have no '-' or '_'."""
    base = os.path.basename(os.fspath(path))
    formats = "{method}_{dataset}-{split}.csv (optionally -{split_type} after split, _{id} before the extension)"
    parts = base.split(".")
    result_name, ext = parts[0], ".".join(parts[1:])
    info = result_name.split("_")
    if len(info) < 2 or not info[0]:
        raise ValueError(f"result file name {base!r} does not follow {formats}")
    ds = info[1].split("-")
    if len(ds) < 2 or len(ds) > 3 or not all(ds):
        raise ValueError(f"result file name {base!r} does not follow {formats}: expected '{{dataset}}-{{split}}' "
                         f"after the first '_', got {info[1]!r}")
    if len(info) > 3:
        raise ValueError(f"result file name {base!r} does not follow {formats}: too many '_' (method names may not "
                         "contain '_')")
    return ResultName(result_name, info[0], ds[0], ds[1], ds[2] if len(ds) > 2 else None,
                      info[2] if len(info) > 2 else None, ext)


def result_filename(method: str, dataset: str, split: str, split_type: str | None = None, ext: str = "csv") -> str:
    for name, val, bad in (("method", method, "_./\\"), ("dataset", dataset, "-_./\\"), ("split", split, "-_./\\"),
                           ("split_type", split_type or "x", "-_./\\")):
        if not val or any(c in val for c in bad):
            raise ValueError(f"{name} {val!r} may not be empty or contain any of {bad!r}")
    return f"{method}_{dataset}-{split}" + (f"-{split_type}" if split_type else "") + f".{ext}"


# ---------------------------------------------------------------------------------------------------------------------
# Pose estimates
# ---------------------------------------------------------------------------------------------------------------------


@dataclass
class PoseEstimates:
    """Columnar pose results (one row per estimate, in file order)."""

    scene_id: np.ndarray  # [M] int64
    im_id: np.ndarray  # [M] int64
    obj_id: np.ndarray  # [M] int64
    score: np.ndarray  # [M] float64
    R: np.ndarray  # [M, 3, 3] float64
    t: np.ndarray  # [M, 3] float64 mm
    time: np.ndarray  # [M] float64 s (whole image; -1 = unknown)

    def __post_init__(self) -> None:
        m = len(self.scene_id)
        self.scene_id = np.asarray(self.scene_id, np.int64).reshape(m)
        self.im_id = np.asarray(self.im_id, np.int64).reshape(m)
        self.obj_id = np.asarray(self.obj_id, np.int64).reshape(m)
        self.score = np.asarray(self.score, np.float64).reshape(m)
        self.R = np.asarray(self.R, np.float64).reshape(m, 3, 3)
        self.t = np.asarray(self.t, np.float64).reshape(m, 3)
        self.time = np.asarray(self.time, np.float64).reshape(m)

    def __len__(self) -> int:
        return len(self.scene_id)

    @classmethod
    def empty(cls) -> "PoseEstimates":
        z = np.zeros(0)
        return cls(z, z, z, z, np.zeros((0, 3, 3)), np.zeros((0, 3)), z)

    @classmethod
    def from_records(cls, records: Sequence[dict]) -> "PoseEstimates":
        """Records with keys scene_id, im_id, obj_id, score, R (9 or 3x3) or T (4x4), t (3), optional time."""
        if not records:
            return cls.empty()
        R, t = [], []
        for r in records:
            if "T" in r:
                T = np.asarray(r["T"], np.float64).reshape(4, 4)
                R.append(T[:3, :3])
                t.append(T[:3, 3])
            else:
                R.append(np.asarray(r["R"], np.float64).reshape(3, 3))
                t.append(np.asarray(r["t"], np.float64).reshape(3))
        return cls(np.array([r["scene_id"] for r in records]), np.array([r["im_id"] for r in records]),
                   np.array([r["obj_id"] for r in records]), np.array([r["score"] for r in records], np.float64),
                   np.stack(R), np.stack(t), np.array([r.get("time", -1.0) for r in records], np.float64))

    def subset(self, idx: np.ndarray) -> "PoseEstimates":
        return PoseEstimates(self.scene_id[idx], self.im_id[idx], self.obj_id[idx], self.score[idx], self.R[idx],
                             self.t[idx], self.time[idx])

    def T(self) -> np.ndarray:  # [M, 4, 4]
        T = np.tile(np.eye(4), (len(self), 1, 1))
        T[:, :3, :3], T[:, :3, 3] = self.R, self.t
        return T



def default_detections_file(root: str | os.PathLike, dataset: str, split: str) -> Path:
    """The one file under ``root/default_detections/`` (any depth) named ``{method}_{dataset}-{split}[_{id}].json
    [.gz]``: BOP's default detections of this dataset and split. None, or several, is an error naming them."""
    d = Path(root) / "default_detections"
    cands = []
    for p in sorted(d.rglob("*.json*")) if d.is_dir() else []:
        try:
            rn = parse_result_filename(p.name)
        except ValueError:
            continue
        if rn.dataset == dataset and rn.split == split and rn.split_type is None and rn.ext in ("json", "json.gz"):
            cands.append(p)
    if len(cands) == 1:
        return cands[0]
    if not cands:
        raise BopFormatError(f"{d}: no default detections *_{dataset}-{split}.json; name a file with --detections")
    raise BopFormatError(f"{d}: {len(cands)} default detection files for {dataset}-{split} "
                         f"({', '.join(str(c.relative_to(d)) for c in cands)}); name one with --detections")

def check_rotations(R: np.ndarray, tol: float = DEFAULT_ROT_TOL) -> np.ndarray:
    """Bool [M]: R R^T = I within tol and det(R) > 0."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    dev = np.abs(R @ np.transpose(R, (0, 2, 1)) - np.eye(3)).max(axis=(1, 2))
    return (dev <= tol) & (np.linalg.det(R) > 0) & np.isfinite(R).all(axis=(1, 2))


def check_consistent_timings(scene_id: np.ndarray, im_id: np.ndarray, time: np.ndarray) -> tuple[bool, str, dict, bool]:
    """Toolkit semantics: (passed, message, {(scene, im): time}, times_available). Negative time = unknown."""
    times: dict[tuple[int, int], float] = {}
    available = True
    for s, i, t in zip(scene_id.tolist(), im_id.tolist(), time.tolist()):
        if t < 0:
            available = False
        key = (s, i)
        if key in times:
            if abs(times[key] - t) > TIME_TOLERANCE_S:
                return False, f"The running time for scene {s} and image {i} is not the same for all estimates.", times, available
        else:
            times[key] = t
    return True, "OK", times, available


def average_time_per_image(est: PoseEstimates) -> float:
    ok, msg, times, available = check_consistent_timings(est.scene_id, est.im_id, est.time)
    if not ok:
        raise BopFormatError(msg)
    return float(np.mean(list(times.values()))) if (available and times) else -1.0


def _parse_floats(s: str, n: int, path: Path, line_no: int, what: str) -> list[float]:
    vals = s.split()
    if len(vals) != n:
        raise BopFormatError(f"{path}:{line_no}: {what} has {len(vals)} values, expected {n}")
    try:
        out = [float(v) for v in vals]
    except ValueError as e:
        raise BopFormatError(f"{path}:{line_no}: {what} is not numeric: {e}") from e
    if not all(math.isfinite(v) for v in out):
        raise BopFormatError(f"{path}:{line_no}: {what} contains non-finite values")
    return out


def read_pose_csv(path: str | Path, max_per_image: int | None = None, rot_tol: float | None = DEFAULT_ROT_TOL,
                  check_times: bool = True, check_name: bool = False) -> PoseEstimates:
    """Read a BOP19-format pose CSV.

    `max_per_image` keeps the top-N estimates (by score) per image and reorders rows as the toolkit's
    load_bop_results does (images in order of first appearance, estimates by decreasing score, stable).
    Errors (BopFormatError) name the file and the line.
    """
    path = Path(path)
    if check_name:
        parse_result_filename(path)
    if not path.is_file():
        raise FileNotFoundError(f"results file not found: {path}")
    sc, im, ob, scores, Rs, ts, times = [], [], [], [], [], [], []
    with open(path, "r", encoding="utf-8") as f:
        for line_no, line in enumerate(f, start=1):
            if line_no == 1 and CSV_HEADER in line:
                continue
            elems = line.split(",")
            if len(elems) != 7:
                raise BopFormatError(f"{path}:{line_no}: a line must have 7 comma-separated fields "
                                     f"({CSV_HEADER}), got {len(elems)}: {line.rstrip()!r}")
            try:
                s, i, o = int(elems[0]), int(elems[1]), int(elems[2])
                score, tm = float(elems[3]), float(elems[6])
            except ValueError as e:
                raise BopFormatError(f"{path}:{line_no}: bad scene_id/im_id/obj_id/score/time: {e}") from e
            if min(s, i, o) < 0:
                raise BopFormatError(f"{path}:{line_no}: negative scene_id/im_id/obj_id")
            if not math.isfinite(score):
                raise BopFormatError(f"{path}:{line_no}: score is not finite")
            R = _parse_floats(elems[4], 9, path, line_no, "R")
            t = _parse_floats(elems[5], 3, path, line_no, "t")
            if rot_tol is not None and not check_rotations(np.array(R), rot_tol)[0]:
                Rm = np.array(R).reshape(3, 3)
                raise BopFormatError(f"{path}:{line_no}: R is not a rotation matrix (max |R R^T - I| = "
                                     f"{np.abs(Rm @ Rm.T - np.eye(3)).max():.3g}, det = {np.linalg.det(Rm):.4f}, tol {rot_tol})")
            sc.append(s), im.append(i), ob.append(o), scores.append(score), Rs.append(R), ts.append(t), times.append(tm)
    est = PoseEstimates(np.array(sc, np.int64), np.array(im, np.int64), np.array(ob, np.int64), np.array(scores),
                        np.array(Rs).reshape(-1, 3, 3), np.array(ts).reshape(-1, 3), np.array(times))
    if max_per_image is not None:
        est = est.subset(top_per_image(est, max_per_image))
    if check_times:
        ok, msg, _, _ = check_consistent_timings(est.scene_id, est.im_id, est.time)
        if not ok:
            raise BopFormatError(f"{path}: {msg}")
    return est


def top_per_image(est: PoseEstimates, n: int) -> np.ndarray:
    """Row indices of the top-n estimates per image, in the toolkit's order (see read_pose_csv)."""
    if len(est) == 0:
        return np.zeros(0, np.int64)
    key = est.scene_id * (1 << 32) + est.im_id
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    group_rank = np.argsort(np.argsort(first, kind="stable"), kind="stable")[inv]  # order of first appearance
    order = np.lexsort((np.arange(len(est)), -est.score, group_rank))
    g = group_rank[order]
    start = np.r_[0, np.flatnonzero(np.diff(g)) + 1]
    rank = np.arange(len(order)) - np.repeat(start, np.diff(np.r_[start, len(order)]))
    dropped = int((rank >= n).sum())
    if dropped:
        log.info("Ignored %d estimates beyond the top %d per image.", dropped, n)
    return order[rank < n]


def pose_row(scene_id: int, im_id: int, obj_id: int, score: float, R: np.ndarray, t: np.ndarray,
             time_s: float = -1.0) -> dict:
    """One row of a BOP pose CSV: R [3, 3] and t [3] mm as lists, ``time`` in seconds for the whole image."""
    return {"scene_id": int(scene_id), "im_id": int(im_id), "obj_id": int(obj_id), "score": float(score),
            "R": np.asarray(R, np.float64).reshape(9).tolist(), "t": np.asarray(t, np.float64).reshape(3).tolist(),
            "time": float(time_s)}  # fmt: skip


def write_pose_csv(path: str | Path, est: PoseEstimates | Sequence[dict], check_name: bool = True,
                   rot_tol: float | None = DEFAULT_ROT_TOL) -> None:
    """Atomic write; floats are written with repr() so a read gives back the same numbers."""
    path = Path(path)
    if check_name:
        parse_result_filename(path)
        if not path.name.endswith(".csv"):
            raise ValueError(f"{path}: pose results must be a .csv file")
    if not isinstance(est, PoseEstimates):
        est = PoseEstimates.from_records(list(est))
    if rot_tol is not None:
        bad = np.flatnonzero(~check_rotations(est.R, rot_tol))
        if len(bad):
            raise ValueError(f"{path}: estimate {int(bad[0])} has an R that is not a rotation matrix")
    ok, msg, _, _ = check_consistent_timings(est.scene_id, est.im_id, est.time)
    if not ok:
        raise ValueError(f"{path}: {msg}")
    lines = [CSV_HEADER]
    for k in range(len(est)):
        lines.append(f"{est.scene_id[k]},{est.im_id[k]},{est.obj_id[k]},{repr(float(est.score[k]))},"
                     + " ".join(repr(v) for v in est.R[k].reshape(9).tolist()) + ","
                     + " ".join(repr(v) for v in est.t[k].tolist()) + f",{repr(float(est.time[k]))}")
    atomic_write_text(path, "\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------------------------------------
# RLE (COCO, uncompressed: column-major, counts start with the background run)
# ---------------------------------------------------------------------------------------------------------------------


def rle_encode(mask: np.ndarray) -> dict:
    """bool [H, W] -> {"counts": [...], "size": [H, W]} (same as bop_toolkit pycoco_utils.binary_mask_to_rle)."""
    m = np.asarray(mask).astype(bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2D, got shape {m.shape}")
    flat = m.ravel(order="F")
    if flat.size == 0:
        return {"counts": [], "size": list(m.shape)}
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.r_[0, change, flat.size]
    counts = np.diff(bounds).tolist()
    if flat[0]:
        counts = [0] + counts
    return {"counts": counts, "size": [int(m.shape[0]), int(m.shape[1])]}


def rle_decode(rle: dict, what: str = "RLE") -> np.ndarray:
    """Uncompressed (list) or COCO-compressed (string) RLE -> bool [H, W]."""
    if not isinstance(rle, dict) or "counts" not in rle or "size" not in rle:
        raise BopFormatError(f"{what}: RLE must be a dict with 'counts' and 'size'")
    size = rle["size"]
    if not isinstance(size, (list, tuple)) or len(size) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in size):
        raise BopFormatError(f"{what}: RLE size must be [height, width], got {size!r}")
    h, w = int(size[0]), int(size[1])
    counts = rle["counts"]
    if isinstance(counts, (str, bytes)):
        counts = rle_string_to_counts(counts if isinstance(counts, str) else counts.decode("ascii"))
    c = np.asarray(counts) if len(counts) else np.zeros(0, np.int64)
    if c.ndim != 1 or (c.size and (c.dtype.kind not in "iu" or c.min() < 0)):
        raise BopFormatError(f"{what}: RLE counts must be a list of non-negative integers")
    if int(c.sum()) != h * w:
        raise BopFormatError(f"{what}: RLE counts sum to {int(c.sum())}, expected height*width = {h * w}")
    values = (np.arange(c.size) % 2).astype(bool)
    flat = np.repeat(values, c)
    return flat.reshape((w, h)).T.copy() if h * w else np.zeros((h, w), bool)


def rle_string_to_counts(s: str) -> list[int]:
    """Decode pycocotools' compressed counts string (LEB128-like, delta-coded from the 3rd run on)."""
    counts: list[int] = []
    p = 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            if p >= len(s):
                raise BopFormatError("truncated compressed RLE string")
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def counts_to_rle_string(counts: Sequence[int]) -> str:
    """Inverse of rle_string_to_counts (pycocotools rleToString)."""
    out = []
    for i, c in enumerate(counts):
        x = int(c) - (int(counts[i - 2]) if i > 2 else 0)
        more = True
        while more:
            ch = x & 0x1F
            x >>= 5
            more = (x != -1) if (ch & 0x10) else (x != 0)
            if more:
                ch |= 0x20
            out.append(chr(ch + 48))
    return "".join(out)


# ---------------------------------------------------------------------------------------------------------------------
# 2D detections / default detections JSON
# ---------------------------------------------------------------------------------------------------------------------


@dataclass
class Detection:
    """A 2D detection of one object in one image: an entry of a BOP detections file and the estimator's input.

    ``mask`` is the decoded bool mask [H, W] (``None`` when there is none, or until `with_mask` decodes
    ``segmentation``, the RLE as a file stores it). ``nocs`` [H, W, 3] and ``pose`` [4, 4] (T_cam_from_obj, mm) are
    ground truth for the test oracle (estimator.oracle); real runs leave them None.
    """

    obj_id: int
    bbox: np.ndarray  # [4] x, y, w, h in pixels (BOP convention: pixel x covers [x, x + 1))
    score: float = 1.0
    mask: np.ndarray | None = None  # [H, W] bool
    nocs: np.ndarray | None = None  # [H, W, 3] float32
    pose: np.ndarray | None = None  # [4, 4]
    scene_id: int = -1
    im_id: int = -1
    time: float = -1.0  # detector seconds for the whole image, as the file reports (-1: unknown)
    segmentation: dict | None = None  # RLE as stored in a detections file
    extra: dict = field(default_factory=dict)  # the file's other keys, kept for writing it back

    def __post_init__(self) -> None:
        self.bbox = np.asarray(self.bbox, dtype=np.float64).reshape(-1)

    def with_mask(self) -> Detection:
        """This detection with ``mask`` decoded from ``segmentation`` (itself when there is nothing to decode)."""
        if self.mask is not None or self.segmentation is None:
            return self
        return replace(self, mask=rle_decode(self.segmentation, f"detection scene {self.scene_id} image {self.im_id}"))

    @classmethod
    def coerce(cls, d: Any) -> Detection:
        """A Detection (mask decoded), a dict (obj_id, bbox, score, mask, nocs, pose) or a tuple
        (obj_id, bbox[, score[, mask[, nocs]]])."""
        if isinstance(d, Detection):
            return d.with_mask()
        if isinstance(d, Mapping):
            return cls(int(d["obj_id"]), d["bbox"], float(d.get("score", 1.0)), d.get("mask"), d.get("nocs"),
                       d.get("pose"))  # fmt: skip
        d = tuple(d)
        if not 2 <= len(d) <= 5:
            raise ValueError(f"a detection is (obj_id, bbox xywh[, score[, mask[, nocs]]]), got {len(d)} items")
        return cls(int(d[0]), d[1], float(d[2]) if len(d) > 2 else 1.0, d[3] if len(d) > 3 else None,
                   d[4] if len(d) > 4 else None)  # fmt: skip

    def to_json(self) -> dict:
        """The entry of a BOP detections file (the mask RLE-encoded when only the decoded one is held)."""
        d: dict[str, Any] = dict(self.extra)
        d.update(scene_id=int(self.scene_id), image_id=int(self.im_id), category_id=int(self.obj_id),
                 score=float(self.score), bbox=[float(v) for v in self.bbox], time=float(self.time))
        seg = self.segmentation if self.segmentation is not None or self.mask is None else rle_encode(self.mask)
        if seg is not None:
            d["segmentation"] = seg
        return d


def _req_int(d: dict, keys: tuple[str, ...], path: Path, i: int) -> int:
    for k in keys:
        if k in d:
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or v < 0:
                raise BopFormatError(f"{path}: entry {i}: {k} = {v!r} is not a non-negative integer")
            return int(v)
    raise BopFormatError(f"{path}: entry {i}: missing {' / '.join(keys)}")


def read_detections_json(path: str | Path, decode_check: bool = True, check_times: bool = True) -> list[Detection]:
    """Default detections (e.g. CNOS) / 2D detection results: a JSON(.gz) list of COCO-style entries."""
    path = Path(path)
    content = read_json(path, "detections file")
    if not isinstance(content, list):
        raise BopFormatError(f"{path}: detections must be a JSON list")
    dets = []
    known = {"scene_id", "image_id", "im_id", "category_id", "obj_id", "score", "bbox", "time", "segmentation"}
    for i, d in enumerate(content):
        if not isinstance(d, dict):
            raise BopFormatError(f"{path}: entry {i} is not an object")
        scene = _req_int(d, ("scene_id",), path, i)
        im = _req_int(d, ("image_id", "im_id"), path, i)
        obj = _req_int(d, ("category_id", "obj_id"), path, i)
        score = d.get("score")
        if isinstance(score, bool) or not isinstance(score, (int, float)) or not math.isfinite(score):
            raise BopFormatError(f"{path}: entry {i}: score must be a finite number")
        bbox = d.get("bbox", [])
        if bbox in ([], None):
            bbox = (0.0, 0.0, 0.0, 0.0)
        elif not isinstance(bbox, list) or len(bbox) != 4 or not all(isinstance(v, (int, float)) for v in bbox):
            raise BopFormatError(f"{path}: entry {i}: bbox must be [x, y, w, h]")
        tm = d.get("time", -1.0)
        if isinstance(tm, bool) or not isinstance(tm, (int, float)):
            raise BopFormatError(f"{path}: entry {i}: time must be a number")
        seg = d.get("segmentation")
        if seg in ({}, None):
            seg = None
        elif decode_check:
            rle_decode(seg, f"{path}: entry {i} segmentation")
        dets.append(Detection(obj, bbox, float(score), scene_id=scene, im_id=im, time=float(tm), segmentation=seg,
                              extra={k: v for k, v in d.items() if k not in known}))
    if check_times and dets:
        ok, msg, _, _ = check_consistent_timings(np.array([x.scene_id for x in dets]), np.array([x.im_id for x in dets]),
                                                 np.array([x.time for x in dets]))
        if not ok:
            raise BopFormatError(f"{path}: {msg}")
    return dets


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Tight [x, y, w, h] of a bool mask (toolkit pycoco_utils.bbox_from_binary_mask); zeros if empty."""
    rows, cols = np.any(mask, axis=1), np.any(mask, axis=0)
    if not rows.any():
        return (0, 0, 0, 0)
    r0, r1 = np.flatnonzero(rows)[[0, -1]]
    c0, c1 = np.flatnonzero(cols)[[0, -1]]
    return (int(c0), int(r0), int(c1 - c0 + 1), int(r1 - r0 + 1))


def make_detection(scene_id: int, im_id: int, obj_id: int, score: float, mask: np.ndarray | None = None,
                   bbox: Sequence[float] | None = None, time: float = -1.0) -> Detection:
    """Detection from a mask (RLE-encoded, bbox derived unless given) or a bbox alone."""
    if mask is None and bbox is None:
        raise ValueError("give a mask or a bbox")
    seg = rle_encode(mask) if mask is not None else None
    bb = bbox if bbox is not None else mask_bbox(mask)
    return Detection(int(obj_id), bb, float(score), scene_id=int(scene_id), im_id=int(im_id), time=float(time),
                     segmentation=seg)


def write_detections_json(path: str | Path, dets: Iterable[Detection]) -> None:
    """BOP's detections JSON (gzipped when the name ends in .gz)."""
    dets = list(dets)
    ok, msg, _, _ = check_consistent_timings(np.array([d.scene_id for d in dets], np.int64),
                                             np.array([d.im_id for d in dets], np.int64), np.array([d.time for d in dets]))
    if not ok:
        raise ValueError(f"{path}: {msg}")
    atomic_write_json(Path(path), [d.to_json() for d in dets], lines=True)
