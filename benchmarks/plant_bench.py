"""The two plants side by side: lockstep wall time of car-park trials, MuJoCo steps/s, slide ratio λ.

For each (start, end, method) trial it plans once (work budget, so the plan does not depend on this
machine's speed), then follows the plan in lockstep on the kinematic and on the dynamic plant and
prints the wall time, the follower's outcome, bus violations, the slide ratio λ and the tracking
error (:func:`sim.metrics.evaluate`), and the mean over time of the largest per-wheel lateral slip
speed the plant reports (the dynamic plant: contact-point velocity from the engine; the kinematic
one: the least-squares misfit of its wheel states). Each trial is followed by the vehicle of the
method's kind (:func:`bridge.model.methods.followed_vehicle`), as in ``caws bench``; one warm-up run
first, so the follower's first-call setup is not charged to the first trial. Also the dynamic plant alone: MuJoCo
steps per second while driving a circle.

Run: ``python benchmarks/plant_bench.py [--trials s0-e1:c-aws,s0-e1:omni]``
"""

from __future__ import annotations

import argparse
import time

from bridge.model.maps import load_parking_lot
from bridge.model.methods import followed_vehicle
from bridge.model.vehicle import load_vehicle
from sim.actuators import WheelCommand
from sim.calibration import calibrate
from sim.closed_loop import LockstepParams, core_module, run_lockstep
from sim.metrics import evaluate
from sim.params import SimParams


def _trial(spec: str) -> tuple[int, int, str]:
    pair, method = spec.split(":")
    s, e = pair.split("-")
    return int(s.removeprefix("s")), int(e.removeprefix("e")), method


def engine_throughput(seconds: float = 20.0) -> str:
    """MuJoCo steps/s of the dynamic plant driving a circle, with and without the Python around it."""
    from bridge.model.kinematics import wheel_states
    from sim.dynamics import DynamicPlant

    v = load_vehicle("baggage_carrier")
    plant = DynamicPlant(v)
    ws = wheel_states(v, 1.5, 0.0, 0.3)
    cmds = [WheelCommand(float(a), float(b)) for a, b in zip(ws.steer, ws.speed, strict=True)]
    n = round(seconds / 0.01)
    t0 = time.perf_counter()
    for k in range(n):
        plant.step(0.01, cmds if k % 2 == 0 else None)
    wall = time.perf_counter() - t0
    import mujoco

    t0 = time.perf_counter()
    mujoco.mj_step(plant.model, plant.data, nstep=plant.mj_steps)
    bare = time.perf_counter() - t0
    return (f"dynamic plant: {seconds:.0f} s simulated in {wall:.3f} s ({seconds / wall:.0f}x real time), "
            f"{plant.mj_steps / wall:,.0f} MuJoCo steps/s with the plant's Python; bare mj_step "
            f"{plant.mj_steps / bare:,.0f} steps/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", default="s0-e1:c-aws,s0-e1:omni,s0-e6:c-aws,s0-e6:omni")
    args = ap.parse_args()
    print(calibrate(), flush=True)  # one line: how fast this machine is (sim.calibration)
    print(engine_throughput(), flush=True)
    lot = load_parking_lot()
    grid = lot.map
    base = load_vehicle("baggage_carrier")
    planner = core_module("planner")
    print(f"{'trial':14s} {'plant':9s} {'wall s':>7s} {'sim s':>6s} {'state':8s} {'viol':>4s} "
          f"{'slide ratio':>11s} {'slip m/s':>9s} {'track m':>8s} {'ttg s':>6s}")
    warm = True
    for spec in args.trials.split(","):
        i, j, method = _trial(spec)
        vehicle = followed_vehicle(method, base)
        start = tuple(float(v) for v in lot.starts[i])
        goal = tuple(float(v) for v in lot.ends[j])
        traj = planner.plan_detailed(grid, start, goal, base, method, work_budget=True).trajectory
        if warm:
            run_lockstep(vehicle, traj, start_pose=start, grid=grid)
            warm = False
        for plant in ("kinematic", "dynamic"):
            t0 = time.perf_counter()
            r = run_lockstep(vehicle, traj, start_pose=start, grid=grid,
                             params=LockstepParams(sim=SimParams(plant=plant)))
            wall = time.perf_counter() - t0
            m = evaluate(vehicle, r.record, traj.t, traj.pose, goal)
            slip = float(abs(r.record.lateral_slip).max(axis=1).mean())
            ttg = f"{m.time_to_goal_s:6.2f}" if m.time_to_goal_s is not None else "   n/a"
            print(f"{spec:14s} {plant:9s} {wall:7.2f} {r.sim_time_s:6.1f} {r.follower_state:8s} "
                  f"{r.limit_violations:4d} {m.slide_ratio:11.3g} {slip:9.2e} {m.tracking_error_m:8.4f} {ttg}",
                  flush=True)


if __name__ == "__main__":
    main()
