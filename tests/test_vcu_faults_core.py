"""VCU core under faults: restart from the measured angles, twists issued before the start, the
persisted E-stop latch, foreign senders on the VCU's own IDs, wheels that do not follow their
commands, and limits that count from when a frame actually left (not from its step)."""

from __future__ import annotations

import math

import can
import pytest

from bridge.can.codec import VCU_STATUS, WHEEL_CMD, WHEEL_FB, WHEELS, CanCodec
from bridge.model.vehicle import load_vehicle
from sim.bus_check import LimitChecker
from vcu.core import (
    CommandInput,
    EstopRequest,
    FeedbackInput,
    Mode,
    RxFrame,
    StepOutput,
    TwistCommand,
    VcuConfig,
    VcuCore,
)

DT = 0.02
VEHICLE = load_vehicle("baggage_carrier")
STEP_A = 120  # raw 0.01° per 20 ms at 60 °/s
STEP_V = 50  # raw 0.001 m/s per 20 ms at 2.5 m/s²


class LagPlant:
    """Ideal wheel modules: each follows its last WHEEL_CMD through first-order lags with the
    vehicle's time constants, and reports it in WHEEL_FB (its own codec: own counters)."""

    def __init__(self, angle_deg: float = 0.0) -> None:
        self.codec = CanCodec()
        self.angle = dict.fromkeys(WHEELS, angle_deg)
        self.speed = dict.fromkeys(WHEELS, 0.0)
        self.cmd: dict[str, tuple[float, float]] = {}
        self.frozen: set[str] = set()  # wheels that no longer move (a hijacked or broken module)
        self._ids = {self.codec.message_id(WHEEL_CMD[w]): w for w in WHEELS}

    def take(self, frames: tuple[can.Message, ...]) -> None:
        for m in frames:
            w = self._ids.get(m.arbitration_id)
            if w is not None:
                sig = self.codec.decode(m)
                self.cmd[w] = (float(sig["STEER_ANGLE"]), float(sig["WHEEL_SPEED"]))

    def advance(self, dt: float) -> list[can.Message]:
        ka = 1.0 - math.exp(-dt / VEHICLE.steer_time_constant)
        ks = 1.0 - math.exp(-dt / VEHICLE.drive_time_constant)
        out = []
        for w in WHEELS:
            if w in self.cmd and w not in self.frozen:
                a, v = self.cmd[w]
                self.angle[w] += (a - self.angle[w]) * ka
                self.speed[w] += (v - self.speed[w]) * ks
            out.append(self.codec.encode(
                WHEEL_FB[w], {"STEER_ANGLE": round(self.angle[w], 2), "WHEEL_SPEED": round(self.speed[w], 3),
                              "FAULT": "NONE"}))
        return out


class Loop:
    """A VCU core and the lag plant in lockstep; every frame the VCU sends goes to a limit checker."""

    def __init__(self, plant: LagPlant | None = None, *, start_t: float | None = 0.0, **config: object) -> None:
        self.core = VcuCore(VEHICLE, VcuConfig(**config), start_t=start_t)  # type: ignore[arg-type]
        self.plant = plant
        self.t = 0.0
        self.checker = LimitChecker("baggage_carrier")
        self.extra: list[can.Message] = []
        self.tx_times: dict[str, float] = {}

    def step(self, twist: tuple[float, float, float] | None = None, *, sent_t: float | None = None,
             estops: tuple[EstopRequest, ...] = ()) -> StepOutput:
        self.t = round(self.t + DT, 9)
        frames = [RxFrame(m, self.t) for m in (self.plant.advance(DT) if self.plant else [])]
        frames += [RxFrame(m, self.t) for m in self.extra]
        self.extra = []
        twists = () if twist is None else (TwistCommand(*twist, self.t, False, sent_t),)
        out = self.core.step(CommandInput(twists=twists, estops=estops),
                             FeedbackInput(frames=tuple(frames), tx_times=self.tx_times), self.t)
        self.tx_times = {}
        for m in out.frames:
            self.checker.add(m)
        if self.plant:
            self.plant.take(out.frames)
        return out

    def run(self, twist: tuple[float, float, float] | None, seconds: float) -> list[StepOutput]:
        return [self.step(twist) for _ in range(round(seconds / DT))]

    def clear(self) -> StepOutput:
        return self.step(estops=(EstopRequest(False, self.t + DT),))


