"""Kinematics against closed-form cases and properties (forward then inverse, limits, flips)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.model.kinematics import body_twist, limit_product, twist_feasible, wheel_states, wheel_velocity
from bridge.model.se2 import wrap_angle
from bridge.model.vehicle import load_vehicle

CARRIER = load_vehicle("baggage_carrier")
OMNI = load_vehicle("omni")
L75 = math.radians(75)

speeds = st.floats(-2.5, 2.5, allow_nan=False)
rates = st.floats(-1.5, 1.5, allow_nan=False)


def _angle_of_line_ok(steer: float, speed: float, vwx: float, vwy: float) -> bool:
    """Independent check: speed·u(steer) reproduces the contact velocity."""
    return math.isclose(speed * math.cos(steer), vwx, abs_tol=1e-9) and math.isclose(
        speed * math.sin(steer), vwy, abs_tol=1e-9
    )


def test_pure_translation_forward_and_backward() -> None:
    ws = wheel_states(CARRIER, 1.5, 0.0, 0.0)
    assert np.allclose(ws.steer, 0.0) and np.allclose(ws.speed, 1.5) and ws.feasible.all()
    back = wheel_states(CARRIER, -1.5, 0.0, 0.0)
    # reversing keeps the wheels at 0 deg and negates the speed (flip), never 180 deg
    assert np.allclose(back.steer, 0.0) and np.allclose(back.speed, -1.5) and back.flipped.all()


def test_crab_inside_and_outside_the_limit() -> None:
    a = math.radians(60)
    ws = wheel_states(CARRIER, math.cos(a), math.sin(a), 0.0)
    assert np.allclose(ws.steer, a) and np.allclose(ws.speed, 1.0) and ws.feasible.all()
    # pure sideways (90 deg) is outside ±75: nearest limit, speed scaled by cos(15 deg)
    side = wheel_states(CARRIER, 0.0, 1.0, 0.0)
    assert not side.feasible.any()
    assert np.allclose(side.steer, L75)
    assert np.allclose(side.angle_error, math.radians(15))
    assert np.allclose(side.speed, math.cos(math.radians(15)))
    assert wheel_states(OMNI, 0.0, 1.0, 0.0).feasible.all()


def test_rotation_about_the_centre() -> None:
    wz = 0.8
    ws = wheel_states(CARRIER, 0.0, 0.0, wz)
    r = math.hypot(1.26, 0.55)
    assert np.allclose(np.abs(ws.speed), wz * r)
    # each wheel is perpendicular to its radius vector: tan(steer) = -x/y
    for (x, y), steer in zip(CARRIER.positions, ws.steer, strict=True):
        assert math.isclose(math.cos(steer) * x + math.sin(steer) * y, 0.0, abs_tol=1e-12)
        assert abs(steer) == pytest.approx(math.atan2(1.26, 0.55))  # 66.4 deg, inside ±75
    assert ws.feasible.all()


def test_rotation_about_an_icm_outside_the_body() -> None:
    # ICM at (0, R): twist (wz·R, 0, wz); each wheel rolls perpendicular to (w − ICM)
    rad, wz = 6.0, 0.3
    ws = wheel_states(CARRIER, wz * rad, 0.0, wz)
    for (x, y), steer, speed in zip(CARRIER.positions, ws.steer, ws.speed, strict=True):
        dx, dy = x - 0.0, y - rad
        assert math.isclose(math.cos(steer) * dx + math.sin(steer) * dy, 0.0, abs_tol=1e-12)
        assert abs(speed) == pytest.approx(wz * math.hypot(dx, dy))
    # front wheels steer left, rear wheels right (the ICM is beside the centre)
    assert ws.steer[0] > 0 and ws.steer[2] < 0


def test_hold_heading_at_zero_speed() -> None:
    prev = np.array([0.3, -0.2, 0.1, 1.0])
    ws = wheel_states(CARRIER, 0.0, 0.0, 0.0, prev_steer=prev)
    assert np.allclose(ws.steer, prev) and np.allclose(ws.speed, 0.0)
    tiny = wheel_states(CARRIER, 1e-5, -1e-5, 0.0, prev_steer=prev)
    assert np.allclose(tiny.steer, prev) and np.allclose(tiny.speed, 0.0)


def test_flip_on_both_sides_of_the_limit() -> None:
    eps = math.radians(0.5)
    for sign in (1.0, -1.0):
        inside = sign * (L75 - eps)
        ws = wheel_states(CARRIER, math.cos(inside), math.sin(inside), 0.0)
        assert ws.feasible.all() and np.allclose(ws.steer, inside)
        outside = sign * (L75 + eps)
        ws = wheel_states(CARRIER, math.cos(outside), math.sin(outside), 0.0)
        assert not ws.feasible.any() and np.allclose(ws.steer, sign * L75)
        # the mirrored direction behind (180 deg away) is realised by the flip
        back = outside + math.pi
        ws = wheel_states(CARRIER, math.cos(back), math.sin(back), 0.0)
        assert not ws.feasible.any()
        back_in = inside + math.pi
        ws = wheel_states(CARRIER, math.cos(back_in), math.sin(back_in), 0.0)
        assert ws.feasible.all() and ws.flipped.all() and np.allclose(ws.steer, inside)


def test_near_180_degrees() -> None:
    for d in (math.pi - 1e-9, -math.pi + 1e-9, math.pi, -math.pi):
        ws = wheel_states(CARRIER, math.cos(d), math.sin(d), 0.0)
        assert ws.feasible.all() and np.allclose(ws.steer, 0.0, atol=1e-8) and np.allclose(ws.speed, -1.0)
    # omni: near ±180 the wheel chooses the candidate nearer its current angle
    d = math.radians(179)
    ws = wheel_states(OMNI, math.cos(d), math.sin(d), 0.0, prev_steer=np.full(4, math.radians(178)))
    assert np.allclose(ws.steer, d) and np.allclose(ws.speed, 1.0)
    ws = wheel_states(OMNI, math.cos(d), math.sin(d), 0.0, prev_steer=np.zeros(4))
    assert np.allclose(ws.steer, d - math.pi) and np.allclose(ws.speed, -1.0)


def test_wrap_angle_far_below_minus_pi() -> None:
    a = np.array([-3 * math.pi - 0.1, -math.pi - 0.1, 7.0, math.pi, -math.pi])
    w = wrap_angle(a)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))


@settings(max_examples=300, deadline=None)
@given(speeds, speeds, rates)
def test_forward_then_inverse_recovers_the_twist(vx: float, vy: float, wz: float) -> None:
    ws = wheel_states(OMNI, vx, vy, wz, zero_speed=0.0)
    est = body_twist(OMNI, ws.steer, ws.speed)
    assert est.vx == pytest.approx(vx, abs=1e-9)
    assert est.vy == pytest.approx(vy, abs=1e-9)
    assert est.wz == pytest.approx(wz, abs=1e-9)
    assert est.max_lateral_slip < 1e-9


@settings(max_examples=300, deadline=None)
@given(speeds, speeds, rates)
def test_steer_inside_limits_whenever_feasible(vx: float, vy: float, wz: float) -> None:
    ws = wheel_states(CARRIER, vx, vy, wz)
    lo, hi = CARRIER.steer_limits[:, 0], CARRIER.steer_limits[:, 1]
    assert np.all(ws.steer >= lo - 1e-12) and np.all(ws.steer <= hi + 1e-12)
    vwx, vwy = wheel_velocity(vx, vy, wz, CARRIER.positions[:, 0], CARRIER.positions[:, 1])
    for i in range(4):
        if np.hypot(vwx[i], vwy[i]) < 1e-3:
            continue
        # independent angle test: the line of v_w is within ±75 deg of the x axis
        line = math.atan2(vwy[i], vwx[i])
        line_dev = min(abs(line), math.pi - abs(line))
        assert bool(ws.feasible[i]) == (line_dev <= L75 + 1e-9)
        if ws.feasible[i]:
            assert _angle_of_line_ok(ws.steer[i], ws.speed[i], vwx[i], vwy[i])
            assert ws.direction[i] == (-1.0 if ws.speed[i] < 0 else 1.0)
    if ws.feasible.all():
        est = body_twist(CARRIER, ws.steer, ws.speed)
        live = np.hypot(vwx, vwy) >= 1e-3
        if live.all():
            assert (est.vx, est.vy, est.wz) == pytest.approx((vx, vy, wz), abs=1e-9)


def test_inverse_reports_slip() -> None:
    # all wheels straight ahead but the front ones slower: not a rigid motion -> lateral slip 0,
    # longitudinal residual; wheels toe-in: lateral slip
    steer = np.array([0.2, -0.2, 0.0, 0.0])
    est = body_twist(CARRIER, steer, np.ones(4))
    assert est.max_lateral_slip > 0.05
    assert est.lateral_slip[0] == pytest.approx(-est.lateral_slip[1])


def test_limit_product_sign_matches_angles() -> None:
    for deg in range(-180, 181, 5):
        a = math.radians(deg)
        p = limit_product(math.cos(a), math.sin(a), -L75, L75)
        line_dev = min(abs(a), math.pi - abs(a))
        if abs(line_dev - L75) > 1e-6:
            assert (p < 0) == (line_dev < L75), deg


def test_symbolic_twin_equals_numpy() -> None:
    casadi = pytest.importorskip("casadi")
    vx, vy, wz = casadi.SX.sym("vx"), casadi.SX.sym("vy"), casadi.SX.sym("wz")
    rng = np.random.default_rng(3)
    for w in CARRIER.wheels:
        sx, sy = wheel_velocity(vx, vy, wz, w.x, w.y)
        prod = limit_product(sx, sy, w.steer_min, w.steer_max)
        f = casadi.Function("f", [vx, vy, wz], [sx, sy, prod])
        for _ in range(20):
            t = rng.uniform(-2, 2, 3)
            nx, ny = wheel_velocity(*t, w.x, w.y)
            out = [float(o) for o in f(*t)]
            assert out[0] == pytest.approx(nx) and out[1] == pytest.approx(ny)
            assert out[2] == pytest.approx(float(limit_product(nx, ny, w.steer_min, w.steer_max)))


def test_twist_feasible_and_s_aws() -> None:
    assert twist_feasible(CARRIER, 1.0, 0.0, 0.2)
    assert not twist_feasible(CARRIER, 0.0, 1.0, 0.0)
    s_aws = load_vehicle("s_aws")
    assert twist_feasible(s_aws, 1.0, 0.0, 0.2)
    assert not twist_feasible(s_aws, 1.0, 0.3, 0.0)  # crab is not an S-AWS motion


V90 = load_vehicle("baggage_carrier_90")


def test_half_turn_wheel_holds_its_limit_within_the_flip_hysteresis() -> None:
    prev = np.full(4, math.radians(89.6))
    d = math.radians(91.0)
    ws = wheel_states(V90, math.cos(d), math.sin(d), 0.0, prev_steer=prev)
    assert np.allclose(ws.steer, 0.5 * math.pi) and np.allclose(ws.speed, math.cos(math.radians(1.0)))
    assert not ws.feasible.any() and np.allclose(ws.angle_error, math.radians(1.0))
    # without the hysteresis, or past it, the flip: −89° rolling backwards
    for kw, deg in (({"flip_hysteresis": 0.0}, 91.0), ({}, 100.5)):
        d = math.radians(deg)
        ws = wheel_states(V90, math.cos(d), math.sin(d), 0.0, prev_steer=prev, **kw)
        assert np.allclose(ws.steer, d - math.pi) and np.allclose(ws.speed, -1.0) and ws.feasible.all()
    # from the other side the flipped angle is the near one: no hold
    ws = wheel_states(V90, math.cos(math.radians(91.0)), math.sin(math.radians(91.0)), 0.0, prev_steer=-prev)
    assert np.allclose(ws.steer, math.radians(-89.0)) and ws.feasible.all()


@settings(max_examples=300, deadline=None)
@given(speeds, speeds, rates, st.lists(st.floats(-math.pi, math.pi), min_size=4, max_size=4))
def test_flip_hysteresis_changes_nothing_below_or_at_a_full_turn(vx, vy, wz, prev) -> None:
    """Only wheels with π ≤ range < 2π have a limit that a line crosses while both sides are
    reachable: ±75° and ±180° wheels are unaffected."""
    for vehicle in (CARRIER, OMNI):
        p = np.clip(np.array(prev), vehicle.steer_limits[:, 0], vehicle.steer_limits[:, 1])
        a = wheel_states(vehicle, vx, vy, wz, prev_steer=p)
        b = wheel_states(vehicle, vx, vy, wz, prev_steer=p, flip_hysteresis=0.0)
        for f in ("steer", "speed", "feasible", "angle_error", "flipped"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), f
