"""Vehicle description (DESIGN §3, a contract): a TOML file per vehicle, loaded into one typed,
validated, immutable :class:`Vehicle` that every process (planner, follower, VCU, sim, metrics)
shares. One description, so the search, the optimizer and the VCU can never disagree on a limit.

File format (units are explicit in every key name; angles may be given in ``_deg`` or ``_rad``)::

    name = "baggage_carrier"
    description = "..."
    wheel_radius_m = 0.25

    [limits]
    wheel_speed_mps = 2.5           # |contact-point speed| of every wheel
    wheel_accel_mps2 = 2.5          # |contact-point acceleration| (paper eq. 7)
    steer_rate_degps = 60.0         # |d delta / dt| of every steering servo
    yaw_rate_degps = 60.0           # |body yaw rate|
    yaw_accel_degps2 = 45.0         # |body yaw acceleration|

    [steering]
    mode = "independent"            # or "symmetric": rear = mirrored front (S-AWS)

    [[wheels]]                      # order FL, FR, RL, RR; body frame: x forward, y left
    name = "FL"
    x_m = 1.26
    y_m = 0.55
    steer_min_deg = -75.0           # steering angle: 0 = rolling along +x, CCW positive
    steer_max_deg = 75.0

    [footprint]                     # either a box ...
    box = { length_m = 3.62, width_m = 2.20, center_x_m = 0.0, center_y_m = 0.0 }
    # ... or a polygon: polygon_m = [[x, y], ...] (body frame, metres)

    [actuators]                     # optional: how the wheel modules respond below their limits
    steer_time_constant_s = 0.05    # first-order lag of a steering servo (default 0.05 s)
    drive_time_constant_s = 0.10    # first-order lag of a drive's speed loop (default 0.10 s)

    [dynamics]                      # optional: the rigid-body plant (sim.dynamics, MuJoCo)
    mass_kg = 1200.0                # whole vehicle, wheel modules included
    yaw_inertia_kgm2 = 1800.0       # whole vehicle, about the vertical through the centre of mass
    cg_x_m = 0.0                    # centre of mass, body frame (default: centre of the wheels)
    cg_y_m = 0.0
    cg_height_m = 0.6               # above the ground
    friction_coeff = 0.8            # tyre-ground Coulomb (sliding) friction coefficient
    wheel_mass_kg = 30.0            # one wheel module's rotating and steered mass
    steer_kp_nm_per_rad = 5000.0    # steering servo: position gain ...
    steer_kd_nms_per_rad = 100.0    # ... and damping (on the error rate: set-point rate fed forward)
    drive_kv_nms_per_rad = 3000.0   # drive motor: speed-loop gain (torque per rad/s of error)
    drive_torque_max_nm = 400.0     # drive torque limit (default: 1.5x what max accel needs)

The ``[actuators]`` table is an extension of the contract's fields, optional and defaulted: the sim
models its wheel modules with these lags, and the VCU matches the steering's response to the
drives' with them (a wheel whose angle arrives before its speed scrubs, see :mod:`vcu.core`).

The ``[dynamics]`` table is another such extension, read only by the rigid-body plant
(:mod:`sim.dynamics`, ``--plant dynamic``); the planner, the follower and the VCU never see it.
Every key is optional; :class:`Dynamics` gives the defaults and why. ``cg_x_m``/``cg_y_m`` default
to the centre of the wheel positions (the geometric centre; 1.26 m ahead of the bicycle preset's
rear-axle control centre) and ``drive_torque_max_nm`` to 1.5 times the torque that accelerating
the whole mass at ``limits.wheel_accel_mps2`` needs per wheel.
"""

from __future__ import annotations

