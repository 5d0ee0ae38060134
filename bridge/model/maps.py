"""Occupancy maps in ROS ``map_server`` format, and the distance field the planner checks against.

A map is a YAML file naming an image (PNG, PGM, ...) plus its geometry::

    image: map.png          # relative to the YAML file
    resolution: 0.05        # m per cell, > 0
    origin: [x, y, yaw]     # world pose (m, m, rad) of the lower-left corner of the lower-left pixel
    negate: 0               # 1: white is occupied
    occupied_thresh: 0.65   # occupancy probability above which a cell is occupied
    free_thresh: 0.196      # ... below which it is free
    mode: trinary           # trinary | scale | raw

Conventions (as ``map_server``): image row 0 is the top edge (largest y); the occupancy probability of
a pixel is ``(255 − mean of its colour channels) / 255`` (alpha ignored), inverted with ``negate``.
In ``trinary`` and ``scale`` mode a cell is free only below ``free_thresh``: occupied **and unknown**
cells both block (a planner must not drive through space it has never seen). In ``raw`` mode the
8-bit pixel value is the occupancy in percent (255 = unknown). Internally row 0 of
:attr:`OccupancyMap.occupied` is the *lowest* row (y grows with the row index), so array indices
and world axes point the same way.

The :class:`DistanceField` gives, for any world point, a guaranteed lower bound of its distance to
the nearest occupied cell (the outside of the map counts as occupied). It is computed with
:func:`scipy.ndimage.distance_transform_edt` on the *corner lattice* of a grid k times finer than
the map, on which the distance to a union of lattice-aligned squares is exact (the nearest point of
an aligned square to a lattice point is one of its corners). A query then loses at most the distance
to the nearest lattice point, i.e. ``spacing/√2``, and it loses it explicitly: the bound stays
rigorous, so a footprint test built on it never misses an obstacle.

:class:`ClearanceField` is the contract the optimizer, its corridor and the verifier ask of any
such field (a callable on (M, 2) world points); :class:`DistanceField` satisfies it, and so does
any function with that signature (a test's synthetic field).

The paper's car park (80 m × 50 m at 1 m/cell, 10 start and 10 end poses) ships as package data:
:func:`load_parking_lot`, :func:`parking_lot_pairs`.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import MutableMapping
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from bridge.errors import MapError

MAP_MODES = ("trinary", "scale", "raw")
#: Default target spacing (m) of the distance-field lattice: a query is at most spacing/√2 pessimistic.
DEFAULT_FIELD_SPACING = 0.1
PARKING_LOT_DIR = Path(str(files("bridge").joinpath("mapdata", "parking_lot")))


# --------------------------------------------------------------------------- the map


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """A validated occupancy grid. Immutable; derived data (distance fields) is cached on it.

    ``occupied[row, col]`` covers the map-frame square ``[col·res, (col+1)·res] × [row·res, (row+1)·res]``;
    the map frame is the world frame moved to ``origin`` (x, y) and rotated by ``origin`` yaw.
    """

    occupied: np.ndarray  #: (rows, cols) bool, row 0 = lowest y; unknown cells are True
    resolution: float  #: m per cell
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: world pose of the map's lower-left corner
    source: str = "<array>"  #: the file the map came from
    _cache: MutableMapping[Any, Any] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        occ = np.array(self.occupied, dtype=bool)
        if occ.ndim != 2 or occ.shape[0] < 1 or occ.shape[1] < 1:
            raise MapError(f"{self.source}: occupancy grid must be a non-empty 2-D array, got {occ.shape}")
        if not (math.isfinite(self.resolution) and self.resolution > 0.0):
            raise MapError(f"{self.source}: resolution must be a positive number, got {self.resolution!r}")
        if len(self.origin) != 3 or not all(math.isfinite(float(v)) for v in self.origin):
            raise MapError(f"{self.source}: origin must be 3 finite numbers [x, y, yaw], got {self.origin!r}")
        occ.setflags(write=False)
        object.__setattr__(self, "occupied", occ)
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))

    @classmethod
    def from_array(
        cls,
        occupied: Any,
        resolution: float,
        origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        image_rows: bool = False,
        source: str = "<array>",
    ) -> OccupancyMap:
        """Build a map from a boolean array.

        :param image_rows: True when row 0 of ``occupied`` is the *top* edge (image convention);
            the rows are then flipped so that row 0 is the lowest y.
        """
        occ = np.asarray(occupied, dtype=bool)
        if image_rows:
            occ = occ[::-1]
        return cls(occ, resolution, origin, source)

    # ----------------------------------------------------------------- geometry

    @property
    def rows(self) -> int:
        return int(self.occupied.shape[0])

    @property
    def cols(self) -> int:
        return int(self.occupied.shape[1])

    @property
    def width(self) -> float:
        """m, extent along the map frame's x axis."""
        return self.cols * self.resolution

    @property
    def height(self) -> float:
        """m, extent along the map frame's y axis."""
        return self.rows * self.resolution

    @property
    def occupied_fraction(self) -> float:
        return float(self.occupied.mean())

    def world_to_map(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """World (m) → map frame (m, relative to the lower-left corner, along the grid axes)."""
        ox, oy, oyaw = self.origin
        dx = np.asarray(x, dtype=float) - ox
        dy = np.asarray(y, dtype=float) - oy
        if oyaw == 0.0:
            return dx, dy
        c, s = math.cos(oyaw), math.sin(oyaw)
        return c * dx + s * dy, -s * dx + c * dy

    def map_to_world(self, u: Any, v: Any) -> tuple[np.ndarray, np.ndarray]:
        """Map frame (m) → world (m)."""
        ox, oy, oyaw = self.origin
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        if oyaw == 0.0:
            return u + ox, v + oy
        c, s = math.cos(oyaw), math.sin(oyaw)
        return ox + c * u - s * v, oy + s * u + c * v

    def world_to_cell(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """World (m) → (row, col) integer indices of the containing cell (may lie outside the grid)."""
        u, v = self.world_to_map(x, y)
        return (
            np.floor(v / self.resolution).astype(np.int64),
            np.floor(u / self.resolution).astype(np.int64),
        )

    def cell_to_world(self, row: Any, col: Any) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) → world coordinates (m) of the cell centre."""
        r = np.asarray(row, dtype=float)
        c = np.asarray(col, dtype=float)
        return self.map_to_world((c + 0.5) * self.resolution, (r + 0.5) * self.resolution)

    def contains(self, x: Any, y: Any) -> np.ndarray:
        """True where the world point lies inside the map rectangle."""
        u, v = self.world_to_map(x, y)
        return (u >= 0.0) & (u < self.width) & (v >= 0.0) & (v < self.height)

    def occupied_at(self, x: Any, y: Any) -> np.ndarray:
        """True where the world point is in an occupied/unknown cell or outside the map."""
        row, col = self.world_to_cell(x, y)
        inside = (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)
        out = np.ones(np.shape(row), dtype=bool)
        out[inside] = self.occupied[row[inside], col[inside]]
        return out

    def world_corners(self) -> np.ndarray:
        """(4, 2) world coordinates of the map rectangle, counter-clockwise from the origin."""
        u = np.array([0.0, self.width, self.width, 0.0])
        v = np.array([0.0, 0.0, self.height, self.height])
        x, y = self.map_to_world(u, v)
        return np.column_stack([x, y])

    def distance_field(self, spacing: float = DEFAULT_FIELD_SPACING) -> DistanceField:
        """The (cached) distance field whose lattice spacing is at most ``spacing`` (m)."""
        k = max(1, math.ceil(self.resolution / spacing - 1e-9))
        key = ("field", k)
        if key not in self._cache:
            self._cache[key] = DistanceField.build(self, k)
        field_: DistanceField = self._cache[key]
        return field_

    def cache(self) -> MutableMapping[Any, Any]:
        """Per-map memo for derived data (distance fields, heuristic graphs). Not part of equality."""
        return self._cache

    def use_cache(self, memo: MutableMapping[Any, Any]) -> MutableMapping[Any, Any]:
        """Make ``memo`` (e.g. a bounded LRU) this map's memo, keeping the entries already memoised.

        A long-running planner asks for per-goal tables without end: the plain dict would grow
        without bound, so the service supplies a bounded one. Returns ``memo``.
        """
        for k, v in list(self._cache.items()):
            memo[k] = v
        object.__setattr__(self, "_cache", memo)  # frozen dataclass; the memo is not map data
        return memo


_CODE_DIGEST: list[str] = []


def _code_digest() -> str:
    """This module's source digest: the code-version part of the distance field's cache key."""
    if not _CODE_DIGEST:
        from bridge.shell.disk_cache import source_digest

        _CODE_DIGEST.append(source_digest(__file__))
    return _CODE_DIGEST[0]


class ClearanceField(Protocol):
    """Clearance of world points: ``(M, 2)`` metres → ``(M,)`` metres, a *lower bound* of the
    distance to the nearest obstacle (≤ 0 inside one). That lower bound is all the optimizer's
    corridor certification and the verifier rely on."""

    def __call__(self, xy: np.ndarray, /) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class DistanceField:
    """Distance (m) from lattice points to the nearest occupied cell or the map's outside.

    Lattice point ``(a, b)`` sits at map-frame ``(b·h, a·h)``; the lattice spans the map exactly, so
    its rim touches the outside and has distance 0. Points beyond it read as occupied.
    """

    values: np.ndarray  #: (A, B) m, exact at the lattice points
    spacing: float  #: h, m
    grid: OccupancyMap = field(repr=False)

    @classmethod
    def build(cls, grid: OccupancyMap, oversample: int) -> DistanceField:
        """The field on a lattice ``oversample`` times finer than the map: from the on-disk cache
        (:mod:`bridge.shell.disk_cache`, keyed by the occupancy bits, resolution, oversampling and
        this module's source) when a process computed it before, else computed and stored.

        A hit skips both the EDT and the import of ``scipy.ndimage`` (~0.3 s of a cold process)."""
        from bridge.shell import disk_cache

        k = int(oversample)
        shape = (grid.rows * k + 1, grid.cols * k + 1)

        def check(arrays: dict[str, np.ndarray]) -> bool:
            v = arrays["values"]
            return bool(v.shape == shape and v.dtype == np.float64 and np.isfinite(v).all() and v.min() >= 0.0)

        parts = (grid.occupied, grid.resolution, k, _code_digest())
        arrays, _hit = disk_cache.cached("field", parts, lambda: {"values": cls.compute(grid, k)}, check)
        values = arrays["values"]
        values.setflags(write=False)
        return cls(values, grid.resolution / k, grid)

    @staticmethod
    def compute(grid: OccupancyMap, oversample: int) -> np.ndarray:
        """The field's values (no cache): exact distances (m) at the lattice points."""
        from scipy.ndimage import distance_transform_edt

        k = int(oversample)
        h = grid.resolution / k
        fine = np.kron(grid.occupied, np.ones((k, k), dtype=bool)) if k > 1 else grid.occupied
        # Occupied cells around the map (outside = occupied). A lattice corner is occupied when any
        # of the four fine cells meeting there is; corner (a, b) is shared by the padded cells
        # (a .. a+1, b .. b+1), i.e. the map's fine cells (a-1 .. a, b-1 .. b).
        q = np.pad(fine, 1, constant_values=True)
        corner_occ = q[:-1, :-1] | q[:-1, 1:] | q[1:, :-1] | q[1:, 1:]
        values: np.ndarray = distance_transform_edt(~corner_occ, sampling=h).astype(float)
        return values

    def __post_init__(self) -> None:
        # A copy with a ring of zeros (occupied) around it, flattened: any look-up index can be
        # clipped into the ring instead of being masked, which keeps the hot path short.
        padded = np.pad(self.values, 1)
        padded.setflags(write=False)
        object.__setattr__(self, "_flat", padded.ravel())
        object.__setattr__(self, "_pshape", padded.shape)

    def lookup(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """(distance at the nearest lattice point, distance to that lattice point); 0 outside."""
        inv = 1.0 / self.spacing
        ox, oy, oyaw = self.grid.origin
        if oyaw == 0.0:  # the common case, inlined: this is the planner's innermost call
            u = (np.asarray(x, dtype=float) - ox) * inv
            v = (np.asarray(y, dtype=float) - oy) * inv
        else:
            u, v = self.grid.world_to_map(x, y)
            u = u * inv
            v = v * inv
        b = np.rint(u)
        a = np.rint(v)
        du = u - b
        dv = v - a
        n_a, n_b = self._pshape  # type: ignore[attr-defined]  # set in __post_init__
        # (ufunc min/max: np.clip's Python wrapper costs more than the work on small arrays)
        ai = np.minimum(np.maximum(a, -1.0), n_a - 2.0).astype(np.int64)
        bi = np.minimum(np.maximum(b, -1.0), n_b - 2.0).astype(np.int64)
        val = self._flat[(ai + 1) * n_b + bi + 1]  # type: ignore[attr-defined]
        return val, np.sqrt(du * du + dv * dv) * self.spacing

    def clearance(self, x: Any, y: Any) -> np.ndarray:
        """A guaranteed lower bound (m) of the distance to the nearest obstacle; ≤ 0 when blocked."""
        val, off = self.lookup(x, y)
        return val - off

    def __call__(self, xy: np.ndarray, /) -> np.ndarray:
        """:meth:`clearance` of ``(M, 2)`` world points: the :class:`ClearanceField` contract."""
        pts = np.asarray(xy, dtype=float).reshape(-1, 2)
        return self.clearance(pts[:, 0], pts[:, 1])

    def clearance_upper(self, x: Any, y: Any) -> np.ndarray:
        """A guaranteed upper bound (m) of the distance to the nearest obstacle."""
        val, off = self.lookup(x, y)
        return val + off


# --------------------------------------------------------------------------- loading


def _fail(path: Path | str, message: str) -> MapError:
    return MapError(f"{path}: {message}")


_KEY = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*)$")


def _strip_comment(line: str) -> str:
    out, quote = [], ""
    for ch in line:
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#":
            break
        out.append(ch)
    return "".join(out).rstrip()


def _scalar(text: str) -> Any:
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def parse_map_yaml(text: str, source: str = "<yaml>") -> dict[str, Any]:
    """Parse the flat YAML subset ``map_server`` files use (no PyYAML dependency).

    Supported: ``key: scalar``, ``key: [a, b, c]``, block lists of scalars (``- a`` lines under a
    ``key:``), comments, blank lines and a ``---`` document start.

    :raises MapError: anything else (nested mappings, duplicate keys, stray lines).
    """
    data: dict[str, Any] = {}
    pending: str | None = None
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = _strip_comment(raw)
        if not line.strip() or line.strip() == "---":
            continue
        stripped = line.strip()
        if stripped.startswith("- ") or stripped == "-":
            if pending is None:
                raise _fail(source, f"line {lineno}: list item without a key")
            data[pending].append(_scalar(stripped[1:]))
            continue
        if line[0].isspace():
            raise _fail(source, f"line {lineno}: nested YAML is not supported in a map file")
        m = _KEY.match(line)
        if not m:
            raise _fail(source, f"line {lineno}: expected 'key: value', got {raw.strip()!r}")
        key, value = m.group(1), m.group(2).strip()
        if key in data:
            raise _fail(source, f"line {lineno}: duplicate key {key!r}")
        pending = None
        if value == "":
            data[key] = []
            pending = key
        elif value.startswith("["):
            if not value.endswith("]"):
                raise _fail(source, f"line {lineno}: unterminated list for {key!r}")
            inner = value[1:-1].strip()
            data[key] = [_scalar(v) for v in inner.split(",")] if inner else []
        else:
            data[key] = _scalar(value)
    return data


def _number(data: dict[str, Any], key: str, path: Path, default: float | None = None) -> float:
    if key not in data:
        if default is None:
            raise _fail(path, f"missing key {key!r}")
        return default
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _fail(path, f"{key} must be a finite number, got {value!r}")
    return float(value)


def _pixels(path: Path, yaml_path: Path) -> tuple[np.ndarray, float]:
    """Image → (rows, cols) float array of colour means (alpha ignored) and the white level."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as opened:
            opened.load()
            img: Image.Image = opened
            mode = img.mode
            if mode == "P":
                img = img.convert("RGBA")
                mode = "RGBA"
            elif mode == "1":
                img = img.convert("L")
                mode = "L"
            arr = np.asarray(img)
    except FileNotFoundError:
        raise _fail(yaml_path, f"image file {path} does not exist") from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise _fail(yaml_path, f"cannot read image {path}: {exc}") from None
    if arr.ndim == 3:
        channels = arr.shape[2]
        colour = arr[:, :, : 3 if channels >= 3 else 1].astype(float)
        values = colour.mean(axis=2)
    elif arr.ndim == 2:
        values = arr.astype(float)
    else:  # pragma: no cover - PIL never returns this for images
        raise _fail(yaml_path, f"image {path} has unsupported shape {arr.shape}")
    if mode.startswith("I;16") or (mode == "I" and values.max(initial=0) > 255):
        white = 65535.0
    elif mode == "F":
        white = max(float(values.max(initial=1.0)), 1.0)
    else:
        white = 255.0
    if values.size == 0:
        raise _fail(yaml_path, f"image {path} is empty")
    return values, white


def load_map(path: str | Path) -> OccupancyMap:
    """Load a ROS ``map_server`` map (YAML + image).

    :raises MapError: naming the file and the problem (missing file, unreadable image, bad or missing
        keys, non-positive resolution, thresholds out of order, unknown mode, yaw not finite, ...).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise _fail(path, "map file does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise _fail(path, f"cannot read map file: {exc}") from None
    data = parse_map_yaml(text, str(path))
    known = {"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise _fail(path, f"unknown key(s) {', '.join(unknown)}; expected {', '.join(sorted(known))}")
    image = data.get("image")
    if not isinstance(image, str) or not image:
        raise _fail(path, "missing key 'image' (the image file, relative to the YAML file)")
    resolution = _number(data, "resolution", path)
    if resolution <= 0.0:
        raise _fail(path, f"resolution must be > 0 m/cell, got {resolution!r}")
    origin = data.get("origin")
    if origin is None:
        raise _fail(path, "missing key 'origin' ([x, y, yaw] of the lower-left pixel corner)")
    if (
        not isinstance(origin, list)
        or len(origin) != 3
        or not all(not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) for v in origin)
    ):
        raise _fail(path, f"origin must be a list of 3 finite numbers [x, y, yaw], got {origin!r}")
    negate = data.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise _fail(path, f"negate must be 0 or 1, got {negate!r}")
    occ_th = _number(data, "occupied_thresh", path, 0.65)
    free_th = _number(data, "free_thresh", path, 0.196)
    if not (0.0 <= free_th <= 1.0 and 0.0 <= occ_th <= 1.0):
        raise _fail(path, f"thresholds must lie in [0, 1], got free {free_th!r}, occupied {occ_th!r}")
    if not free_th < occ_th:
        raise _fail(path, f"free_thresh ({free_th}) must be below occupied_thresh ({occ_th})")
    mode = data.get("mode", "trinary")
    if mode not in MAP_MODES:
        raise _fail(path, f"mode must be one of {', '.join(MAP_MODES)}, got {mode!r}")

    values, white = _pixels(path.parent / image, path)
    if mode == "raw":
        # The pixel value is the occupancy in percent; anything at or above free_thresh blocks.
        occupied = values >= free_th * 100.0
    else:
        p = values / white
        occ = p if negate else 1.0 - p
        # Free only when confidently free: occupied (> occupied_thresh) and unknown (between the
        # thresholds) both block. In scale mode the in-between values are costs, which a binary
        # collision grid treats conservatively as blocking as well.
        occupied = ~(occ < free_th)
    return OccupancyMap.from_array(
        occupied, resolution, (float(origin[0]), float(origin[1]), float(origin[2])),
        image_rows=True, source=str(path),
    )


# --------------------------------------------------------------------------- the paper's car park


@dataclass(frozen=True, eq=False)
class ParkingLot:
    """The paper's car park with the authors' hand-picked poses."""

    map: OccupancyMap
    starts: np.ndarray  #: (10, 3) x (m), y (m), yaw (rad)
    ends: np.ndarray  #: (10, 3)


def load_poses(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``set,index,x_m,y_m,yaw_rad`` CSV into ``{set: (n, 3) array}`` ordered by index.

    :raises MapError: missing file or malformed row.
    """
    path = Path(path)
    rows: dict[str, dict[int, tuple[float, float, float]]] = {}
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            for lineno, row in enumerate(csv.DictReader(fh), 2):
                try:
                    pose = (float(row["x_m"]), float(row["y_m"]), float(row["yaw_rad"]))
                    idx = int(row["index"])
                    name = row["set"].strip()
                except (KeyError, TypeError, ValueError):
                    raise _fail(path, f"line {lineno}: expected set,index,x_m,y_m,yaw_rad") from None
                if not all(math.isfinite(v) for v in pose):
                    raise _fail(path, f"line {lineno}: non-finite pose {pose}")
                rows.setdefault(name, {})[idx] = pose
    except FileNotFoundError:
        raise _fail(path, "pose file does not exist") from None
    return {name: np.array([by_index[i] for i in sorted(by_index)]) for name, by_index in rows.items()}


def load_parking_lot() -> ParkingLot:
    """The shipped car park (``bridge/mapdata/parking_lot``): map, 10 starts, 10 ends."""
    grid = load_map(PARKING_LOT_DIR / "map.yaml")
    poses = load_poses(PARKING_LOT_DIR / "poses.csv")
    return ParkingLot(grid, poses["start"], poses["end"])


def parking_lot_map_path() -> Path:
    """Path of the shipped car park's YAML file (the default ``--map``)."""
    return PARKING_LOT_DIR / "map.yaml"


def parking_lot_pairs(lot: ParkingLot | None = None) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """The paper's 100 trials: ``(i, j, start_i, end_j)`` for all 10 × 10 combinations.

    Unlike the authors' back-to-back protocol (each trial started where the previous one ended),
    every trial here starts from its own recorded start pose, so trials are independent.
    """
    lot = lot or load_parking_lot()
    return [
        (i, j, lot.starts[i].copy(), lot.ends[j].copy())
        for i in range(len(lot.starts))
        for j in range(len(lot.ends))
    ]
