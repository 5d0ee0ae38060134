"""The sim core against closed-form physics: servo and drive limits and lags, watchdog, SE(2) arcs,
slip, reset, collisions, and the WHEEL_CMD → WHEEL_FB adapter in lockstep (no bus, no clock)."""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bridge.can.codec import WHEEL_CMD, WHEEL_FB, WHEELS, CanCodec, FrameReceiver
from bridge.errors import ConfigError
from bridge.model.kinematics import wheel_states
from bridge.model.maps import OccupancyMap
from bridge.model.se2 import wrap_angle
from bridge.model.vehicle import load_vehicle
from sim.actuators import WheelCommand, rate_limited_lag
from sim.collision import footprint_collision
from sim.core import SimCore
from sim.params import SimParams
from sim.plant import Plant, advance_pose
from sim.wheel_can import WheelFault

CARRIER = load_vehicle("baggage_carrier")
RATE = CARRIER.max_steer_rate  # π/3 rad/s
ACCEL = CARRIER.max_wheel_accel  # 2.5 m/s²
DT = 0.01
P = SimParams()


def twist_commands(vx: float, vy: float, wz: float, *, speed_scale: float = 1.0) -> list[WheelCommand]:
    ws = wheel_states(CARRIER, vx, vy, wz)
    return [WheelCommand(float(a), float(s) * speed_scale) for a, s in zip(ws.steer, ws.speed, strict=True)]


def run(plant: Plant, seconds: float, commands: list[WheelCommand] | None, every: int = 2) -> list:
    """Step at 100 Hz, delivering ``commands`` every ``every`` ticks (50 Hz, like the VCU)."""
    states = []
    for k in range(round(seconds / DT)):
        states.append(plant.step(DT, commands if commands is not None and k % every == 0 else None))
    return states


def servo_closed_form(t: float, start: float, target: float, tau: float, rate: float) -> float:
    """Ramp at ``rate`` until the error is rate·τ, then exponential with time constant τ."""
    e0 = target - start
    t_ramp = max(0.0, (abs(e0) - rate * tau) / rate)
    if t <= t_ramp:
        return start + math.copysign(rate * t, e0)
    return target - math.copysign(min(abs(e0), rate * tau), e0) * math.exp(-(t - t_ramp) / tau)


# ------------------------------------------------------------------------------------ actuators


def test_steering_servo_ramps_at_the_rate_limit_then_decays_exponentially() -> None:
    plant = Plant(CARRIER)
    target = math.radians(45)
    cmd = [WheelCommand(target, 0.0)] * 4
    states = run(plant, 1.5, cmd)
    tau = CARRIER.steer_time_constant
    t_ramp = (target - RATE * tau) / RATE
    assert 0.6 < t_ramp < 0.8  # the case really has both phases
    prev = 0.0
    for s in states:
        expected = servo_closed_form(s.t, 0.0, target, tau, RATE)
        assert s.steer == pytest.approx((expected,) * 4, abs=1e-9)
        assert abs(s.steer[0] - prev) <= RATE * DT + 1e-12  # never faster than the limit
        prev = s.steer[0]
    # well into the exponential phase: e^{-(t - t_ramp)/τ} of the knee error remains
    assert states[-1].steer[0] == pytest.approx(target - RATE * tau * math.exp(-(1.5 - t_ramp) / tau), abs=1e-12)
    assert all(v == 0.0 for v in states[-1].speed)
    assert states[-1].x == 0.0 and states[-1].y == 0.0  # steering at standstill moves nothing


def test_actuator_lags_come_from_the_vehicle_unless_the_params_set_them() -> None:
    """The plant's lags are the vehicle file's ``[actuators]`` (what the VCU matches), a SimParams
    value overrides them (a plant that differs from its description)."""
    from bridge.model.vehicle import _replace

    slow = _replace(CARRIER, steer_time_constant=0.2, drive_time_constant=0.3)
    cmd = [WheelCommand(math.radians(10), 0.5)] * 4
    for plant, st, dr in ((Plant(slow), 0.2, 0.3), (Plant(slow, SimParams(drive_time_constant_s=0.05)), 0.2, 0.05)):
        assert (plant.steer_tau, plant.drive_tau) == (st, dr)
        s = run(plant, 0.5, cmd)[-1]
        assert s.steer[0] == pytest.approx(servo_closed_form(0.5, 0.0, math.radians(10), st, RATE), abs=1e-9)
        assert s.speed[0] == pytest.approx(servo_closed_form(0.5, 0.0, 0.5, dr, ACCEL), abs=1e-9)


