"""A bounded on-disk cache of derived arrays, keyed by content, shared by every process of the stack.

Why: a user's first ``caws plan`` is a new process, and so is every planner worker. Per-map derived
data (the distance field, the heuristic's grid graph) costs an EDT or a graph build and, worse, the
import of the scipy module that computes it (``scipy.ndimage`` alone ~0.3 s here). Cached on disk,
a second process reads a few megabytes instead and never imports the module.

Entries are ``.npz`` files (no pickles: :func:`numpy.load` with ``allow_pickle=False``), named by the
SHA-256 of everything the arrays depend on (:func:`content_key`: the map's occupancy bits, the
parameters, the digest of the code that computes them). A changed input is a new name, so an entry
is never stale; writes go to a temporary file and are renamed into place, so readers never see half
a file. The directory is bounded (:data:`MAX_ENTRIES`, :data:`MAX_BYTES`; least recently *used*
first, by modification time, which a hit refreshes). A file that cannot be read or fails its
caller's check is logged, removed and recomputed: the cache can only ever cost a recomputation,
never a crash.

Location: ``$CAWS_CACHE_DIR/maps`` (default ``~/.cache/caws-stack/maps``, next to the compiled stage
functions of the optimizer). ``CAWS_DISK_CACHE=0`` turns it off (every call recomputes).
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

MB = 1024 * 1024
#: Bounds of the directory. The car park's distance field is 3.2 MB; 64 entries / 256 MB hold the
#: derived data of a few dozen maps and parameter sets.
MAX_ENTRIES = 64
MAX_BYTES = 256 * MB
SUFFIX = ".npz"

Arrays = dict[str, np.ndarray]


def cache_dir(sub: str = "maps") -> Path:
    """``$CAWS_CACHE_DIR/<sub>`` (or ``$XDG_CACHE_HOME/caws-stack/<sub>``, or ``~/.cache/caws-stack/<sub>``)."""
    root = os.environ.get("CAWS_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache"), "caws-stack"
    )
    return Path(root) / sub


def enabled() -> bool:
    """False when ``CAWS_DISK_CACHE`` is ``0``/``off``/``no``/``false``."""
    return os.environ.get("CAWS_DISK_CACHE", "1").strip().lower() not in ("0", "off", "no", "false")


def content_key(kind: str, *parts: Any) -> str:
    """SHA-256 (hex) of ``kind`` and ``parts``: arrays by dtype, shape and bytes, anything else by
    ``repr`` (floats with every digit), so two inputs that differ anywhere get different keys."""
    h = hashlib.sha256(kind.encode())
    for part in parts:
        if isinstance(part, np.ndarray):
            a = np.ascontiguousarray(part)
            h.update(f"|nd:{a.dtype.str}:{a.shape}|".encode())
            h.update(a.tobytes())
        elif isinstance(part, (bytes, bytearray, memoryview)):
            h.update(b"|b:")
            h.update(bytes(part))
        else:
            h.update(f"|{part!r}".encode())
    return h.hexdigest()


def source_digest(path: str | Path) -> str:
    """SHA-256 of a source file: the "code version" part of a key (any edit of the code that
    computes the arrays makes new keys)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def entry_path(kind: str, key: str, root: Path | None = None, suffix: str = SUFFIX) -> Path:
    """Where the entry of ``key`` lives (128 bits of the key in the name)."""
    return (root or cache_dir()) / f"{kind}-{key[:32]}{suffix}"


def write_atomic(path: Path, write: Callable[[str], object], *, max_entries: int = MAX_ENTRIES,
                 max_bytes: int = MAX_BYTES) -> bool:
    """``write(tmp_name)`` into a temporary file beside ``path``, renamed into place (readers never
    see half a file), then the directory pruned to its bounds. False when it could not be written."""
    if not enabled():
        return False
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp", dir=path.parent)
        os.close(fd)
        write(tmp)
        os.replace(tmp, path)
        tmp = None
    except Exception as exc:  # a writer's own failure (disk full, a library's error) costs the entry only
        log.debug("disk cache: cannot write %s: %s", path, exc)
        return False
    finally:
        if tmp is not None:
            _remove(Path(tmp))
    prune(path.parent, max_entries, max_bytes, keep=path, suffix=path.suffix)
    return True