import difflib
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from bridge.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PRESET_DIR = Path(str(files("bridge").joinpath("vehicles")))
DEFAULT_VEHICLE = "baggage_carrier"
STEERING_MODES = ("independent", "symmetric")
#: Absolute bound on any configured limit: a typo like 2500 m/s is an error, not a fast robot.
_SANITY = {"m": 100.0, "mps": 100.0, "mps2": 100.0, "radps": 100.0, "radps2": 100.0, "s": 10.0}
#: s, the actuator lags when a file has no ``[actuators]`` table: a stiff steering position loop
#: (bandwidth ≈ 3 Hz) and a traction motor's speed loop with a heavy vehicle on it.
DEFAULT_STEER_TIME_CONSTANT_S = 0.05
DEFAULT_DRIVE_TIME_CONSTANT_S = 0.10


@dataclass(frozen=True, slots=True)
class Wheel:
    """One steerable wheel module."""

    name: str  #: e.g. "FL"
    x: float  #: m, body frame, forward +, from the control centre
    y: float  #: m, body frame, left +
    steer_min: float  #: rad, lower steering limit (0 = rolling along +x, CCW +)
    steer_max: float  #: rad, upper steering limit, > steer_min

    @property
    def steer_range(self) -> float:
        """Width of the steering range in rad."""
        return self.steer_max - self.steer_min

    @property
    def unlimited(self) -> bool:
        """True when, with the 180° flip, every rolling direction is reachable (range >= π)."""
        return self.steer_range >= math.pi - 1e-12

    @property
    def continuous(self) -> bool:
        """True when the wheel can follow its rolling *line* all the way round (range >= 2π).

        Only then is the flip free while rolling, so that only the angle between rolling lines
        counts (the paper's OMNI). A wheel with π ≤ range < 2π (±90°) reaches every line, but its
        servo stops at its limits: a line that crosses a limit while rolling needs the wheel to
        swing ~180° to the flipped angle, which takes time at the steering rate. The planner
        treats such a wheel like a limited one (a direction flag per interval, flips at rest).
        """
        return self.steer_range >= 2.0 * math.pi - 1e-9


@dataclass(frozen=True, slots=True)
class Dynamics:
    """Mass, inertia, tyre friction and actuator gains of the rigid-body plant (``[dynamics]``). SI units.

    The defaults describe the paper's airport baggage carrier as a ~1.2 t electric machine (the
    paper gives its geometry, not its mass): 1200 kg is the mass class of a small electric baggage
    tractor; the yaw inertia is that of a uniform 3.62 m × 2.20 m slab of that mass,
    m(L² + W²)/12 ≈ 1800 kg m²; 0.8 is the textbook sliding coefficient of rubber on dry concrete or
    asphalt (0.7–0.9); a 0.25 m wheel with its hub motor and steering fork ≈ 30 kg. The servo gains
    make each actuator track its shaped set-point (:class:`sim.actuators.WheelModules`) within
    about a tenth of its lag: the steering's natural frequency with the module's inertia is
    ≈ 15 Hz, critically damped; the drive's speed error at full acceleration ≈ 0.03 m/s.
    """

    mass_kg: float = 1200.0  #: whole vehicle, wheel modules included
    yaw_inertia_kgm2: float = 1800.0  #: whole vehicle, about the vertical through the centre of mass
    cg_x_m: float | None = None  #: m, body frame; None: centre of the wheel positions
    cg_y_m: float | None = None  #: m, body frame; None: centre of the wheel positions
    cg_height_m: float = 0.6  #: m, centre of mass above the ground
    friction_coeff: float = 0.8  #: tyre–ground Coulomb (sliding) friction coefficient
    wheel_mass_kg: float = 30.0  #: one wheel module (wheel, hub motor, steering fork)
    steer_kp_nm_per_rad: float = 5000.0  #: steering servo position gain
    steer_kd_nms_per_rad: float = 100.0  #: steering servo damping on the error rate
    drive_kv_nms_per_rad: float = 3000.0  #: drive speed-loop gain
    drive_torque_max_nm: float | None = None  #: drive torque limit; None: 1.5x what max accel needs

    def drive_torque_limit(self, vehicle: Vehicle) -> float:
        """N m, the drive torque limit: as given, else 1.5 × the per-wheel torque that accelerates the
        whole mass at the vehicle's ``max_wheel_accel`` (margin for slopes of the set-point lag)."""
        if self.drive_torque_max_nm is not None:
            return self.drive_torque_max_nm
        return 1.5 * self.mass_kg * vehicle.max_wheel_accel * vehicle.wheel_radius / vehicle.n_wheels

    def cg(self, vehicle: Vehicle) -> tuple[float, float]:
        """m, the centre of mass in the body frame (the defaults resolved against the wheels)."""
        cx, cy = (float(c) for c in vehicle.positions.mean(axis=0))
        return (cx if self.cg_x_m is None else self.cg_x_m, cy if self.cg_y_m is None else self.cg_y_m)