def wheel_frames(out: StepOutput) -> list[can.Message]:
    ids = {CanCodec().message_id(WHEEL_CMD[w]) for w in WHEELS}
    return [m for m in out.frames if m.arbitration_id in ids]


def status_signals(out: StepOutput) -> dict[str, object]:
    codec = CanCodec()
    (msg,) = [m for m in out.frames if m.arbitration_id == codec.message_id(VCU_STATUS)]
    return dict(codec.decode(msg).signals)


# ---- start-up ------------------------------------------------------------------------------------


def test_a_restarted_vcu_waits_for_feedback_then_starts_from_the_measured_angles() -> None:
    plant = LagPlant(angle_deg=46.7)  # killed mid-crab: the wheels stand at 46.7°
    loop = Loop(plant)
    first = loop.step((1.0, 0.6, 0.0))  # every wheel reported, a fresh twist: the first frames start there
    assert len(wheel_frames(first)) == 4 and status_signals(first)["MODE"] == "ACTIVE"
    # the take-over frame: the measured angles at rest, even though a command is there already
    assert [(w.steer, w.speed) for w in first.status.wheels] == [(pytest.approx(math.radians(46.7)), 0.0)] * 4
    # then a crab command: from 46.7° at the rate limit, never through 0°
    outs = loop.run((1.0, 0.6, 0.0), 1.0)
    angles = [math.degrees(w.steer) for o in outs for w in o.status.wheels]
    target = math.degrees(math.atan2(0.6, 1.0))
    assert min(angles) >= target - 0.01 and outs[-1].status.mode is Mode.ACTIVE
    assert abs(math.degrees(outs[-1].status.wheels[0].steer) - target) < 0.01
    assert loop.checker.report().ok, loop.checker.report().summary()


def test_without_feedback_the_first_wheel_frames_wait_for_the_startup_bound() -> None:
    loop = Loop(None, startup_feedback_wait_s=0.5)
    outs = loop.run((0.5, 0.0, 0.0), 1.0)
    first = next(i for i, o in enumerate(outs) if wheel_frames(o))
    assert (first + 1) * DT == pytest.approx(0.5, abs=DT + 1e-9)  # the 0.5 s wait, to one cycle
    assert all(status_signals(o)["MODE"] in ("INIT", "ACTIVE") for o in outs)  # the heartbeat went on
    assert [w.steer_raw for w in outs[first].status.wheels] == [0] * 4


def test_only_twists_issued_after_the_start_are_obeyed() -> None:
    loop = Loop(LagPlant(), start_t=1.0, startup_feedback_wait_s=0.0)
    loop.t = 1.0
    # a twist published before this VCU started and delivered after it: not obeyed
    outs = [loop.step((1.0, 0.0, 0.0), sent_t=0.99) for _ in range(10)]
    assert all(o.status.mode is Mode.INIT and all(w.speed == 0.0 for w in o.status.wheels) for o in outs)
    assert loop.step((1.0, 0.0, 0.0), sent_t=loop.t + DT).status.mode is Mode.ACTIVE


def test_an_estop_latched_at_start_holds_until_an_explicit_clear() -> None:
    core = VcuCore(VEHICLE, VcuConfig(startup_feedback_wait_s=0.0), estop_latched=True, start_t=0.0)
    assert core.estop_latched
    t = 0.0
    for _ in range(50):
        t += DT
        out = core.step(CommandInput(twists=(TwistCommand(1.0, 0.0, 0.0, t),)), None, t)
        assert out.status.mode is Mode.ESTOP and all(w.speed == 0.0 for w in out.status.wheels)
    t += DT
    out = core.step(CommandInput(estops=(EstopRequest(False, t),)), None, t)
    assert out.status.mode is Mode.INIT and not core.estop_latched
    t += DT
    assert core.step(CommandInput(twists=(TwistCommand(1.0, 0.0, 0.0, t),)), None, t).status.mode is Mode.ACTIVE


# ---- foreign senders -----------------------------------------------------------------------------


