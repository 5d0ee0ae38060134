"""The simulated plant's physics: four wheel modules (steering servo + drive) on a rigid body. Pure.

Why this shape: the stack's closed-loop benchmark runs the VCU core, this plant and the follower core
in one process, in lockstep with a simulated clock and much faster than real time, while ``python -m
sim`` runs the very same code in real time on a CAN bus (DESIGN §2: one implementation of each
behaviour, a pure core and a thin shell). Nothing in this module reads a clock, touches a bus or a
session, or draws a random number: every output is a function of the inputs and the time given in.

:meth:`Plant.step` takes per-wheel :class:`~sim.actuators.WheelCommand` objects (or ``None``: no new
command) and a time step and returns a :class:`PlantState`:

- each **steering servo** follows its target with a first-order lag (time constant: the vehicle's
  ``steer_time_constant``, or :attr:`SimParams.steer_time_constant_s`) whose rate is clipped at the
  vehicle's ``max_steer_rate``, inside the wheel's mechanical limits, solved in closed form
  (:func:`sim.actuators.rate_limited_lag`), so the result does not depend on the step size;
- each **drive** does the same with its own time constant and the vehicle's ``max_wheel_accel``;
- each module has its own **watchdog**: with no command for :attr:`SimParams.watchdog_timeout_s`,
  or with ``enable`` false, it holds its steering angle and brakes to standstill at the
  acceleration limit (DBC: "hold the steer angle and brake to standstill");
- the **body twist** is the least-squares fit of the wheels' contact velocities
  (:func:`bridge.model.kinematics.body_twist`); what the fit cannot explain is slip, reported per wheel
  as the lateral slip speed and its maximum;
- the **pose** advances by the SE(2) exponential of the (step-averaged) body twist
  (:func:`bridge.model.se2.se2_exp`), not by an Euler step, so a constant twist lands on its arc;
- with an occupancy map, the **footprint** polygon at the pose is tested against the occupied
  cells (:func:`sim.collision.footprint_collision`).

The CAN side is :mod:`sim.wheel_can`, both together on a clock :mod:`sim.core`, the tunables
:mod:`sim.params`. Units are SI throughout (m, s, rad); angles become degrees only in CAN frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from bridge.model.kinematics import BodyEstimate, body_twist
from bridge.model.se2 import arc_coefficients, compose_terms, exp_terms, wrap_angle
from bridge.model.vehicle import Vehicle
from sim.actuators import WheelCommand, WheelModules
from sim.collision import CollisionResult, footprint_collision
from sim.params import SimParams

if TYPE_CHECKING:
    from bridge.model.maps import OccupancyMap


__all__ = ["Plant", "PlantState", "advance_pose", "wheel_modules"]


def advance_pose(
    x: float, y: float, yaw: float, vx: float, vy: float, wz: float, dt: float
) -> tuple[float, float, float]:
    """Pose after moving with the constant body twist ``(vx, vy, wz)`` for ``dt``: the SE(2) exponential.

    A constant twist moves the body along a circular arc (a line when ``wz = 0``); this is that
    arc for any ``dt`` (:func:`bridge.model.se2.se2_exp` composed onto the pose) — an Euler step
    would cut every corner and drift outward. The yaw is wrapped to [−π, π) only when it leaves
    it, so a body at rest keeps its yaw bits.

    :param x: m, world. :param y: m, world. :param yaw: rad, world, CCW +.
    :param vx: m/s, body frame, forward +. :param vy: m/s, body frame, left +.
    :param wz: rad/s, CCW +. :param dt: s.
    """
    # se2_exp then compose, in the module's scalar form (its shared formulas: the same arithmetic
    # and small-angle threshold, without three numpy array calls per physics tick)
    th = wz * dt
    s, c = arc_coefficients(np.asarray(th))
    dx, dy = exp_terms(vx * dt, vy * dt, float(s), float(c))
    nx, ny = compose_terms(x, y, math.cos(yaw), math.sin(yaw), dx, dy)
    nyaw = yaw + th
    if not -math.pi <= nyaw < math.pi:
        nyaw = float(wrap_angle(nyaw))
    return nx, ny, nyaw


def wheel_modules(vehicle: Vehicle, params: SimParams, steer_tau: float, drive_tau: float) -> WheelModules:
    """The vehicle's wheel modules with the sim's watchdog and tolerances (one recipe for both plants)."""
    return WheelModules(
        vehicle.wheel_names, vehicle.steer_limits[:, 0], vehicle.steer_limits[:, 1],
        max_speed=vehicle.max_wheel_speed, max_steer_rate=vehicle.max_steer_rate,
        max_accel=vehicle.max_wheel_accel, steer_tau=steer_tau, drive_tau=drive_tau,
        watchdog_s=params.watchdog_timeout_s, steer_tolerance=params.steer_tolerance_rad,
        speed_tolerance=params.speed_tolerance_mps,
    )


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
    #: m/s, per wheel: contact-point velocity along the heading minus ω·r (the dynamic plant measures
    #: it; the kinematic plant has no such slip and leaves it empty)
    longitudinal_slip: tuple[float, ...] = ()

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
        self._footprint = np.array(vehicle.footprint, dtype=float)
        self._t = 0.0
        #: the wheel modules' command handling (shared with :class:`sim.dynamics.DynamicPlant`)
        self.modules = wheel_modules(vehicle, p, self.steer_tau, self.drive_tau)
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
        self.modules.reset()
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
            steer=tuple(float(v) for v in self.modules.steer),
            speed=tuple(float(v) for v in self.modules.speed),
            lateral_slip=slip,
            max_lateral_slip=max_slip,
            enabled=tuple(bool(e) for e in enabled),
            timed_out=tuple(bool(e) for e in timed_out),
            invalid_commands=tuple(self.modules.invalid),
            collision=bool(hit is not None and hit.collision),
            collision_cells=hit.cells if hit is not None else 0,
            collision_events=self._collision_events,
        )

    # ---- stepping ----------------------------------------------------------------------------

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
        self.modules.accept_all(commands, self._t)
        enabled, timed_out = self.modules.advance(self._t, dt)
        v = self.vehicle
        body = body_twist(v, self.modules.steer, self.modules.speed)
        vx0, vy0, wz0 = self._twist
        self._twist = (body.vx, body.vy, body.wz)
        self._x, self._y, self._yaw = advance_pose(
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

