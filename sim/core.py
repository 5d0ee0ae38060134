"""The whole simulator minus I/O: plant + wheel modules' CAN side on a fixed physics clock (:class:`SimCore`).

Feed frames with ``receive(msg, now)``, advance with ``step(now)``: the real-time shell
(:mod:`sim.node`) calls it from its loop, the lockstep runner (:mod:`sim.closed_loop`) with
simulated time and ``can.Message`` objects straight from the VCU core (no bus). Physics ticks at
:attr:`SimParams.physics_period_s` (100 Hz); feedback frames and the pose at the DBC's feedback
cycle (50 Hz).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from bridge.can.codec import CanCodec
from bridge.model.vehicle import Vehicle
from sim.actuators import WheelCommand
from sim.params import SimParams
from sim.plant import Plant, PlantState
from sim.wheel_can import WheelCanAdapter

if TYPE_CHECKING:
    import can

    from bridge.model.maps import OccupancyMap
    from sim.dynamics import DynamicPlant

log = logging.getLogger(__name__)

__all__ = ["SimCore", "SimOutput", "make_plant"]


def make_plant(
    vehicle: Vehicle,
    params: SimParams,
    *,
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    grid: OccupancyMap | None = None,
) -> Plant | DynamicPlant:
    """The plant :attr:`SimParams.plant` names (the dynamic one imports MuJoCo only when asked for).

    :raises ConfigError: ``plant="dynamic"`` without mujoco installed (one line: pip install mujoco).
    """
    if params.plant == "dynamic":
        from sim.dynamics import DynamicPlant

        return DynamicPlant(vehicle, params, pose=pose, grid=grid)
    return Plant(vehicle, params, pose=pose, grid=grid)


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
        self.plant = make_plant(vehicle, self.params, pose=pose, grid=grid)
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
