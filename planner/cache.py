"""Bounded LRU caches for the planner's memoised data (NLPs, stage functions, per-map and per-goal data).

Why: a long-running planner service meets a new NLP horizon, a new goal cell and a new goal pose with
almost every request. Unbounded, those memos grow the process with every new NLP horizon and goal,
without limit. Every cache here has two bounds, a count and a byte budget, and evicts the least
recently used entries first.

Bytes are *estimates* given by the cache's sizer: numpy arrays count their buffers exactly; opaque
objects (CasADi solvers) are sized by a measured model supplied by their owner (see
:func:`planner.ocp.nlp_bytes`). A process-level guard (the service's worker RSS limit) covers what
the estimates miss.

:func:`map_memo` bounds an :class:`~bridge.model.maps.OccupancyMap`'s own memo dict (distance fields,
search contexts, heuristic graphs and the per-goal heuristic tables of :mod:`planner.heuristics` and
:mod:`planner.search`), so every user of a map — service, CLI, benchmark — gets the bound.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

Sizer = Callable[[Hashable, Any], int]

MB = 1024 * 1024

#: The map memo's bounds. Measured entries on the car park (720 × 310 cells at 0.1 m): distance
#: field 3.2 MB, search context 3.3 MB, heuristic grid graph 0.02 MB; per goal: two Dijkstra
#: tables, one clearance-penalty table and one lattice table of 0.13 MB each (0.5 MB per goal).
#: 256 entries ≈ 60 goals' tables plus the map-level entries; 96 MB covers larger maps.
MAP_MEMO_ENTRIES = 256
MAP_MEMO_BYTES = 96 * MB


def estimate_bytes(value: Any, _depth: int = 0) -> int:
    """Bytes held by ``value``: numpy buffers exactly, scipy sparse arrays by their three buffers,
    dataclasses, tuples, lists and dicts by their parts (3 levels deep), anything else as 0 — an
    estimate for memo entries, whose bulk is arrays."""
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if _depth > 3:
        return 0
    if isinstance(value, BoundedLru):
        return value.bytes
    if all(hasattr(value, a) for a in ("data", "indices", "indptr")):  # scipy CSR/CSC
        return sum(estimate_bytes(getattr(value, a), _depth + 1) for a in ("data", "indices", "indptr"))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return sum(estimate_bytes(getattr(value, f.name, None), _depth + 1) for f in dataclasses.fields(value))
    if isinstance(value, (tuple, list)):
        return sum(estimate_bytes(v, _depth + 1) for v in value)
    if isinstance(value, dict):
        return sum(estimate_bytes(v, _depth + 1) for v in value.values())
    return 0


def _default_sizer(key: Hashable, value: Any) -> int:
    return estimate_bytes(value)


class BoundedLru(OrderedDict[Hashable, Any]):
    """A dict-compatible LRU cache bounded by entry count and estimated bytes.

    Reading an entry (``cache[key]``, :meth:`get`) makes it the most recent; inserting evicts the
    least recent entries until both bounds hold again (an entry larger than the byte budget on its
    own is still kept, alone: the caller asked for it and is about to use it). Thread-safe.
    It is a dict (an ``OrderedDict``) so code written against a plain memo dict works unchanged.

    :param max_entries: count bound (≥ 1).
    :param max_bytes: byte bound on the sizer's estimates (≥ 0).
    :param sizer: ``(key, value) -> bytes``; default :func:`estimate_bytes` of the value.
    :param name: for logs and :meth:`stats`.
    :param on_evict: called (outside the lock) after entries were evicted, e.g. to return freed
        memory to the OS.
    """

    def __init__(self, max_entries: int, max_bytes: int, *, sizer: Sizer | None = None, name: str = "cache",
                 on_evict: Callable[[], None] | None = None) -> None:
        super().__init__()
        if max_entries < 1 or max_bytes < 0:
            raise ValueError(f"{name}: max_entries must be ≥ 1 and max_bytes ≥ 0, got {max_entries}, {max_bytes}")
        self.max_entries = int(max_entries)
        self.max_bytes = int(max_bytes)
        self.name = name
        self._sizer = sizer or _default_sizer
        self._sizes: dict[Hashable, int] = {}
        self._lock = threading.RLock()
        self._on_evict = on_evict
        self.bytes = 0
        self.hits = 0
        self.misses = 0
        self.evictions = 0

    # -- dict protocol -------------------------------------------------------------------------

    def __getitem__(self, key: Hashable) -> Any:
        with self._lock:
            try:
                value = super().__getitem__(key)
            except KeyError:
                self.misses += 1
                raise
            self.move_to_end(key)
            self.hits += 1
            return value

    def get(self, key: Hashable, default: Any = None) -> Any:
        try:
            return self[key]
        except KeyError:
            return default

    def __setitem__(self, key: Hashable, value: Any) -> None:
        size = max(0, int(self._sizer(key, value)))
        with self._lock:
            if key in self:
                self.bytes -= self._sizes.pop(key, 0)
                super().__delitem__(key)
            super().__setitem__(key, value)
            self._sizes[key] = size
            self.bytes += size
            evicted = self._evict_locked()
        if evicted:
            self._evicted(evicted)

    def setdefault(self, key: Hashable, default: Any = None) -> Any:
        with self._lock:
            if key in self:
                return self[key]
            self[key] = default
            return default

    def __delitem__(self, key: Hashable) -> None:
        with self._lock:
            super().__delitem__(key)
            self.bytes -= self._sizes.pop(key, 0)

    def pop(self, key: Hashable, *default: Any) -> Any:
        with self._lock:
            if key in self:
                value = super().__getitem__(key)
                del self[key]
                return value
            if default:
                return default[0]
            raise KeyError(key)

    def clear(self) -> None:
        with self._lock:
            super().clear()
            self._sizes.clear()
            self.bytes = 0

    def __reduce__(self) -> Any:  # never pickled with its contents (memo data is per process)
        return (_empty_like, (self.max_entries, self.max_bytes, self.name))

    def __eq__(self, other: object) -> bool:
        return self is other

    __hash__ = object.__hash__  # type: ignore[assignment]  # identity, like __eq__ (dict sets None)

    # -- bounds --------------------------------------------------------------------------------

    def resize(self, max_entries: int | None = None, max_bytes: int | None = None) -> None:
        """Change the bounds (evicting at once if they shrank)."""
        with self._lock:
            if max_entries is not None:
                self.max_entries = max(1, int(max_entries))
            if max_bytes is not None:
                self.max_bytes = max(0, int(max_bytes))
            evicted = self._evict_locked()
        if evicted:
            self._evicted(evicted)

    def _evict_locked(self) -> int:
        n = 0
        while len(self) > 1 and (len(self) > self.max_entries or self.bytes > self.max_bytes):
            key = next(iter(self))
            super().__delitem__(key)
            self.bytes -= self._sizes.pop(key, 0)
            n += 1
        self.evictions += n
        return n

    def _evicted(self, n: int) -> None:
        log.debug("%s: evicted %d entr%s (%d left, %.1f MB)", self.name, n, "y" if n == 1 else "ies",
                  len(self), self.bytes / MB)
        if self._on_evict is not None:
            self._on_evict()

    def stats(self) -> dict[str, Any]:
        """Entries, estimated bytes, bounds, hits, misses and evictions (for logs and tests)."""
        with self._lock:
            return {"name": self.name, "entries": len(self), "bytes": self.bytes, "max_entries": self.max_entries,
                    "max_bytes": self.max_bytes, "hits": self.hits, "misses": self.misses,
                    "evictions": self.evictions}


def _empty_like(max_entries: int, max_bytes: int, name: str) -> BoundedLru:
    return BoundedLru(max_entries, max_bytes, name=name)


_libc: Any = None


def release_memory() -> None:
    """Hand freed heap pages back to the OS (glibc ``malloc_trim``; a no-op elsewhere).

    Measured: dropping 10 built NLPs freed 30 MB of RSS only after this call (102 → 72 MB).
    """
    global _libc
    if _libc is None:
        name = ctypes.util.find_library("c")
        try:
            _libc = ctypes.CDLL(name) if name else False
        except OSError:
            _libc = False
    if _libc and hasattr(_libc, "malloc_trim"):
        _libc.malloc_trim(0)


#: Whether solvers built in this process are saved to the on-disk NLP cache (:func:`set_disk_saves`).
_DISK_SAVES = True


def set_disk_saves(enabled: bool) -> None:
    """Save (True, the default) or do not save NLPs built in this process to the on-disk cache of
    :mod:`planner.nlp_disk_cache`; they are loaded from there either way.

    Why off for processes that plan again and again (:func:`planner.methods.prepare` with
    ``repeated``: the planner service's workers, the bench): the save is on the plan's critical
    path (``casadi.Function.save`` of ~9 MB at H ≈ 100, then the directory's pruning), and such a
    process meets more horizons than the disk cache keeps, so its saves mostly evict each other.
    Measured: a save takes 46 ms at H = 40 and 100 ms at H = 100; ``benchmarks/nlp_cache_bench.py``
    (40 car-park C-AWS plans in one process, the same trajectories) gains −5 to 36 % of ``optimize_s``
    p50 without saves, run to run (a saving process also reloads horizons it evicted). A one-shot
    ``caws plan`` still saves: that is how the next process skips the build. Kept here, a module without CasADi, so a
    search-only process can set it without importing the solver.
    """
    global _DISK_SAVES
    _DISK_SAVES = bool(enabled)


def disk_saves() -> bool:
    """True when NLPs built here are saved to the on-disk cache (:func:`set_disk_saves`)."""
    return _DISK_SAVES


_MEMO_LOCK = threading.Lock()


def map_memo(grid: Any, max_entries: int | None = None, max_bytes: int | None = None) -> BoundedLru:
    """The map's memo dict, made a :class:`BoundedLru` on first use (its existing entries kept).

    ``OccupancyMap.cache()`` hands out a plain dict that every module memoises derived data in; this
    swaps it for a bounded one in place, so the map-level entries (touched by every search, hence
    never the least recent) stay and per-goal tables are evicted. Bounds default to
    :data:`MAP_MEMO_ENTRIES` / :data:`MAP_MEMO_BYTES`; passing them resizes.
    """
    memo = grid.cache()
    if not isinstance(memo, BoundedLru):
        with _MEMO_LOCK:
            memo = grid.cache()
            if not isinstance(memo, BoundedLru):
                memo = grid.use_cache(BoundedLru(MAP_MEMO_ENTRIES, MAP_MEMO_BYTES, name="map memo"))
    if max_entries is not None or max_bytes is not None:
        memo.resize(max_entries, max_bytes)
    return memo
