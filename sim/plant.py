"""The simulated plant: four wheel modules (steering servo + drive) on a rigid body. Pure and deterministic.

Why this shape: the stack's closed-loop benchmark runs the VCU core, this plant and the follower core
in one process, in lockstep with a simulated clock and much faster than real time, while ``python -m
sim`` runs the very same code in real time on a CAN bus (DESIGN §2: one implementation of each
behaviour, a pure core and a thin shell). Nothing in this module reads a clock, touches a bus or a
session, or draws a random number: every output is a function of the inputs and the time given in.

Three layers, each usable on its own:

* :class:`Plant` — the physics. :meth:`Plant.step` takes per-wheel :class:`WheelCommand` objects (or
  ``None``: no new command) and a time step and returns a :class:`PlantState`:

  - each **steering servo** follows its target with a first-order lag (time constant: the
    vehicle's ``steer_time_constant``, or :attr:`SimParams.steer_time_constant_s`) whose rate is
    clipped at the vehicle's ``max_steer_rate``, inside the wheel's mechanical limits. The solution over a step with a
    constant target is computed in closed form (a ramp at the rate limit, then an exponential), so
    the result does not depend on the step size;
  - each **drive** does the same with its own time constant and the vehicle's ``max_wheel_accel``;
  - each module has its own **watchdog**: with no command for :attr:`SimParams.watchdog_timeout_s`,
    or with ``enable`` false, it holds its steering angle and brakes to standstill at the
    acceleration limit (DBC: "hold the steer angle and brake to standstill");
  - the **body twist** is the least-squares fit of the wheels' contact velocities
    (:func:`bridge.model.kinematics.body_twist`); what the fit cannot explain is slip, reported per wheel
    as the lateral slip speed and its maximum;
  - the **pose** advances by the exact SE(2) exponential of the (step-averaged) body twist
    (:func:`integrate_se2`), not by an Euler step, so a constant twist lands exactly on its arc;
  - with an occupancy map, the **footprint** polygon at the pose is tested against the occupied
    cells (:func:`footprint_collision`).

* :class:`WheelCanAdapter` — the wheel modules' CAN side, also pure: checks received ``WHEEL_CMD_*``
  frames (CRC, counter, DLC, range, via :class:`bridge.can.codec.FrameReceiver`; bad frames are
  counted and ignored), turns them into :class:`WheelCommand` objects, and encodes ``WHEEL_FB_*``
  frames (measured angle and speed, ``FAULT``) from a :class:`PlantState`.

* :class:`SimCore` — the two together on a fixed physics clock (100 Hz) with the feedback/pose
  output rate (50 Hz): ``receive(msg, now)`` frames, then ``step(now)``; the shell calls it from its
  real-time loop, a lockstep benchmark calls it with simulated time and passes ``can.Message``
  objects straight from the VCU core (no bus).

Units are SI throughout (m, s, rad); angles become degrees only in CAN frames.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

from bridge.can.codec import WHEEL_CMD, WHEEL_FB, WHEELS, CanCodec, CodecError, FrameReceiver
from bridge.errors import ConfigError
from bridge.model.kinematics import BodyEstimate, body_twist
from bridge.model.se2 import wrap_angle
from bridge.model.vehicle import Vehicle

if TYPE_CHECKING:
    import can

    from bridge.model.maps import OccupancyMap

log = logging.getLogger(__name__)

__all__ = [
    "AdapterStats",
    "CollisionResult",
    "Plant",
    "PlantState",
    "SimCore",
    "SimOutput",
    "SimParams",
    "WheelCanAdapter",
    "WheelCommand",
    "WheelFault",
    "footprint_collision",
    "integrate_se2",
    "rate_limited_lag",
]


# --------------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SimParams:
    """Every tunable of the simulator, with the defaults ``python -m sim`` uses.

    The actuator *limits* (steering rate, wheel acceleration, wheel speed, steering range) are not
    here: they belong to the vehicle description (DESIGN §3), so the sim cannot disagree with the
    planner and the VCU about them.

    :ivar steer_time_constant_s: s, first-order lag of a steering servo below its rate limit; 0 gives
        a pure rate limiter. None (default): the vehicle file's ``[actuators]`` value (0.05 s for
        the presets: a stiff position loop of an industrial steering actuator, bandwidth ≈ 3 Hz),
        which the VCU also knows; set it to model a plant that differs from its description.
    :ivar drive_time_constant_s: s, first-order lag of a drive's speed loop below its acceleration
        limit; 0 gives a pure ramp. None (default): the vehicle's (0.10 s for the presets: a
        traction motor with a heavy vehicle on it).
    :ivar watchdog_timeout_s: s without a valid command after which a wheel module stops on its own
        (holds the steering, brakes at the acceleration limit) and reports ``CMD_TIMEOUT``. 0.2 s =
        10 ``WHEEL_CMD`` cycles of 20 ms, the DBC's definition of ``CMD_TIMEOUT``.
    :ivar physics_period_s: s, fixed integration step of :class:`SimCore` (100 Hz).
    :ivar output_period_s: s, period of ``WHEEL_FB_*`` frames and pose messages (50 Hz, the DBC's
        ``GenMsgCycleTime`` of ``WHEEL_FB_*``); a whole multiple of ``physics_period_s``.
    :ivar steer_tolerance_rad: rad, how far beyond its mechanical limit a commanded angle may lie and
        still count as valid (one 0.01° DBC step of rounding, plus margin). Beyond it the wheel still
        goes to its stop, and the feedback reports ``CMD_INVALID``.
    :ivar speed_tolerance_mps: m/s, the same for the commanded speed beyond ``max_wheel_speed``.
    :ivar max_catchup_s: s, the most simulated time one :meth:`SimCore.step` call catches up; after a
        longer stall (a suspended process) the clock skips ahead instead of replaying the gap.
    """

    steer_time_constant_s: float | None = None
    drive_time_constant_s: float | None = None
    watchdog_timeout_s: float = 0.20
    physics_period_s: float = 0.01
    output_period_s: float = 0.02
    steer_tolerance_rad: float = math.radians(0.02)
    speed_tolerance_mps: float = 0.002
    max_catchup_s: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name.endswith("_time_constant_s"):
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"must be a finite number >= 0, got {value!r}", field=f"SimParams.{f.name}")
        for name in ("physics_period_s", "output_period_s"):
            if getattr(self, name) <= 0.0:
                raise ConfigError("must be > 0", field=f"SimParams.{name}")
        ratio = self.output_period_s / self.physics_period_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(
                f"must be a whole multiple of physics_period_s ({self.physics_period_s} s)",
                field="SimParams.output_period_s",
            )

    @property
    def output_every(self) -> int:
        """Physics ticks per output (feedback frames, pose)."""
        return round(self.output_period_s / self.physics_period_s)


# --------------------------------------------------------------------------------------------------
# Pure building blocks
# --------------------------------------------------------------------------------------------------


def rate_limited_lag(x: float, target: float, tau: float, rate: float, dt: float) -> float:
    """Exact solution of ``dx/dt = clip((target − x)/τ, −rate, rate)`` after ``dt`` (target constant).

    Why closed form and not an Euler step: the result is then independent of the step size (the
    lockstep benchmark and the real-time shell may step differently and must agree), and it can
    never overshoot the target. While ``|target − x| > rate·τ`` the state ramps at ``rate``; from
    there on it decays exponentially with time constant ``τ``. ``τ = 0`` is a pure rate limiter.

    :param x: current value.
    :param target: set-point, held over the step.
    :param tau: s, time constant (≥ 0).
    :param rate: maximum |dx/dt| (> 0).
    :param dt: s, step (≥ 0).
    """
    err = target - x
    mag = abs(err)
    if mag == 0.0 or dt <= 0.0:
        return x
    knee = rate * tau  # error at which the lag's own rate drops to the rate limit
    if mag > knee:
        t_ramp = (mag - knee) / rate
        if dt <= t_ramp or tau == 0.0:
            return target if rate * dt >= mag else x + math.copysign(rate * dt, err)
        dt -= t_ramp
        err = math.copysign(knee, err)
    return target - err * math.exp(-dt / tau)


def integrate_se2(
    x: float, y: float, yaw: float, vx: float, vy: float, wz: float, dt: float
) -> tuple[float, float, float]:
    """Pose after moving with the constant body twist ``(vx, vy, wz)`` for ``dt``: the SE(2) exponential.

    A constant twist moves the body along a circular arc (a line when ``wz = 0``); this is that
    arc, exactly, for any ``dt`` — an Euler step would cut every corner and drift outward. The
    returned yaw is wrapped to [−π, π).

    :param x: m, world. :param y: m, world. :param yaw: rad, world, CCW +.
    :param vx: m/s, body frame, forward +. :param vy: m/s, body frame, left +.
    :param wz: rad/s, CCW +. :param dt: s.
    """
    th = wz * dt
    if abs(th) < 1e-6:
        # Series of sin(th)/wz and (1 − cos th)/wz: exact to double precision near wz = 0.
        a = dt * (1.0 - th * th / 6.0)
        b = dt * (th / 2.0 - th**3 / 24.0)
    else:
        a = math.sin(th) / wz
        b = (1.0 - math.cos(th)) / wz
    dx_b = a * vx - b * vy
    dy_b = b * vx + a * vy
    c, s = math.cos(yaw), math.sin(yaw)
    yaw_new = yaw + th
    if not -math.pi <= yaw_new < math.pi:  # wrap only when needed: a body at rest keeps its yaw bits
        yaw_new = float(wrap_angle(yaw_new))
    return x + c * dx_b - s * dy_b, y + s * dx_b + c * dy_b, yaw_new


@dataclass(frozen=True, slots=True)
class CollisionResult:
    """Footprint against the map at one pose."""

    cells: int  #: occupied (or unknown) cells the footprint overlaps
    off_map: bool  #: part of the footprint lies outside the map

    @property
    def collision(self) -> bool:
        """Any overlap with a blocked cell, or leaving the map (its outside counts as occupied)."""
        return self.cells > 0 or self.off_map


def footprint_collision(
    grid: OccupancyMap, footprint: np.ndarray, x: float, y: float, yaw: float
) -> CollisionResult:
    """Which occupied cells the footprint polygon, placed at the pose, overlaps (interiors, not edges).

    Exact polygon–square overlap (shapely) on the cells of the footprint's bounding box; the numpy
    pre-check makes the common case (no blocked cell nearby) cost one slice. Cells that merely touch
    the footprint along an edge or at a corner do not count: a box exactly between two cars is free.
    The outside of the map counts as occupied, as in :class:`bridge.model.maps.DistanceField`.

    :param grid: the occupancy map (``occupied[row, col]``, row 0 = lowest y).
    :param footprint: (K, 2) m, body-frame polygon vertices.
    """
    import shapely

    c, s = math.cos(yaw), math.sin(yaw)
    wx = x + c * footprint[:, 0] - s * footprint[:, 1]
    wy = y + s * footprint[:, 0] + c * footprint[:, 1]
    u, v = grid.world_to_map(wx, wy)
    res = grid.resolution
    cu, cv = np.asarray(u) / res, np.asarray(v) / res  # cell units
    off_map = bool(cu.min() < 0.0 or cv.min() < 0.0 or cu.max() > grid.cols or cv.max() > grid.rows)
    j0, j1 = max(0, math.floor(cu.min())), min(grid.cols, math.ceil(cu.max()))
    i0, i1 = max(0, math.floor(cv.min())), min(grid.rows, math.ceil(cv.max()))
    if j0 >= j1 or i0 >= i1:
        return CollisionResult(0, off_map)
    window = grid.occupied[i0:i1, j0:j1]
    if not window.any():
        return CollisionResult(0, off_map)
    rows, cols = np.nonzero(window)
    rows = rows + i0
    cols = cols + j0
    eps = 1e-9  # shrink the cells so that edge contact is not an overlap
    boxes = shapely.box(cols + eps, rows + eps, cols + 1 - eps, rows + 1 - eps)
    poly = shapely.Polygon(np.column_stack([cu, cv]))
    shapely.prepare(poly)
    return CollisionResult(int(np.count_nonzero(shapely.intersects(poly, boxes))), off_map)


# --------------------------------------------------------------------------------------------------
# The plant
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WheelCommand:
    """A set-point for one wheel module (what one ``WHEEL_CMD_*`` frame carries)."""

    steer: float  #: rad, body frame, CCW +, 0 = rolling along +x
    speed: float  #: m/s, signed contact-point speed along the wheel heading
    enable: bool = True  #: False: hold the steering angle and brake to standstill


@dataclass(frozen=True, slots=True)
class PlantState:
    """The plant after a step. Tuples are per wheel, in the vehicle's wheel order.

    Field names match :class:`sim.metrics.RunRecord`, so a run records states as they come.
    """

    t: float  #: s, simulated time since the plant was created
    x: float  #: m, world
    y: float  #: m, world
    yaw: float  #: rad, world, CCW +, in [−π, π)
    vx: float  #: m/s, body frame, least-squares twist of the measured wheel states
    vy: float  #: m/s, body frame
    wz: float  #: rad/s
    steer: tuple[float, ...]  #: rad, measured steering angles
    speed: tuple[float, ...]  #: m/s, measured signed contact speeds
    lateral_slip: tuple[float, ...]  #: m/s, slip across each wheel's heading (left +)
    max_lateral_slip: float  #: m/s, max |lateral_slip|
    enabled: tuple[bool, ...]  #: the wheel follows a fresh command with ENABLE set
    timed_out: tuple[bool, ...]  #: the wheel's watchdog has stopped it (no command for the timeout)
    invalid_commands: tuple[int, ...]  #: commands rejected (non-finite) or clamped (out of range), cumulative
    collision: bool = False  #: the footprint overlaps a blocked cell or leaves the map (needs a map)
    collision_cells: int = 0  #: blocked cells under the footprint
    collision_events: int = 0  #: number of times a collision began since the last reset

    @property
    def pose(self) -> np.ndarray:
        """(3,) x (m), y (m), yaw (rad)."""
        return np.array([self.x, self.y, self.yaw])

    @property
    def twist(self) -> np.ndarray:
        """(3,) vx, vy (m/s), wz (rad/s), body frame."""
        return np.array([self.vx, self.vy, self.wz])


class Plant:
    """Wheel modules and rigid body; advance it with :meth:`step`. Deterministic, no I/O, no clock.

    :param vehicle: wheel positions, steering limits, rate, speed and acceleration limits.
    :param params: time constants and the watchdog (:class:`SimParams`).
    :param pose: initial (x, y, yaw) in m, m, rad.
    :param grid: occupancy map for collision reporting, or None (no collision check).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        params: SimParams | None = None,
        *,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        grid: OccupancyMap | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.params = params or SimParams()
        p = self.params
        #: s, the lags in use: the params' where set, else the vehicle description's
        self.steer_tau = vehicle.steer_time_constant if p.steer_time_constant_s is None else p.steer_time_constant_s
        self.drive_tau = vehicle.drive_time_constant if p.drive_time_constant_s is None else p.drive_time_constant_s
        self.grid = grid
        self._n = vehicle.n_wheels
        self._lo = vehicle.steer_limits[:, 0].copy()
        self._hi = vehicle.steer_limits[:, 1].copy()
        self._footprint = np.array(vehicle.footprint, dtype=float)
        self._t = 0.0
        self._invalid = [0] * self._n
        self._state: PlantState
        self._reset_state(*pose)

    # ---- state -------------------------------------------------------------------------------

    @property
    def state(self) -> PlantState:
        """The latest state (after the last :meth:`step` or :meth:`reset`)."""
        return self._state

    @property
    def t(self) -> float:
        """s, simulated time."""
        return self._t

    def _reset_state(self, x: float, y: float, yaw: float) -> None:
        for v, name in ((x, "x"), (y, "y"), (yaw, "yaw")):
            if not math.isfinite(v):
                raise ValueError(f"pose {name} must be finite, got {v!r}")
        # At rest, steering at 0 (or the nearest limit): the same state as a fresh start, so a
        # reset scenario does not depend on what ran before it.
        self._steer = np.clip(0.0, self._lo, self._hi).astype(float)
        self._speed = np.zeros(self._n)
        self._cmd: list[WheelCommand | None] = [None] * self._n
        self._cmd_t = [-math.inf] * self._n
        self._x, self._y, self._yaw = float(x), float(y), float(wrap_angle(yaw))
        self._twist = (0.0, 0.0, 0.0)
        self._collision_events = 0
        hit = self._collide()
        if hit is not None and hit.collision:
            self._collision_events = 1
        self._state = self._make_state(
            body=None, enabled=[False] * self._n, timed_out=[True] * self._n, hit=hit
        )

    def reset(self, x: float, y: float, yaw: float) -> PlantState:
        """Teleport to the pose with the wheels at rest (speed 0, steering 0) and no command held.

        The simulated time and the invalid-command counts carry on (they describe the run, not
        the pose); collision events restart from 0.
        """
        self._reset_state(x, y, yaw)
        return self._state

    def _collide(self) -> CollisionResult | None:
        if self.grid is None:
            return None
        return footprint_collision(self.grid, self._footprint, self._x, self._y, self._yaw)

    def _make_state(
        self,
        body: BodyEstimate | None,
        enabled: Sequence[bool],
        timed_out: Sequence[bool],
        hit: CollisionResult | None,
    ) -> PlantState:
        if body is None:
            slip = (0.0,) * self._n
            max_slip = 0.0
        else:
            slip = tuple(float(v) for v in body.lateral_slip)
            max_slip = body.max_lateral_slip
        vx, vy, wz = self._twist
        return PlantState(
            t=self._t,
            x=self._x,
            y=self._y,
            yaw=self._yaw,
            vx=vx,
            vy=vy,
            wz=wz,
            steer=tuple(float(v) for v in self._steer),
            speed=tuple(float(v) for v in self._speed),
            lateral_slip=slip,
            max_lateral_slip=max_slip,
            enabled=tuple(bool(e) for e in enabled),
            timed_out=tuple(bool(e) for e in timed_out),
            invalid_commands=tuple(self._invalid),
            collision=bool(hit is not None and hit.collision),
            collision_cells=hit.cells if hit is not None else 0,
            collision_events=self._collision_events,
        )

    # ---- commands ----------------------------------------------------------------------------

    def _accept(self, i: int, cmd: WheelCommand) -> None:
        """Take a new command for wheel ``i``: reject non-finite values, clamp out-of-range ones."""
        p = self.params
        steer, speed = float(cmd.steer), float(cmd.speed)
        if not (math.isfinite(steer) and math.isfinite(speed)):
            # A wheel module cannot act on NaN; it keeps the last good command and lets its
            # watchdog run, exactly as for a frame that never arrived.
            self._invalid[i] += 1
            log.debug("wheel %s: non-finite command %r ignored", self.vehicle.wheels[i].name, cmd)
            return
        lo, hi = float(self._lo[i]), float(self._hi[i])
        vmax = self.vehicle.max_wheel_speed
        clamped_steer = min(max(steer, lo), hi)
        clamped_speed = min(max(speed, -vmax), vmax)
        if abs(clamped_steer - steer) > p.steer_tolerance_rad or abs(clamped_speed - speed) > p.speed_tolerance_mps:
            # The servo hits its stop and the motor its top speed anyway; the count makes the
            # VCU's mistake visible (FAULT = CMD_INVALID) instead of hiding it.
            self._invalid[i] += 1
        self._cmd[i] = WheelCommand(clamped_steer, clamped_speed, bool(cmd.enable))
        self._cmd_t[i] = self._t

    def step(self, dt: float, commands: Sequence[WheelCommand | None] | None = None) -> PlantState:
        """Advance the plant by ``dt`` seconds.

        :param dt: s, > 0. Any size works: the actuators are integrated in closed form, the body
            with the SE(2) exponential of the mean of the twists at the start and the end of the step.
        :param commands: per wheel (vehicle order), a new command received at the start of the step,
            or ``None`` for "nothing new" (the wheel keeps its last command until its watchdog
            expires). ``None`` for the whole argument: no new command for any wheel.
        :raises ValueError: ``dt`` not positive and finite, or the wrong number of commands.
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        n = self._n
        if commands is not None:
            if len(commands) != n:
                raise ValueError(f"expected {n} wheel commands (one per wheel, or None), got {len(commands)}")
            for i, cmd in enumerate(commands):
                if cmd is not None:
                    self._accept(i, cmd)

        p = self.params
        v = self.vehicle
        enabled = [False] * n
        timed_out = [False] * n
        for i in range(n):
            cmd = self._cmd[i]
            # The age at the start of the step; a tiny tolerance keeps float sums of 0.01 from
            # deciding whether the 20th or the 21st tick times out.
            stale = cmd is None or self._t - self._cmd_t[i] > p.watchdog_timeout_s + 1e-9
            timed_out[i] = stale
            if not stale and cmd is not None and cmd.enable:
                enabled[i] = True
                self._steer[i] = rate_limited_lag(
                    float(self._steer[i]), cmd.steer, self.steer_tau, v.max_steer_rate, dt
                )
                self._speed[i] = rate_limited_lag(
                    float(self._speed[i]), cmd.speed, self.drive_tau, v.max_wheel_accel, dt
                )
            else:
                # Stopped or disabled: steering stays where it is, the drive brakes at the limit.
                self._speed[i] = rate_limited_lag(float(self._speed[i]), 0.0, 0.0, v.max_wheel_accel, dt)

        body = body_twist(v, self._steer, self._speed)
        vx0, vy0, wz0 = self._twist
        self._twist = (body.vx, body.vy, body.wz)
        self._x, self._y, self._yaw = integrate_se2(
            self._x, self._y, self._yaw,
            0.5 * (vx0 + body.vx), 0.5 * (vy0 + body.vy), 0.5 * (wz0 + body.wz), dt,
        )
        self._t += dt
        was_colliding = self._state.collision
        hit = self._collide()
        if hit is not None and hit.collision and not was_colliding:
            self._collision_events += 1
        self._state = self._make_state(body, enabled, timed_out, hit)
        return self._state


# --------------------------------------------------------------------------------------------------
# The CAN side of the wheel modules
# --------------------------------------------------------------------------------------------------


class WheelFault(str, Enum):
    """``WHEEL_FB_*.FAULT`` as the DBC names it (the codec maps the names to raw values)."""

    NONE = "NONE"
    STEER_FAULT = "STEER_FAULT"
    DRIVE_FAULT = "DRIVE_FAULT"
    CMD_TIMEOUT = "CMD_TIMEOUT"
    CMD_INVALID = "CMD_INVALID"


@dataclass
class AdapterStats:
    """What the wheel modules' receive side saw (cumulative)."""

    accepted: int = 0  #: WHEEL_CMD frames taken as commands
    rejected: int = 0  #: WHEEL_CMD frames that failed CRC, counter, DLC or range (ignored)
    untrusted: int = 0  #: well-formed frames dropped because their counter history is bad
    unknown: int = 0  #: frames whose ID is not in the DBC
    per_wheel_rejected: dict[str, int] = field(default_factory=dict)


