"""The search's compiled inner loops (planner/search_kernel.c), bound with ``ctypes``.

What is compiled: the footprint tests of :class:`planner.collision.FootprintChecker` (centre
pre-checks, clearance tiers, point tiers, swept clearance), one whole expansion of the search
(:class:`Expander`: successor poses, lattice keys, clearance floor and penalty, f, one successor
per cell, the sort by f, the node store), the obstacle heuristic's grid Dijkstra
(:func:`grid_dijkstra`) and the distance-field look-up the optimizer's corridor and verifier use
(:class:`FieldClearance`).

Why: these were chains of small NumPy operations whose per-call overhead, not their arithmetic, was
the cost (a C-AWS car-park search: p50 ~50 → ~20 ms of CPU, interleaved A/B). The C loops do the
same operations in the same order, so every result is bit-identical to the NumPy code, which stays
as the reference and the fallback (tests/test_search_kernel.py and tests/test_grid_dijkstra.py
compare them bit for bit; the committed benchmark trials rerun bit for bit): only the time changes.

The library is compiled once per machine (:func:`bridge.shell.c_library.shared_library`, cached
under ``$CAWS_CACHE_DIR/native``, ~0.5 s) by the first process that needs it, in ``prepare``
(``timing.setup_s``), never inside a timed search. Without a C compiler, after a failed compile, with
a broken cached library, with a rotated map frame, or with ``CAWS_NATIVE=0``, :func:`kernel_for`
and the other entry points return None and the NumPy code runs, which computes the same.
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import threading
import weakref
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("search_kernel.c")
#: No fused multiply-adds and no fast-math: the same IEEE operations as NumPy, hence the same bits.
FLAGS = ("-O2", "-fno-fast-math", "-ffp-contract=off", "-fno-math-errno", "-fno-strict-aliasing", "-std=c99")

_D, _I, _P = ctypes.c_double, ctypes.c_int64, ctypes.c_void_p


class _Footprint(ctypes.Structure):
    _fields_ = [("flat", _P), ("n_a", _I), ("n_b", _I), ("ox", _D), ("oy", _D), ("inv", _D), ("spacing", _D),
                ("cen_x", _D), ("cen_y", _D), ("r_circ", _D), ("r_in", _D),
                ("crs", _P), ("crs_r", _P), ("n_c", _I), ("pts", _P), ("pts_r", _P), ("n_p", _I),
                ("outl", _P), ("n_o", _I)]


class _Offsets(ctypes.Structure):
    _fields_ = [("cen_x", _P), ("cen_y", _P), ("crs_x", _P), ("crs_y", _P), ("out_x", _P), ("out_y", _P)]


class _Expander(ctypes.Structure):
    _fields_ = [("nx", _I), ("ny", _I), ("n_headings", _I), ("lox", _D), ("loy", _D), ("linv", _D), ("hb_scale", _D),
                ("n_prim", _I), ("ex", _P), ("ey", _P), ("eth", _P), ("travel", _P),
                ("best_g", _P), ("closed", _P), ("h2d", _P), ("goal_yaw", _D), ("inv_yaw_rate", _D), ("k_h", _D),
                ("cap", _D), ("minimum", _D), ("zone2", _D), ("sx", _D), ("sy", _D), ("gx", _D), ("gy", _D),
                ("half_ppm", _D), ("inv_desired", _D), ("use_penalty", _I), ("fp", _P), ("offsets", _P)]


class _Nodes(ctypes.Structure):
    _fields_ = [("pose", _P), ("steer", _P), ("dflag", _P), ("rate", _P), ("g", _P), ("dt", _P), ("wait", _P),
                ("parent", _P), ("prim", _P), ("phase", _P), ("key", _P), ("verified", _P), ("floored", _P),
                ("clear", _P), ("n_wheels", _I)]


class _Edges(ctypes.Structure):
    _fields_ = [("cost", _P), ("dt", _P), ("wait", _P), ("stop", _P), ("steer", _P), ("dflag", _P), ("rate", _P)]


#: (Nodes field, dtype) in the order of the C struct caws_nodes.
_NODE_FIELDS = (("pose", np.float64), ("steer", np.float64), ("dflag", np.int8), ("rate", np.float64),
                ("g", np.float64), ("dt", np.float64), ("wait", np.float64), ("parent", np.int64),
                ("prim", np.int64), ("phase", np.int64), ("key", np.int64), ("verified", np.bool_),
                ("floored", np.bool_), ("clear", np.float64))
#: (EdgeBatch field, dtype) in the order of the C struct caws_edges.
_EDGE_FIELDS = (("cost", np.float64), ("dt", np.float64), ("wait", np.float64), ("stop", np.bool_),
                ("steer", np.float64), ("dflag", np.int8), ("rate", np.float64))


def enabled() -> bool:
    """False when ``CAWS_NATIVE`` is ``0``/``off``/``no``/``false`` (the NumPy code runs)."""
    return os.environ.get("CAWS_NATIVE", "1").strip().lower() not in ("0", "off", "no", "false")


_LOCK = threading.Lock()
_LIB: list[ctypes.CDLL | None] = []  # [] not tried yet, [None] unavailable, [lib]


def library() -> ctypes.CDLL | None:
    """The loaded library (compiled first if this machine has none yet); None when unavailable or
    turned off (``CAWS_NATIVE=0``: then nothing is compiled or loaded). Every entry point of this
    module asks here, so the switch and the fallback live in one place."""
    if not enabled():
        return None
    if _LIB:
        return _LIB[0]
    with _LOCK:
        if not _LIB:
            _LIB.append(_load())
    return _LIB[0]


def _load() -> ctypes.CDLL | None:
    from bridge.shell.c_library import shared_library

    try:
        source = SOURCE.read_bytes()
    except OSError as exc:
        log.warning("search kernel source %s unreadable (%s): the NumPy code runs", SOURCE, exc)
        return None
    path = shared_library("search_kernel", source, FLAGS, subdir="native",
                          what="the search's compiled loops (else NumPy runs them)")
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        log.warning("search kernel %s does not load (%s): the NumPy code runs", path, exc)
        return None
    lib.caws_centre.argtypes = [_P, _P, _P, _P, _I, _P, _P]
    lib.caws_centre.restype = None
    lib.caws_clearance.argtypes = [_P, _P, _P, _P, _P, _P, _I, _D, _P, _P]
    lib.caws_clearance.restype = _I
    lib.caws_points_clear.argtypes = [_P, _P, _P, _P, _P, _I, ctypes.c_int, _P, _P]
    lib.caws_points_clear.restype = _I
    lib.caws_clearance_offsets.argtypes = [_P, _P, _D, _D, _D, _D, _P, _I, _D, _P]
    lib.caws_clearance_offsets.restype = None
    lib.caws_sweep_clearance.argtypes = [_P, _P, _P, _P, _I, _D, _I, _I, _D, _D, _D, _D, _D, _D, _D, _P, _P]
    lib.caws_sweep_clearance.restype = _I
    lib.caws_field_clearance.argtypes = [_P, _P, _I, _P]
    lib.caws_field_clearance.restype = None
    lib.caws_field_pose_min.argtypes = [_P, _P, _P, _P, _I, _P, _I, _P]
    lib.caws_field_pose_min.restype = None
    lib.caws_boxes_free.argtypes = [_P, _P, _P, _P, _P, _P, _P, _P, _P, _I, _D, _P]
    lib.caws_boxes_free.restype = None
    lib.caws_grid_dijkstra.argtypes = [_P, _I, _I, _I, _I, _P]
    lib.caws_grid_dijkstra.restype = _I
    lib.caws_expand.argtypes = [_P, _D, _D, _D, _D, _D, _D, _D, _I, _I, _I, _P, _P, _P, _P, _P]
    lib.caws_expand.restype = _I
    if not _same_bits_as_numpy(lib):
        log.warning("search kernel %s does not compute NumPy's bits (a compiler whose floating-point model "
                    "contracts or reorders operations? CC=%s): the NumPy code runs", path,
                    os.environ.get("CC", "gcc"))
        return None
    return lib


def _same_bits_as_numpy(lib: ctypes.CDLL) -> bool:
    """A self-test when the library loads: the distance-field look-up of 512 points (random, on
    rounding ties, outside the map) against :meth:`bridge.model.maps.DistanceField.clearance`, bit for
    bit. It fails for a compiler that fuses multiply-adds or reassociates by default."""
    from bridge.model.maps import DistanceField, OccupancyMap

    rng = np.random.default_rng(20261225)
    grid = OccupancyMap.from_array(np.zeros((8, 12), dtype=bool), 0.25, (1.3, -2.1, 0.0))
    field = DistanceField(rng.uniform(0.0, 2.0, (9, 13)), 0.25, grid)
    x = rng.uniform(0.5, 5.0, 512)
    y = rng.uniform(-3.0, 0.5, 512)
    x[::4] = 1.3 + (np.floor((x[::4] - 1.3) / 0.25) + 0.5) * 0.25  # half-lattice ties
    pts = np.column_stack([x, y])
    got = FieldClearance(lib, field)(pts)
    want = field(pts)
    return bool(np.array_equal(got.view(np.int64), want.view(np.int64)))


class FieldClearance:
    """:meth:`bridge.model.maps.DistanceField.clearance` of ``(M, 2)`` world points in C (the
    :class:`bridge.model.maps.ClearanceField` contract), bit-identical; the optimizer's corridor and
    verifier read hundreds of thousands of points per plan through it."""

    def __init__(self, lib: ctypes.CDLL, field: Any) -> None:
        self._struct, self._keep = _footprint_struct(field)
        self._fp = ctypes.addressof(self._struct)
        self._fn = lib.caws_field_clearance
        self._pose_min = lib.caws_field_pose_min
        self._boxes_free = lib.caws_boxes_free

    def __call__(self, xy: np.ndarray, /) -> np.ndarray:
        pts = _f64(np.asarray(xy, dtype=float).reshape(-1, 2))
        out = np.empty(len(pts))
        self._fn(self._fp, pts.ctypes.data, len(pts), out.ctypes.data)
        return out

    def pose_min(self, points: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Per pose ``(M, 3)`` the smallest clearance of body ``points`` ``(P, 2)`` placed at it
        (the verifier's footprint test): the clearance of ``M × P`` world points without building
        them, bit-identical to transforming them with NumPy (:func:`planner.verify._transform`) and
        taking the minimum. ``inf`` for no points."""
        q = _f64(np.asarray(points, dtype=float).reshape(-1, 2))
        pose = _f64(np.asarray(poses, dtype=float).reshape(-1, 3))
        c, s = _f64(np.cos(pose[:, 2])), _f64(np.sin(pose[:, 2]))
        out = np.empty(len(pose))
        self._pose_min(self._fp, pose.ctypes.data, c.ctypes.data, s.ctypes.data, len(pose), q.ctypes.data, len(q),
                       out.ctypes.data)
        return out

    def boxes_free(self, u0: np.ndarray, u1: np.ndarray, v0: np.ndarray, v1: np.ndarray, phi: np.ndarray,
                   nu: np.ndarray, nv: np.ndarray, need: float) -> np.ndarray:
        """Per oriented box (``u0..u1 × v0..v1`` in the frame at angle ``phi``) whether every
        centre of its ``nu × nv`` covering cells has clearance ≥ ``need`` (the corridor's
        certification, :func:`planner.corridor._free`), stopping at a box's first failing centre:
        bit-identical verdicts, without building the centres."""
        arrs = [_f64(np.asarray(a, dtype=float).ravel()) for a in (u0, u1, v0, v1)]
        ang = np.asarray(phi, dtype=float).ravel()
        c, s = _f64(np.cos(ang)), _f64(np.sin(ang))
        ni = [np.ascontiguousarray(np.asarray(n, dtype=np.int64).ravel()) for n in (nu, nv)]
        m = len(ang)
        if any(len(a) != m for a in (*arrs, *ni)):
            raise ValueError("boxes_free: every per-box array needs one entry per box")
        out = np.zeros(m, dtype=np.uint8)
        self._boxes_free(self._fp, *(a.ctypes.data for a in arrs), c.ctypes.data, s.ctypes.data,
                         *(n.ctypes.data for n in ni), m, float(need), out.ctypes.data)
        return out.astype(bool)