def test_servo_stays_inside_the_mechanical_limit_and_flags_the_command() -> None:
    plant = Plant(CARRIER)
    states = run(plant, 3.0, [WheelCommand(math.radians(90), 0.0)] * 4)
    top = max(max(s.steer) for s in states)
    assert top <= math.radians(75) + 1e-12
    assert states[-1].steer[0] == pytest.approx(math.radians(75), abs=1e-9)
    assert states[-1].invalid_commands == (150,) * 4  # every one of the 150 commands was out of range


def test_drive_respects_the_acceleration_limit_then_lags() -> None:
    plant = Plant(CARRIER)
    states = run(plant, 1.5, [WheelCommand(0.0, 2.0)] * 4)
    tau = CARRIER.drive_time_constant
    prev = 0.0
    for s in states:
        assert s.speed[0] == pytest.approx(servo_closed_form(s.t, 0.0, 2.0, tau, ACCEL), abs=1e-9)
        assert abs(s.speed[0] - prev) <= ACCEL * DT + 1e-12
        prev = s.speed[0]
    # 0.7 s at 2.5 m/s² gets to 1.75 m/s, the knee of a 0.1 s lag: the ramp ends exactly there
    assert states[69].speed[0] == pytest.approx(1.75, abs=1e-9)


def test_actuator_solution_does_not_depend_on_the_step_size() -> None:
    one = rate_limited_lag(0.1, 1.2, 0.05, RATE, 1.3)
    many = 0.1
    for _ in range(1300):
        many = rate_limited_lag(many, 1.2, 0.05, RATE, 0.001)
    assert one == pytest.approx(many, abs=1e-12)
    assert rate_limited_lag(0.0, 1.0, 0.0, 2.0, 0.2) == pytest.approx(0.4)  # τ = 0: pure ramp
    assert rate_limited_lag(0.0, 1.0, 0.0, 2.0, 5.0) == 1.0  # ... that stops at the target


# ------------------------------------------------------------------------------------ watchdog


def test_watchdog_stops_the_wheels_at_the_accel_limit_and_holds_the_steering() -> None:
    plant = Plant(CARRIER)
    steer = math.radians(30)
    run(plant, 3.0, [WheelCommand(steer, 1.5)] * 4)
    t_last = 2.98  # commands went out at the start of every other tick: the last at 2.98 s
    states = run(plant, 1.5, None)
    for s in states:
        age = s.t - DT - t_last  # age of the command at the start of the tick that produced s
        if age <= P.watchdog_timeout_s + 1e-9:
            assert s.speed[0] == pytest.approx(1.5, abs=1e-6) and not s.timed_out[0]
        else:
            t_stop = s.t - (t_last + P.watchdog_timeout_s + DT)
            assert s.timed_out == (True,) * 4
            assert s.speed[0] == pytest.approx(max(0.0, 1.5 - ACCEL * t_stop), abs=1e-6)
        assert s.steer == pytest.approx((steer,) * 4, abs=1e-9)  # held throughout
    assert states[-1].speed == (0.0,) * 4 and states[-1].vx == 0.0


def test_enable_zero_brakes_at_the_limit_and_ignores_the_commanded_angle() -> None:
    plant = Plant(CARRIER)
    run(plant, 2.0, [WheelCommand(math.radians(20), 1.0)] * 4)
    held = plant.state.steer
    states = run(plant, 0.6, [WheelCommand(math.radians(-40), 2.0, enable=False)] * 4)
    for k, s in enumerate(states):
        assert s.speed[0] == pytest.approx(max(0.0, 1.0 - ACCEL * (k + 1) * DT), abs=1e-6)
        assert s.steer == held
        assert not any(s.enabled) and not any(s.timed_out)
    assert states[-1].speed == (0.0,) * 4


