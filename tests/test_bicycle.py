"""The paper's bicycle case (Fig. ``instance_0_half``): front wheels ±75°, rear wheels locked at ±0.001°.

Three layouts: the rear wheels symmetric to the front (x = −1.26 m), moved forward beside the
control centre (x = 0), and the shipped ``bicycle`` preset (control centre on the rear axle,
2.52 m wheelbase). What is checked here:

- the search's primitive table of the symmetric layout is not empty: straight driving is exact
  translations, and turning uses ICMs on the locked rear axle line (x = −1.26 m) — before, the
  last ε ring was tested as ICMs 1.4e4 m away (0.005° at the rear wheels, beyond 0.001°) and no
  ICM of the grid lay on the axle line;
- the Dubins goal connections of that layout turn about the rear axle and end on the goal;
- plans on car-park pairs (``work_budget=True``: the outcome does not depend on the machine's
  speed) pass verification, and an independent recomputation from the knots finds every wheel
  inside its limits at every knot and the locked wheels' slip between knots within the
  verifier's documented allowance. Before the fix the rear-forward layout failed verification on
  most pairs: the inner rear wheel slipped 0.02–0.05 rad between knots (the NLP shared one slip
  cone between both rear wheels, the outer's).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bridge.errors import ConfigError
from bridge.model.maps import load_parking_lot
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, Wheel, load_vehicle
from planner.ocp_stage import ModelOptions, stage_function
from planner.primitives import (
    axle_offset,
    build_table,
    connections,
    ends_at,
    icm_feasible,
    icm_or_translation_feasible,
    icm_samples,
    min_turn_radius,
    zeta_feasible,
)
from planner.verify import VerifyParams

LOCK = math.radians(0.001)
CARRIER = load_vehicle("baggage_carrier")
FRONT_REACH = 0.55 + 2.52 * math.tan(math.radians(15.0))  # m: the inner front wheel at 75°


def rear_locked(rear_x: float | None = None, name: str = "bicycle_test") -> Vehicle:
    """The baggage carrier with its rear wheels locked at ±0.001°, optionally moved to ``rear_x``."""
    wheels = tuple(
        Wheel(w.name, w.x if rear_x is None else rear_x, w.y, -LOCK, LOCK) if w.name.startswith("R") else w
        for w in CARRIER.wheels
    )
    return dataclasses.replace(CARRIER, wheels=wheels, name=name)


SYMMETRIC = rear_locked(name="bicycle_symmetric")
FORWARD = rear_locked(0.0, name="bicycle_forward")


# --------------------------------------------------------------------------- primitives


def test_symmetric_rear_layout_drives_straight_and_turns_about_the_rear_axle() -> None:
    table = build_table(SYMMETRIC)
    assert table.size > 0
    z = table.zeta
    straight = z[z[:, 2] == 0.0]
    # exact translations (no yaw) forward and backward along the body x axis (0.707 m: the arc cap)
    assert np.all(np.abs(straight[:, 1]) < 1e-9)
    assert sorted(np.round(straight[:, 0], 6).tolist()) == [-0.707107, 0.707107]
    # every turning primitive rotates about a point of the rear axle line, beyond the front reach
    turning = z[z[:, 2] != 0.0]
    assert len(turning) >= 8
    icm = np.column_stack([-turning[:, 1] / turning[:, 2], turning[:, 0] / turning[:, 2]])
    np.testing.assert_allclose(icm[:, 0], -1.26, atol=1e-9)
    assert np.all(np.abs(icm[:, 1]) >= FRONT_REACH - 1e-9)
    assert {np.sign(icm[:, 1]).min(), np.sign(icm[:, 1]).max()} == {-1.0, 1.0}  # both ways
    assert {np.sign(turning[:, 0]).min(), np.sign(turning[:, 0]).max()} == {-1.0, 1.0}  # forward and back
    assert np.all(zeta_feasible(SYMMETRIC, z))
    # the grid alone keeps only the two straight ring points; the authors' table stops there
    assert table.icm_feasible == 2
    assert build_table(SYMMETRIC, axle_line=False).size == 2


def test_ring_as_translation_changes_nothing_without_locked_wheels() -> None:
    """The last ε ring tested as translations keeps the same grid points as the ICM test for every
    shipped preset without locked wheels (their tables must not change)."""
    for name in ("baggage_carrier", "baggage_carrier_90", "s_aws", "omni"):
        v = load_vehicle(name)
        for n_eps, n_psi in ((8, 8), (8, 16), (16, 16)):
            icm = icm_samples(n_eps, n_psi)[2]
            np.testing.assert_array_equal(icm_or_translation_feasible(v, icm), icm_feasible(v, icm))
        assert axle_offset(v) == 0.0
    # ... while for the symmetric bicycle it is what keeps straight driving
    icm = icm_samples(8, 8)[2]
    assert not icm_feasible(SYMMETRIC, icm).any()
    assert icm_or_translation_feasible(SYMMETRIC, icm).sum() == 2


def test_locked_axle_offsets_and_turning_radii() -> None:
    assert axle_offset(SYMMETRIC) == pytest.approx(-1.26)
    assert axle_offset(FORWARD) == 0.0 and axle_offset(load_vehicle("bicycle")) == 0.0
    # turning about (−1.26, ±ρ): the inner front wheel, 2.52 m ahead, needs atan(2.52 / (ρ − 0.55)) ≤ 75°
    assert min_turn_radius(SYMMETRIC) == pytest.approx(FRONT_REACH, rel=1e-2)
    assert min_turn_radius(FORWARD) == pytest.approx(0.55 + 1.26 / math.tan(math.radians(75.0)), rel=1e-2)


def test_symmetric_rear_goal_connections_turn_about_the_rear_axle() -> None:
    rho = min_turn_radius(SYMMETRIC) * 1.25
    rng = np.random.default_rng(3)
    found = 0
    for _ in range(40):
        p = np.array([*rng.uniform(-10, 10, 2), rng.uniform(-4, 4)])
        g = np.array([*rng.uniform(-10, 10, 2), rng.uniform(-4, 4)])
        for c in connections(SYMMETRIC, p, g, rho):
            assert ends_at(p, c.segments, g)
            assert np.all(zeta_feasible(SYMMETRIC, np.array(c.segments)))
            found += c.kind == "dubins"
    assert found >= 40  # several words per pair (without the axle offset: none were feasible)


def test_a_vehicle_whose_locked_wheels_disagree_has_no_table_and_one_clear_error() -> None:
    """Front wheels locked at 10°, rear at 0°: three different axle lines, no common ICM but single
    points, no translation either — an empty table, which the search reports as a ConfigError."""
    ten = math.radians(10.0)
    wheels = tuple(
        Wheel(w.name, w.x, w.y, ten - LOCK, ten + LOCK) if w.name.startswith("F") else w for w in SYMMETRIC.wheels
    )
    stuck = dataclasses.replace(SYMMETRIC, wheels=wheels, name="stuck")
    assert build_table(stuck).size == 0
    from planner.methods import plan

    lot = load_parking_lot()
    with pytest.raises(ConfigError, match="no manoeuvre of the search's ICM grid"):
        plan(lot.map, lot.starts[0], lot.ends[0], stuck, "search")


# --------------------------------------------------------------------------- the NLP


def test_every_locked_wheel_has_its_own_slip_cones() -> None:
    """Both locked rear wheels share the rolling equality (the same row: no lateral velocity at the
    axle) but not the slip cones: the same lateral velocity is a larger angle at the slower, inner
    wheel. Three cone samples (quarter, middle, late) × two sides × two wheels."""
    _, counts = stage_function(FORWARD, ModelOptions())
    assert counts["fixed"] == 1
    assert counts["slip"] == 12
    _, counts_carrier = stage_function(CARRIER, ModelOptions())
    assert "fixed" not in counts_carrier and "slip" not in counts_carrier


# --------------------------------------------------------------------------- plans


def _dense_rear_slip(traj: Trajectory, vehicle: Vehicle, per_interval: int = 40) -> np.ndarray:
    """(N,) worst slip angle (rad) of each wheel between knots, recomputed here from the knots: the
    motion the trajectory implies is constant world-frame acceleration per interval."""
    yaw = traj.pose[:, 2]
    c, s = np.cos(yaw), np.sin(yaw)
    vel = np.column_stack([c * traj.twist[:, 0] - s * traj.twist[:, 1], s * traj.twist[:, 0] + c * traj.twist[:, 1],
                           traj.twist[:, 2]])
    worst = np.zeros(vehicle.n_wheels)
    tau = np.linspace(0.0, 1.0, per_interval + 1)[1:-1]
    for k, dt in enumerate(traj.dt):
        acc = (vel[k + 1] - vel[k]) / dt
        th = yaw[k] + vel[k, 2] * tau * dt + 0.5 * acc[2] * (tau * dt) ** 2
        vw = vel[k][None, :] + acc[None, :] * (tau * dt)[:, None]
        ct, st = np.cos(th), np.sin(th)
        bvx, bvy = ct * vw[:, 0] + st * vw[:, 1], -st * vw[:, 0] + ct * vw[:, 1]
        for i, (px, py) in enumerate(vehicle.positions):
            cx, cy = bvx - vw[:, 2] * py, bvy + vw[:, 2] * px
            rolling = np.hypot(cx, cy) > VerifyParams().still_speed
            if rolling.any():
                ang = np.abs(np.arctan2(cy[rolling], np.abs(cx[rolling])))  # from straight, either way
                worst[i] = max(worst[i], float(ang.max()))
    return worst


def _knot_angle_excess(traj: Trajectory, vehicle: Vehicle) -> np.ndarray:
    """(N,) worst excess (rad) of each moving wheel's rolling direction beyond its limits at the knots."""
    px, py = vehicle.positions[:, 0], vehicle.positions[:, 1]
    cx = traj.twist[:, 0:1] - traj.twist[:, 2:3] * py
    cy = traj.twist[:, 1:2] + traj.twist[:, 2:3] * px
    lo, hi = vehicle.steer_limits[:, 0], vehicle.steer_limits[:, 1]
    mid = 0.5 * (lo + hi)
    rel = np.mod(np.arctan2(cy, cx) - mid + math.pi / 2, math.pi) - math.pi / 2  # either rolling direction
    excess = np.where(np.hypot(cx, cy) > 1e-3, np.abs(rel) - 0.5 * (hi - lo), -np.inf)
    return excess.max(axis=0)