def _footprint_struct(field: Any, checker: Any = None) -> tuple[_Footprint, list[np.ndarray]]:
    """The C view of a :class:`bridge.model.maps.DistanceField` (its padded values) and, with
    ``checker``, of that :class:`planner.collision.FootprintChecker`'s centre, radii and point tiers;
    with the arrays it points into (the caller keeps them)."""
    ox, oy, _ = field.grid.origin
    n_a, n_b = field._pshape
    keep = [_f64(field._flat)]  # (the padded values, set in DistanceField.__post_init__)
    head = (keep[0].ctypes.data, n_a, n_b, float(ox), float(oy), 1.0 / field.spacing, float(field.spacing))
    if checker is None:
        return _Footprint(*head, 0.0, 0.0, 0.0, 0.0, None, None, 0, None, None, 0, None, 0), keep
    keep += [_f64(checker.coarse_points), _f64(checker.coarse_radii), _f64(checker.points), _f64(checker.radii),
             _f64(checker.outline)]
    _, crs, crs_r, pts, pts_r, outl = keep
    return _Footprint(*head, float(checker.centre[0]), float(checker.centre[1]), float(checker.r_circ),
                      float(checker.r_in), crs.ctypes.data, crs_r.ctypes.data, len(crs), pts.ctypes.data,
                      pts_r.ctypes.data, len(pts), outl.ctypes.data, len(outl)), keep