@dataclass(frozen=True, slots=True)
class Vehicle:
    """A validated vehicle description. All values SI (m, s, rad)."""

    name: str
    description: str
    wheels: tuple[Wheel, ...]
    wheel_radius: float  #: m
    max_wheel_speed: float  #: m/s, per wheel contact point
    max_wheel_accel: float  #: m/s², per wheel contact point
    max_steer_rate: float  #: rad/s, per steering servo
    max_yaw_rate: float  #: rad/s, body
    max_yaw_accel: float  #: rad/s², body
    steering_mode: str  #: "independent" or "symmetric" (S-AWS: no lateral velocity at the centre)
    footprint: tuple[tuple[float, float], ...]  #: polygon vertices, body frame, m, CCW
    source: str = ""  #: file the description came from
    #: s, first-order lag of a steering servo below its rate limit (``[actuators]``)
    steer_time_constant: float = DEFAULT_STEER_TIME_CONSTANT_S
    #: s, first-order lag of a drive's speed loop below its acceleration limit (``[actuators]``)
    drive_time_constant: float = DEFAULT_DRIVE_TIME_CONSTANT_S
    #: the rigid-body plant's mass, inertia, friction and gains (``[dynamics]``)
    dynamics: Dynamics = field(default_factory=Dynamics)
    positions: np.ndarray = field(init=False, repr=False, compare=False)  #: (N, 2) wheel x, y
    steer_limits: np.ndarray = field(init=False, repr=False, compare=False)  #: (N, 2) min, max

    def __post_init__(self) -> None:
        pos = np.array([[w.x, w.y] for w in self.wheels], dtype=float)
        lim = np.array([[w.steer_min, w.steer_max] for w in self.wheels], dtype=float)
        pos.setflags(write=False)
        lim.setflags(write=False)
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "steer_limits", lim)

    @property
    def wheel_names(self) -> tuple[str, ...]:
        return tuple(w.name for w in self.wheels)

    @property
    def n_wheels(self) -> int:
        return len(self.wheels)

    @property
    def symmetric(self) -> bool:
        return self.steering_mode == "symmetric"

    def with_steer_limits(self, lower: float, upper: float, name: str | None = None) -> Vehicle:
        """A copy with the same limits on every wheel (e.g. the paper's ±90° or OMNI variants)."""
        wheels = tuple(
            Wheel(w.name, w.x, w.y, float(lower), float(upper)) for w in self.wheels
        )
        return _replace(self, wheels=wheels, name=name or self.name)


def _replace(v: Vehicle, **changes: Any) -> Vehicle:
    kwargs = {
        f: getattr(v, f)
        for f in (
            "name", "description", "wheels", "wheel_radius", "max_wheel_speed", "max_wheel_accel",
            "max_steer_rate", "max_yaw_rate", "max_yaw_accel", "steering_mode", "footprint", "source",
            "steer_time_constant", "drive_time_constant", "dynamics",
        )
    }
    kwargs.update(changes)
    return Vehicle(**kwargs)


# --------------------------------------------------------------------------- loading