class WheelCanAdapter:
    """The four wheel modules' CAN interface: ``WHEEL_CMD_*`` in, ``WHEEL_FB_*`` out. Pure.

    ``FAULT`` in the feedback, per wheel, in order of precedence: ``CMD_TIMEOUT`` while the wheel's
    watchdog holds it stopped (also before the first command: "no valid WHEEL_CMD for 10 cycles");
    ``CMD_INVALID`` when, since the previous feedback frame, a command frame of that wheel failed a
    check or the plant had to clamp or reject its values; else ``NONE``.

    :param vehicle: its wheels must be exactly FL, FR, RL, RR (the DBC's wheel modules).
    :param codec: the DBC codec (one per transmitting process: it owns the FB counters).
    :raises ConfigError: the vehicle's wheels do not match the DBC's.
    """

    def __init__(self, vehicle: Vehicle, codec: CanCodec | None = None) -> None:
        names = vehicle.wheel_names
        if sorted(names) != sorted(WHEELS):
            raise ConfigError(
                f"the CAN bus carries exactly the wheel modules {', '.join(WHEELS)}; "
                f"vehicle {vehicle.name!r} has {', '.join(names)}"
            )
        self.vehicle = vehicle
        self.codec = codec or CanCodec()
        self._index = {w: names.index(w) for w in WHEELS}  # DBC wheel → vehicle index
        self._cmd_names = [WHEEL_CMD[w] for w in WHEELS]
        self._wheel_of_id = {self.codec.message_id(WHEEL_CMD[w]): w for w in WHEELS}
        self.receiver = FrameReceiver(self.codec, self._cmd_names, decode_choices=False)
        self._fresh: list[WheelCommand | None] = [None] * vehicle.n_wheels
        n = vehicle.n_wheels
        self._bad = [0] * n  # frame-level rejections per vehicle wheel, cumulative
        self._bad_at_fb = [0] * n
        self._invalid_at_fb = [0] * n
        self.stats = AdapterStats(per_wheel_rejected=dict.fromkeys(WHEELS, 0))

    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can filters for the WHEEL_CMD IDs, the only frames the wheel modules read: a flood
        of other IDs must not starve their feedback (in the kernel on SocketCAN, on the frame header
        on the zenoh bus)."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self._wheel_of_id)]

    def receive(self, msg: can.Message, now: float) -> None:
        """Check one received frame; keep it as its wheel's newest command if it passes.

        Frames of other DBC messages (VCU_STATUS, ESTOP, other wheel modules' feedback) are ignored
        silently; frames that fail a check are counted and ignored, never raised.

        :param now: s, reception time in the same time base as :meth:`SimCore.step`.
        """
        wheel = self._wheel_of_id.get(msg.arbitration_id) if not msg.is_extended_id else None
        try:
            frame = self.receiver.receive(msg, now)
        except CodecError as exc:
            if wheel is None:
                self.stats.unknown += 1
                return
            self.stats.rejected += 1
            self.stats.per_wheel_rejected[wheel] += 1
            self._bad[self._index[wheel]] += 1
            log.debug("wheel %s: frame rejected: %s", wheel, exc)
            return
        if frame is None or wheel is None:
            return
        if not self.receiver.valid(frame.name, now):
            # A sender whose counter keeps failing must not keep the wheel alive with the odd
            # frame that gets through as a "restart" (see FrameReceiver.valid).
            self.stats.untrusted += 1
            self._bad[self._index[wheel]] += 1
            return
        self.stats.accepted += 1
        sig = frame.signals
        self._fresh[self._index[wheel]] = WheelCommand(
            steer=math.radians(float(sig["STEER_ANGLE"])),
            speed=float(sig["WHEEL_SPEED"]),
            enable=int(sig["ENABLE"]) == 1,
        )

    def take_commands(self) -> list[WheelCommand | None]:
        """The newest command per wheel (vehicle order) received since the last call, else None."""
        out, self._fresh = self._fresh, [None] * self.vehicle.n_wheels
        return out

    def clear(self) -> None:
        """Drop commands received but not yet taken (after a reset)."""
        self._fresh = [None] * self.vehicle.n_wheels

    def fault(self, state: PlantState, i: int) -> WheelFault:
        """The FAULT the next feedback frame of vehicle wheel ``i`` reports (does not consume it)."""
        if state.timed_out[i]:
            return WheelFault.CMD_TIMEOUT
        if self._bad[i] > self._bad_at_fb[i] or state.invalid_commands[i] > self._invalid_at_fb[i]:
            return WheelFault.CMD_INVALID
        return WheelFault.NONE

    def feedback(self, state: PlantState, now: float) -> tuple[can.Message, ...]:
        """Encode the four ``WHEEL_FB_*`` frames (DBC wheel order) for ``state``.

        :param now: s, the frames' timestamp (a bus stamps its own time on send anyway).
        """
        frames = []
        for w in WHEELS:
            i = self._index[w]
            name = WHEEL_FB[w]
            lim = self.codec.limits(name)
            lo_a, hi_a = lim["STEER_ANGLE"]
            lo_s, hi_s = lim["WHEEL_SPEED"]
            fault = self.fault(state, i)
            frames.append(
                self.codec.encode(
                    name,
                    {
                        "STEER_ANGLE": min(max(math.degrees(state.steer[i]), lo_a), hi_a),
                        "WHEEL_SPEED": min(max(state.speed[i], lo_s), hi_s),
                        "FAULT": fault.value,
                    },
                    timestamp=now,
                )
            )
            self._bad_at_fb[i] = self._bad[i]
            self._invalid_at_fb[i] = state.invalid_commands[i]
        return tuple(frames)