def field_clearance(field: Any) -> FieldClearance | None:
    """The compiled clearance of a :class:`bridge.model.maps.DistanceField` (an unrotated map frame),
    or None: the caller uses the field itself, which computes the same."""
    if field.grid.origin[2] != 0.0:
        return None
    lib = library()
    return None if lib is None else FieldClearance(lib, field)


def grid_dijkstra(stacked: np.ndarray, source: tuple[int, int]) -> np.ndarray | None:
    """(rows, cols) shortest-path lengths from ``source`` over the 8-connected grid whose direction
    weights are ``stacked`` (8, rows, cols) (:class:`planner.grid_dijkstra.GridWeights`), by the C
    Dijkstra: the same bits as the NumPy relaxation. None when the library is unavailable."""
    lib = library()
    if lib is None:
        return None
    w = _f64(stacked)  # (held: C reads it during the call)
    if w.ndim != 3 or w.shape[0] != 8:
        raise ValueError(f"grid weights must be (8, rows, cols), got {w.shape}")
    _, rows, cols = w.shape
    r, c = source
    if not (0 <= r < rows and 0 <= c < cols):
        raise ValueError(f"source {source} outside the {rows} × {cols} grid")
    dist = np.empty((rows, cols))
    if lib.caws_grid_dijkstra(w.ctypes.data, rows, cols, int(r), int(c), dist.ctypes.data) != 0:
        raise MemoryError(f"grid Dijkstra: no memory for the heap of a {rows} × {cols} grid")
    return dist


