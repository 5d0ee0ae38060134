"""The rigid-body plant: the vehicle as a MuJoCo multibody with tyre–ground friction (:class:`DynamicPlant`).

Why: the kinematic plant (:mod:`sim.plant`) moves the body by the least-squares twist of its wheels,
so nothing has mass and nothing really slides — a slide ratio there is only the misfit of the
wheel states. The paper ran its robot in a physics simulator; this plant does the same with MuJoCo:
the body has the vehicle's mass and yaw inertia, each wheel module is a steering servo and a
torque-limited drive, and the wheels stay on their paths only as far as Coulomb friction holds them.

Same interface as :class:`sim.plant.Plant` (constructor, :meth:`~DynamicPlant.step`,
:meth:`~DynamicPlant.reset`, :attr:`~DynamicPlant.state`, :attr:`~DynamicPlant.t`) and the same
:class:`~sim.plant.PlantState`, so :class:`sim.core.SimCore`, the real-time node and the lockstep
runner use either (``SimParams(plant="dynamic")``, ``--plant dynamic``).

Per :meth:`DynamicPlant.step`:

1. the commands go through :class:`sim.actuators.WheelModules` — the very code the kinematic plant
   uses — which rejects non-finite values, clamps and counts out-of-range ones, runs each module's
   watchdog and ENABLE, and shapes the set-points (steering lag and rate limit, drive lag and
   acceleration limit; a stopped module holds its angle and brakes its set-point at the limit);
2. the shaped set-points become the servo inputs, held over the step: the steering servo gets the
   angle plus ``kd/kp`` times the set-point's rate over the step (so its damping acts on the error
   rate, and a ramp is tracked without a lag), the drive the set-point speed over the wheel radius;
3. MuJoCo advances ``ceil(dt / SimParams.dynamic_timestep_s)`` fixed steps in one call (the model:
   :mod:`sim.dyn_model`);
4. everything in the state is read from the engine's positions and velocities: the pose and the
   body twist (body frame) of the chassis' control centre, the steering angles of the steering
   joints, the wheel speeds as ω·r of the drive joints, and per wheel the velocity of the fork's
   point at the contact (straight below the axle): its component across the wheel's heading is the
   **lateral slip**, along it minus ω·r the **longitudinal slip** (:attr:`PlantState.longitudinal_slip`);
5. with an occupancy map, the footprint at the engine's pose is tested as in the kinematic plant
   (:func:`sim.collision.footprint_collision`).

Deterministic: no clock, no randomness, no I/O; the same inputs give bit-identical states (MuJoCo
runs single-threaded here). What it does not model: suspension (the chassis is rigid on four
contacts, the load split among them follows from the contact softness), tyre compliance beyond
MuJoCo's soft-contact creep (no Pacejka curve: below the friction limit a tyre grips, above it it
slides), rolling resistance, torsional scrub of a tyre turned at standstill, motor electrics and
steering-torque limits, and uneven ground.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from bridge.errors import ConfigError
from bridge.model.se2 import wrap_angle
from bridge.model.vehicle import Vehicle
from sim.actuators import WheelCommand
from sim.collision import CollisionResult, footprint_collision
from sim.dyn_model import build_mjcf
from sim.params import SimParams
from sim.plant import PlantState, wheel_modules

if TYPE_CHECKING:
    from bridge.model.maps import OccupancyMap

log = logging.getLogger(__name__)

__all__ = ["DynamicPlant", "import_mujoco"]

#: s of simulated settling at construction: the chassis sinks into its soft contacts and comes to rest.
SETTLE_S = 1.0


def import_mujoco() -> Any:
    """The ``mujoco`` module, or one clear line saying how to get it.

    :raises ConfigError: mujoco is not installed.
    """
    try:
        import mujoco  # type: ignore[import-untyped]  # (no stubs; pyproject's override list is not this file's)
    except ImportError:
        raise ConfigError("the dynamic plant needs MuJoCo: pip install mujoco (or use --plant kinematic)") from None
    return mujoco


def _yaw_of(q: np.ndarray) -> float:
    """rad, the yaw (about world z) of the unit quaternion (w, x, y, z)."""
    w, x, y, z = q.tolist()
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


class DynamicPlant:
    """The vehicle as a MuJoCo rigid-body model; advance it with :meth:`step`. Deterministic, no I/O.

    :param vehicle: geometry, limits and the ``[dynamics]`` table (mass, inertia, friction, gains).
    :param params: lags, watchdog and ``dynamic_timestep_s`` (:class:`SimParams`).
    :param pose: initial (x, y, yaw) in m, m, rad.
    :param grid: occupancy map for collision reporting, or None (no collision check).
    :raises ConfigError: mujoco missing, or a ``[dynamics]`` table the model cannot be built from.
    """

    def __init__(
        self,
        vehicle: Vehicle,
        params: SimParams | None = None,
        *,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        grid: OccupancyMap | None = None,
    ) -> None:
        mj = import_mujoco()
        self._mj = mj
        self.vehicle = vehicle
        self.params = params or SimParams()
        p = self.params
        self.steer_tau = vehicle.steer_time_constant if p.steer_time_constant_s is None else p.steer_time_constant_s
        self.drive_tau = vehicle.drive_time_constant if p.drive_time_constant_s is None else p.drive_time_constant_s
        self.grid = grid
        self._n = n = vehicle.n_wheels
        self._r = vehicle.wheel_radius
        self._footprint = np.array(vehicle.footprint, dtype=float)
        #: the wheel modules' command handling (the same code as :class:`sim.plant.Plant`'s)
        self.modules = wheel_modules(vehicle, p, self.steer_tau, self.drive_tau)
        #: the MJCF text the engine runs (:func:`sim.dyn_model.build_mjcf`)
        self.mjcf = build_mjcf(vehicle, p.dynamic_timestep_s)
        self.model = mj.MjModel.from_xml_string(self.mjcf)
        self.data = mj.MjData(self.model)
        m = self.model
        names = vehicle.wheel_names

        def joint(name: str) -> tuple[int, int]:
            jid = mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, name)
            return int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid])

        self._steer_q = np.array([joint(f"steer_{w}")[0] for w in names])
        self._drive_v = np.array([joint(f"drive_{w}")[1] for w in names])
        self._steer_act = np.array([mj.mj_name2id(m, mj.mjtObj.mjOBJ_ACTUATOR, f"steer_{w}") for w in names])
        self._drive_act = np.array([mj.mj_name2id(m, mj.mjtObj.mjOBJ_ACTUATOR, f"drive_{w}") for w in names])
        self._ff = vehicle.dynamics.steer_kd_nms_per_rad / vehicle.dynamics.steer_kp_nm_per_rad
        # body-frame contact points below the axles, relative to the control centre (z: wheel centre)
        self._contact = np.column_stack([vehicle.positions, np.full(n, -self._r)])
        self.mj_steps = 0  #: MuJoCo steps run (for throughput figures)
        self._t = 0.0
        self._rest = self._settle()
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

    def _settle(self) -> tuple[np.ndarray, np.ndarray]:
        """Let the vehicle, at the origin with its wheels at rest, sink into its contacts and stop.

        Returns the rested positions and the solver's warm start: every reset starts from them (moved
        to the new pose), so a reset vehicle does not drop onto the ground, and two resets to the
        same pose start bit-identically.
        """
        mj, m, d = self._mj, self.model, self.data
        mj.mj_resetData(m, d)
        d.ctrl[self._steer_act] = self.modules.steer
        d.ctrl[self._drive_act] = 0.0
        mj.mj_step(m, d, nstep=max(1, round(SETTLE_S / m.opt.timestep)))
        return d.qpos.copy(), d.qacc_warmstart.copy()

    def _reset_state(self, x: float, y: float, yaw: float) -> None:
        for v, name in ((x, "x"), (y, "y"), (yaw, "yaw")):
            if not math.isfinite(v):
                raise ValueError(f"pose {name} must be finite, got {v!r}")
        mj, m, d = self._mj, self.model, self.data
        self.modules.reset()
        qpos, warm = self._rest
        mj.mj_resetData(m, d)
        d.qpos[:] = qpos
        yaw = float(wrap_angle(yaw))
        turn = yaw - _yaw_of(qpos[3:7])
        d.qpos[0:2] = (x, y)
        d.qpos[3:7] = _quat_mul(np.array([math.cos(turn / 2), 0.0, 0.0, math.sin(turn / 2)]), qpos[3:7])
        d.qacc_warmstart[:] = warm
        d.ctrl[self._steer_act] = self.modules.steer
        d.ctrl[self._drive_act] = 0.0
        mj.mj_forward(m, d)
        self._collision_events = 0
        hit = self._collide(x, y, yaw)
        if hit is not None and hit.collision:
            self._collision_events = 1
        self._state = self._measure([False] * self._n, [True] * self._n, hit, pose=(float(x), float(y), yaw))

    def reset(self, x: float, y: float, yaw: float) -> PlantState:
        """Teleport to the pose, at rest on the ground with the wheels at 0, and no command held.

        The simulated time and the invalid-command counts carry on; collision events restart from 0.
        """
        self._reset_state(x, y, yaw)
        return self._state

    def _collide(self, x: float, y: float, yaw: float) -> CollisionResult | None:
        if self.grid is None:
            return None
        return footprint_collision(self.grid, self._footprint, x, y, yaw)

    def _pose(self) -> tuple[float, float, float]:
        """(x, y, yaw) of the control centre from the engine; yaw in [−π, π)."""
        qpos = self.data.qpos
        yaw = _yaw_of(qpos[3:7])
        if yaw >= math.pi:
            yaw = -math.pi
        return float(qpos[0]), float(qpos[1]), yaw

    def _measure(
        self,
        enabled: Sequence[bool],
        timed_out: Sequence[bool],
        hit: CollisionResult | None,
        pose: tuple[float, float, float] | None = None,
    ) -> PlantState:
        """The state read from the engine (positions and velocities after the last MuJoCo step).

        Scalar arithmetic for the chassis and one vector pass over the wheels: this runs every
        physics tick, and numpy's per-call overhead on 3-vectors cost more than the MuJoCo steps.
        """
        d = self.data
        qpos, qvel = d.qpos, d.qvel
        w, qx, qy, qz = qpos[3:7].tolist()
        # chassis rotation (body → world) from the quaternion, row by row
        r00, r01 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - w * qz)
        r10, r11 = 2 * (qx * qy + w * qz), 1 - 2 * (qx * qx + qz * qz)
        r20, r21, r22 = 2 * (qx * qz - w * qy), 2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy)
        x, y, yaw = self._pose() if pose is None else pose
        # free joint: linear velocity of the body origin in the world frame, angular in the body frame
        ux, uy, uz, ox, oy, oz = qvel[0:6].tolist()
        bx = r00 * ux + r10 * uy + r20 * uz  # the origin's velocity in the body frame (Rᵀ v)
        by = r01 * ux + r11 * uy + r21 * uz
        c, s = math.cos(yaw), math.sin(yaw)
        # horizontal body twist: the control centre's velocity in the yaw-only frame; yaw rate about world z
        vx = c * ux + s * uy
        vy = -s * ux + c * uy
        wz = r20 * ox + r21 * oy + r22 * oz
        steer = qpos[self._steer_q]
        speed = qvel[self._drive_v] * self._r
        # the fork's point at each contact (no spin: the drive joint is below it), body frame: v + ω × p
        px, py, pz = self._contact[:, 0], self._contact[:, 1], self._contact[:, 2]
        cvx = bx + (oy * pz - oz * py)
        cvy = by + (oz * px - ox * pz)
        cs, sn = np.cos(steer), np.sin(steer)
        along = cs * cvx + sn * cvy
        lat = (-sn * cvx + cs * cvy).tolist()
        return PlantState(
            t=self._t,
            x=x,
            y=y,
            yaw=yaw,
            vx=vx,
            vy=vy,
            wz=wz,
            steer=tuple(steer.tolist()),
            speed=tuple(speed.tolist()),
            lateral_slip=tuple(lat),
            max_lateral_slip=max(abs(v) for v in lat),
            enabled=tuple(bool(e) for e in enabled),
            timed_out=tuple(bool(e) for e in timed_out),
            invalid_commands=tuple(self.modules.invalid),
            collision=bool(hit is not None and hit.collision),
            collision_cells=hit.cells if hit is not None else 0,
            collision_events=self._collision_events,
            longitudinal_slip=tuple((along - speed).tolist()),
        )

    # ---- stepping ----------------------------------------------------------------------------

    def step(self, dt: float, commands: Sequence[WheelCommand | None] | None = None) -> PlantState:
        """Advance the plant by ``dt`` seconds (``ceil(dt / dynamic_timestep_s)`` equal MuJoCo steps).

        :param dt: s, > 0.
        :param commands: per wheel a new command received at the start of the step, or ``None``
            (nothing new); ``None`` for the whole argument: nothing new for any wheel.
        :raises ValueError: ``dt`` not positive and finite, or the wrong number of commands.
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        mods = self.modules
        mods.accept_all(commands, self._t)
        steer0 = mods.steer.copy()
        enabled, timed_out = mods.advance(self._t, dt)
        m, d = self.model, self.data
        d.ctrl[self._steer_act] = mods.steer + self._ff * (mods.steer - steer0) / dt
        d.ctrl[self._drive_act] = mods.speed / self._r
        nominal = self.params.dynamic_timestep_s
        nstep = max(1, math.ceil(dt / nominal - 1e-9))
        h = dt / nstep
        if m.opt.timestep != h:
            m.opt.timestep = h
        self._mj.mj_step(m, d, nstep=nstep)
        self.mj_steps += nstep
        self._t += dt
        pose = self._pose()
        hit = self._collide(*pose)
        if hit is not None and hit.collision and not self._state.collision:
            self._collision_events += 1
        self._state = self._measure(enabled, timed_out, hit, pose)
        return self._state