#: car-park pairs on which the rear-forward layout failed verification before the fix (inner rear
#: wheel slipping 0.0103–0.034 rad between knots) and the symmetric layout could not search.
PAIRS = {"forward": ("s0-e5", "s4-e5"), "preset": ("s1-e0",), "symmetric": ("s1-e0",)}


@pytest.mark.parametrize(("layout", "pair"), [(k, p) for k, ps in PAIRS.items() for p in ps])
def test_rear_locked_plans_verify_with_every_wheel_inside_its_limits(layout: str, pair: str) -> None:
    from planner.methods import plan

    vehicle = {"forward": FORWARD, "symmetric": SYMMETRIC, "preset": load_vehicle("bicycle")}[layout]
    lot = load_parking_lot()
    i, j = (int(v) for v in pair[1:].split("-e"))
    traj = plan(lot.map, lot.starts[i], lot.ends[j], vehicle, "c-aws", work_budget=True)  # raises if unverified
    np.testing.assert_allclose(traj.pose[-1, :2], lot.ends[j][:2], atol=1e-6)
    # at the knots: every wheel inside its limits (locked wheels: within 0.05 of their ±0.001°)
    excess = _knot_angle_excess(traj, vehicle)
    half = 0.5 * (vehicle.steer_limits[:, 1] - vehicle.steer_limits[:, 0])
    assert np.all(excess <= np.minimum(1e-3, 0.05 * half) + 1e-12), excess
    # the commanded rear angles are the locked ones
    rear = [k for k, w in enumerate(vehicle.wheels) if w.name.startswith("R")]
    assert np.all(np.abs(traj.steer[:, rear]) <= LOCK + 1e-12)
    # between knots: the locked wheels slip at most the verifier's allowance for a nonholonomic wheel
    slip = _dense_rear_slip(traj, vehicle)[rear]
    assert np.all(slip <= VerifyParams().slip_tol + 1e-9), slip


def test_a_turn_from_rest_is_split_for_a_locked_wheel_only() -> None:
    """A turning first step from rest: the bicycle's knot grid gives it three pieces (only the
    first has to be straight: a locked wheel cannot roll through an interval that starts at rest
    and turns); the baggage carrier's grid is the path's, unchanged."""
    from planner.problem import REST_TURN_PIECES, OptimizerParams, Problem, StartState
    from sim.synthetic_paths import search_like

    bicycle = load_vehicle("bicycle")
    segments = [(0.6, 0.0, 0.4, 0.5), (1.5, 0.0, 0.0, 2.0)]  # 0.2 rad in 0.5 s: one search step
    for vehicle, first_pieces in ((bicycle, REST_TURN_PIECES), (CARRIER, 1)):
        ref = search_like(vehicle, segments)
        assert abs(ref.pose[1, 2] - ref.pose[0, 2]) > 0.1 and ref.dt[0] < 0.6  # one turning step
        prob = Problem.prepare(ref, vehicle, StartState(*ref.pose[0]), ref.pose[-1], OptimizerParams())
        assert int(np.sum(prob.source_knot[:-1] == 0)) == first_pieces
