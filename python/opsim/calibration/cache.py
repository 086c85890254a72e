"""A content-addressed JSON cache on disk, for results that are slow to compute (FEM solves).

>>> import tempfile
>>> cache = DiskCache(tempfile.mkdtemp())
>>> cache.get_or_compute({"E": 1e6, "nu": 0.3}, lambda: {"tip": 0.0123})
{'tip': 0.0123}
>>> cache.get_or_compute({"nu": 0.3, "E": 1e6}, lambda: {"tip": -1.0})   # same key: a hit
{'tip': 0.0123}
>>> cache.hits, cache.misses
(1, 1)

A key is a JSON-serialisable dict; its identity is the SHA-256 of its canonical JSON
(:func:`canonical_json`: sorted keys, no whitespace, floats written with ``repr`` — the shortest
string that reads back to the same double — so keys that differ in the last bit of a float
are different keys). Types are kept: the integer 1 and the float 1.0 are
different keys. NaN and infinity are rejected in keys.

Every entry is one file ``DIR/ab/abcdef….json`` holding ``{"key": …, "value": …}``, written to
a temporary file in the same folder and moved into place with :func:`os.replace`, so a reader
(another process, a later run after a crash) sees either the whole entry or none. An entry
that cannot be read back (corrupt, or the key does not match) counts as a miss.

The default folder is ``$OPSIM_CACHE`` or else ``~/.cache/opsim/fem``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

__all__ = ["DiskCache", "canonical_json", "key_hash", "default_directory", "to_json_value"]


def default_directory() -> Path:
    """``$OPSIM_CACHE`` if set (and not empty), else ``~/.cache/opsim/fem``."""
    env = os.environ.get("OPSIM_CACHE")
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "opsim" / "fem"


def to_json_value(obj: Any) -> Any:
    """``obj`` with numpy scalars and arrays, tuples and paths turned into plain JSON types
    (floats stay floats, so their ``repr`` is exact). TypeError for anything else."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj)
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"JSON object keys must be strings, got {k!r}")
            out[k] = to_json_value(v)
        return out
    if isinstance(obj, (list, tuple)):
        return [to_json_value(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    # numpy without importing it: scalars have .item(), arrays .tolist()
    tolist = getattr(obj, "tolist", None)
    if callable(tolist) and hasattr(obj, "dtype"):
        return to_json_value(tolist())
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__} {obj!r}")


def _check_finite(obj: Any, where: str = "key") -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"{where}: NaN and infinity cannot be part of a cache key")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{where}[{k!r}]")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _check_finite(v, f"{where}[{i}]")


def canonical_json(key: Any) -> str:
    """The canonical JSON text of ``key``: sorted keys, compact separators, exact floats."""
    plain = to_json_value(key)
    _check_finite(plain)
    return json.dumps(
        plain, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )


def key_hash(key: Any) -> str:
    """SHA-256 (hex) of :func:`canonical_json` of ``key``."""
    return hashlib.sha256(canonical_json(key).encode("ascii")).hexdigest()


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and
    :func:`os.replace`: an interrupted write leaves the old file (or nothing), never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class DiskCache:
    """JSON values on disk keyed by dicts (see the module docstring).

    ``hits`` and ``misses`` count the lookups made through this object (:meth:`get` and
    :meth:`get_or_compute`).
    """

    def __init__(self, directory: str | os.PathLike | None = None):
        self.directory = Path(directory).expanduser() if directory else default_directory()
        self.hits = 0
        self.misses = 0

    def __repr__(self) -> str:
        return f"DiskCache({str(self.directory)!r}, hits={self.hits}, misses={self.misses})"

    def path_for(self, key: Any) -> Path:
        """The file that holds (or would hold) the entry for ``key``."""
        h = key_hash(key)
        return self.directory / h[:2] / f"{h}.json"

    def _load(self, key: Any) -> tuple[bool, Any]:
        path = self.path_for(key)
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False, None
        if not isinstance(entry, dict) or "value" not in entry:
            return False, None
        if canonical_json(entry.get("key")) != canonical_json(key):
            return False, None  # a hash collision or a hand-edited file: not ours
        return True, entry["value"]

    def get(self, key: Any) -> Any | None:
        """The stored value for ``key``, or None (a miss)."""
        found, value = self._load(key)
        if found:
            self.hits += 1
            return value
        self.misses += 1
        return None

    def put(self, key: Any, value: Any) -> Any:
        """Store ``value`` (JSON-serialisable) under ``key``, atomically; returns the value as it
        reads back (tuples as lists, numpy values as Python numbers)."""
        plain_key = to_json_value(key)
        plain = to_json_value(value)
        text = json.dumps({"key": plain_key, "value": plain}, sort_keys=True, indent=1)
        atomic_write_text(self.path_for(plain_key), text + "\n")
        return plain

    def get_or_compute(self, key: Any, fn: Callable[[], Any]) -> Any:
        """The stored value for ``key``; on a miss, ``fn()`` is computed, stored and returned (in
        its read-back form, so a hit and a miss return the same thing)."""
        found, value = self._load(key)
        if found:
            self.hits += 1
            return value
        self.misses += 1
        return self.put(key, fn())

    def __contains__(self, key: Any) -> bool:
        return self._load(key)[0]
