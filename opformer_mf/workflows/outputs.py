"""Output folders of the commands: checked before any work, and gone again when the command that made them fails.

``check_output_dir`` refuses, before anything slow starts, an ``--out`` that exists (without ``--overwrite``) or that
is a regular file (``--overwrite`` replaces folders only, never a file). ``output_dir`` wraps a command's work: if it
raises or is interrupted (Ctrl-C, or SIGTERM through ``sigterm_as_interrupt``), a folder the command created itself is
removed, so a rerun is not blocked by a half-written one. Resumable commands pass ``keep_partial=True``: their
folder is removed only while it holds no file (checkpoints survive for the resume).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
from collections.abc import Iterator
from pathlib import Path

__all__ = ["OutputExistsError", "Terminated", "check_output_dir", "output_dir", "sigterm_as_interrupt"]


class OutputExistsError(FileExistsError):
    """The output path exists and may not be replaced."""


def check_output_dir(path: str | os.PathLike, overwrite: bool = False, what: str = "output folder",
                     resumable: bool = False) -> Path:
    """Refuse ``path`` if it is a file (always) or an existing folder (unless ``overwrite`` or ``resumable``)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputExistsError(f"{p}: exists and is not a folder (--overwrite replaces folders only, never a file; "
                                "choose another --out)")  # fmt: skip
    if p.exists() and not (overwrite or resumable):
        raise OutputExistsError(f"{p}: {what} exists (pass --overwrite to replace it)")
    return p


def _holds_files(p: Path) -> bool:
    return any(not q.is_dir() for q in p.rglob("*"))


@contextlib.contextmanager
def output_dir(path: str | os.PathLike, keep_partial: bool = False) -> Iterator[Path]:
    """Around a command's work: remove ``path`` again if this block created it and fails or is interrupted.

    A folder that existed before is never touched. ``keep_partial``: remove it only while it holds no file.
    """
    p = Path(path)
    existed = p.exists()
    try:
        yield p
    except BaseException:
        if not existed and p.is_dir() and not (keep_partial and _holds_files(p)):
            shutil.rmtree(p, ignore_errors=True)
        raise


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised as an interrupt so that every ``finally`` and clean-up runs."""


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt in the main thread while the block runs (the previous handler comes back).

    Python's default is to die at once: no clean-up, and native libraries' crash handlers may print stack dumps.
    Outside the main thread this does nothing.
    """
    try:
        prev = signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, prev)


def _raise_terminated(signum, frame) -> None:
    raise Terminated("terminated (SIGTERM)")

