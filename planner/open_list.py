"""Node storage and the open list of the search.

Why a struct of arrays: a node is a pose plus the wheel state the manoeuvre into it left behind, and
the search appends the successors of one expansion as a whole batch, so numpy column writes replace
one Python object per node (most generated nodes are never popped).

Why an open list of *sibling batches*: the successors of one expansion are sorted by f once, and
only the best not-yet-popped member of each batch sits in the heap; popping it pushes its next
sibling. An expansion then costs one heap push instead of P. Ties are broken by the order in which
entries entered the heap (a sequence number; a sibling enters when its predecessor is popped),
which makes the search deterministic.

:func:`one_per_cell` is the batch-level part of Hybrid-A*'s per-cell pruning: of several siblings
landing in the same lattice cell only one may claim it.
"""

from __future__ import annotations

import heapq

import numpy as np


class Nodes:
    """Struct-of-arrays node store, grown by doubling (the search appends whole batches).

    Node 0 is the start; ``parent`` is −1 there. ``prim`` is the primitive that led into the node.
    """

    _FIELDS = ("pose", "steer", "dflag", "rate", "g", "dt", "wait", "parent", "prim", "phase", "key", "verified",
               "floored", "clear")

    def __init__(self, n_wheels: int, cap: int = 4096) -> None:
        n = n_wheels
        self.n = n
        self.count = 0
        self.pose = np.empty((cap, 3))
        self.steer = np.empty((cap, n))
        self.dflag = np.empty((cap, n), np.int8)
        self.rate = np.empty((cap, n + 1))
        self.g = np.empty(cap)  #: s, cost from the start (time + clearance penalty)
        self.dt = np.empty(cap)  #: s, duration of the move into the node
        self.wait = np.empty(cap)  #: s, at-rest time before that move
        self.parent = np.empty(cap, np.int64)
        self.prim = np.empty(cap, np.int64)
        self.phase = np.empty(cap, np.int64)
        self.key = np.empty(cap, np.int64)  #: lattice key (planner.lattice)
        self.verified = np.empty(cap, bool)  #: the sweep into the node is proven free
        self.floored = np.empty(cap, bool)  #: ... and proven to keep the clearance floor
        self.clear = np.empty(cap)  #: m, clearance estimate of the node's pose (capped)

    def add_start(self, pose: np.ndarray, steer: np.ndarray, key: int, clear: float) -> int:
        """Store the start node (at rest, cost 0, free by validation); returns its index 0."""
        self.reserve(1)
        self.pose[0] = pose
        self.steer[0] = steer
        self.dflag[0] = 0
        self.rate[0] = 0.0
        self.g[0] = self.dt[0] = self.wait[0] = 0.0
        self.parent[0] = self.prim[0] = -1
        self.phase[0] = 0
        self.key[0] = key
        self.verified[0] = self.floored[0] = True
        self.clear[0] = clear
        self.count = 1
        return 0

    def reserve(self, extra: int) -> None:
        """Make room for ``extra`` more nodes (amortised doubling)."""
        cap = self.g.shape[0]
        if self.count + extra <= cap:
            return
        new_cap = max(2 * cap, self.count + extra)
        for name in self._FIELDS:
            arr = getattr(self, name)
            bigger = np.empty((new_cap, *arr.shape[1:]), arr.dtype)
            bigger[: self.count] = arr[: self.count]
            setattr(self, name, bigger)

    def lineage(self, i: int) -> list[int]:
        """Node indices from the start's first child to ``i`` (the start itself left out)."""
        out = []
        while self.parent[i] >= 0:
            out.append(i)
            i = int(self.parent[i])
        return out[::-1]


class OpenList:
    """A heap of sibling batches, each sorted by f (see the module docstring)."""

    def __init__(self) -> None:
        self._f: list[list[float]] = []
        self._ids: list[list[int]] = []
        self._heap: list[tuple[float, int, int, int]] = []  # (f, seq, batch, position)
        self._seq = 0

    def __bool__(self) -> bool:
        return bool(self._heap)

    def push_batch(self, f_sorted: list[float], first_id: int) -> None:
        """Add nodes ``first_id, first_id + 1, …`` whose f values are ``f_sorted`` (ascending)."""
        self._f.append(f_sorted)
        self._ids.append(list(range(first_id, first_id + len(f_sorted))))
        heapq.heappush(self._heap, (f_sorted[0], self._seq, len(self._f) - 1, 0))
        self._seq += 1

    def pop(self) -> int:
        """The node with the least f (ties: the earliest pushed); its next sibling takes its place.

        :raises IndexError: the list is empty.
        """
        _, _, b, pos = heapq.heappop(self._heap)
        bf = self._f[b]
        if pos + 1 < len(bf):
            heapq.heappush(self._heap, (bf[pos + 1], self._seq, b, pos + 1))
            self._seq += 1
        return self._ids[b][pos]


def one_per_cell(keys: np.ndarray, g: np.ndarray, likely_blocked: np.ndarray | None) -> np.ndarray | None:
    """Indices of the siblings that claim their cell: per key the cheapest ``g``, and with clearance
    estimates (``likely_blocked``: estimated clearance ≤ 0) the cheapest of those not likely blocked
    (a blocked one would take the cell from a free sibling and only be found out when popped).

    :returns: the kept indices in key order, or None when every key is distinct (keep all).
    """
    if keys.size <= 1:
        return None
    order = np.lexsort((g, likely_blocked, keys)) if likely_blocked is not None else np.lexsort((g, keys))
    dup = np.zeros(order.size, bool)
    dup[1:] = keys[order[1:]] == keys[order[:-1]]
    if not dup.any():
        return None
    return order[~dup]