def test_non_finite_commands_are_not_obeyed() -> None:
    plant = Plant(CARRIER)
    run(plant, 1.0, [WheelCommand(0.0, 1.0)] * 4)
    before = plant.state.speed
    s = plant.step(DT, [WheelCommand(math.nan, 2.0)] * 4)
    assert s.invalid_commands == (1,) * 4
    assert s.speed == pytest.approx(before, abs=1e-3)  # still the old 1 m/s command
    with pytest.raises(ValueError):
        plant.step(DT, [None] * 3)
    with pytest.raises(ValueError):
        plant.step(0.0)


# ------------------------------------------------------------------------------------ rigid body


def test_se2_step_of_a_constant_twist_is_the_closed_form_arc() -> None:
    vx, wz, T = 1.2, 0.4, 3.0
    r = vx / wz
    x, y, yaw = advance_pose(0.0, 0.0, 0.0, vx, 0.0, wz, T)  # one single step: no Euler chord
    assert (x, y) == pytest.approx((r * math.sin(wz * T), r * (1 - math.cos(wz * T))), abs=1e-12)
    assert yaw == pytest.approx(wz * T)
    # the same arc from a rotated, translated start
    x0, y0, th0 = 3.0, -2.0, 2.5
    x, y, yaw = advance_pose(x0, y0, th0, vx, 0.0, wz, T)
    cx, cy = x0 - r * math.sin(th0), y0 + r * math.cos(th0)  # centre of the circle
    assert math.hypot(x - cx, y - cy) == pytest.approx(r, abs=1e-12)
    assert float(wrap_angle(yaw - th0 - wz * T)) == pytest.approx(0.0, abs=1e-12)
    # straight line, and continuity at wz → 0
    assert advance_pose(1.0, 1.0, math.pi / 2, 2.0, 0.5, 0.0, 2.0) == pytest.approx((0.0, 5.0, math.pi / 2))
    near = advance_pose(0.0, 0.0, 0.3, 1.0, 0.2, 1e-9, 2.0)
    assert near == pytest.approx(advance_pose(0.0, 0.0, 0.3, 1.0, 0.2, 0.0, 2.0), abs=1e-8)


def test_se2_step_with_lateral_velocity_matches_an_ode_solver_and_composes() -> None:
    vx, vy, wz, T = 0.8, -0.5, -0.7, 4.0

    def rhs(_t: float, q: np.ndarray) -> list[float]:
        c, s = math.cos(q[2]), math.sin(q[2])
        return [c * vx - s * vy, s * vx + c * vy, wz]

    ref = solve_ivp(rhs, (0.0, T), [1.0, 2.0, 0.1], rtol=1e-12, atol=1e-12).y[:, -1]
    x, y, yaw = advance_pose(1.0, 2.0, 0.1, vx, vy, wz, T)
    assert (x, y) == pytest.approx((ref[0], ref[1]), abs=1e-9)
    assert float(wrap_angle(yaw - ref[2])) == pytest.approx(0.0, abs=1e-9)
    q = (1.0, 2.0, 0.1)
    for _ in range(400):
        q = advance_pose(*q, vx, vy, wz, T / 400)
    assert q == pytest.approx((x, y, yaw), abs=1e-9)


def test_plant_drives_a_constant_twist_along_the_closed_form_arc() -> None:
    vx, wz = 1.0, 0.3
    plant = Plant(CARRIER, pose=(5.0, -1.0, 0.7))
    cmd = twist_commands(vx, 0.0, wz)
    run(plant, 4.0, cmd)  # let servos and drives settle onto the twist
    s0 = plant.state
    assert (s0.vx, s0.vy, s0.wz) == pytest.approx((vx, 0.0, wz), abs=1e-9)
    T = 3.0
    s1 = run(plant, T, cmd)[-1]
    # in the start frame: x = R sin(ωT), y = R (1 − cos ωT)
    r = vx / wz
    c, s = math.cos(s0.yaw), math.sin(s0.yaw)
    dx, dy = s1.x - s0.x, s1.y - s0.y
    local = (c * dx + s * dy, -s * dx + c * dy)
    assert local == pytest.approx((r * math.sin(wz * T), r * (1 - math.cos(wz * T))), abs=1e-6)
    assert float(wrap_angle(s1.yaw - s0.yaw - wz * T)) == pytest.approx(0.0, abs=1e-6)
    assert s1.max_lateral_slip < 1e-9


