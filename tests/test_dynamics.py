"""The rigid-body plant (sim.dynamics): physics invariants with closed-form expectations, the one
comparison with the kinematic plant, the shared command handling, determinism, and a lockstep run."""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np
import pytest

pytest.importorskip("mujoco")

from bridge.errors import ConfigError
from bridge.model.kinematics import wheel_states
from bridge.model.vehicle import Vehicle, load_vehicle
from sim.actuators import WheelCommand
from sim.dyn_model import GRAVITY
from sim.dynamics import DynamicPlant
from sim.params import SimParams
from sim.plant import Plant, PlantState

CARRIER = load_vehicle("baggage_carrier")
DT = 0.01


def with_friction(v: Vehicle, mu: float) -> Vehicle:
    return dataclasses.replace(v, dynamics=dataclasses.replace(v.dynamics, friction_coeff=mu))


def twist_commands(v: Vehicle, vx: float, vy: float, wz: float, prev: np.ndarray | None = None) -> list[WheelCommand]:
    ws = wheel_states(v, vx, vy, wz, prev)
    return [WheelCommand(float(s), float(u)) for s, u in zip(ws.steer, ws.speed, strict=True)]


def drive(plant: Plant | DynamicPlant, cmds: list[WheelCommand] | None, seconds: float) -> list[PlantState]:
    """Send ``cmds`` every 20 ms (the WHEEL_CMD cycle) for ``seconds``; the states of every tick."""
    out = []
    for k in range(round(seconds / DT)):
        out.append(plant.step(DT, cmds if k % 2 == 0 else None))
    return out


def drive_com(
    plant: DynamicPlant, cmds: list[WheelCommand] | None, seconds: float
) -> tuple[list[PlantState], np.ndarray]:
    """:func:`drive`, with the whole vehicle's centre-of-mass velocity (world, m/s) after every tick:
    what Coulomb's law bounds (the control centre's own velocity also carries roll and pitch)."""
    import mujoco

    states, com = [], []
    for k in range(round(seconds / DT)):
        states.append(plant.step(DT, cmds if k % 2 == 0 else None))
        mujoco.mj_subtreeVel(plant.model, plant.data)
        com.append(plant.data.subtree_linvel[1, :2].copy())  # body 1: the chassis, the whole vehicle's subtree
    return states, np.array(com)


def test_slow_straight_drive_matches_the_kinematic_plant() -> None:
    # The one comparison of the two plants. Both shape the set-points with the same code, so on a
    # slow straight drive (no cornering force, acceleration a tenth of mu*g) they may differ only by
    # the dynamic drive's speed-loop error and tyre creep while accelerating and braking: measured
    # ~0.02 m/s for ~0.3 s at each end, i.e. a few mm. Tolerance: 1 cm in 5 m and 2 mm/s at cruise.
    cmds = [WheelCommand(0.0, 0.5)] * 4
    kin, dyn = Plant(CARRIER), DynamicPlant(CARRIER)
    k_run, d_run = drive(kin, cmds, 10.0), drive(dyn, cmds, 10.0)
    assert abs(d_run[-1].vx - k_run[-1].vx) < 0.002 and abs(d_run[-1].vx - 0.5) < 0.002
    stop = [WheelCommand(0.0, 0.0)] * 4
    k_run, d_run = drive(kin, stop, 2.0), drive(dyn, stop, 2.0)
    assert abs(d_run[-1].vx) < 1e-3 and abs(k_run[-1].vx) < 1e-6
    assert 4.8 < k_run[-1].x < 5.2
    assert d_run[-1].x == pytest.approx(k_run[-1].x, abs=0.01)
    assert abs(d_run[-1].y) < 1e-6 and abs(d_run[-1].yaw) < 1e-6


def _circle(v: Vehicle, speed: float, radius: float, seconds: float) -> tuple[list[PlantState], np.ndarray]:
    plant = DynamicPlant(v)
    cmds = twist_commands(v, speed, 0.0, speed / radius)
    return drive_com(plant, cmds, seconds)


def test_a_gentle_circle_is_held_with_little_slip() -> None:
    # v²/r = 1.5²/5 = 0.45 m/s², a seventeenth of mu*g = 7.8 m/s²: the tyres hold the circle
    speed, radius = 1.5, 5.0
    run, _ = _circle(CARRIER, speed, radius, 12.0)
    steady = run[-300:]
    wz = np.mean([s.wz for s in steady])
    vx = np.mean([s.vx for s in steady])
    assert wz == pytest.approx(speed / radius, rel=0.02)
    assert vx == pytest.approx(speed, rel=0.02)
    assert max(s.max_lateral_slip for s in steady) < 0.01  # m/s: creep only


