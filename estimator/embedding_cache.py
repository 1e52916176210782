"""Template embeddings, computed once per (TemplateSet, weights) and cached in memory and optionally on disk.

Key = (``TemplateSet.fingerprint()``, weights fingerprint). A change of either gives a different key, so a stale
embedding is never used. On disk the embeddings live in a cache folder of their own, never in the user's template
folders (which may be read-only or shared)::

    <cache_dir>/<sha256(templates fingerprint, weights fingerprint)[:32]>.safetensors

with the full fingerprints in the safetensors header; a file whose header is broken or whose fingerprints differ is
recomputed and atomically replaced. ``default_cache_dir()`` is ``$OPFORMER_MF_CACHE`` or the user's cache folder
(``$XDG_CACHE_HOME`` or ``~/.cache``) + ``opformer-mf/embeddings``; the CLI's ``--cache-dir`` moves it.

The payload is a flat ``dict[str, Tensor]`` (e.g. ``TemplateEmbedding.tensors()``); turning it back into an
embedding is the caller's job, so this module knows nothing about the network.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections import OrderedDict
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from opformer_mf.files import atomic_write_bytes

__all__ = ["EmbeddingCache", "cache_file", "default_cache_dir", "read_cached", "write_cached"]

log = logging.getLogger(__name__)

FORMAT = "opformer-mf.template-embedding"
FORMAT_VERSION = "1"


def default_cache_dir() -> Path:
    """``$OPFORMER_MF_CACHE``, else ``$XDG_CACHE_HOME/opformer-mf/embeddings`` (``~/.cache`` when unset)."""
    env = os.environ.get("OPFORMER_MF_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "opformer-mf" / "embeddings"


def cache_file(cache_dir: str | Path, templates_fp: str, weights_fp: str) -> Path:
    """``<cache_dir>/<sha256(both fingerprints)[:32]>.safetensors``: any fingerprint strings give a safe name; the
    full fingerprints are in the file's header."""
    name = hashlib.sha256(f"{templates_fp}\n{weights_fp}".encode()).hexdigest()[:32]
    return Path(cache_dir) / f"{name}.safetensors"


def read_cached(path: Path, templates_fp: str, weights_fp: str) -> dict[str, Tensor] | None:
    """The cached tensors, or None when missing, stale (other fingerprints) or unreadable (logged)."""
    if not path.is_file():
        return None
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
                log.info("%s: not a version-%s embedding cache; recomputing", path, FORMAT_VERSION)
                return None
            if meta.get("templates_fingerprint") != templates_fp or meta.get("weights_fingerprint") != weights_fp:
                log.info("%s: stale embedding (templates or weights changed); recomputing", path)
                return None
            return {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # a truncated / corrupt file must not stop a run: recompute it
        log.warning("%s: unreadable embedding cache (%s); recomputing", path, e)
        return None


def write_cached(path: Path, tensors: Mapping[str, Tensor], templates_fp: str, weights_fp: str,
                 extra: Mapping[str, str] | None = None) -> None:
    """Atomic write (temp file in the same folder, then rename)."""
    from safetensors.torch import save

    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "templates_fingerprint": templates_fp,
            "weights_fingerprint": weights_fp, **{k: str(v) for k, v in (extra or {}).items()}}  # fmt: skip
    data = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    atomic_write_bytes(path, save(data, metadata=meta))


class EmbeddingCache:
    """In-memory LRU of embeddings keyed by (templates fingerprint, weights fingerprint), backed by optional files.

    ``directory``: where embeddings are kept on disk (None: memory only). ``stats`` counts memory hits, disk hits and
    computations (tests and logs use it).
    """

    def __init__(self, directory: str | Path | None = None, max_items: int = 64) -> None:
        self.directory = Path(directory) if directory is not None else None
        self.max_items = int(max_items)
        self._mem: OrderedDict[tuple[str, str], Any] = OrderedDict()
        self.stats = {"memory": 0, "disk": 0, "computed": 0}

    def __len__(self) -> int:
        return len(self._mem)

    def clear(self) -> None:
        self._mem.clear()

    def get_or_compute(
        self,
        templates_fp: str,
        weights_fp: str,
        compute: Callable[[], Any],
        to_tensors: Callable[[Any], Mapping[str, Tensor]],
        from_tensors: Callable[[Mapping[str, Tensor]], Any],
    ) -> Any:
        """Memory -> disk (with a ``directory``) -> ``compute()``; a computed embedding is written to disk too."""
        key = (templates_fp, weights_fp)
        if key in self._mem:
            self._mem.move_to_end(key)
            self.stats["memory"] += 1
            return self._mem[key]
        emb = None
        path = cache_file(self.directory, templates_fp, weights_fp) if self.directory is not None else None
        if path is not None:
            tensors = read_cached(path, templates_fp, weights_fp)
            if tensors is not None:
                try:
                    emb = from_tensors(tensors)
                    self.stats["disk"] += 1
                except Exception as e:
                    log.warning("%s: cached embedding does not decode (%s); recomputing", path, e)
                    emb = None
        if emb is None:
            with torch.no_grad():
                emb = compute()
            self.stats["computed"] += 1
            if path is not None:
                try:
                    write_cached(path, to_tensors(emb), templates_fp, weights_fp)
                except OSError as e:  # caching is best effort: a read-only cache folder must not stop a run
                    log.warning("could not write embedding cache %s (%s)", path, e)
        self._mem[key] = emb
        while len(self._mem) > self.max_items:
            self._mem.popitem(last=False)
        return emb