def test_slip_is_zero_for_a_rigid_motion_and_the_closed_form_for_toe_in() -> None:
    plant = Plant(CARRIER)
    run(plant, 3.0, twist_commands(0.7, 0.3, -0.4))
    assert plant.state.max_lateral_slip < 1e-9
    assert plant.state.twist == pytest.approx([0.7, 0.3, -0.4], abs=1e-9)

    plant = Plant(CARRIER)
    d, s = math.radians(5.0), 1.0
    toe_in = [WheelCommand(-d, s), WheelCommand(d, s), WheelCommand(0.0, s), WheelCommand(0.0, s)]
    st = run(plant, 3.0, toe_in)[-1]
    vx = s * (1 + math.cos(d)) / 2  # the least-squares fit: the mean forward speed, no yaw, no crab
    assert st.twist == pytest.approx([vx, 0.0, 0.0], abs=1e-9)
    # a front wheel's slip is the rigid body's velocity across its heading: vx·sin(δ)
    assert [abs(v) for v in st.lateral_slip] == pytest.approx([vx * math.sin(d)] * 2 + [0.0] * 2, abs=1e-9)
    assert st.max_lateral_slip == pytest.approx(vx * math.sin(d), abs=1e-9)
    assert abs(st.y) < 1e-9 and st.x > 2.0  # it still drives straight ahead


def test_reset_teleports_with_the_wheels_at_rest() -> None:
    plant = Plant(CARRIER)
    run(plant, 2.0, twist_commands(1.0, 0.0, 0.2))
    s = plant.reset(5.0, -3.0, 7.0)
    assert (s.x, s.y) == (5.0, -3.0) and s.yaw == pytest.approx(7.0 - 2 * math.pi)
    assert s.speed == (0.0,) * 4 and s.steer == (0.0,) * 4 and s.twist.tolist() == [0.0, 0.0, 0.0]
    after = run(plant, 0.5, None)[-1]  # the old command is gone: nothing moves
    assert (after.x, after.y, after.yaw) == (s.x, s.y, s.yaw) and all(after.timed_out)
    with pytest.raises(ValueError):
        plant.reset(math.inf, 0.0, 0.0)


# ------------------------------------------------------------------------------------ collisions


def _block_map() -> OccupancyMap:
    """20 m × 20 m at 0.5 m/cell with one blocked cell column at x ∈ [10, 10.5], y ∈ [8, 12]."""
    occ = np.zeros((40, 40), dtype=bool)
    occ[16:24, 20] = True
    return OccupancyMap.from_array(occ, 0.5)


def test_footprint_collision_counts_overlapped_cells_only() -> None:
    grid = _block_map()
    fp = np.array(CARRIER.footprint)  # 3.62 × 2.20 box around the centre
    assert not footprint_collision(grid, fp, 5.0, 10.0, 0.0).collision
    # front edge at x = 10 exactly touches the blocked column: contact is not overlap
    assert not footprint_collision(grid, fp, 10.0 - 1.81, 10.0, 0.0).collision
    hit = footprint_collision(grid, fp, 10.0 - 1.5, 10.0, 0.0)  # 0.31 m into the column
    assert hit.collision and hit.cells == 6  # y ∈ [8.9, 11.1] overlaps the cells 8.5–9, 9–9.5, …, 11–11.5
    rotated = footprint_collision(grid, fp, 10.25, 10.0, math.pi / 2)  # long side along the column
    assert rotated.cells == 8
    edge = footprint_collision(grid, fp, 0.5, 10.0, 0.0)
    assert edge.off_map and edge.cells == 0 and edge.collision


def test_plant_counts_collision_events() -> None:
    plant = Plant(CARRIER, pose=(5.0, 10.0, 0.0), grid=_block_map())
    states = run(plant, 6.0, twist_commands(1.0, 0.0, 0.0))
    first = next(s for s in states if s.collision)
    assert first.x + 1.81 == pytest.approx(10.0, abs=0.05)  # the front edge reaches x = 10
    assert states[-1].collision and states[-1].collision_events == 1
    assert plant.reset(5.0, 10.0, 0.0).collision_events == 0