def test_a_circle_beyond_the_friction_limit_slides() -> None:
    # mu = 0.05: mu*g = 0.49 m/s², commanded v²/r = 2²/4 = 1.0 m/s² (twice the limit). Coulomb: no
    # horizontal acceleration of the whole vehicle beyond mu*g, so it cannot follow the circle.
    mu, speed, radius = 0.05, 2.0, 4.0
    v = with_friction(CARRIER, mu)
    run, com = _circle(v, speed, radius, 12.0)
    steady, vel = run[-500:], com[-500:]
    acc = np.linalg.norm(np.diff(vel[::10], axis=0), axis=1) / (10 * DT)
    # Coulomb: |a| <= mu (g + a_z); the sliding chassis bounces on its contacts, so the normal load
    # (and the limit) swings by ~10 % tick to tick (measured), while on average a = mu*g
    assert np.mean(acc) == pytest.approx(mu * GRAVITY, rel=0.05)
    assert np.max(acc) <= 1.2 * mu * GRAVITY
    assert np.mean([s.max_lateral_slip for s in steady]) > 0.2  # the tyres slide
    # neither the speed nor the yaw rate commanded: their product (the centripetal acceleration) is
    # held at mu*g, half the commanded v²/r
    assert np.mean([math.hypot(s.vx, s.vy) for s in steady]) < 0.8 * speed
    assert np.mean([s.wz for s in steady]) < 0.97 * speed / radius


def test_steered_90_degrees_it_crabs_sideways() -> None:
    v = load_vehicle("baggage_carrier_90")
    plant = DynamicPlant(v)
    drive(plant, [WheelCommand(math.pi / 2, 0.0)] * 4, 2.0)  # turn the wheels at standstill (1.5 s)
    assert plant.state.steer == pytest.approx((math.pi / 2,) * 4, abs=1e-3)
    assert abs(plant.state.x) < 1e-3 and abs(plant.state.y) < 1e-3
    run = drive(plant, [WheelCommand(math.pi / 2, 0.5)] * 4, 8.0)
    last = run[-1]
    assert last.vy == pytest.approx(0.5, abs=0.005)
    assert abs(last.vx) < 0.005 and abs(last.wz) < 1e-3
    assert last.y == pytest.approx(0.5 * 8.0 - 0.5 * (0.1 + 0.1), abs=0.05)  # minus the ramp and drive lag
    assert abs(last.x) < 0.01 and abs(last.yaw) < 0.01


def test_braking_decelerates_no_faster_than_friction_allows() -> None:
    # mu = 0.1: mu*g = 0.98 m/s², below the wheels' 2.5 m/s² braking ramp: the tyres lock-slide,
    # and the stopping distance is at least v²/(2 mu g) (closed form, Coulomb)
    mu = 0.1
    v = with_friction(CARRIER, mu)
    plant = DynamicPlant(v)
    drive(plant, [WheelCommand(0.0, 1.0)] * 4, 6.0)
    v0, x0 = plant.state.vx, plant.state.x
    assert v0 == pytest.approx(1.0, abs=0.01)
    run, com = drive_com(plant, [WheelCommand(0.0, 0.0)] * 4, 3.0)
    decel = -np.diff(com[::10, 0]) / (10 * DT)
    assert np.max(decel) <= 1.05 * mu * GRAVITY
    assert run[-1].x - x0 >= 0.95 * v0**2 / (2 * mu * GRAVITY)
    assert min(s.longitudinal_slip[0] for s in run) > -0.01 and max(s.longitudinal_slip[0] for s in run) > 0.3
    assert abs(run[-1].vx) < 0.01


def test_the_watchdog_stops_it() -> None:
    plant = DynamicPlant(CARRIER)
    drive(plant, [WheelCommand(0.0, 1.0)] * 4, 3.0)
    assert plant.state.vx == pytest.approx(1.0, abs=0.01)
    run = drive(plant, None, 3.0)  # no command at all from here on
    assert all(run[25].timed_out) and not any(run[25].enabled)
    assert abs(run[-1].vx) < 0.01 and all(abs(u) < 0.01 for u in run[-1].speed)
    # braked at the 2.5 m/s² limit after the 0.2 s timeout: ~0.2 m + 0.2 m
    assert run[-1].x - run[0].x < 0.6


def test_command_handling_is_the_kinematic_plants() -> None:
    # the same sequence with NaN, out-of-range, disabled and missing commands: identical counts,
    # enable and timeout flags (one implementation, sim.actuators.WheelModules)
    seq: list[list[WheelCommand | None] | None] = []
    for k in range(400):
        if k < 50:
            seq.append([WheelCommand(0.2, 1.0)] * 4)
        elif k < 60:
            seq.append([WheelCommand(math.nan, 1.0), WheelCommand(0.1, math.inf), None, WheelCommand(3.0, 9.0)])
        elif k < 150:
            seq.append(None)
        elif k < 250:
            seq.append([WheelCommand(-0.3, 0.8, enable=k % 40 < 20)] * 4)
        else:
            seq.append([WheelCommand(0.0, -1.0)] * 4 if k % 2 else None)
    kin, dyn = Plant(CARRIER), DynamicPlant(CARRIER)
    for cmds in seq:
        a, b = kin.step(DT, cmds), dyn.step(DT, cmds)
        assert (a.invalid_commands, a.enabled, a.timed_out) == (b.invalid_commands, b.enabled, b.timed_out)
    assert dyn.state.invalid_commands == (10, 10, 0, 10)


