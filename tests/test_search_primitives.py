"""The search's building blocks: the authors' primitive table, SE(2) arcs, wheel representations,
edge timing in real units, goal connections and the collision checker's rigour."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from shapely import Polygon, box
from shapely.affinity import rotate, translate
from shapely.ops import unary_union

from bridge.model.kinematics import wheel_states
from bridge.model.maps import OccupancyMap, load_parking_lot
from bridge.model.se2 import compose, se2_exp, se2_log
from bridge.model.vehicle import Wheel, load_vehicle
from planner.collision import FootprintChecker
from planner.expansion import EdgeModel, WheelState
from planner.primitives import (
    build_table,
    connections,
    ends_at,
    min_duration,
    min_turn_radius,
    wheel_reps,
    zeta_feasible,
)
from planner.search import SearchParams

CARRIER = load_vehicle("baggage_carrier")
AUTHORS = {"max_arc": math.sqrt(2) / 2}  # the authors' arc cap; every other table setting is theirs


def _rear_locked(front_x: float, rear_x: float, rear_limit: float):
    wheels = tuple(
        Wheel(w.name, front_x if w.name[0] == "F" else rear_x, w.y,
              -rear_limit if w.name[0] == "R" else w.steer_min, rear_limit if w.name[0] == "R" else w.steer_max)
        for w in CARRIER.wheels
    )
    return dataclasses.replace(CARRIER, wheels=wheels)


@pytest.mark.parametrize(("vehicle", "icms", "prims"), [
    (CARRIER, 46, 122),                                               # ±75°
    (load_vehicle("baggage_carrier_90"), 81, 259),                    # ±90°
    (CARRIER.with_steer_limits(-math.pi, math.pi), 81, 259),          # unlimited
    (CARRIER.with_steer_limits(-math.pi / 3, math.pi / 3), 16, 50),   # ±60°
    (_rear_locked(1.26, -1.26, 2e-4), 2, 2),                          # bicycle, centre offset −L/2
    # The authors' "centre offset 0" bicycle: rear axle at the centre, front axle left at +1.26 m
    # (so a 1.26 m wheelbase); our bicycle preset has the full 2.52 m and gets 8 / 30.
    (_rear_locked(1.26, 0.0, 2e-4), 21, 58),
    (load_vehicle("bicycle"), 8, 30),
])
def test_primitive_table_counts_match_the_authors(vehicle, icms: int, prims: int) -> None:
    # axle_line=False: the authors' grid alone (this project also samples a locked rear axle line)
    table = build_table(vehicle, **AUTHORS, axle_line=False)
    assert (table.icm_feasible, table.icm_total, table.size) == (icms, 81, prims)
    # The authors cap the control centre's arc, so every primitive moves it at most 0.707 m.
    arc = np.where(np.abs(table.zeta[:, 2]) > 1e-12, np.hypot(table.zeta[:, 0], table.zeta[:, 1]),
                   np.hypot(table.end[:, 0], table.end[:, 1]))
    assert np.all(arc <= math.sqrt(2) / 2 + 1e-9)
    assert np.all(np.abs(table.zeta[:, 2]) <= math.pi / 4 + 1e-12)


def test_locked_rear_axle_line_adds_turns_only_where_the_grid_misses_the_line() -> None:
    """The symmetric bicycle's grid keeps only straight driving; its rear axle line (x = −1.26 m)
    adds turning primitives. Where the axle passes through the control centre the line is the
    grid's y-axis ray and adds nothing (the authors' counts hold)."""
    sym = _rear_locked(1.26, -1.26, 2e-4)
    assert build_table(sym, **AUTHORS).size > build_table(sym, **AUTHORS, axle_line=False).size == 2
    for vehicle in (_rear_locked(1.26, 0.0, 2e-4), load_vehicle("bicycle"), CARRIER):
        ours, theirs = build_table(vehicle, **AUTHORS), build_table(vehicle, **AUTHORS, axle_line=False)
        np.testing.assert_array_equal(ours.zeta, theirs.zeta)


def test_table_primitives_are_realisable_by_every_wheel() -> None:
    table = build_table(CARRIER)
    lim = CARRIER.steer_limits
    for z in table.zeta:
        ws = wheel_states(CARRIER, *z, guard=False)
        assert ws.feasible.all()
        assert np.all(ws.steer >= lim[:, 0] - 1e-9) and np.all(ws.steer <= lim[:, 1] + 1e-9)
    s_aws = build_table(load_vehicle("s_aws"))
    assert np.all(s_aws.zeta[:, 1] == 0.0)  # S-AWS: no lateral velocity at the centre


def test_wheel_reps_agree_with_the_kinematics_module() -> None:
    rng = np.random.default_rng(3)
    zeta = rng.normal(size=(400, 3))
    reps = wheel_reps(CARRIER, zeta)
    for z, ok, arc, ang, repok in zip(zeta, reps.feasible, reps.arc, reps.angle, reps.ok, strict=True):
        ws = wheel_states(CARRIER, *z, guard=False)
        assert ok == bool(ws.feasible.all())
        np.testing.assert_allclose(arc, np.abs(ws.speed), atol=1e-12)
        if ok:
            chosen = np.where(repok[:, 1] & ~repok[:, 0], ang[:, 1], ang[:, 0])
            np.testing.assert_allclose(chosen, ws.steer, atol=1e-9)
            assert np.all((repok[:, 1] & ~repok[:, 0]) == ws.flipped)


def test_se2_exp_log_round_trip_and_composition() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(size=(200, 3)) * [3.0, 3.0, 1.0]
    np.testing.assert_allclose(se2_log(se2_exp(z)), z, atol=1e-12)
    # Two halves of an arc compose to the whole arc.
    p = np.array([1.0, -2.0, 0.7])
    for zz in z[:20]:
        half = compose(compose(p, se2_exp(zz / 2)), se2_exp(zz / 2))
        np.testing.assert_allclose(half, compose(p, se2_exp(zz)), atol=1e-12)


def test_min_duration_is_the_smallest_feasible_step() -> None:
    rng = np.random.default_rng(1)
    d = rng.normal(size=(500, 5)) * 0.6
    b = rng.normal(size=(500, 5)) * 1.5
    a = np.array([2.5, 2.5, 2.5, 2.5, math.pi / 4])
    lower = np.abs(rng.normal(size=500)) * 0.3 + 0.01
    for end_at_rest in (False, True):
        t = min_duration(d, b, a, lower, end_at_rest=end_at_rest)

        def ok(tt: np.ndarray, e: bool = end_at_rest) -> np.ndarray:
            tol = 1e-9 * (1 + np.abs(d) / tt[:, None])
            good = np.all(np.abs(d / tt[:, None] - b) <= a * tt[:, None] + tol, axis=1)
            return good & (~e | np.all(np.abs(d / tt[:, None]) <= a * tt[:, None] + tol, axis=1))

        assert ok(t).all() and np.all(t >= lower)
        for f in np.linspace(0.0, 0.999, 200):  # nothing shorter works
            tt = lower + (t - lower) * f
            assert not np.any(ok(tt) & (tt < t * (1 - 1e-6)))


def test_edge_costs_are_times_in_real_units() -> None:
    model = EdgeModel(CARRIER)
    table = build_table(CARRIER, max_arc=1.0)
    moves = table.moves
    straight = int(np.flatnonzero((np.abs(table.zeta[:, 1]) < 1e-12) & (np.abs(table.zeta[:, 2]) < 1e-12)
                                  & (table.zeta[:, 0] > 0))[0])
    rest = WheelState(np.zeros(4), np.zeros(4, np.int8), np.zeros(5), False)
    eb = model.step(rest, moves)
    # 1 m from rest at 2.5 m/s² with a constant speed over the step: 1/dt ≤ 2.5·dt → dt = 0.632 s.
    assert eb.cost[straight] == pytest.approx(math.sqrt(1.0 / 2.5))
    np.testing.assert_allclose(eb.rate[straight, :4], 1.0 / eb.dt[straight])
    # Cruising at the speed limit: 1 m takes exactly 0.4 s.
    cruise = WheelState(np.zeros(4), np.ones(4, np.int8), np.array([2.5, 2.5, 2.5, 2.5, 0.0]), True)
    eb = model.step(cruise, moves)
    assert eb.cost[straight] == pytest.approx(0.4) and not eb.stop[straight]
    # Reversing needs a stop: brake 2.5 m/s at 2.5 m/s² (1 s) then 1 m from rest (0.632 s).
    back = int(np.flatnonzero((np.abs(table.zeta[:, 1]) < 1e-12) & (np.abs(table.zeta[:, 2]) < 1e-12)
                              & (table.zeta[:, 0] < 0))[0])
    assert eb.stop[back] and eb.wait[back] == pytest.approx(1.0)
    assert eb.cost[back] == pytest.approx(1.0 + math.sqrt(1.0 / 2.5))
    # A steering change limits the step: crab 45° from rolling straight at speed.
    crab = int(np.flatnonzero((np.abs(table.zeta[:, 2]) < 1e-12) & (table.zeta[:, 0] > 0.1)
                              & (table.zeta[:, 1] > 0.1))[0])
    assert eb.dt[crab] >= (math.pi / 4) / CARRIER.max_steer_rate - 1e-12


def test_steering_change_is_wrapped_for_continuous_servos() -> None:
    omni = CARRIER.with_steer_limits(-math.pi, math.pi)
    model = EdgeModel(omni)
    zeta = np.array([[-0.02, 1.0, 0.0]])  # rolling at ~+91° ...
    from planner.primitives import ManoeuvreSet

    moves = ManoeuvreSet.build(omni, zeta)
    prev = WheelState(np.full(4, -math.pi + 0.05), np.ones(4, np.int8), np.zeros(5), True)
    eb = model.step(prev, moves)
    # ... from −179°: the nearer flipped representation (−89°, D = −1) after a stop, never a 270° swing.
    assert eb.cost[0] < 3.0
    assert np.all(np.abs(eb.steer[0]) < math.pi / 2 + 0.1)


def test_goal_connections_end_exactly_and_are_feasible() -> None:
    rng = np.random.default_rng(7)
    for name in ("baggage_carrier", "s_aws", "bicycle", "omni"):
        v = load_vehicle(name)
        rho = min_turn_radius(v) * 1.25
        kinds = set()
        for _ in range(60):
            p = np.array([*rng.uniform(-10, 10, 2), rng.uniform(-4, 4)])
            g = np.array([*rng.uniform(-10, 10, 2), rng.uniform(-4, 4)])
            for c in connections(v, p, g, rho):
                kinds.add(c.kind)
                assert ends_at(p, c.segments, g)
                assert np.all(zeta_feasible(v, np.array(c.segments)))
        assert "dubins" in kinds  # every layout can drive car-like
        if name in ("baggage_carrier", "omni"):
            assert {"arc", "rtr"} <= kinds


def test_min_turn_radius() -> None:
    # ICM on the y axis at ρ: the inner front wheel needs atan(1.26 / (ρ − 0.55)) ≤ 75°.
    assert min_turn_radius(CARRIER) == pytest.approx(0.55 + 1.26 / math.tan(math.radians(75)), rel=1e-2)
    assert min_turn_radius(load_vehicle("bicycle")) == pytest.approx(0.55 + 2.52 / math.tan(math.radians(75)),
                                                                     rel=1e-2)


def test_footprint_checker_never_passes_a_collision() -> None:
    lot = load_parking_lot()
    grid: OccupancyMap = lot.map
    checker = FootprintChecker.build(grid.distance_field(0.1), CARRIER.footprint, 0.4)
    cells = [box(c, r, c + 1, r + 1) for r, c in zip(*np.nonzero(grid.occupied), strict=True)]
    blocked = unary_union([*cells, box(-9, -9, 89, 59).difference(box(0, 0, 80, 50))])
    rng = np.random.default_rng(5)
    poses = np.column_stack([rng.uniform(0, 80, 1500), rng.uniform(0, 50, 1500), rng.uniform(-4, 4, 1500)])
    free = checker.poses_free(poses)
    fp = Polygon(CARRIER.footprint)
    dist = np.array([translate(rotate(fp, th, origin=(0, 0), use_radians=True), x, y).distance(blocked)
                     for x, y, th in poses])
    assert not np.any(free & (dist <= 0.0))  # rigorous
    assert not np.any(~free & (dist > 0.2))  # and at most ~0.2 m conservative
    # Swept: a rotation in place next to a car is caught although both end poses are free.
    start = np.array([23.0, 8.95, 0.0])  # 1 m below a parked car (x 22..24, y ≥ 11); upright: 0.24 m
    spin = np.array([0.0, 0.0, math.pi / 2])
    assert checker.pose_free(start) and checker.pose_free(compose(start, se2_exp(spin)))
    assert not checker.sweep_free(start, spin, SearchParams().sweep_step)  # a corner reaches y = 11.07
    assert checker.sweep_free(np.array([23.0, 8.65, 0.0]), spin, SearchParams().sweep_step)