def touch(path: Path) -> None:
    """Mark an entry as just used (the pruning order)."""
    try:
        os.utime(path)
    except OSError:
        pass


def discard(path: Path, reason: str) -> None:
    """Log and remove an entry that could not be used, so the next process recomputes it."""
    log.warning("disk cache: ignoring %s (%s); recomputing", path, reason)
    _remove(path)


def load(kind: str, key: str, check: Callable[[Arrays], bool] | None = None, *,
         root: Path | None = None) -> Arrays | None:
    """The arrays stored under ``key``, or None (absent, unreadable, or rejected by ``check``: then
    logged once and removed, so the caller recomputes and stores a good copy)."""
    if not enabled():
        return None
    path = entry_path(kind, key, root)
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (FileNotFoundError, NotADirectoryError):
        return None
    except Exception as exc:  # a corrupt or foreign file: any failure of the reader means "recompute"
        discard(path, f"unreadable: {type(exc).__name__}: {exc}")
        return None
    if check is not None and not _passes(check, arrays):
        discard(path, "its contents fail the check")
        return None
    touch(path)  # a hit makes the entry the most recently used
    return arrays


def _passes(check: Callable[[Arrays], bool], arrays: Arrays) -> bool:
    try:
        return bool(check(arrays))
    except Exception:  # a check that trips over a malformed entry rejects it
        return False


def store(kind: str, key: str, arrays: Mapping[str, np.ndarray], *, root: Path | None = None,
          max_entries: int = MAX_ENTRIES, max_bytes: int = MAX_BYTES) -> bool:
    """Write ``arrays`` under ``key`` (atomically), then prune the directory to its bounds.

    Returns False (logged at debug level) when the directory is not writable: a read-only home
    costs recomputation, nothing else.
    """
    path = entry_path(kind, key, root)

    def write(tmp: str) -> None:
        savez: Any = np.savez  # (its stubs type **kwds as its allow_pickle flag)
        with open(tmp, "wb") as fh:
            savez(fh, **dict(arrays))

    return write_atomic(path, write, max_entries=max_entries, max_bytes=max_bytes)


def cached(kind: str, parts: tuple[Any, ...], build: Callable[[], Mapping[str, np.ndarray]],
           check: Callable[[Arrays], bool] | None = None, *, root: Path | None = None) -> tuple[Arrays, bool]:
    """``(arrays, hit)``: the stored arrays of ``content_key(kind, *parts)``, else ``build()``'s,
    stored for the next process."""
    key = content_key(kind, *parts)
    arrays = load(kind, key, check, root=root)
    if arrays is not None:
        return arrays, True
    built = dict(build())
    store(kind, key, built, root=root)
    return built, False


def prune(root: Path, max_entries: int = MAX_ENTRIES, max_bytes: int = MAX_BYTES, keep: Path | None = None,
          suffix: str = SUFFIX) -> int:
    """Remove the least recently used ``suffix`` entries until ``root`` holds at most ``max_entries``
    of them and ``max_bytes`` bytes (``keep``, the entry just written, stays). Returns how many were
    removed."""
    entries = []
    try:
        for p in root.iterdir():
            if p.suffix == suffix:
                try:
                    st = p.stat()
                except OSError:
                    continue
                entries.append((st.st_mtime, st.st_size, p))
    except OSError:
        return 0
    entries.sort(key=lambda e: e[0])
    total = sum(e[1] for e in entries)
    count = len(entries)
    removed = 0
    for _, size, p in entries:
        if count <= max_entries and total <= max_bytes:
            break
        if keep is not None and p == keep:
            continue
        _remove(p)
        count -= 1
        total -= size
        removed += 1
    if removed:
        log.debug("disk cache: pruned %d entr%s from %s", removed, "y" if removed == 1 else "ies", root)
    return removed


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass
