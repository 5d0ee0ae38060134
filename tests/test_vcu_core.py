"""VCU core: each pipeline stage against closed-form numbers, then random and property runs checked
by the independent :mod:`sim.bus_check` (zero violations of angle, rate, speed, acceleration)."""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Iterable

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.can.codec import ESTOP, VCU_STATUS, WHEEL_FB, WHEELS, CanCodec
from bridge.errors import ConfigError
from bridge.model.messages import Outbox, decode
from bridge.model.vehicle import load_vehicle
from sim.bus_check import LimitChecker
from vcu import stages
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
CARRIER = load_vehicle("baggage_carrier")
STEP_A = 120  # raw 0.01° per 20 ms at 60 °/s
STEP_V = 50  # raw 0.001 m/s per 20 ms at 2.5 m/s²


class Rig:
    """A core on a simulated clock, every frame it sends fed to an exact (lockstep) checker."""

    def __init__(self, vehicle: str = "baggage_carrier", **config: object) -> None:
        self.vehicle = load_vehicle(vehicle)
        # the pipeline tests start at once; the start-up wait for feedback has tests of its own
        config.setdefault("startup_feedback_wait_s", 0.0)
        self.core = VcuCore(self.vehicle, VcuConfig(**config))  # type: ignore[arg-type]
        self.codec = CanCodec()  # a separate codec: the "other nodes" on the bus
        self.checker = LimitChecker(vehicle)
        self.t = 0.0
        self._failed: frozenset[str] = frozenset()
        self.sent: list[can.Message] = []
        self.takeover = self.step()  # the first frame is the take-over frame (at rest): out of the way

    def step(
        self,
        command: CommandInput | None = None,
        *,
        frames: Iterable[can.Message] = (),
        fail: Iterable[str] = (),
        dt: float = DT,
        cyclic: bool = True,
    ) -> StepOutput:
        self.t += dt
        fb = FeedbackInput(tuple(RxFrame(m, self.t) for m in frames), self._failed)
        out = self.core.step(command, fb, self.t, cyclic=cyclic)
        fail = frozenset(fail)
        for m in out.frames:
            if self.codec.message_name(m.arbitration_id) not in fail:
                self.checker.add(m)
                self.sent.append(m)
        self._failed = fail
        return out

    def twist(self, vx: float, vy: float, wz: float, **kw: object) -> StepOutput:
        return self.step(CommandInput(twists=(TwistCommand(vx, vy, wz, self.t + DT),)), **kw)  # type: ignore[arg-type]

    def drive(self, vx: float, vy: float, wz: float, n: int) -> list[StepOutput]:
        return [self.twist(vx, vy, wz) for _ in range(n)]

    def idle(self, n: int, **kw: object) -> list[StepOutput]:
        return [self.step(**kw) for _ in range(n)]  # type: ignore[arg-type]

    def status_frame(self, out: StepOutput) -> dict[str, object]:
        (msg,) = [m for m in out.frames if self.codec.message_name(m.arbitration_id) == VCU_STATUS]
        return dict(self.codec.decode(msg).signals)

    def assert_clean(self) -> None:
        report = self.checker.report()
        assert report.ok, report.summary()


def raw(out: StepOutput) -> list[tuple[int, int]]:
    return [(w.steer_raw, w.speed_raw) for w in out.status.wheels]


def closed_form(vx: float, vy: float, wz: float, vehicle=CARRIER) -> list[tuple[int, int]]:
    """Raw (angle, speed) per wheel for a ±<90° vehicle: atan2 folded into (−90°, 90°] by the flip."""
    out = []
    for w in vehicle.wheels:
        vwx, vwy = vx - wz * w.y, vy + wz * w.x
        a, s = math.atan2(vwy, vwx), math.hypot(vwx, vwy)
        if a > math.pi / 2:
            a, s = a - math.pi, -s
        elif a <= -math.pi / 2:
            a, s = a + math.pi, -s
        out.append((round(math.degrees(a) * 100), round(s * 1000)))
    return out


def close(a: list[tuple[int, int]], b: list[tuple[int, int]], tol: int = 1) -> bool:
    """Equal within ``tol`` raw units; a wheel that should not roll (|v| < 1 mm/s) holds its
    heading, so only its speed is compared."""
    return all(
        abs(x[1] - y[1]) <= tol and (abs(y[1]) < 1 or abs(x[0] - y[0]) <= tol) for x, y in zip(a, b, strict=True)
    )


# ------------------------------------------------------------------------------------------------
# raw limits
# ------------------------------------------------------------------------------------------------


def test_raw_limits_are_exact_whole_steps() -> None:
    lim = stages.RawLimits.from_vehicle(CARRIER, CanCodec())
    assert lim.angle_lo == (-7500,) * 4 and lim.angle_hi == (7500,) * 4 and lim.speed_max == 2500
    # 60 °/s is 59.99999999999999 after deg→rad→deg: still 120 steps of 0.01° in 20 ms, not 119
    assert lim.steer_step(0.02) == STEP_A and lim.speed_step(0.02) == STEP_V
    assert lim.steer_step(0.0199) == 119 and lim.speed_step(0.0) == 0 and lim.steer_step(-1.0) == 0
    bike = stages.RawLimits.from_vehicle(load_vehicle("bicycle"), CanCodec())
    assert bike.angle_lo[2:] == (0, 0) and bike.angle_hi[2:] == (0, 0)  # ±0.001° holds only 0.00°
    narrow = CARRIER.with_steer_limits(math.radians(0.001), math.radians(0.005))
    with pytest.raises(ConfigError, match="holds no angle the DBC can carry"):
        stages.RawLimits.from_vehicle(narrow, CanCodec())


# ------------------------------------------------------------------------------------------------
# 1. validation
# ------------------------------------------------------------------------------------------------


def test_validate_rejects_non_finite_and_absurd_twists() -> None:
    b = stages.CommandBounds.for_vehicle(CARRIER)
    assert (b.speed, b.wheel_speed) == (5.0, 5.0) and b.yaw_rate == pytest.approx(2 * math.pi / 3)
    ok = stages.validate_twist
    assert ok(CARRIER, b, 4.9, 0.0, 0.0) is None  # saturating, not absurd
    assert "not a finite" in ok(CARRIER, b, math.nan, 0.0, 0.0)
    assert "not a finite" in ok(CARRIER, b, 0.0, math.inf, 0.0)
    assert "|v|" in ok(CARRIER, b, 4.0, 3.1, 0.0)
    assert "|wz|" in ok(CARRIER, b, 0.0, 0.0, 2.2)
    # |v| = 4 and wz = 1.5 are each fine, but the front-right wheel would need 5.18 m/s
    assert "wheel would need" in ok(CARRIER, b, 4.0, 0.0, 1.5)


def test_invalid_command_is_flagged_and_the_last_good_one_kept() -> None:
    rig = Rig()
    good = rig.drive(1.0, 0.0, 0.0, 30)[-1]
    assert raw(good) == [(0, 1000)] * 4
    bad = rig.twist(math.nan, 0.0, 0.0)
    assert bad.status.mode is Mode.ACTIVE and raw(bad) == raw(good)
    assert bad.status.faults["cmd_invalid"] and rig.status_frame(bad)["FAULT_CMD_INVALID"] == 1
    assert rig.twist(40.0, 0.0, 0.0).status.faults["cmd_invalid"]  # absurd: rejected too
    again = rig.twist(1.0, 0.0, 0.0)
    assert not again.status.faults["cmd_invalid"] and rig.status_frame(again)["FAULT_CMD_INVALID"] == 0
    # garbage does not feed the watchdog: a stream of it times out like silence
    outs = [rig.twist(math.nan, 0.0, 0.0) for _ in range(16)]
    assert outs[-1].status.mode is Mode.TIMEOUT
    assert rig.core.counters["twists_rejected"] == 18
    rig.assert_clean()


# ------------------------------------------------------------------------------------------------
# 2. watchdog
# ------------------------------------------------------------------------------------------------


def test_watchdog_ramps_to_zero_at_the_accel_limit_and_holds_steering() -> None:
    rig = Rig()
    settled = rig.drive(1.5, 0.0, 0.3, 60)[-1]
    assert settled.status.mode is Mode.ACTIVE and close(raw(settled), closed_form(1.5, 0.0, 0.3))
    last_cmd_t = rig.t
    before = raw(settled)
    outs = rig.idle(60)
    ramp_start = next(i for i, o in enumerate(outs) if raw(o) != before)
    # still obeyed while the command is younger than 0.3 s, then TIMEOUT
    assert outs[ramp_start].status.mode is Mode.TIMEOUT
    age_at_ramp = outs[ramp_start].status.cmd_age_s
    assert age_at_ramp is not None and 0.3 < age_at_ramp <= 0.3 + DT + 1e-9
    assert age_at_ramp == pytest.approx(rig.t - (60 - ramp_start - 1) * DT - last_cmd_t)
    fastest = max(range(4), key=lambda i: abs(before[i][1]))
    prev = before
    for o in outs[ramp_start:]:
        now = raw(o)
        assert [a for a, _ in now] == [a for a, _ in before]  # steering held
        # the fastest wheel changes by exactly a_max·dt per cycle (the last step: what is left)
        assert abs(now[fastest][1] - prev[fastest][1]) in (0, STEP_V) or now[fastest][1] == 0
        prev = now
    stopped = next(i for i, o in enumerate(outs) if all(v == 0 for _, v in raw(o)))
    # stop time: timeout + v_max/a_max, to the cycle
    v0 = abs(before[fastest][1]) / 1000
    assert (stopped - ramp_start + 1) == math.ceil(v0 / 2.5 / DT)
    # common scaling: the twist keeps its shape on the way down (ratios within quantisation)
    mid = raw(outs[ramp_start + 5])
    for i in range(4):
        assert mid[i][1] / mid[fastest][1] == pytest.approx(before[i][1] / before[fastest][1], abs=2e-3)
    assert not outs[stopped].frames[0].data[4] & 1  # ENABLE 0 once stopped
    fresh = rig.twist(1.5, 0.0, 0.3)
    assert fresh.status.mode is Mode.ACTIVE and raw(fresh)[fastest][1] == STEP_V
    rig.assert_clean()


# ------------------------------------------------------------------------------------------------
# 3. E-stop
# ------------------------------------------------------------------------------------------------


def test_estop_over_zenoh_latches_until_an_explicit_clear() -> None:
    rig = Rig()
    rig.drive(2.0, 0.0, 0.0, 50)
    engage = CommandInput(
        twists=(TwistCommand(2.0, 0.0, 0.0, rig.t + DT),), estops=(EstopRequest(True, rig.t + DT),)
    )
    out = rig.step(engage)
    assert out.status.mode is Mode.ESTOP and raw(out) == [(0, 2000 - STEP_V)] * 4
    outs = rig.drive(2.0, 0.0, 0.0, 60)  # commands keep coming: ignored
    assert all(o.status.mode is Mode.ESTOP for o in outs)
    assert raw(outs[38]) == [(0, 0)] * 4 and all(raw(o) == [(0, 0)] * 4 for o in outs[38:])
    # clear: back to INIT; the twist received before the clear is not obeyed
    cleared = rig.step(CommandInput(estops=(EstopRequest(False, rig.t + DT),)))
    assert cleared.status.mode is Mode.INIT and raw(cleared) == [(0, 0)] * 4
    assert rig.status_frame(cleared)["MODE"] == "INIT"
    moving = rig.twist(2.0, 0.0, 0.0)
    assert moving.status.mode is Mode.ACTIVE and raw(moving) == [(0, STEP_V)] * 4
    rig.assert_clean()


def test_estop_over_can_engage_with_bad_counter_honoured_clear_not() -> None:
    rig = Rig()
    other = rig.codec
    rig.drive(1.0, 0.0, 0.0, 30)

    def estop(request: str, counter: int | None = None) -> can.Message:
        return other.encode(ESTOP, {"REQUEST": request}, counter=counter)

    corrupt = estop("ENGAGE")
    corrupt.data[0] ^= 0x01  # flipped bit: CRC fails, the request cannot be trusted
    out = rig.twist(1.0, 0.0, 0.0, frames=[corrupt])
    assert out.status.mode is Mode.ACTIVE and rig.core.counters["rx_checksum"] == 1
    first = estop("ENGAGE", counter=3)
    out = rig.twist(1.0, 0.0, 0.0, frames=[first])
    assert out.status.mode is Mode.ESTOP
    rig.idle(30)
    replayed_clear = estop("CLEAR", counter=3)  # repeated counter: a replay must not release
    out = rig.step(frames=[replayed_clear])
    assert out.status.mode is Mode.ESTOP and rig.core.counters["estop_ignored"] == 1
    rig.step(frames=[estop("CLEAR", counter=4)])
    assert rig.core.mode is Mode.INIT
    rig.drive(1.0, 0.0, 0.0, 3)
    assert rig.core.mode is Mode.ACTIVE
    repeated_engage = estop("ENGAGE", counter=4)  # repeated counter, but a stop is always honoured
    assert rig.twist(1.0, 0.0, 0.0, frames=[repeated_engage]).status.mode is Mode.ESTOP
    # after more than 1 s of silence the stream is stale: a lone CLEAR (any COUNTER passes as a
    # "restart") is not enough, the sender's next one (in sequence) is
    rig.idle(60)
    assert rig.step(frames=[estop("CLEAR", counter=9)]).status.mode is Mode.ESTOP
    assert rig.step(frames=[estop("CLEAR", counter=10)]).status.mode is Mode.INIT
    rig.assert_clean()


# ------------------------------------------------------------------------------------------------
# 4. kinematics, flip, hold heading, steering-limit guard
# ------------------------------------------------------------------------------------------------


def test_steady_twist_matches_closed_form_kinematics() -> None:
    rig = Rig()
    out = rig.drive(1.0, 0.3, 0.2, 80)[-1]
    assert close(raw(out), closed_form(1.0, 0.3, 0.2))
    assert not any(out.status.limits.values())
    status = rig.status_frame(out)
    assert status["MODE"] == "ACTIVE" and status["CMD_AGE"] == 0
    assert not any(v for k, v in status.items() if k.startswith("LIMIT_"))
    rig.assert_clean()


def test_reversing_uses_the_flip_not_a_half_turn() -> None:
    rig = Rig()
    rig.drive(1.0, 0.0, 0.0, 30)
    outs = rig.drive(-1.0, 0.0, 0.0, 50)
    assert all(a == 0 for o in outs for a, _ in raw(o))  # never steers, the speed changes sign
    assert raw(outs[-1]) == [(0, -1000)] * 4
    rig.assert_clean()


def test_heading_held_at_zero_speed() -> None:
    rig = Rig()
    a = math.radians(30)
    rig.drive(math.cos(a), math.sin(a), 0.0, 60)
    outs = rig.drive(0.0, 0.0, 0.0, 40)
    assert raw(outs[-1]) == [(3000, 0)] * 4  # not snapped back to 0°
    rig.assert_clean()


def test_unlimited_wheel_takes_the_linearly_nearer_solution() -> None:
    rig = Rig("omni")
    a = math.radians(170)
    out = rig.drive(math.cos(a), math.sin(a), 0.0, 40)[-1]
    # 170° forward or -10° backward: -10° is 10° from 0, 170° would be 170° (no wrap past the stop)
    assert raw(out) == [(-1000, -1000)] * 4
    rig.assert_clean()


def test_steering_limit_guard_nearest_angle_and_cos_scaled_speed() -> None:
    rig = Rig()
    out = rig.drive(0.0, 1.0, 0.0, 90)[-1]  # straight sideways: 90° is outside ±75°
    assert raw(out) == [(7500, round(1000 * math.cos(math.radians(15))))] * 4
    assert out.status.limits["steer_angle"] and rig.status_frame(out)["LIMIT_STEER_ANGLE"] == 1
    rig.assert_clean()
    bike = Rig("bicycle")
    outs = bike.drive(0.5, 0.5, 0.3, 60)
    assert all(raw(o)[2][0] == 0 and raw(o)[3][0] == 0 for o in outs)  # rear locked at 0.00°
    bike.assert_clean()


def test_s_aws_drops_vy_and_flags_it() -> None:
    rig = Rig("s_aws")
    out = rig.drive(1.0, 0.5, 0.2, 80)[-1]
    assert close(raw(out), closed_form(1.0, 0.0, 0.2))
    fl, fr, rl, rr = raw(out)
    assert (fl[0], fr[0]) == (-rl[0], -rr[0])  # symmetric steering
    assert out.status.limits["vy_dropped"] and rig.status_frame(out)["LIMIT_STEER_ANGLE"] == 1
    rig.assert_clean()


# ------------------------------------------------------------------------------------------------
# 5. steering rate and speed alignment
# ------------------------------------------------------------------------------------------------


def test_steering_rate_limit_per_cycle() -> None:
    rig = Rig(match_drive_lag=False)  # the rate limit alone (the lag match: its own test below)
    a = math.radians(60)
    outs = rig.drive(0.5 * math.cos(a), 0.5 * math.sin(a), 0.0, 60)
    angles = [raw(o)[0][0] for o in outs]
    assert angles[:50] == [STEP_A * (k + 1) for k in range(50)] and angles[50:] == [6000] * 10
    assert all(o.status.limits["steer_rate"] for o in outs[:49]) and not outs[55].status.limits["steer_rate"]
    rig.assert_clean()


def test_steering_rate_limit_moves_the_wheels_together() -> None:
    """One common fraction of the way (closed form): the wheel with the largest jump takes its
    full step, the others the same fraction of theirs, so all arrive in the same cycle."""
    new, limited = stages.limit_steer_rate([3000, 1000, -600, 0], [0, 0, 0, 0], [120, 120, 120, 120])
    assert limited and new == (120, 40, -24, 0)
    assert stages.limit_steer_rate([100, -50], [0, 0], [120, 120]) == ((100, -50), False)
    # a wheel whose step is smaller (an event step: its last frame was sent more recently) sets the pace
    assert stages.limit_steer_rate([1000, 1000], [0, 0], [120, 60]) == ((60, 60), True)
    # from straight ahead to a crab-and-turn: each wheel its own angle, all arrive together
    rig = Rig(match_drive_lag=False)
    outs = rig.drive(0.6, 0.3, 0.3, 60)
    want = closed_form(0.6, 0.3, 0.3)
    assert len({abs(a) for a, _ in want}) == 4  # four different jumps
    ramps = [[raw(o)[i][0] for o in outs] for i in range(4)]
    far = max(range(4), key=lambda i: abs(want[i][0]))
    n_cycles = -(-abs(want[far][0]) // STEP_A)
    for i in range(4):  # every wheel reaches its angle in the same cycle
        assert abs(ramps[i][n_cycles - 1] - want[i][0]) <= 1 and abs(ramps[i][n_cycles - 2] - want[i][0]) > 1
    rig.assert_clean()


def test_lead_lag_stage_closed_form() -> None:
    """``r·target + (1 − r)·f``, f the target through a first-order lag τ_d: a step moves r of the
    way at once, then the rest with τ_d (closed form); τ_s = 0 leaves the pure lag."""
    assert stages.lag_fraction(0.02, 0.1) == pytest.approx(1.0 - math.exp(-0.2))
    assert stages.lag_fraction(0.02, 0.0) == 1.0 and stages.lag_fraction(0.0, 0.1) == 0.0
    state: tuple[float, ...] = (0.0, 0.0)
    out: tuple[int, ...] = (0, 0)
    for n in range(1, 30):
        out, state = stages.match_drive_lag([1000, -400], state, out, 0.02, 0.05, 0.10)
        for tgt, got in zip((1000, -400), out, strict=True):
            assert got == round(tgt * (1.0 - 0.5 * math.exp(-0.02 * n / 0.10)))
    out, _ = stages.match_drive_lag([1000], (0.0,), [0], 0.02, 0.0, 0.10)
    assert out == (round(1000 * (1.0 - math.exp(-0.2))),)
    # clipped between the last angles sent and the target: a state ahead of the sent angle (the
    # rate limit held it back) cannot push the wheel away from a target behind it, nor move a hold
    out, _ = stages.match_drive_lag([0, 300], (800.0, 800.0), [300, 300], 0.02, 0.05, 0.10)
    assert out == (min(300, round(0.5 * 800 * math.exp(-0.2))), 300)


def test_steering_gets_the_drives_response_while_rolling() -> None:
    """With the vehicle's lags (steer 0.05 s, drive 0.10 s) the angles sent after a new twist are
    the lead-lag's (closed form, within rounding), so servo plus shaping answer like the drive;
    without the match the angle is sent at once; an align twist (wheels not rolling) turns at the
    plain rate limit."""
    assert (CARRIER.drive_time_constant, CARRIER.steer_time_constant) == (0.10, 0.05)
    rig = Rig()
    rig.drive(1.0, 0.0, 0.0, 60)  # rolling straight ahead
    a = math.radians(1)  # a small change: the rate limit (1.2° per cycle) does not act
    outs = rig.drive(math.cos(a), math.sin(a), 0.0, 40)
    target = round(math.degrees(a) * 100)
    for n, o in enumerate(outs, start=1):
        assert abs(raw(o)[0][0] - target * (1.0 - 0.5 * math.exp(-0.02 * n / 0.10))) <= 1.0
        assert not o.status.limits["steer_rate"]
    rig.assert_clean()
    plain = Rig(match_drive_lag=False)
    plain.drive(1.0, 0.0, 0.0, 60)
    assert raw(plain.drive(math.cos(a), math.sin(a), 0.0, 1)[0])[0][0] == target
    still = Rig()
    outs = [still.step(CommandInput(twists=(TwistCommand(math.cos(1.0), math.sin(1.0), 0.0, still.t + DT,
                                                          align=True),))) for _ in range(3)]
    assert [raw(o)[0][0] for o in outs] == [STEP_A, 2 * STEP_A, 3 * STEP_A]
    still.assert_clean()


def test_no_wheel_pushes_against_its_direction_while_the_shaped_angles_turn() -> None:
    """The speed is scaled by the angle error to the *true* target, not to the lead-lag's shaped
    one: from a stop at a 60° crab to a −60° crab (120° to turn) no wheel may drive while it points
    more than 90° away from where it should roll (the shaped target is only ~70° away after one
    cycle: scaled by that, the wheels pushed the wrong way)."""
    rig = Rig()
    rig.drive(0.5, 0.866, 0.0, 100)
    rig.drive(0.0, 0.0, 0.0, 60)  # stopped, wheels held at 60°
    vx, vy = 0.5, -0.866
    for o in rig.drive(vx, vy, 0.0, 150):
        for (a, s), w in zip(raw(o), CARRIER.wheels, strict=True):
            ang = math.radians(a / 100)
            assert (s / 1000) * (math.cos(ang) * vx + math.sin(ang) * vy) >= 0.0, (a, s, w.name)
    rig.assert_clean()


def test_the_shaping_only_slows_a_turn_never_reverses_or_moves_a_hold() -> None:
    """Interrupted turns (the rate limit held the wheels back while the lead-lag's state ran ahead):
    a zero twist holds every angle where it was sent; a new target back the way the wheel came makes
    it turn toward that target at once (monotonic), never on away from it first."""
    a = math.radians(40)
    rig = Rig()
    rig.drive(1.0, 0.0, 0.0, 60)
    rig.drive(math.cos(a), math.sin(a), 0.0, 10)  # rate-limited half-way into a 40° crab
    held = [st for st, _ in raw(rig.drive(math.cos(a), math.sin(a), 0.0, 1)[0])]
    assert all(0 < st < 4000 for st in held)
    stop = rig.drive(0.0, 0.0, 0.0, 30)
    assert all([st for st, _ in raw(o)] == held for o in stop)  # zero twist: held, while rolling down
    rig.assert_clean()
    back = Rig()
    back.drive(1.0, 0.0, 0.0, 60)
    back.drive(math.cos(a), math.sin(a), 0.0, 10)
    start = raw(back.drive(math.cos(a), math.sin(a), 0.0, 1)[0])[0][0]
    angles = [start] + [raw(o)[0][0] for o in back.drive(1.0, 0.0, 0.0, 60)]
    assert all(b <= a_ for a_, b in itertools.pairwise(angles)) and angles[-1] == 0
    back.assert_clean()


def test_angle_and_speed_reach_the_simulated_wheel_together() -> None:
    """The physical invariant behind the match: through the VCU and the sim's wheel modules, the
    fraction of a twist change the steering angle has reached equals the fraction the wheel speed
    has reached (within quantisation), where without the match the angle runs ahead."""
    from sim.core import SimCore

    def fractions(match: bool) -> float:
        vcu = VcuCore(CARRIER, VcuConfig(match_drive_lag=match))
        sim = SimCore(CARRIER)
        a, v0, v1 = math.radians(2.0), 1.0, 1.045  # small: no rate or acceleration limit acts
        worst = 0.0
        for k in range(400):
            t = k * 0.01
            st = sim.step(t).state
            if k >= 300:
                fs = st.steer[0] / a
                fv = (st.speed[0] - v0) / (v1 - v0)
                worst = max(worst, abs(fs - fv))
            if k % 2 == 0:
                v = v0 if k < 300 else v1
                ang = 0.0 if k < 300 else a
                out = vcu.step(CommandInput(twists=(TwistCommand(v * math.cos(ang), v * math.sin(ang), 0.0, t),)),
                               None, t)
                for m in out.frames:
                    sim.receive(m, t)
        return worst

    assert fractions(True) < 0.06
    assert fractions(False) > 0.15


def test_align_command_turns_the_wheels_at_zero_speed() -> None:
    """An align twist gets the angles of its direction (closed form), at the rate limit, and wheel
    speeds of zero throughout; its magnitude does not matter (a tiny one aligns just the same)."""
    rig = Rig()
    a = math.radians(60)
    tiny = 1e-4  # below the VCU's zero wheel speed: a plain twist this small would hold the angles
    outs = [rig.step(CommandInput(twists=(TwistCommand(tiny * math.cos(a), tiny * math.sin(a), 0.0,
                                                        rig.t + DT, align=True),)))
            for _ in range(60)]
    angles = [raw(o)[0][0] for o in outs]
    assert angles[:50] == [STEP_A * (k + 1) for k in range(50)] and angles[50:] == [6000] * 10
    assert all(speed == 0 for o in outs for _, speed in raw(o))
    assert all(o.status.mode is Mode.ACTIVE for o in outs)
    want = closed_form(math.cos(a), math.sin(a), 0.0)
    assert close([(st, 0) for st, _ in want], raw(outs[-1]))
    rig.assert_clean()


def test_align_command_while_moving_ramps_the_speed_down_then_a_twist_drives_again() -> None:
    rig = Rig()
    rig.drive(1.0, 0.0, 0.0, 40)
    v0 = raw(rig.drive(1.0, 0.0, 0.0, 1)[0])[0][1]
    assert v0 == 1000
    outs = [rig.step(CommandInput(twists=(TwistCommand(0.0, 0.0, 0.3, rig.t + DT, align=True),)))
            for _ in range(80)]
    speeds = [abs(raw(o)[0][1]) for o in outs]
    assert speeds[0] == v0 - STEP_V and speeds[-1] == 0  # ramped at the acceleration limit
    # the wheels keep their angles while any of them still rolls (turning a rolling wheel scrubs)
    rolling = [o for o in outs if any(sp != 0 for _, sp in raw(o))]
    assert rolling and all(raw(o)[i][0] == 0 for o in rolling for i in range(4))
    want = closed_form(0.0, 0.0, 0.3)  # a turn in place: every wheel tangential
    assert close([(st, 0) for st, _ in want], [(st, 0) for st, _ in raw(outs[-1])])
    driven = rig.drive(0.0, 0.0, 0.3, 60)[-1]
    assert close(raw(driven), want)
    rig.assert_clean()


def test_align_command_waits_for_the_measured_wheels_to_stop() -> None:
    """The drives lag their commands: with feedback, the VCU turns only once every measured wheel
    speed is below ALIGN_STILL_SPEED (the commanded speeds are already zero)."""
    from vcu.core import ALIGN_STILL_SPEED

    rig = Rig()
    codec = CanCodec()

    def fb(speed: float) -> list[can.Message]:
        return [codec.encode(WHEEL_FB[w], {"STEER_ANGLE": 0.0, "WHEEL_SPEED": speed, "FAULT": "NONE"})
                for w in WHEELS]

    rolling = 2.0 * ALIGN_STILL_SPEED
    for _ in range(10):
        align = CommandInput(twists=(TwistCommand(0.0, 0.0, 0.3, rig.t + DT, align=True),))
        out = rig.step(align, frames=fb(rolling))
        assert all(r == (0, 0) for r in raw(out))  # measured rolling: hold
    turned = [rig.step(CommandInput(twists=(TwistCommand(0.0, 0.0, 0.3, rig.t + DT, align=True),)),
                       frames=fb(0.5 * ALIGN_STILL_SPEED)) for _ in range(5)]
    assert all(abs(raw(o)[0][0]) == STEP_A * (k + 1) for k, o in enumerate(turned))
    assert all(sp == 0 for o in turned for _, sp in raw(o))


def test_align_turn_starts_after_a_timeout_when_the_speed_reading_never_settles() -> None:
    """A speed reading stuck above ALIGN_STILL_SPEED (noise, an offset) delays the align turn by
    ALIGN_STILL_TIMEOUT_S after the commanded speeds reached zero, not for ever."""
    from vcu.core import ALIGN_STILL_SPEED, ALIGN_STILL_TIMEOUT_S

    rig = Rig()
    codec = CanCodec()

    def stuck() -> list[can.Message]:
        return [codec.encode(WHEEL_FB[w], {"STEER_ANGLE": 0.0, "WHEEL_SPEED": 3 * ALIGN_STILL_SPEED, "FAULT": "NONE"})
                for w in WHEELS]

    outs = [rig.step(CommandInput(twists=(TwistCommand(0.0, 0.0, 0.3, rig.t + DT, align=True),)), frames=stuck())
            for _ in range(round(ALIGN_STILL_TIMEOUT_S / DT) + 10)]
    first = next(i for i, o in enumerate(outs) if raw(o)[0][0] != 0)
    assert first * DT == pytest.approx(ALIGN_STILL_TIMEOUT_S, abs=2 * DT)
    assert all(sp == 0 for o in outs for _, sp in raw(o))
    rig.assert_clean()


def test_align_command_magnitude_is_free_and_s_aws_drops_vy_first() -> None:
    """An align twist is only a direction: far beyond twice the limits it is accepted (a plain one
    is rejected); on S-AWS vy is dropped before normalising, so a tiny vx still points the
    wheels straight ahead."""
    rig = Rig()
    big = rig.step(CommandInput(twists=(TwistCommand(10.0, 0.0, 0.0, rig.t + DT, align=True),)))
    assert not big.status.faults["cmd_invalid"] and big.status.mode is Mode.ACTIVE
    plain = rig.step(CommandInput(twists=(TwistCommand(10.0, 0.0, 0.0, rig.t + DT),)))
    assert plain.status.faults["cmd_invalid"]
    nan = rig.step(CommandInput(twists=(TwistCommand(math.nan, 0.0, 0.0, rig.t + DT, align=True),)))
    assert nan.status.faults["cmd_invalid"]
    s_aws = Rig("s_aws")
    s_aws.drive(0.5, 0.0, 0.4, 80)  # wheels turned for an arc
    turned = raw(s_aws.drive(0.0, 0.0, 0.0, 60)[-1])
    assert all(abs(a) > 1000 for a, _ in turned)
    outs = [s_aws.step(CommandInput(twists=(TwistCommand(0.0005, 1.0, 0.0, s_aws.t + DT, align=True),)))
            for _ in range(80)]
    assert all(a == 0 and v == 0 for a, v in raw(outs[-1]))
    s_aws.assert_clean()


def test_align_turn_is_not_stopped_by_a_wheel_speed_seen_after_it_started() -> None:
    """Once every wheel was still, the align turn goes on even if a wheel then reports a small
    speed (encoder noise, a scrub radius): no stop-and-go steering."""
    from vcu.core import ALIGN_STILL_SPEED

    rig = Rig()
    codec = CanCodec()

    def fb(speed: float) -> list[can.Message]:
        return [codec.encode(WHEEL_FB[w], {"STEER_ANGLE": 0.0, "WHEEL_SPEED": speed, "FAULT": "NONE"})
                for w in WHEELS]

    def align() -> CommandInput:
        return CommandInput(twists=(TwistCommand(0.0, 0.0, 0.3, rig.t + DT, align=True),))

    first = raw(rig.step(align(), frames=fb(0.0)))
    noisy = [raw(rig.step(align(), frames=fb(2.0 * ALIGN_STILL_SPEED))) for _ in range(3)]
    angles = [abs(first[0][0])] + [abs(r[0][0]) for r in noisy]
    assert angles == [STEP_A * (k + 1) for k in range(4)]


def test_align_speed_closed_form() -> None:
    lim = stages.RawLimits.from_vehicle(CARRIER, CanCodec())
    (v,) = stages.align_speed([2.0], [6000], [3000], lim)
    assert v == pytest.approx(2.0 * math.cos(math.radians(30)))
    assert stages.align_speed([2.0], [6000], [6000], lim) == (2.0,)
    assert stages.align_speed([2.0], [7500], [-1500], lim) == (0.0,)  # 90° away: stop until turned


def test_wheels_stop_while_turning_more_than_90_degrees() -> None:
    rig = Rig()
    a = math.radians(-75)
    rig.drive(math.cos(a), math.sin(a), 0.0, 80)  # crab right at -75°
    outs = rig.drive(math.cos(-a), math.sin(-a), 0.0, 140)  # now crab left at +75°: 150° to turn
    for o in outs:
        angle, speed = raw(o)[0]
        if 7500 - angle >= 9000:  # still more than 90° from the target
            assert speed <= raw(outs[0])[0][1]  # never speeding up the wrong way
    assert raw(outs[-1])[0] == (7500, 1000)
    rig.assert_clean()


# ------------------------------------------------------------------------------------------------
# 6-7. desaturation, yaw rate, acceleration
# ------------------------------------------------------------------------------------------------


def test_common_speed_scale_keeps_the_twist_shape() -> None:
    rig = Rig()
    out = rig.drive(2.0, 0.0, 1.0, 120)[-1]
    want = closed_form(2.0, 0.0, 1.0)
    k = 2500 / max(abs(s) for _, s in want)
    assert max(abs(s) for _, s in raw(out)) == 2500
    assert close(raw(out), [(a, round(s * k)) for a, s in want])
    assert out.status.limits["wheel_speed"] and rig.status_frame(out)["LIMIT_WHEEL_SPEED"] == 1
    rig.assert_clean()


def test_yaw_rate_limit_scales_the_twist() -> None:
    rig = Rig()
    out = rig.drive(0.0, 0.0, 1.5, 150)[-1]
    assert close(raw(out), closed_form(0.0, 0.0, math.pi / 3))
    assert out.status.limits["yaw_rate"] and rig.status_frame(out)["LIMIT_WHEEL_SPEED"] == 1
    rig.assert_clean()


def test_acceleration_limit_common_fraction() -> None:
    rig = Rig()
    rig.drive(0.0, 0.0, 0.0, 2)
    outs = rig.drive(2.0, 0.0, 0.4, 80)
    want = closed_form(2.0, 0.0, 0.4)
    # the steering reaches its angles (≤ 10°) first; meanwhile the speed follows cos(error)
    fastest = max(range(4), key=lambda i: abs(want[i][1]))
    prev = [0] * 4
    for o in outs:
        speeds = [s for _, s in raw(o)]
        assert abs(speeds[fastest] - prev[fastest]) <= STEP_V
        prev = speeds
    ramp = [o for o in outs if o.status.limits["wheel_accel"]]
    assert len(ramp) >= math.floor(abs(want[fastest][1]) / STEP_V) - 1
    mid = raw(ramp[len(ramp) // 2])
    for i in range(4):
        assert mid[i][1] / mid[fastest][1] == pytest.approx(want[i][1] / want[fastest][1], abs=5e-3)
    assert close(raw(outs[-1]), want) and not outs[-1].status.limits["wheel_accel"]
    rig.assert_clean()


def test_limit_accel_stage_closed_form() -> None:
    new, limited = stages.limit_accel([1000, 500, -1000, 0], [0, 0, 0, 0], [50, 50, 50, 50])
    assert new == (50, 25, -50, 0) and limited
    assert stages.limit_accel([10, 20], [0, 0], [50, 50]) == ((10, 20), False)
    assert stages.limit_accel([7, 7], [0, 0], [0, 0]) == ((0, 0), True)  # dt = 0: no change


# ------------------------------------------------------------------------------------------------
# 8. transmit failures, feedback, INIT, status
# ------------------------------------------------------------------------------------------------


def test_failed_frame_is_rolled_back_values_and_counter() -> None:
    rig = Rig()
    rig.drive(2.0, 0.0, 0.0, 10)  # ramping at 50 raw per cycle: 500
    lost = rig.twist(2.0, 0.0, 0.0, fail={"WHEEL_CMD_FL"})  # 550 never reached the bus
    nxt = rig.twist(2.0, 0.0, 0.0)
    assert raw(lost)[0][1] == 550 and raw(nxt)[0][1] == 550  # from 500 again, not 600
    # FR: the common fraction is set by FL, now the furthest from its target (slightly under 600)
    assert 590 <= raw(nxt)[1][1] <= 600
    assert nxt.status.faults["can_tx"] and rig.status_frame(nxt)["FAULT_CAN_TX"] == 1
    assert rig.core.counters["tx_failed"] == 1
    rig.assert_clean()  # also checks that FL's COUNTER on the bus has no gap


def _feedback(codec: CanCodec, angle: float = 0.0, fault: str = "NONE", wheels: Iterable[str] = WHEELS):
    return [codec.encode(WHEEL_FB[w], {"STEER_ANGLE": angle, "WHEEL_SPEED": 0.0, "FAULT": fault}) for w in wheels]


def test_feedback_faults() -> None:
    rig = Rig()
    other = rig.codec
    out = rig.drive(1.0, 0.0, 0.0, 5)[-1]
    assert out.status.mode is Mode.ACTIVE  # no feedback ever: not a fault
    for _ in range(5):
        rig.twist(1.0, 0.0, 0.0, frames=_feedback(other))
    bad = _feedback(other)
    bad[1].data[2] ^= 0x10
    out = rig.twist(1.0, 0.0, 0.0, frames=bad)
    assert out.status.faults["fb_crc"] and rig.status_frame(out)["FAULT_FB_CRC"] == 1
    assert out.status.mode is Mode.ACTIVE and rig.core.counters["rx_checksum"] == 1
    out = rig.twist(1.0, 0.0, 0.0, frames=_feedback(other))
    assert rig.status_frame(out)["FAULT_FB_CRC"] == 0  # an event, reported once
    # feedback lost: stale after 10 cycles → FAULT, ramp down, steering held
    outs = [rig.twist(1.0, 0.0, 0.0) for _ in range(40)]
    first = next(i for i, o in enumerate(outs) if o.status.mode is Mode.FAULT)
    # 10 cycles after FR's last accepted frame (the one after the corrupted frame was dropped too:
    # its COUNTER skipped)
    assert first <= 11 and outs[first].status.faults["fb_stale"]
    assert rig.status_frame(outs[first])["FAULT_FB_STALE"] == 1 and raw(outs[-1]) == [(0, 0)] * 4
    # back: INIT until a twist received after the recovery, then ACTIVE
    out = rig.twist(1.0, 0.0, 0.0, frames=_feedback(other))
    assert out.status.mode is Mode.INIT
    out = rig.twist(1.0, 0.0, 0.0, frames=_feedback(other))
    assert out.status.mode is Mode.ACTIVE
    # a module reporting a steering fault stops the vehicle
    out = rig.twist(1.0, 0.0, 0.0, frames=_feedback(other, fault="STEER_FAULT"))
    assert out.status.mode is Mode.FAULT and out.status.faults["fb_wheel_fault"]
    rig.assert_clean()


def test_feedback_informational_with_no_feedback_option() -> None:
    rig = Rig(expect_feedback=False)
    other = rig.codec
    rig.drive(1.0, 0.0, 0.0, 3)
    rig.twist(1.0, 0.0, 0.0, frames=_feedback(other, fault="DRIVE_FAULT"))
    outs = [rig.twist(1.0, 0.0, 0.0) for _ in range(20)]
    assert all(o.status.mode is Mode.ACTIVE and not o.status.faults["fb_stale"] for o in outs)


def test_repeated_feedback_counter_flagged_and_dropped() -> None:
    rig = Rig()
    other = rig.codec
    fb = _feedback(other, wheels=["FL"])
    rig.step(frames=fb)
    out = rig.step(frames=[other.encode(WHEEL_FB["FL"], {"STEER_ANGLE": 5.0, "WHEEL_SPEED": 0.0, "FAULT": "NONE"},
                                        counter=0)])
    assert out.status.faults["fb_counter"] and rig.core.counters["rx_counter_repeated"] == 1
    assert rig.status_frame(out)["FAULT_FB_COUNTER"] == 1


def test_init_frames_and_slew_to_the_measured_angle() -> None:
    rig = Rig()
    other = rig.codec
    out = rig.step()
    status = rig.status_frame(out)
    assert status["MODE"] == "INIT" and status["CMD_AGE"] == 10_000 and out.status.cmd_age_s is None
    assert raw(out) == [(0, 0)] * 4 and all(not w.enable for w in out.status.wheels)
    outs = [rig.step(frames=_feedback(other, angle=10.0)) for _ in range(12)]
    assert [raw(o)[0][0] for o in outs[:9]] == [min(STEP_A * (k + 1), 1000) for k in range(9)]
    assert raw(outs[-1]) == [(1000, 0)] * 4 and outs[-1].status.mode is Mode.INIT
    rig.assert_clean()


def test_status_message_is_a_valid_vcu_status() -> None:
    rig = Rig()
    out = rig.drive(0.0, 1.0, 0.0, 3)[-1]
    doc = decode("caws.vcu_status/1", Outbox("caws.vcu_status/1").make(**out.status.to_message()))
    assert doc["mode"] == "ACTIVE" and doc["limits"]["steer_angle"] and doc["counters"]["twists_accepted"] == 3
    assert [w["name"] for w in doc["wheels"]] == list(WHEELS)


def test_event_step_sends_only_changed_wheel_frames_within_elapsed_time_limits() -> None:
    rig = Rig()
    rig.drive(1.0, 0.0, 0.0, 30)
    quiet = rig.step(dt=0.004, cyclic=False)  # nothing new: nothing sent
    assert quiet.frames == ()
    ev = rig.twist(2.0, 0.0, 0.0, dt=0.001, cyclic=False)
    names = [rig.codec.message_name(m.arbitration_id) for m in ev.frames]
    assert names == ["WHEEL_CMD_FL", "WHEEL_CMD_FR", "WHEEL_CMD_RL", "WHEEL_CMD_RR"]
    assert raw(ev) == [(0, 1000 + math.floor(2.5 * 0.005 * 1000))] * 4  # 5 ms since the last frame
    nxt = rig.twist(2.0, 0.0, 0.0, dt=DT - 0.005)
    assert raw(nxt) == [(0, 1012 + math.floor(2.5 * 0.015 * 1000 + 1e-6))] * 4
    rig.assert_clean()


def test_time_going_backwards_allows_no_change() -> None:
    rig = Rig()
    rig.drive(2.0, 0.0, 0.0, 5)
    before = raw(rig.idle(1)[0])
    out = rig.twist(2.0, 0.0, 0.0, dt=-0.5)
    assert raw(out) == before and rig.core.counters["time_backwards"] == 1


# ------------------------------------------------------------------------------------------------
# random commands and a property test, over every preset
# ------------------------------------------------------------------------------------------------


def _random_twist(rng: random.Random) -> tuple[float, float, float]:
    r = rng.random()
    if r < 0.05:
        return (rng.choice([math.nan, math.inf, -math.inf]), rng.uniform(-1, 1), 0.0)
    if r < 0.12:
        return (rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-8, 8))  # huge
    if r < 0.35:  # infeasible or borderline directions around the ±75° limits
        a = math.radians(rng.choice([75, -75, 76, -76, 90, -90, 105, -105, 165]))
        s = rng.uniform(-3.0, 3.0)
        return (s * math.cos(a), s * math.sin(a), rng.choice([0.0, rng.uniform(-0.5, 0.5)]))
    if r < 0.5:  # reversals
        return (rng.choice([-1, 1]) * rng.uniform(1.5, 3.0), 0.0, rng.choice([0.0, 0.8, -0.8]))
    return (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-1.5, 1.5))


PRESETS = ["baggage_carrier", "baggage_carrier_90", "omni", "s_aws", "bicycle"]


@pytest.mark.parametrize("vehicle", PRESETS)
def test_random_commands_never_break_a_limit(vehicle: str, seed: int | None = None) -> None:
    rng = random.Random(PRESETS.index(vehicle) if seed is None else seed)
    rig = Rig(vehicle)
    seen: set[str] = set()
    tw = good = (0.0, 0.0, 0.0)
    align = good_align = False
    silent = 0
    for _ in range(3000):
        dt = DT * rng.uniform(0.6, 1.6)
        cmd = None
        if silent:
            silent -= 1
        elif rng.random() < 0.01:
            silent = rng.randint(10, 40)  # the commander goes quiet: timeout ramps
        else:
            if rng.random() < 0.3:
                tw = _random_twist(rng)
                align = rng.random() < 0.1
            estops = ()
            if rng.random() < 0.005:
                estops = (EstopRequest(rng.random() < 0.5, rig.t + dt),)
            cmd = CommandInput(twists=(TwistCommand(*tw, rig.t + dt, align=align),), estops=estops)
        fail = {"WHEEL_CMD_FR"} if rng.random() < 0.02 else ()
        out = rig.step(cmd, dt=dt, fail=fail)
        if cmd is not None and not out.status.faults["cmd_invalid"]:
            good = tw
            good_align = align
        seen.update(k for k, v in out.status.limits.items() if v)
        if vehicle == "baggage_carrier" and out.status.mode is Mode.ACTIVE and not any(out.status.limits.values()) \
                and not good_align:
            # no flag ⇒ no limit acted: the frame is the plain kinematics of the command
            assert close(raw(out), closed_form(*good)), (good, raw(out))
    rig.assert_clean()
    assert {"steer_rate", "wheel_speed", "wheel_accel"} <= seen
    if vehicle not in ("omni", "baggage_carrier_90"):
        assert "steer_angle" in seen


def _held_flag(vehicle: str, twist: tuple[float, float, float], flag: str) -> None:
    rig = Rig(vehicle)
    out = rig.drive(*twist, 150)[-1]
    assert rig.status_frame(out)[flag] == 1, (vehicle, twist, flag)


def test_limit_flags_stay_set_while_a_limit_holds_the_output() -> None:
    _held_flag("baggage_carrier", (0.0, -2.0, 0.0), "LIMIT_STEER_ANGLE")
    _held_flag("baggage_carrier", (4.0, 0.0, 0.0), "LIMIT_WHEEL_SPEED")
    _held_flag("s_aws", (1.0, 1.0, 0.0), "LIMIT_STEER_ANGLE")
    _held_flag("bicycle", (1.0, 0.0, 0.9), "LIMIT_STEER_ANGLE")


finite = st.floats(-8.0, 8.0, allow_nan=False)
any_float = st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf, 1e9, -1e9, 0.0]))
op = st.one_of(
    st.tuples(st.just("twist"), any_float, any_float, any_float, st.booleans()),
    st.tuples(st.just("quiet"), st.integers(1, 30)),
    st.tuples(st.just("estop"), st.booleans()),
    st.tuples(st.just("txfail"), st.sampled_from(["WHEEL_CMD_FL", "WHEEL_CMD_RR", "VCU_STATUS"])),
)


