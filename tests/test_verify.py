"""The independent verifier: it passes a clean trajectory and catches each kind of violation.

Trajectories here are built by hand from piecewise-constant world accelerations (the motion model
the verifier assumes between knots), with closed-form expectations for the worst values.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.model.kinematics import wheel_states
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, load_vehicle
from planner.verify import VerifyParams, sample, verify
from sim.synthetic_paths import edt_field


def from_accels(
    vehicle: Vehicle,
    accs: list[tuple[float, float, float]],
    dts: list[float],
    *,
    pose0: tuple[float, float, float] = (0.0, 0.0, 0.0),
    vel0: tuple[float, float, float] = (0.0, 0.0, 0.0),
    phase: list[int] | None = None,
) -> Trajectory:
    """Knots of the exact motion under constant world accelerations (ẍ, ÿ, θ̈) per interval."""
    p = [np.array(pose0, dtype=float)]
    v = [np.array(vel0, dtype=float)]
    for a, dt in zip(accs, dts, strict=True):
        a = np.asarray(a, dtype=float)
        p.append(p[-1] + v[-1] * dt + 0.5 * a * dt * dt)
        v.append(v[-1] + a * dt)
    pose, vel = np.array(p), np.array(v)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    twist = np.column_stack([c * vel[:, 0] + s * vel[:, 1], -s * vel[:, 0] + c * vel[:, 1], vel[:, 2]])
    n = len(p)
    shape = (n, vehicle.n_wheels)
    steer, speed, direction = np.zeros(shape), np.zeros(shape), np.ones(shape)
    prev = None
    for k in range(n):
        ws = wheel_states(vehicle, *twist[k], prev_steer=prev)
        steer[k], speed[k], direction[k], prev = ws.steer, ws.speed, ws.direction, ws.steer
    return Trajectory(
        t=np.concatenate([[0.0], np.cumsum(dts)]), pose=pose, twist=twist, steer=steer, speed=speed,
        direction=direction, phase=np.array(phase if phase is not None else [0] * n),
        wheel_names=vehicle.wheel_names, method="test", vehicle=vehicle.name,
    )


def drive(vehicle: Vehicle, vx: float, vy: float, wz: float, cruise: float, ramp: float = 1.5) -> Trajectory:
    """Speed up along a constant world direction, cruise, stop (no rotation unless wz)."""
    a = (vx / ramp, vy / ramp, wz / ramp)
    return from_accels(vehicle, [a, (0.0, 0.0, 0.0), tuple(-x for x in a)], [ramp, cruise, ramp])


@pytest.fixture(scope="module")
def carrier() -> Vehicle:
    return load_vehicle("baggage_carrier")


def test_clean_trajectory_passes(carrier):
    traj = drive(carrier, 2.0, 0.5, 0.0, 3.0)
    rep = verify(traj, carrier, start=(0.0, 0.0, 0.0), goal=traj.pose[-1])
    assert rep.ok, rep.summary()
    assert rep["wheel_speed"].value == pytest.approx(math.hypot(2.0, 0.5), rel=1e-9)
    assert rep["wheel_accel"].value == pytest.approx(math.hypot(2.0, 0.5) / 1.5, rel=1e-6)


def test_reversing_is_inside_the_limits_thanks_to_the_flip(carrier):
    traj = drive(carrier, -1.5, 0.0, 0.0, 2.0)
    rep = verify(traj, carrier)
    assert rep.ok, rep.summary()
    assert rep["steer_angle"].value == 0.0


def test_wheel_speed_violation(carrier):
    rep = verify(drive(carrier, 2.6, 0.0, 0.0, 2.0, ramp=2.0), carrier)
    assert not rep["wheel_speed"].ok
    assert rep["wheel_speed"].value == pytest.approx(2.6, rel=1e-9)
    assert rep["wheel_accel"].ok


def test_wheel_acceleration_violation_and_centripetal_term(carrier):
    rep = verify(drive(carrier, 2.0, 0.0, 0.0, 1.0, ramp=0.5), carrier)
    assert not rep["wheel_accel"].ok
    assert rep["wheel_accel"].value == pytest.approx(4.0, rel=1e-6)
    # turning in place at a constant 1 rad/s: every contact point accelerates by ω²·|w| (eq. 7)
    omni = load_vehicle("omni")
    w = 1.0
    traj = from_accels(omni, [(0.0, 0.0, 0.0)], [2.0], vel0=(0.0, 0.0, w))
    r = np.hypot(omni.positions[:, 0], omni.positions[:, 1]).max()
    assert verify(traj, omni)["wheel_accel"].value == pytest.approx(w * w * r, rel=1e-6)


def test_steering_angle_violation_crab_at_80_degrees(carrier):
    ang = math.radians(80.0)
    traj = drive(carrier, 1.5 * math.cos(ang), 1.5 * math.sin(ang), 0.0, 2.0)
    rep = verify(traj, carrier)
    assert not rep["steer_angle"].ok and not rep["steer_angle_knots"].ok
    assert rep["steer_angle"].value == pytest.approx(math.radians(5.0), abs=1e-9)
    assert verify(traj, load_vehicle("omni")).ok  # no limits: fine


def test_steering_rate_while_rolling(carrier):
    # rolling along +x, then a sideways acceleration bends the wheel direction by ~25° in 0.1 s
    accs = [(0.0, 0.0, 0.0), (0.0, 7.0, 0.0), (0.0, 0.0, 0.0)]
    traj = from_accels(carrier, accs, [1.0, 0.1, 1.0], vel0=(1.5, 0.0, 0.0))
    rep = verify(traj, carrier, params=VerifyParams())
    assert not rep["steer_rate"].ok
    assert rep["steer_rate"].value > 2.0 * carrier.max_steer_rate


def test_resteering_at_rest_needs_the_time(carrier):
    """Stop after driving along x, then drive along y: the wheels turn 90°... beyond ±75°, so use a
    45° crab: re-steering 45° at π/3 rad/s takes 0.75 s of standstill."""
    def stop_and_go(dwell: float) -> Trajectory:
        a = 1.0
        accs = [(a, 0.0, 0.0), (-a, 0.0, 0.0), (0.0, 0.0, 0.0), (a / math.sqrt(2), a / math.sqrt(2), 0.0)]
        return from_accels(carrier, accs, [1.0, 1.0, dwell, 1.0])

    assert not verify(stop_and_go(0.3), carrier)["steer_rate"].ok
    rep = verify(stop_and_go(0.8), carrier)
    assert rep["steer_rate"].ok, rep.summary()


def test_yaw_rate_and_yaw_acceleration(carrier):
    omni = load_vehicle("omni")
    traj = from_accels(omni, [(0.0, 0.0, 1.0), (0.0, 0.0, -1.0)], [1.2, 1.2])
    rep = verify(traj, omni)
    assert not rep["yaw_rate"].ok and rep["yaw_rate"].value == pytest.approx(1.2, rel=1e-9)
    assert not rep["yaw_accel"].ok and rep["yaw_accel"].value == pytest.approx(1.0, rel=1e-9)


def test_continuity_start_goal_and_keyframes(carrier):
    traj = drive(carrier, 2.0, 0.0, 0.0, 2.0)
    pose = traj.pose.copy()
    pose[2, 1] += 0.01  # a knot off the implied motion
    bad = Trajectory(traj.t, pose, traj.twist, traj.steer, traj.speed, traj.direction, traj.phase, traj.wheel_names)
    rep = verify(bad, carrier)
    assert not rep["continuity"].ok and rep["continuity"].value == pytest.approx(0.01, rel=1e-6)
    rep = verify(traj, carrier, start=(0.0, 0.1, 0.0), goal=(0.0, 0.0, 0.0))
    assert not rep["start_pose"].ok and not rep["goal_pose"].ok
    assert not verify(traj, carrier, start=(0.0, 0.0, 0.0, 1.0, 0.0, 0.0))["start_twist"].ok
    # a phase change at a knot where the robot moves is not a keyframe at rest
    moving_key = Trajectory(traj.t, traj.pose, traj.twist, traj.steer, traj.speed, traj.direction,
                            np.array([0, 0, 1, 1]), traj.wheel_names)
    assert not verify(moving_key, carrier)["keyframe_rest"].ok


def test_s_aws_lateral_motion_is_caught():
    saws = load_vehicle("s_aws")
    rep = verify(drive(saws, 1.0, 0.3, 0.0, 1.0), saws)
    assert not rep["lateral"].ok and not rep["lateral_knots"].ok
    assert verify(drive(saws, 1.0, 0.0, 0.0, 1.0), saws).ok


def test_collision_with_the_distance_field(carrier):
    traj = drive(carrier, 2.0, 0.0, 0.0, 3.0)  # footprint sweeps y ∈ [-1.1, 1.1], x up to ~11.8
    clear = verify(traj, carrier, distance_field=edt_field([(4.0, 6.0, 1.5, 3.0)]))
    assert clear["clearance"].ok
    assert clear["clearance"].value == pytest.approx(0.4, abs=0.1)
    hit = verify(traj, carrier, distance_field=edt_field([(4.0, 6.0, 1.0, 3.0)]))
    assert not hit["clearance"].ok and hit["clearance"].value < 0.0
    # a small post fully inside the footprint at a knot (no boundary point touches it)
    post = verify(traj, carrier, distance_field=edt_field([(-0.1, 0.1, -0.1, 0.1)]))
    assert not post["clearance"].ok


def test_dense_samples_cover_every_interval(carrier):
    traj = drive(carrier, 2.0, 0.0, 0.0, 3.0)
    prm = VerifyParams(sample_dt=0.01)
    smp = sample(traj, prm)
    assert smp.t[0] == 0.0 and smp.t[-1] == pytest.approx(traj.t[-1])
    assert np.max(np.diff(smp.t)) <= 0.01 + 1e-12
    np.testing.assert_allclose(smp.pose[-1], traj.pose[-1], atol=1e-9)


def test_skipped_checks_are_not_reported(carrier):
    accs = [(0.0, 0.0, 0.0), (0.0, 7.0, 0.0), (0.0, 0.0, 0.0)]
    traj = from_accels(carrier, accs, [1.0, 0.1, 1.0], vel0=(1.5, 0.0, 0.0))
    full = verify(traj, carrier)
    assert not full["steer_rate"].ok
    part = verify(traj, carrier, params=VerifyParams(skip=("steer_rate",)))
    assert "steer_rate" not in part.checks
    assert set(part.checks) == set(full.checks) - {"steer_rate"}
    assert {c.name for c in part.failed()} == {c.name for c in full.failed()} - {"steer_rate"}


def test_half_turn_wheel_is_timed_by_its_servo_travel_not_by_its_rolling_line():
    """A ±90° crab (wheels at 90°) that stops and leaves along 115°: the line is 25° away, but the
    servo cannot pass 90°, so the wheels swing 155° to −65°, 2.6 s at 60°/s. A 1 s stop passes
    for a full-turn (OMNI) wheel, which turns 25°, and fails for the ±90° one; 3 s passes both."""
    v90, omni = load_vehicle("baggage_carrier_90"), load_vehicle("omni")
    a = 0.5
    d = math.radians(115.0)
    go = (a * math.cos(d), a * math.sin(d), 0.0)
    stop = tuple(-x for x in go)
    for dwell, ok90 in ((1.0, False), (3.0, True)):
        accs = [(0.0, a, 0.0), (0.0, -a, 0.0), (0.0, 0.0, 0.0), go, stop]
        dts = [1.5, 1.5, dwell, 1.5, 1.5]
        phase = [0, 0, 1, 2, 2, 2]
        rep = verify(from_accels(v90, accs, dts, phase=phase), v90)
        assert rep["steer_rate"].ok is ok90, rep.summary()
        if not ok90:  # 155° over the stop and 0.1 s either side of it (below 0.05 m/s the heading is free)
            assert rep["steer_rate"].value == pytest.approx(math.radians(155.0) / (dwell + 0.2), rel=0.03)
        assert verify(from_accels(omni, accs, dts, phase=phase), omni)["steer_rate"].ok
