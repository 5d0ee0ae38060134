"""The VCU's supervisor: which mode the cycle runs in, from E-stops, feedback and latched faults.

:class:`Supervisor` is the safety state of :class:`vcu.core.VcuCore`, pure like the core (every
call gets the time): the E-stop latch, the feedback checks of every received frame (CRC, COUNTER,
freshness through a :class:`~bridge.can.codec.FrameReceiver`), the two faults that latch until an
operator's E-stop clear (a foreign sender on the VCU's IDs, a wheel that does not follow its
commands) and the moment after which a twist may be obeyed again (start, clear, recovery).
The mode order is ESTOP > FAULT > INIT > TIMEOUT > ACTIVE (see ``vcu/__init__.py`` for why).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

from bridge.can.codec import (
    ESTOP,
    CanCodec,
    ChecksumError,
    CodecError,
    CounterError,
    FrameReceiver,
)
from bridge.model.vehicle import Vehicle
from vcu.config import VcuConfig
from vcu.interface import WHEEL_FAULTS_STOPPING, EstopRequest, Mode, RxFrame, TwistCommand

__all__ = ["FeedbackHealth", "Supervisor"]

log = logging.getLogger(__name__)

#: (stale, invalid, stopping wheel fault) over the wheels whose feedback was ever seen
FeedbackHealth = tuple[bool, bool, bool]


class Supervisor:
    """E-stop latch, feedback and latched faults, and the mode of each cycle.

    :param vehicle: the vehicle (its actuator lags predict what a healthy wheel measures).
    :param config: the core's tunables.
    :param codec: the DBC codec (message names and IDs).
    :param counters: the core's counter dict, updated in place (``estop_*``, ``foreign_frames``).
    :param fb_names: WHEEL_FB message names in vehicle order.
    :param own_ids: the IDs only this VCU may send.
    :param estop_latched: start with the E-stop latched.
    """

    def __init__(
        self,
        vehicle: Vehicle,
        config: VcuConfig,
        codec: CanCodec,
        counters: dict[str, int],
        *,
        fb_names: tuple[str, ...],
        own_ids: frozenset[int],
        estop_latched: bool = False,
    ) -> None:
        self.vehicle = vehicle
        self.config = config
        self.codec = codec
        self._n = counters
        self._names = vehicle.wheel_names
        self._fb_names = fb_names
        self._own_ids = own_ids
        self.receiver = FrameReceiver(codec, [*fb_names, ESTOP])
        self._estop_id = codec.message_id(ESTOP)
        self.estop = bool(estop_latched)
        self.fault = False
        self.latched: set[str] = set()  #: LATCHED_FAULTS in force
        self._foreign_last = -math.inf  #: receive time of the last foreign frame
        #: twists issued at or before this are not obeyed (start, E-stop clear, fault recovery)
        self.release_t = -math.inf
        #: per wheel: the commanded angle (deg) and speed (m/s) through the actuator lags
        self._predicted: list[tuple[float, float]] | None = None
        self._predicted_t = 0.0
        self._mismatch_since: list[float | None] = [None] * len(self._names)

    # ---- received frames and E-stops -----------------------------------------------------------

    def receive_frames(self, frames: tuple[RxFrame, ...], faults: dict[str, bool]) -> list[EstopRequest]:
        """Check every frame; bad ones are counted and dropped. Returns the E-stop requests.

        ESTOP frames: ENGAGE is honoured even with a bad COUNTER (a repeated or replayed stop can
        only stop the robot). CLEAR only in sequence on a live stream: with a good COUNTER *and*
        after another valid ESTOP frame within the stream's timeout — the receiver accepts any
        COUNTER as the first frame after silence, so a lone replayed CLEAR would pass the counter
        check alone. (A sender repeats its request every 100 ms, DBC; its second CLEAR clears.)
        A bad CRC means the REQUEST bits cannot be trusted at all: dropped.
        """
        estops: list[EstopRequest] = []
        estop_id = self._estop_id
        for rx in frames:
            if rx.msg.arbitration_id in self._own_ids and not rx.msg.is_extended_id:
                # the VCU's bus never delivers its own frames (no receive_own_messages), so every
                # one here is foreign; python-can's is_rx cannot tell (SocketCAN marks frames of
                # any socket on this host is_rx=False)
                self._foreign(rx, faults)
                continue
            live = rx.msg.arbitration_id == estop_id and not self.receiver.stale(ESTOP, rx.t)
            try:
                frame = self.receiver.receive(rx.msg, rx.t)
            except CounterError as exc:
                if exc.message == ESTOP:
                    if exc.frame["REQUEST"] == "ENGAGE":
                        estops.append(EstopRequest(True, rx.t, "CAN (counter error)"))
                    else:
                        self._n["estop_ignored"] += 1
                else:
                    faults["fb_counter"] = True
                continue
            except ChecksumError as exc:
                if exc.message in self._fb_names:
                    faults["fb_crc"] = True
                continue
            except CodecError:
                continue  # unknown ID, DLC, range: counted by the receiver
            if frame is None or frame.name != ESTOP:
                continue
            request = frame["REQUEST"]
            if request == "ENGAGE" or (request == "CLEAR" and live):
                estops.append(EstopRequest(request == "ENGAGE", rx.t, "CAN"))
            else:
                self._n["estop_ignored"] += 1  # NONE is invalid by the DBC; a lone CLEAR, see above
        return estops

    def _foreign(self, rx: RxFrame, faults: dict[str, bool]) -> None:
        """A frame on our own IDs that we did not send: a second VCU or a spoofer. Like a production
        safety layer's relay-malfunction check, the bus is then not ours alone: latch a FAULT (the
        wheel modules may be obeying the other sender)."""
        self._n["foreign_frames"] += 1
        self._foreign_last = rx.t
        faults["foreign_cmd"] = True
        if "foreign_cmd" not in self.latched:
            name = self.codec.message_name(rx.msg.arbitration_id)
            log.error("foreign sender: a %s frame this VCU did not send (a second VCU or a spoofer on the bus); "
                      "FAULT until the bus is quiet for %g s and an E-stop clear", name, self.config.foreign_quiet_s)
            self.latched.add("foreign_cmd")

    def apply_estop(self, req: EstopRequest) -> None:
        """Latch or clear the E-stop; a clear is also the operator's reset of the latched faults."""
        if req.engage:
            self._n["estop_engaged"] += 1
            if not self.estop:
                log.warning("E-stop engaged (%s)", req.source)
            self.estop = True
            return
        self._n["estop_cleared"] += 1
        released = False
        if self.estop:
            log.warning("E-stop cleared (%s); waiting for a fresh command", req.source)
            self.estop = False
            released = True
        if self.latched:  # the clear is also the operator's fault reset
            if "foreign_cmd" in self.latched and req.t - self._foreign_last < self.config.foreign_quiet_s:
                log.warning("clear (%s): a foreign sender was on the VCU's IDs %.2f s ago; fault kept",
                            req.source, req.t - self._foreign_last)
                self.latched.discard("fb_mismatch")
            else:
                log.warning("clear (%s): latched faults %s reset; waiting for a fresh command",
                            req.source, sorted(self.latched))
                self.latched.clear()
                self._mismatch_since = [None] * len(self._names)
            released = True
        if released:
            self.release_t = req.t

    # ---- feedback ------------------------------------------------------------------------------

    def feedback_health(self, t: float) -> FeedbackHealth:
        """(stale, invalid, stopping wheel fault) over the wheels whose feedback was ever seen.

        A wheel never heard from counts as none of these: before the first feedback frame (or
        with no wheel modules at all) the VCU runs; losing feedback it had is what is a fault.
        """
        stale = invalid = wheel_fault = False
        rx = self.receiver
        for name in self._fb_names:
            latest = rx.latest(name)
            if latest is None:
                continue
            is_stale = rx.stale(name, t)
            stale = stale or is_stale
            invalid = invalid or not rx.valid(name, t)
            if not is_stale and latest["FAULT"] in WHEEL_FAULTS_STOPPING:
                wheel_fault = True
        if not self.config.expect_feedback:
            stale = False
        return stale, invalid, wheel_fault

    def check_mismatch(self, t: float, commanded: Sequence[tuple[float, float]], started: bool) -> None:
        """Latch ``fb_mismatch`` when a wheel's valid feedback disagrees with its lagged command.

        :param commanded: per wheel, the last sent angle (deg) and speed (m/s).
        :param started: wheel frames go out (the start-up wait is over).
        """
        if not (self.config.expect_feedback and started):
            return
        cmd = list(commanded)
        if self._predicted is None:
            self._predicted, self._predicted_t = cmd, t
            return
        dt = max(0.0, t - self._predicted_t)
        self._predicted_t = t
        ka = 1.0 - math.exp(-dt / max(self.vehicle.steer_time_constant, 1e-6))
        ks = 1.0 - math.exp(-dt / max(self.vehicle.drive_time_constant, 1e-6))
        self._predicted = [(pa + (ca - pa) * ka, ps + (cs - ps) * ks)
                           for (pa, ps), (ca, cs) in zip(self._predicted, cmd, strict=True)]
        cfg = self.config
        for i, name in enumerate(self._fb_names):
            if not self.receiver.valid(name, t):
                self._mismatch_since[i] = None
                continue
            latest = self.receiver.latest(name)
            assert latest is not None
            pa, ps = self._predicted[i]
            bad = (abs(float(latest["STEER_ANGLE"]) - pa) > cfg.mismatch_steer_deg
                   or abs(float(latest["WHEEL_SPEED"]) - ps) > cfg.mismatch_speed_mps + 0.1 * abs(ps))
            if not bad:
                self._mismatch_since[i] = None
                continue
            since = self._mismatch_since[i]
            if since is None:
                self._mismatch_since[i] = t
            elif t - since >= cfg.mismatch_time_s and "fb_mismatch" not in self.latched:
                log.error("wheel %s does not follow its commands for %.2f s (measured %.1f deg %.3f m/s, "
                          "expected %.1f deg %.3f m/s): FAULT until an E-stop clear", self._names[i], t - since,
                          float(latest["STEER_ANGLE"]), float(latest["WHEEL_SPEED"]), pa, ps)
                self.latched.add("fb_mismatch")

    def update_fault(self, t: float, health: FeedbackHealth) -> None:
        """MODE FAULT while a fault is latched or (expecting feedback) it is invalid or a wheel is
        faulty; on recovery only twists issued from now on are obeyed."""
        fb_stale, fb_invalid, wheel_fault = health
        fault = bool(self.latched) or (self.config.expect_feedback and (fb_invalid or wheel_fault))
        if self.fault and not fault:
            self.release_t = t  # recovered: obey only twists received from now on
            log.info("feedback fault cleared; waiting for a fresh command")
        elif fault and not self.fault:
            log.warning("fault: stopping (stale=%s invalid=%s wheel=%s latched=%s)", fb_stale, fb_invalid,
                        wheel_fault, sorted(self.latched))
        self.fault = fault

    # ---- mode ----------------------------------------------------------------------------------

    def mode(self, t: float, last_twist: TwistCommand | None) -> Mode:
        """ESTOP > FAULT > INIT (no twist issued since the last release) > TIMEOUT > ACTIVE."""
        if self.estop:
            return Mode.ESTOP
        if self.fault:
            return Mode.FAULT
        if last_twist is None or last_twist.issued_t <= self.release_t:
            return Mode.INIT
        if t - last_twist.t > self.config.cmd_timeout_s:
            return Mode.TIMEOUT
        return Mode.ACTIVE