@settings(max_examples=60, deadline=None)
@given(
    vehicle=st.sampled_from(["baggage_carrier", "omni", "s_aws", "bicycle"]),
    ops=st.lists(st.tuples(op, st.floats(0.0, 0.05)), min_size=1, max_size=40),
)
def test_property_every_frame_within_limits(vehicle: str, ops: list) -> None:
    rig = Rig(vehicle)
    for (kind, *args), dt in ops:
        if kind == "twist":
            vx, vy, wz, align = args
            rig.step(CommandInput(twists=(TwistCommand(vx, vy, wz, rig.t + dt, align=align),)), dt=dt)
        elif kind == "quiet":
            rig.idle(args[0], dt=dt)
        elif kind == "estop":
            rig.step(CommandInput(estops=(EstopRequest(args[0], rig.t + dt),)), dt=dt)
        else:
            rig.step(dt=dt, fail=[args[0]], cyclic=dt > 0.01)
    rig.idle(3)
    rig.assert_clean()


def test_half_turn_wheel_crossing_its_limit_stays_there_instead_of_swinging_round() -> None:
    """A ±90° wheel crabbing at 89.6° whose wanted line crosses 90° by 1° stays at 90° (speed
    ×cos 1°); told to flip it would swing 179° to −89° while the robot stands. 15° past the limit
    (beyond the 10° hysteresis) it flips."""
    rig = Rig("baggage_carrier_90")
    a = math.radians(89.6)
    rig.drive(math.cos(a), math.sin(a), 0.0, 150)  # 1 m/s crab: the wheels settle at 89.6°
    b = math.radians(91.0)
    outs = rig.drive(math.cos(b), math.sin(b), 0.0, 60)
    angles = [ang for o in outs for ang, _ in raw(o)]
    assert min(angles) >= 8960 and raw(outs[-1]) == [(9000, round(1000 * math.cos(math.radians(1.0))))] * 4
    c = math.radians(105.0)
    outs = rig.drive(math.cos(c), math.sin(c), 0.0, 250)
    assert raw(outs[-1]) == [(-7500, -1000)] * 4  # the flip: −75° rolling backwards
    rig.assert_clean()