def _f64(a: np.ndarray) -> np.ndarray:
    """``a`` as contiguous float64: ``a`` itself when it is already, else a copy. A caller that passes
    the result's address to C must hold the result in a variable until the call returns (a copy used
    only for its ``.ctypes.data`` is freed before C reads it)."""
    return np.ascontiguousarray(a, dtype=np.float64)


class FootprintKernel:
    """The C tests of one checker: its field and body points pinned in a C struct (the arrays are
    kept alive here), so a call passes only what changes."""

    def __init__(self, lib: ctypes.CDLL, checker: Any) -> None:
        """``checker``: a :class:`planner.collision.FootprintChecker` (not imported: it imports this)."""
        self._struct, self._keep = _footprint_struct(checker.field, checker)
        self._fp = ctypes.addressof(self._struct)
        self._lib = lib
        self._offsets: weakref.WeakKeyDictionary[Any, _OffsetsEntry] = weakref.WeakKeyDictionary()
        self._offsets_lock = threading.Lock()
        self.n_coarse, self.n_outline = len(checker.coarse_points), len(checker.outline)

    @staticmethod
    def _poses(p: np.ndarray, c: np.ndarray, s: np.ndarray, *more: np.ndarray) -> list[np.ndarray]:
        """Poses (M, 3) and per-pose arrays (M,) as contiguous float64, checked against each other."""
        arrays = [_f64(p), _f64(c), _f64(s), *(_f64(a) for a in more)]
        m = len(arrays[0])
        if arrays[0].shape != (m, 3) or any(a.shape != (m,) for a in arrays[1:]):
            raise ValueError("footprint kernel: poses (M, 3) and per-pose arrays (M,) expected, got "
                             + ", ".join(str(a.shape) for a in arrays))
        return arrays

    def centre(self, p: np.ndarray, c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(val, off) of the field look-up at each pose's footprint centre (``_centre``)."""
        pa, ca, sa = self._poses(p, c, s)
        m = len(pa)
        val, off = np.empty(m), np.empty(m)
        self._lib.caws_centre(self._fp, pa.ctypes.data, ca.ctypes.data, sa.ctypes.data, m, val.ctypes.data,
                              off.ctypes.data)
        return val, off

    def clearance(self, p: np.ndarray, c: np.ndarray, s: np.ndarray, val: np.ndarray, off: np.ndarray,
                  cap: float) -> tuple[np.ndarray, np.ndarray]:
        """Capped clearance estimates and the indices whose outline tier ran (``_clearance``)."""
        pa, ca, sa, va, oa = self._poses(p, c, s, val, off)
        m = len(pa)
        out, todo = np.empty(m), np.empty(m, dtype=np.int64)
        k = self._lib.caws_clearance(self._fp, pa.ctypes.data, ca.ctypes.data, sa.ctypes.data, va.ctypes.data,
                                     oa.ctypes.data, m, cap, out.ctypes.data, todo.ctypes.data)
        return out, todo[:k]

    def points_clear(self, p: np.ndarray, c: np.ndarray, s: np.ndarray, fine: bool, margin: np.ndarray,
                     idx: np.ndarray | None) -> np.ndarray:
        """(k,) True where every point of the fine (else the coarse) tier clears its radius + margin, for
        the poses ``idx`` (all when None); ``margin`` is per tested pose (``_points_clear``)."""
        pa, ca, sa = self._poses(p, c, s)
        k = len(pa) if idx is None else len(idx)
        ok = np.empty(k, dtype=np.uint8)
        ip = None if idx is None else np.ascontiguousarray(idx, dtype=np.int64)
        if ip is not None and ip.size and not (int(ip.min()) >= 0 and int(ip.max()) < len(pa)):
            raise IndexError("footprint kernel: pose index out of range")
        m = _f64(np.broadcast_to(margin, (k,)))
        self._lib.caws_points_clear(self._fp, pa.ctypes.data, ca.ctypes.data, sa.ctypes.data,
                                    None if ip is None else ip.ctypes.data, k, 1 if fine else 0, m.ctypes.data,
                                    ok.ctypes.data)
        return ok.view(bool)

    def sweep_clearance(self, poses: np.ndarray, c: np.ndarray, s: np.ndarray, cap: float, verified: bool,
                        floor: Any, margin: float) -> tuple[int, np.ndarray]:
        """(status, capped clearance estimates) of a sweep's sample poses (``sweep_clearance``):
        status 0 not free or below ``floor`` (a :class:`planner.collision.FloorZones` or None), 1
        free, 2 undecided without the refining swept test."""
        pa, ca, sa = self._poses(poses, c, s)
        m = len(pa)
        out, scratch = np.empty(m), np.empty(3 * m)
        if floor is None:
            fl = (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        else:
            fl = (1, floor.minimum, floor.zone2, floor.a[0], floor.a[1], floor.b[0], floor.b[1])
        status = self._lib.caws_sweep_clearance(self._fp, pa.ctypes.data, ca.ctypes.data, sa.ctypes.data, m, cap,
                                                1 if verified else 0, *fl, margin, out.ctypes.data,
                                                scratch.ctypes.data)
        return int(status), out

    def offsets_entry(self, offsets: Any) -> _OffsetsEntry:
        """The C view of ``offsets`` (a :class:`planner.collision.BodyOffsets` of this checker), made
        once (under a lock: threads may share a checker) and kept as long as ``offsets`` lives; a
        caller holds the entry while C uses its address."""
        with self._offsets_lock:
            entry = self._offsets.get(offsets)
            if entry is None:
                entry = _OffsetsEntry(offsets, self.n_coarse, self.n_outline)
                self._offsets[offsets] = entry
            return entry

    def clearance_offsets(self, pose: np.ndarray, c: float, s: float, offsets: Any, rows: np.ndarray,
                          cap: float) -> np.ndarray:
        """The capped clearance of the poses ``pose ∘ rel[rows]`` (``clearance_offsets``)."""
        entry = self.offsets_entry(offsets)
        r = np.ascontiguousarray(rows, dtype=np.int64)
        if r.size and not (int(r.min()) >= 0 and int(r.max()) < entry.n_rows):
            raise IndexError("footprint kernel: primitive row out of range")
        out = np.empty(r.size)
        self._lib.caws_clearance_offsets(self._fp, entry.address, float(pose[0]), float(pose[1]), c, s,
                                         r.ctypes.data, r.size, cap, out.ctypes.data)
        return out


class _OffsetsEntry:
    """The C struct of one :class:`planner.collision.BodyOffsets` and the arrays it points into."""

    def __init__(self, offsets: Any, n_coarse: int, n_outline: int) -> None:
        self.arrays = [_f64(a) for a in (offsets.centre_x, offsets.centre_y, offsets.coarse_x, offsets.coarse_y,
                                         offsets.outline_x, offsets.outline_y)]
        cx, cy, kx, ky, ox, oy = self.arrays
        p = len(cx)
        if (cy.shape != (p,) or kx.shape != (p, n_coarse) or ky.shape != kx.shape or ox.shape != (p, n_outline)
                or oy.shape != ox.shape):
            raise ValueError("BodyOffsets of another checker")  # pragma: no cover - a programming error
        self.n_rows = p
        self.struct = _Offsets(*(a.ctypes.data for a in self.arrays))
        self.address = ctypes.addressof(self.struct)


class Expander:
    """The compiled expansion of one search call (planner.search._Run.expand and _store): the lattice,
    the primitive table, this search's ``best_g`` / ``closed`` arrays (updated in place, shared with
    the search), its heuristic table and clearance policy pinned in a C struct. Successors go straight
    into the search's node store; their f values into :attr:`f` (valid until the next call)."""

    def __init__(self, kernel: FootprintKernel, *, lattice: Any, ends: tuple[np.ndarray, np.ndarray, np.ndarray],
                 travel: np.ndarray, sweep_radius: np.ndarray, offsets: Any, nodes: Any, best_g: np.ndarray,
                 closed: np.ndarray, h2d: np.ndarray, goal_yaw: float, inv_yaw_rate: float, k_h: float,
                 policy: Any) -> None:
        """``lattice``: a :class:`planner.lattice.Lattice` with an unrotated origin; ``nodes``: the
        search's :class:`planner.open_list.Nodes`; ``policy``: its
        :class:`planner.clearance.ClearancePolicy`; ``best_g`` (float64) and ``closed`` (bool)
        contiguous, written by this object and read by the search."""
        if lattice.origin[2] != 0.0 or best_g.dtype != np.float64 or closed.dtype != np.bool_:
            raise ValueError("Expander: an unrotated lattice and float64 / bool search arrays")
        if not (best_g.flags.c_contiguous and closed.flags.c_contiguous):
            raise ValueError("Expander: best_g and closed must be contiguous (they are updated in place)")
        p = len(ends[0])
        self.n_prim = p
        self._keep = [_f64(a) for a in (*ends, travel, h2d, sweep_radius)]
        ex, ey, eth, tr, h, self._radius = self._keep
        n_keys = lattice.nx * lattice.ny * lattice.n_headings
        self._offsets = kernel.offsets_entry(offsets)  # (held: the struct below points into it)
        if (any(a.shape != (p,) for a in (ex, ey, eth, tr, self._radius)) or h.shape != (lattice.nx * lattice.ny,)
                or best_g.shape != (n_keys,) or closed.shape != (n_keys,) or self._offsets.n_rows != p):
            raise ValueError("Expander: the primitive arrays, the heuristic table and the search arrays do not "
                             "match the table and the lattice")
        self._arrays = (best_g, closed)
        self._struct = _Expander(
            lattice.nx, lattice.ny, lattice.n_headings, float(lattice.origin[0]), float(lattice.origin[1]),
            1.0 / lattice.resolution, lattice.n_headings / (2.0 * math.pi), p, ex.ctypes.data, ey.ctypes.data,
            eth.ctypes.data, tr.ctypes.data, best_g.ctypes.data, closed.ctypes.data, h.ctypes.data, goal_yaw,
            inv_yaw_rate, k_h, policy.cap, policy.minimum, policy.zones.zone2, policy.start_xy[0], policy.start_xy[1],
            policy.goal_xy[0], policy.goal_xy[1], 0.5 * policy.penalty_per_m, 1.0 / policy.desired,
            1 if policy.use_penalty else 0, kernel._fp, self._offsets.address)
        self._kernel = kernel  # (keeps the footprint struct alive)
        self._addr = ctypes.addressof(self._struct)
        self._nodes = nodes
        self._node_struct = _Nodes()
        self._node_cap = -1
        self.f = np.empty(p)
        self._work = np.empty(12 * p, dtype=np.int64)
        self._fn = kernel._lib.caws_expand

    def _node_addr(self) -> int:
        """The node store's C view, refreshed when its arrays were reallocated (``Nodes.reserve``)."""
        n = self._nodes
        if n.g.shape[0] != self._node_cap:
            ptrs = []
            for name, dtype in _NODE_FIELDS:
                arr = getattr(n, name)
                if arr.dtype != dtype or not arr.flags.c_contiguous:
                    raise ValueError(f"Nodes.{name}: contiguous {np.dtype(dtype)} expected")
                ptrs.append(arr.ctypes.data)
            self._node_struct = _Nodes(*ptrs, n.n)
            self._node_cap = n.g.shape[0]
        return ctypes.addressof(self._node_struct)

    def _edges(self, eb: Any) -> tuple[_Edges, list[np.ndarray]]:
        """The C view of an :class:`planner.expansion.EdgeBatch` (its struct and the arrays it points
        into), made once per batch and kept on it: the stepper's memo shares batches across searches
        (they are read-only). ``setdefault`` on the batch's ``__dict__`` is atomic, so two threads
        making one at once both get the same entry."""
        entry = eb.__dict__.get("_c_edges")
        if entry is None:
            keep = [np.ascontiguousarray(getattr(eb, name), dtype=dtype) for name, dtype in _EDGE_FIELDS]
            p, n = self.n_prim, self._nodes.n
            want = [(p,), (p,), (p,), (p,), (p, n), (p, n), (p, n + 1)]
            if [a.shape for a in keep] != want:
                raise ValueError(f"EdgeBatch shapes {[a.shape for a in keep]} do not match {want}")
            entry = eb.__dict__.setdefault("_c_edges", (_Edges(*(a.ctypes.data for a in keep)), keep))
        return entry

    def expand(self, i: int, eb: Any) -> int:
        """Append the successors of node ``i`` of the store, its edges ``eb`` timed from its wheel
        state, to the store (the caller reserved room for :attr:`n_prim` more and advances its count);
        returns their number m, their f values ascending in ``f[:m]``."""
        n = self._nodes
        if n.count + self.n_prim > n.g.shape[0]:
            raise ValueError("Expander.expand: reserve room for n_prim more nodes first")
        pose = n.pose[i]
        px, py, th = float(pose[0]), float(pose[1]), float(pose[2])
        edges = self._edges(eb)  # (held during the call)
        return int(self._fn(self._addr, px, py, th, math.cos(th), math.sin(th), float(n.g[i]), float(n.clear[i]),
                            int(n.phase[i]), i, n.count, self._node_addr(), ctypes.addressof(edges[0]),
                            self._radius.ctypes.data, self.f.ctypes.data, self._work.ctypes.data))


_KERNELS: weakref.WeakKeyDictionary[Any, FootprintKernel | None] = weakref.WeakKeyDictionary()


def kernel_for(checker: Any) -> FootprintKernel | None:
    """The compiled tests of ``checker`` (made once per checker), or None: the NumPy code runs."""
    try:
        return _KERNELS[checker]
    except KeyError:
        pass
    kernel = None
    if checker.field.grid.origin[2] == 0.0:
        lib = library()
        if lib is not None:
            kernel = FootprintKernel(lib, checker)
    _KERNELS[checker] = kernel
    return kernel