class _Reader:
    """Reads typed values from a parsed TOML table, raising ConfigError naming file and field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field_name: str, message: str) -> ConfigError:
        return ConfigError(message, source=self.source, field=field_name)

    def known(self, data: Mapping[str, Any], allowed: Iterable[str], prefix: str = "") -> None:
        """Refuse keys this format does not have: a typo must not be silently ignored (and then
        reported as the real key "missing"), nor a plausible-looking key that means nothing."""
        allowed = tuple(allowed)
        for key in data:
            if key not in allowed:
                close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.6)
                hint = f"did you mean {close[0]!r}? " if close else ""
                raise self.fail(prefix + str(key), f"unknown key ({hint}known: {', '.join(allowed)})")

    def table(self, data: Mapping[str, Any], key: str, prefix: str = "") -> Mapping[str, Any]:
        value = data.get(key)
        if not isinstance(value, Mapping):
            raise self.fail(prefix + key, "missing table" if value is None else "must be a table")
        return value

    def string(self, data: Mapping[str, Any], key: str, prefix: str = "", default: str | None = None) -> str:
        value = data.get(key, default)
        if not isinstance(value, str) or not value:
            raise self.fail(prefix + key, f"must be a non-empty string, got {value!r}")
        return value

    def number(self, data: Mapping[str, Any], key: str, prefix: str = "") -> float:
        if key not in data:
            raise self.fail(prefix + key, "missing")
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(prefix + key, f"must be a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise self.fail(prefix + key, f"must be finite, got {value!r}")
        return float(value)

    def positive(self, data: Mapping[str, Any], key: str, unit: str, prefix: str = "") -> float:
        value = self.number(data, key, prefix)
        if value <= 0.0:
            raise self.fail(prefix + key, f"must be > 0, got {value!r}")
        limit = _SANITY.get(unit)
        if limit is not None and value > limit:
            raise self.fail(prefix + key, f"{value!r} is implausibly large (> {limit} in SI units)")
        return value

    def angle(self, data: Mapping[str, Any], stem: str, prefix: str = "") -> float:
        """An angle given as ``<stem>_deg`` or ``<stem>_rad`` (exactly one), returned in rad."""
        has_deg, has_rad = f"{stem}_deg" in data, f"{stem}_rad" in data
        if has_deg and has_rad:
            raise self.fail(prefix + stem, f"give either {stem}_deg or {stem}_rad, not both")
        if has_deg:
            return math.radians(self.number(data, f"{stem}_deg", prefix))
        if has_rad:
            return self.number(data, f"{stem}_rad", prefix)
        raise self.fail(prefix + stem, f"missing (give {stem}_deg or {stem}_rad)")

    def duration(self, data: Mapping[str, Any], key: str, default: float, prefix: str = "") -> float:
        """An optional time in seconds, ≥ 0 (0: no lag)."""
        if key not in data:
            return default
        value = self.number(data, key, prefix)
        if not 0.0 <= value <= _SANITY["s"]:
            raise self.fail(prefix + key, f"must be in 0 .. {_SANITY['s']:g} s, got {value!r}")
        return value

    def positive_rate(self, data: Mapping[str, Any], stem: str, unit_rad: str, prefix: str = "") -> float:
        """A positive angular rate given as ``<stem>_deg<suffix>`` or ``<stem>_rad<suffix>``."""
        suffix = unit_rad.removeprefix("rad")
        deg_key, rad_key = f"{stem}_deg{suffix}", f"{stem}_rad{suffix}"
        has_deg, has_rad = deg_key in data, rad_key in data
        if has_deg and has_rad:
            raise self.fail(prefix + stem, f"give either {deg_key} or {rad_key}, not both")
        if has_deg:
            value = math.radians(self.positive(data, deg_key, "deg", prefix))
        elif has_rad:
            value = self.positive(data, rad_key, unit_rad, prefix)
        else:
            raise self.fail(prefix + stem, f"missing (give {deg_key} or {rad_key})")
        if value > _SANITY[unit_rad]:
            raise self.fail(prefix + stem, f"{value!r} rad-based is implausibly large")
        return value


def _footprint(r: _Reader, data: Mapping[str, Any]) -> tuple[tuple[float, float], ...]:
    from shapely.geometry import Polygon
    from shapely.validation import explain_validity

    fp = r.table(data, "footprint")
    r.known(fp, ("box", "polygon_m"), "footprint.")
    has_box, has_poly = "box" in fp, "polygon_m" in fp
    if has_box == has_poly:
        raise r.fail("footprint", "give exactly one of footprint.box or footprint.polygon_m")
    if has_box:
        box = r.table(fp, "box", "footprint.")
        r.known(box, ("length_m", "width_m", "center_x_m", "center_y_m"), "footprint.box.")
        length = r.positive(box, "length_m", "m", "footprint.box.")
        width = r.positive(box, "width_m", "m", "footprint.box.")
        cx = r.number(box, "center_x_m", "footprint.box.") if "center_x_m" in box else 0.0
        cy = r.number(box, "center_y_m", "footprint.box.") if "center_y_m" in box else 0.0
        hl, hw = length / 2.0, width / 2.0
        pts = [(cx - hl, cy - hw), (cx + hl, cy - hw), (cx + hl, cy + hw), (cx - hl, cy + hw)]
    else:
        raw = fp["polygon_m"]
        if not isinstance(raw, list) or len(raw) < 3:
            raise r.fail("footprint.polygon_m", "must be a list of at least 3 [x, y] points")
        pts = []
        for i, p in enumerate(raw):
            key = f"footprint.polygon_m[{i}]"
            if not isinstance(p, list) or len(p) != 2:
                raise r.fail(key, f"must be [x, y], got {p!r}")
            xy = []
            for c in p:
                if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c):
                    raise r.fail(key, f"coordinates must be finite numbers, got {p!r}")
                if abs(c) > _SANITY["m"]:
                    raise r.fail(key, f"{p!r} is implausibly far from the control centre")
                xy.append(float(c))
            pts.append((xy[0], xy[1]))
    poly = Polygon(pts)
    if not poly.is_valid or poly.area <= 0.0:
        raise r.fail("footprint", f"polygon is not a valid simple polygon ({explain_validity(poly)})")
    # Store counter-clockwise so every consumer can rely on the orientation.
    if poly.exterior.is_ccw is False:
        pts = pts[::-1]
    return tuple(pts)


def _check_corners(r: _Reader, wheels: Sequence[Wheel]) -> None:
    """Wheels named FL/FR/RL/RR (the DBC's modules) must sit where the names say: front ahead of
    rear, left beside right (x forward, y left). Swapped positions would steer the wrong wheels."""
    at = {w.name: w for w in wheels}
    pairs = [("FL", "RL", "x", "ahead"), ("FR", "RR", "x", "ahead"),
             ("FL", "FR", "y", "left"), ("RL", "RR", "y", "left")]
    for a, b, axis, more in pairs:
        if a in at and b in at and not getattr(at[a], axis) > getattr(at[b], axis):
            key = "x_m" if axis == "x" else "y_m"
            raise r.fail(
                f"wheels.{a}.{key}",
                f"wheel {a} ({key} = {getattr(at[a], axis):g}) must be {more} of {b} ({key} = "
                f"{getattr(at[b], axis):g}): x is forward, y is left",
            )


def vehicle_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Vehicle:
    """Validate a parsed vehicle description.

    :raises ConfigError: naming the source and the offending field.
    """
    r = _Reader(source)
    r.known(data, ("name", "description", "wheel_radius_m", "limits", "steering", "wheels", "footprint", "actuators",
                    "dynamics"))
    name = r.string(data, "name")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise r.fail("description", "must be a string")
    radius = r.positive(data, "wheel_radius_m", "m")
    lim = r.table(data, "limits")
    p = "limits."
    r.known(lim, ("wheel_speed_mps", "wheel_accel_mps2", "steer_rate_degps", "steer_rate_radps", "yaw_rate_degps",
                  "yaw_rate_radps", "yaw_accel_degps2", "yaw_accel_radps2"), p)
    max_speed = r.positive(lim, "wheel_speed_mps", "mps", p)
    max_accel = r.positive(lim, "wheel_accel_mps2", "mps2", p)
    steer_rate = r.positive_rate(lim, "steer_rate", "radps", p)
    yaw_rate = r.positive_rate(lim, "yaw_rate", "radps", p)
    yaw_accel = r.positive_rate(lim, "yaw_accel", "radps2", p)
    steering = data.get("steering", {})
    if not isinstance(steering, Mapping):
        raise r.fail("steering", "must be a table")
    r.known(steering, ("mode",), "steering.")
    mode = steering.get("mode", "independent")
    if mode not in STEERING_MODES:
        raise r.fail("steering.mode", f"must be one of {', '.join(STEERING_MODES)}, got {mode!r}")

    raw_wheels = data.get("wheels")
    if not isinstance(raw_wheels, list) or not all(isinstance(w, Mapping) for w in raw_wheels):
        raise r.fail("wheels", "missing: give an array of [[wheels]] tables")
    if len(raw_wheels) < 3:
        raise r.fail("wheels", f"a vehicle needs at least 3 wheels, got {len(raw_wheels)}")
    wheels: list[Wheel] = []
    for i, w in enumerate(raw_wheels):
        wp = f"wheels[{i}]."
        r.known(w, ("name", "x_m", "y_m", "steer_min_deg", "steer_min_rad", "steer_max_deg", "steer_max_rad"), wp)
        wname = r.string(w, "name", wp)
        if any(o.name == wname for o in wheels):
            raise r.fail(wp + "name", f"duplicate wheel name {wname!r}")
        x = r.number(w, "x_m", wp)
        y = r.number(w, "y_m", wp)
        if abs(x) > _SANITY["m"] or abs(y) > _SANITY["m"]:
            raise r.fail(wp + "x_m", "wheel position implausibly far from the control centre")
        lo = r.angle(w, "steer_min", wp)
        hi = r.angle(w, "steer_max", wp)
        if not -math.pi - 1e-9 <= lo < hi <= math.pi + 1e-9:
            raise r.fail(
                wp + "steer_min",
                f"steering limits must satisfy -180° <= min < max <= 180°, got "
                f"[{math.degrees(lo):.3f}°, {math.degrees(hi):.3f}°]",
            )
        wheels.append(Wheel(wname, x, y, lo, hi))
    _check_corners(r, wheels)
    positions = [(w.x, w.y) for w in wheels]
    if len(set(positions)) != len(positions):
        raise r.fail("wheels", "two wheels share the same position")
    if np.linalg.matrix_rank(_ik_matrix(np.array(positions))) < 3:
        raise r.fail("wheels", "wheel positions are degenerate: the body twist is not observable")
    if mode == "symmetric" and len(wheels) != 4:
        raise r.fail("steering.mode", "symmetric steering needs exactly 4 wheels FL, FR, RL, RR")
    footprint = _footprint(r, data)
    act = data.get("actuators", {})
    if not isinstance(act, Mapping):
        raise r.fail("actuators", "must be a table")
    r.known(act, ("steer_time_constant_s", "drive_time_constant_s"), "actuators.")
    steer_tc = r.duration(act, "steer_time_constant_s", DEFAULT_STEER_TIME_CONSTANT_S, "actuators.")
    drive_tc = r.duration(act, "drive_time_constant_s", DEFAULT_DRIVE_TIME_CONSTANT_S, "actuators.")
    dyn = _dynamics(r, data, len(wheels))
    return Vehicle(
        name=name,
        description=description,
        wheels=tuple(wheels),
        wheel_radius=radius,
        max_wheel_speed=max_speed,
        max_wheel_accel=max_accel,
        max_steer_rate=steer_rate,
        max_yaw_rate=yaw_rate,
        max_yaw_accel=yaw_accel,
        steering_mode=mode,
        footprint=footprint,
        source=source,
        steer_time_constant=steer_tc,
        drive_time_constant=drive_tc,
        dynamics=dyn,
    )


#: ``[dynamics]`` keys → (exclusive lower, inclusive upper) bound, SI units: a typo like 12000000 kg
#: is an error, not a heavy robot.
_DYNAMICS_BOUNDS: dict[str, tuple[float, float]] = {
    "mass_kg": (0.0, 1e5),
    "yaw_inertia_kgm2": (0.0, 1e6),
    "cg_height_m": (0.0, 10.0),
    "friction_coeff": (0.0, 5.0),
    "wheel_mass_kg": (0.0, 1e4),
    "steer_kp_nm_per_rad": (0.0, 1e7),
    "steer_kd_nms_per_rad": (0.0, 1e6),
    "drive_kv_nms_per_rad": (0.0, 1e7),
    "drive_torque_max_nm": (0.0, 1e6),
}


def _dynamics(r: _Reader, data: Mapping[str, Any], n_wheels: int) -> Dynamics:
    """The optional ``[dynamics]`` table: every key optional, each checked against a plausible range."""
    dyn = data.get("dynamics", {})
    if not isinstance(dyn, Mapping):
        raise r.fail("dynamics", "must be a table")
    p = "dynamics."
    r.known(dyn, (*_DYNAMICS_BOUNDS, "cg_x_m", "cg_y_m"), p)
    values: dict[str, float] = {}
    for key, (lo, hi) in _DYNAMICS_BOUNDS.items():
        if key in dyn:
            value = r.number(dyn, key, p)
            if not lo < value <= hi:
                raise r.fail(p + key, f"must be in ({lo:g}, {hi:g}], got {value!r}")
            values[key] = value
    for key in ("cg_x_m", "cg_y_m"):
        if key in dyn:
            value = r.number(dyn, key, p)
            if abs(value) > _SANITY["m"]:
                raise r.fail(p + key, f"{value!r} is implausibly far from the control centre")
            values[key] = value
    out = Dynamics(**values)
    if out.mass_kg <= n_wheels * out.wheel_mass_kg:
        raise r.fail(
            p + "mass_kg",
            f"{out.mass_kg:g} kg must exceed the {n_wheels} wheel modules' {n_wheels * out.wheel_mass_kg:g} kg "
            "(mass_kg is the whole vehicle's)",
        )
    return out


def _ik_matrix(positions: np.ndarray) -> np.ndarray:
    """Rows [1, 0, -y], [0, 1, x] per wheel: contact velocity = A @ (vx, vy, wz)."""
    n = positions.shape[0]
    a = np.zeros((2 * n, 3))
    a[0::2, 0] = 1.0
    a[0::2, 2] = -positions[:, 1]
    a[1::2, 1] = 1.0
    a[1::2, 2] = positions[:, 0]
    return a


def preset_names() -> list[str]:
    """Names of the shipped vehicle presets."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def load_vehicle(name_or_path: str | Path | None = None) -> Vehicle:
    """Load a preset by name (``baggage_carrier``) or a vehicle TOML file by path.

    :raises ConfigError: unknown preset, unreadable file, TOML syntax error or invalid field.
    """
    spec = str(name_or_path) if name_or_path is not None else DEFAULT_VEHICLE
    path = Path(spec)
    if not (spec.endswith(".toml") or path.exists() or "/" in spec):
        candidate = PRESET_DIR / f"{spec}.toml"
        if not candidate.exists():
            raise ConfigError(
                f"unknown vehicle preset {spec!r}; presets: {', '.join(preset_names())}, "
                "or give the path of a vehicle .toml file"
            )
        path = candidate
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read vehicle file: {exc.strerror}", source=str(path)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"TOML syntax error: {exc}", source=str(path)) from None
    return vehicle_from_dict(data, source=str(path))