# ------------------------------------------------------------------------------------ CAN side


class FakeVcu:
    """Sends a set-point as WHEEL_CMD frames through its own codec (its own counters)."""

    def __init__(self) -> None:
        self.codec = CanCodec()

    def frames(self, cmds: list[WheelCommand], t: float) -> list:
        by_name = dict(zip(CARRIER.wheel_names, cmds, strict=True))
        return [
            self.codec.encode(
                WHEEL_CMD[w],
                {"STEER_ANGLE": math.degrees(by_name[w].steer), "WHEEL_SPEED": by_name[w].speed,
                 "ENABLE": int(by_name[w].enable)},
                timestamp=t,
            )
            for w in WHEELS
        ]


def lockstep(core: SimCore, vcu: FakeVcu | None, cmds: list[WheelCommand], t0: float, seconds: float,
             corrupt: dict[int, str] | None = None) -> tuple[list, list]:
    """Run VCU (50 Hz) and sim (100 Hz) in lockstep; returns (states, feedback frames)."""
    states, feedback = [], []
    for k in range(round(seconds / DT)):
        t = t0 + k * DT
        if vcu is not None and k % 2 == 0:
            for msg in vcu.frames(cmds, t):
                if corrupt and k in corrupt and msg.arbitration_id == vcu.codec.message_id(corrupt[k]):
                    msg.data[7] ^= 0xFF  # break the CHECKSUM
                core.receive(msg, t)
        out = core.step(t)
        states.append(out.state)
        feedback.extend(out.feedback)
    return states, feedback


def test_lockstep_frames_in_feedback_frames_out() -> None:
    core = SimCore(CARRIER)
    vcu = FakeVcu()
    cmds = twist_commands(0.8, 0.0, 0.25)
    states, fb = lockstep(core, vcu, cmds, 100.0, 4.0)
    assert len(fb) == 4 * 200  # 50 Hz × 4 wheels, from the very first step
    rx = FrameReceiver(CanCodec(), [WHEEL_FB[w] for w in WHEELS])
    decoded = [rx.receive(m, m.timestamp) for m in fb]
    assert rx.stats.errors == 0 and rx.stats.accepted == len(fb)  # CRC and counters all valid
    assert {d["FAULT"] for d in decoded[:4]} == {"CMD_TIMEOUT"}  # before the first command arrived
    last = {d.name: d for d in decoded[-4:]}
    for i, w in enumerate(CARRIER.wheel_names):
        assert last[WHEEL_FB[w]]["FAULT"] == "NONE"
        assert last[WHEEL_FB[w]]["STEER_ANGLE"] == pytest.approx(math.degrees(cmds[i].steer), abs=0.006)
        assert last[WHEEL_FB[w]]["WHEEL_SPEED"] == pytest.approx(cmds[i].speed, abs=0.0006)
    assert states[-1].twist == pytest.approx([0.8, 0.0, 0.25], abs=2e-3)  # DBC quantisation only
    assert core.adapter.stats.accepted == 4 * 200 and core.adapter.stats.rejected == 0


def test_bad_frames_are_counted_ignored_and_reported_as_cmd_invalid() -> None:
    core = SimCore(CARRIER)
    vcu = FakeVcu()
    lockstep(core, vcu, twist_commands(0.5, 0.0, 0.0), 0.0, 1.0)
    # at tick 10 the FL frame has a bad CRC; the following FL frame then skips a counter value
    states, fb = lockstep(core, vcu, twist_commands(2.0, 0.0, 0.0), 1.0, 0.06, corrupt={0: "WHEEL_CMD_FL"})
    assert core.adapter.stats.per_wheel_rejected == {"FL": 2, "FR": 0, "RL": 0, "RR": 0}
    faults = [CanCodec().decode(m)["FAULT"] for m in fb if m.arbitration_id == CanCodec().message_id("WHEEL_FB_FL")]
    assert faults[:2] == ["CMD_INVALID", "CMD_INVALID"] and faults[2] == "NONE"
    # the FL wheel kept its old 0.5 m/s set-point while the others sped up
    fl = CARRIER.wheel_names.index("FL")
    fr = CARRIER.wheel_names.index("FR")
    assert states[3].speed[fl] == pytest.approx(0.5, abs=1e-3)
    assert states[3].speed[fr] > 0.55