# --------------------------------------------------------------------------------------------------
# Plant + CAN adapter on a fixed clock
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SimOutput:
    """What one :meth:`SimCore.step` produced."""

    state: PlantState  #: the plant at the last physics tick run
    feedback: tuple[can.Message, ...] = ()  #: WHEEL_FB_* frames to send (empty when none is due)
    publish: bool = False  #: a pose message is due (50 Hz)
    ticks: int = 0  #: physics ticks run by this call


class SimCore:
    """The whole simulator minus I/O: feed frames with :meth:`receive`, advance with :meth:`step`.

    Time: the first :meth:`step` call fixes the start; after it, physics ticks of
    :attr:`SimParams.physics_period_s` run until the simulated time reaches ``now``. Commands
    received up to a ``step(now)`` call act from ``now`` on (zero-order hold, causal), so a lockstep
    loop is::

        for k in range(n):
            t = k * dt
            for msg in vcu.step(t, feedback):   # the VCU core's WHEEL_CMD frames at t
                sim.receive(msg, t)
            out = sim.step(t)                   # the plant at t; commands act over [t, t + dt]
            feedback = out.feedback             # WHEEL_FB frames at t (every output_period)

    :param vehicle: the vehicle (must have wheels FL, FR, RL, RR for the CAN side).
    :param params: :class:`SimParams`.
    :param pose: initial (x, y, yaw).
    :param grid: occupancy map for collision reporting, or None.
    :param codec: DBC codec (default: the shipped DBC).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        params: SimParams | None = None,
        *,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        grid: OccupancyMap | None = None,
        codec: CanCodec | None = None,
    ) -> None:
        self.params = params or SimParams()
        self.plant = Plant(vehicle, self.params, pose=pose, grid=grid)
        self.adapter = WheelCanAdapter(vehicle, codec)
        self._t0: float | None = None
        self._ticks = 0
        self._pending: list[WheelCommand | None] | None = None
        self.skipped_s = 0.0  #: simulated time skipped after stalls longer than max_catchup_s

    @property
    def state(self) -> PlantState:
        return self.plant.state

    def receive(self, msg: can.Message, now: float) -> None:
        """A received frame (any ID); see :meth:`WheelCanAdapter.receive`."""
        self.adapter.receive(msg, now)

    def reset(self, x: float, y: float, yaw: float) -> PlantState:
        """Teleport (:meth:`Plant.reset`) and drop commands not yet applied."""
        self._pending = None
        self.adapter.clear()
        return self.plant.reset(x, y, yaw)

    def step(self, now: float) -> SimOutput:
        """Run the physics ticks due by ``now``, then take the commands received so far.

        At most one batch of feedback frames (and one pose) per call, for the newest output tick
        run: when a call catches up several ticks, older outputs are stale and bunched-up frames
        would only burst the bus.
        """
        p = self.params
        dt = p.physics_period_s
        if self._t0 is None:
            self._t0 = now
            self._pending = self.adapter.take_commands()
            state = self.plant.state
            return SimOutput(state, self.adapter.feedback(state, now), True, 0)
        due = math.floor((now - self._t0) / dt + 1e-6) - self._ticks
        max_ticks = max(1, math.floor(p.max_catchup_s / dt + 1e-9))
        if due > max_ticks:
            skip = due - max_ticks
            self._t0 += skip * dt
            self.skipped_s += skip * dt
            log.warning("simulation %.3f s behind: skipped %.3f s of simulated time", due * dt, skip * dt)
            due = max_ticks
        output_tick: int | None = None
        for _ in range(max(0, due)):
            self.plant.step(dt, self._pending)
            self._pending = None
            self._ticks += 1
            if self._ticks % p.output_every == 0:
                output_tick = self._ticks
        if due > 0:
            self._pending = self.adapter.take_commands()
        else:
            fresh = self.adapter.take_commands()
            # Nothing ran: merge, keeping the newest command per wheel for the next tick.
            if self._pending is None:
                self._pending = fresh
            else:
                self._pending = [f if f is not None else o for f, o in zip(fresh, self._pending, strict=True)]
        state = self.plant.state
        if output_tick is None:
            return SimOutput(state, (), False, max(0, due))
        t_out = self._t0 + output_tick * dt
        return SimOutput(state, self.adapter.feedback(state, t_out), True, due)