def test_a_frame_on_the_vcus_own_ids_from_another_sender_latches_a_fault() -> None:
    loop = Loop(LagPlant())
    loop.run((1.0, 0.0, 0.0), 1.0)
    spoofer = CanCodec()
    spoof = spoofer.encode("WHEEL_CMD_FL", {"STEER_ANGLE": 75.0, "WHEEL_SPEED": 2.5, "ENABLE": 1})
    spoof.is_rx = False  # SocketCAN marks a frame of any socket on this host so: it is still foreign
    assert loop.step((1.0, 0.0, 0.0)).status.mode is Mode.ACTIVE
    loop.extra = [spoof]
    out = loop.step((1.0, 0.0, 0.0))
    assert out.status.mode is Mode.FAULT and out.status.faults["foreign_cmd"]
    assert status_signals(out)["FAULT_FOREIGN_CMD"] == 1 and status_signals(out)["MODE"] == "FAULT"
    assert loop.core.counters["foreign_frames"] == 1
    outs = loop.run((1.0, 0.0, 0.0), 1.0)  # the spoofer stopped; the fault holds, the wheels ramp down
    assert all(o.status.mode is Mode.FAULT for o in outs) and all(w.speed == 0.0 for w in outs[-1].status.wheels)
    # a clear within foreign_quiet_s of a foreign frame keeps the fault
    loop.extra = [spoofer.encode("VCU_STATUS", dict(status_signals(out)))]
    loop.step((1.0, 0.0, 0.0))
    assert loop.clear().status.mode is Mode.FAULT
    loop.run(None, 1.0)
    assert loop.clear().status.mode is Mode.INIT  # quiet for 1 s: the clear resets it
    assert loop.step((1.0, 0.0, 0.0)).status.mode is Mode.ACTIVE
    assert loop.checker.report().ok, loop.checker.report().summary()


# ---- feedback mismatch ---------------------------------------------------------------------------


def test_wheels_that_follow_their_commands_never_raise_a_mismatch() -> None:
    loop = Loop(LagPlant())
    for twist in [(1.0, 0.0, 0.0), (1.0, 0.6, 0.25), (0.0, 0.0, 0.5), (-1.5, 0.3, -0.2), (0.0, 0.0, 0.0)]:
        outs = loop.run(twist, 2.0)
        assert all(not o.status.faults["fb_mismatch"] for o in outs), twist
    assert loop.core.latched_faults == frozenset()


def test_a_wheel_that_stops_following_latches_a_mismatch_after_the_bound() -> None:
    plant = LagPlant()
    loop = Loop(plant, mismatch_time_s=0.5)
    loop.run((1.0, 0.0, 0.0), 2.0)
    plant.frozen.add("FL")
    plant.speed["FL"] = 0.0  # its drive stalls (and it reports so)
    outs = loop.run((1.0, 0.0, 0.0), 1.0)
    first = next(i for i, o in enumerate(outs) if o.status.mode is Mode.FAULT)
    assert 0.5 <= (first + 1) * DT <= 0.5 + 2 * DT and outs[first].status.faults["fb_mismatch"]
    assert status_signals(outs[first])["FAULT_FB_MISMATCH"] == 1
    plant.frozen.clear()
    loop.run(None, 1.0)
    assert loop.clear().status.mode is Mode.INIT and loop.core.latched_faults == frozenset()


# ---- limits on the bus clock ---------------------------------------------------------------------


@pytest.mark.parametrize("late_s", [0.0, 0.010, 0.018])
def test_the_limits_count_from_when_the_last_frame_actually_left(late_s: float) -> None:
    loop = Loop(None, startup_feedback_wait_s=0.0)
    loop.step((0.0, 1.0, 0.0))
    out = loop.step((0.0, 1.0, 0.0))
    before = [(w.steer_raw, w.speed_raw) for w in out.status.wheels]
    # the last frames left late_s after their step (a preempted send): the next frame follows
    # them DT − late_s later on the bus, so it may only change that much
    loop.tx_times = {WHEEL_CMD[w]: loop.t + late_s for w in WHEELS}
    after = [(w.steer_raw, w.speed_raw) for w in loop.step((0.0, 1.0, 0.0)).status.wheels]
    gap = DT - late_s
    for (a0, v0), (a1, v1) in zip(before, after, strict=True):
        assert abs(a1 - a0) <= math.floor(STEP_A * gap / DT + 1e-9)
        assert abs(v1 - v0) <= math.floor(STEP_V * gap / DT + 1e-9)
    allowed = math.floor(STEP_A * gap / DT + 1e-9)
    assert any(abs(a1 - a0) == allowed for (a0, _), (a1, _) in zip(before, after, strict=True))  # and uses it