def test_lockstep_watchdog_reports_cmd_timeout_after_ten_missed_cycles() -> None:
    core = SimCore(CARRIER)
    vcu = FakeVcu()
    lockstep(core, vcu, twist_commands(1.0, 0.0, 0.0), 0.0, 2.0)
    states, fb = lockstep(core, None, [], 2.0, 1.0)
    codec = CanCodec()
    fl = [codec.decode(m) for m in fb if m.arbitration_id == codec.message_id("WHEEL_FB_FL")]
    first_timeout = next(i for i, d in enumerate(fl) if d["FAULT"] == "CMD_TIMEOUT")
    # last command at t = 1.98 s; the module stops when it is more than 0.2 s old (t > 2.18 s)
    assert fl[first_timeout].timestamp == pytest.approx(2.20, abs=1e-9)
    assert all(d["FAULT"] == "CMD_TIMEOUT" for d in fl[first_timeout:])
    assert states[-1].speed == (0.0,) * 4 and states[-1].vx == 0.0


def test_lockstep_is_deterministic() -> None:
    def once() -> list:
        core = SimCore(CARRIER, pose=(1.0, 2.0, 0.3))
        return lockstep(core, FakeVcu(), twist_commands(0.6, 0.2, -0.3), 0.0, 2.0)[0]

    assert once() == once()


def test_sim_core_runs_missed_ticks_and_skips_long_stalls() -> None:
    core = SimCore(CARRIER)
    core.step(0.0)
    out = core.step(0.05)
    assert out.ticks == 5 and out.state.t == pytest.approx(0.05) and len(out.feedback) == 4
    assert core.step(0.055).ticks == 0
    out = core.step(10.0)
    assert out.ticks == round(P.max_catchup_s / DT) and core.skipped_s == pytest.approx(9.95 - P.max_catchup_s)


def test_adapter_needs_the_dbc_wheels_and_params_are_validated() -> None:
    bad = load_vehicle("baggage_carrier")
    from bridge.model.vehicle import Wheel, _replace  # test-only access to build an odd vehicle

    odd = _replace(bad, wheels=(*bad.wheels[:3], Wheel("XX", -1.26, -0.55, -1.0, 1.0)))
    with pytest.raises(ConfigError):
        SimCore(odd)
    with pytest.raises(ConfigError):
        SimParams(output_period_s=0.015)
    with pytest.raises(ConfigError):
        SimParams(watchdog_timeout_s=-1.0)
    assert {f.value for f in WheelFault} <= set(CanCodec().signal_specs("WHEEL_FB_FL")["FAULT"].choices)


def test_cli_help_quotes_the_param_defaults() -> None:
    from sim.command import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    text = parser.format_help().replace("\n", " ")
    text = " ".join(text.split())
    assert "(default: the vehicle file's [actuators] value, 0.05 s for the presets)" in text
    assert "(default: the vehicle file's, 0.1 s for the presets)" in text
    assert f"(default {P.watchdog_timeout_s:g} s = 10 WHEEL_CMD cycles)" in text
    args = parser.parse_args(["--x", "1", "--steer-tau", "0.2"])
    from sim.node import config_from_args

    cfg = config_from_args(args)
    assert cfg.pose == (1.0, 0.0, 0.0) and cfg.params.steer_time_constant_s == 0.2
    assert cfg.params.drive_time_constant_s is None  # the vehicle's


def test_cli_plant_flag(monkeypatch: pytest.MonkeyPatch) -> None:
    from sim.command import add_arguments
    from sim.node import config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert f"(default: {P.plant})" in " ".join(parser.format_help().split())  # the help quotes the default
    assert config_from_args(parser.parse_args([])).params.plant == "kinematic"
    if importlib.util.find_spec("mujoco") is not None:
        assert config_from_args(parser.parse_args(["--plant", "dynamic"])).params.plant == "dynamic"
    monkeypatch.setitem(sys.modules, "mujoco", None)  # as if not installed: one line, before any bus opens
    with pytest.raises(ConfigError, match="pip install mujoco"):
        config_from_args(parser.parse_args(["--plant", "dynamic"]))
