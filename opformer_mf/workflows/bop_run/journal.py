"""The run journal: append-only JSON lines, fsynced per record, one file per rank (``journal/rank{R}.jsonl``).

Every finished object and image is one line. A process killed mid-write leaves at most one partial last line, which
the reader skips and the writer cuts off before appending, so the journal always says exactly which items are done.
Several files (ranks of this and of earlier sessions, whatever their world size) are merged by item key; the record
written last wins (``seq``: session start time, then the line number), which only matters when failures are retried.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Iterator

__all__ = ["Journal", "read_journals", "latest_records", "image_key", "object_key"]

log = logging.getLogger(__name__)


def image_key(scene_id: int, im_id: int) -> str:
    return f"image:{int(scene_id)}:{int(im_id)}"


def object_key(obj_id: int, kind: str = "object") -> str:
    return f"{kind}:{int(obj_id)}"


class Journal:
    """Appends records to ``folder/rank{rank}.jsonl``; each ``append`` is on disk (fsync) when it returns."""

    def __init__(self, folder: Path, rank: int) -> None:
        self.path = Path(folder) / f"rank{int(rank)}.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._cut_partial_line()
        self._f = open(self.path, "ab")
        self._session = time.time_ns()
        self._n = 0
        _fsync_dir(self.path.parent)

    def _cut_partial_line(self) -> None:
        if not self.path.is_file():
            return
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end != len(data):
            log.warning("%s: dropping a partial last record (%d bytes) left by an interrupted run", self.path,
                        len(data) - end)  # fmt: skip
            with open(self.path, "r+b") as f:
                f.truncate(end)
                f.flush()
                os.fsync(f.fileno())

    def append(self, key: str, record: dict[str, Any]) -> None:
        rec = {"key": key, "seq": [self._session, self._n], **record}
        self._n += 1
        self._f.write((json.dumps(rec, sort_keys=True) + "\n").encode("utf-8"))
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # not every file system syncs directories
        pass
    finally:
        os.close(fd)


def read_journals(folder: Path) -> Iterator[dict[str, Any]]:
    """Every complete record of every ``rank*.jsonl`` in ``folder`` (a partial or corrupt line is skipped)."""
    folder = Path(folder)
    if not folder.is_dir():
        return
    for path in sorted(folder.glob("rank*.jsonl")):
        with open(path, "rb") as f:
            for line_no, line in enumerate(f, start=1):
                if not line.endswith(b"\n"):
                    continue  # the partial last line of a killed writer
                try:
                    rec = json.loads(line)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    log.warning("%s:%d: unreadable journal record skipped", path, line_no)
                    continue
                if isinstance(rec, dict) and "key" in rec and "seq" in rec:
                    yield rec


def latest_records(folder: Path) -> dict[str, dict[str, Any]]:
    """{key: the record written last for it} over all journal files of ``folder``."""
    out: dict[str, dict[str, Any]] = {}
    for rec in read_journals(folder):
        old = out.get(rec["key"])
        if old is None or tuple(rec["seq"]) >= tuple(old["seq"]):
            out[rec["key"]] = rec
    return out