def test_bad_step_arguments_are_refused_as_in_the_kinematic_plant() -> None:
    plant = DynamicPlant(CARRIER)
    with pytest.raises(ValueError, match="dt must be"):
        plant.step(0.0)
    with pytest.raises(ValueError, match="expected 4 wheel commands"):
        plant.step(DT, [WheelCommand(0.0, 0.0)])
    with pytest.raises(ValueError, match="pose x must be finite"):
        plant.reset(math.nan, 0.0, 0.0)


def test_deterministic_and_reset_repeats_bit_for_bit() -> None:
    def run(p: DynamicPlant) -> list[PlantState]:
        cmds = twist_commands(CARRIER, 1.0, 0.3, 0.2)
        return drive(p, cmds, 2.0)

    a, b = DynamicPlant(CARRIER, pose=(3.0, 4.0, 1.0)), DynamicPlant(CARRIER, pose=(3.0, 4.0, 1.0))
    first = run(a)
    assert first == run(b)
    a.reset(3.0, 4.0, 1.0)
    again = run(a)
    assert [dataclasses.replace(s, t=0.0, invalid_commands=()) for s in again] == [
        dataclasses.replace(s, t=0.0, invalid_commands=()) for s in first
    ]
    assert first[-1].x != 3.0  # it moved


def test_odd_step_sizes_and_six_wheels() -> None:
    from bridge.model.vehicle import Wheel, _replace  # test-only access to build a 6-wheel vehicle

    middle = (Wheel("ML", 0.0, 0.55, -1.3, 1.3), Wheel("MR", 0.0, -0.55, -1.3, 1.3))
    v = _replace(CARRIER, wheels=(*CARRIER.wheels, *middle))
    plant = DynamicPlant(v)
    for k in range(300):
        plant.step(0.003 + 0.001 * (k % 3), [WheelCommand(0.0, 0.5)] * v.n_wheels if k % 5 == 0 else None)
    s = plant.state
    assert s.t == pytest.approx(sum(0.003 + 0.001 * (k % 3) for k in range(300)))
    assert s.vx == pytest.approx(0.5, abs=0.01) and len(s.steer) == 6 and abs(s.yaw) < 1e-6


def test_collisions_use_the_footprint_on_the_engine_pose() -> None:
    from bridge.model.maps import OccupancyMap

    grid = np.zeros((100, 100), dtype=bool)
    grid[:, 70:] = True  # a wall from x = 7 m
    occ = OccupancyMap(grid, resolution=0.1, origin=(0.0, 0.0, 0.0))
    plant = DynamicPlant(CARRIER, pose=(3.0, 5.0, 0.0), grid=occ)
    assert not plant.state.collision
    run = drive(plant, [WheelCommand(0.0, 1.0)] * 4, 5.0)
    first = next(i for i, s in enumerate(run) if s.collision)
    # the 1.81 m front overhang reaches x = 7 m when the centre passes 5.19 m
    assert run[first].x == pytest.approx(7.0 - 1.81, abs=0.05)
    assert run[-1].collision_events == 1


def test_selection_and_its_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    from sim.core import SimCore

    assert isinstance(SimCore(CARRIER, SimParams(plant="dynamic")).plant, DynamicPlant)
    assert isinstance(SimCore(CARRIER).plant, Plant)
    with pytest.raises(ConfigError, match=r"SimParams.plant.*kinematic, dynamic"):
        SimParams(plant="mujoco")
    monkeypatch.setitem(sys.modules, "mujoco", None)  # as if not installed
    with pytest.raises(ConfigError, match="pip install mujoco"):
        SimCore(CARRIER, SimParams(plant="dynamic"))


def test_lockstep_car_park_trajectory_on_the_dynamic_plant() -> None:
    # the short car-park manoeuvre (start 0 -> end 6, ~5 s) planned with C-AWS, followed in lockstep
    from bridge.model.maps import load_map, load_parking_lot, parking_lot_map_path
    from sim.closed_loop import LockstepParams, core_module, run_lockstep
    from sim.metrics import evaluate

    lot = load_parking_lot()
    start = tuple(float(v) for v in lot.starts[0])
    goal = tuple(float(v) for v in lot.ends[6])
    res = core_module("planner").plan_detailed(load_map(parking_lot_map_path()), start, goal, CARRIER, "c-aws",
                                            work_budget=True)  # work, not wall-clock, budgets
    traj = res.trajectory
    r = run_lockstep(CARRIER, traj, grid=lot.map, params=LockstepParams(sim=SimParams(plant="dynamic")))
    assert r.follower_state == "arrived", r.follower_reason
    assert r.limit_violations == 0, r.bus_violations
    m = evaluate(CARRIER, r.record, traj.t, traj.pose, goal)
    assert m.reached and not m.collided and m.final_position_error_m < 0.1
