"""The paper authors' toy problem solved by this optimizer, to time beside their ``a_toy_example.py``.

Their toy (github.com/Rex-sys-hk/AWSPlanning, ``a_toy_example.py``): 21 knots evenly along the
diagonal (0, 0, 0) → (2, 2, 0), 0.1 s apart, the vehicle moving at 0.5 m/s (body x) at the start;
they solve it with IPOPT defaults (53 iterations, ~1.0 s wall / 0.65 s inside IPOPT as measured in
/work/shared/reference). Here the same 20-interval reference is a search-like path (constant
twist knot to knot) for the method's vehicle, the start state is hard at 0.5 m/s, the goal hard
at rest — the same facts, with this optimizer's model (limits, margins, verifier) on top.

Printed per solver: the *cold* solve (the first call in this process: the NLP for H = 20 is built,
the stage functions loaded from the on-disk cache or compiled) and the *warm* solves (NLP cached),
each as wall time of the whole ``optimize_detailed`` call, the solver's own time and iterations,
plus the CPU time (``time.process_time``) so runs on a loaded machine compare. Every result passes
:mod:`planner.verify` (the optimizer raises otherwise).

Usage::

    .venv/bin/python benchmarks/toy20.py                      # fatrop and ipopt, c-aws
    .venv/bin/python benchmarks/toy20.py --solvers fatrop --repeat 20
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import replace

import numpy as np

from bridge.errors import StackError
from bridge.model.kinematics import wheel_states
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, load_vehicle
from planner.methods import optimizer_params, vehicle_for_method
from planner.optimizer import OptimizeResult, StartState, optimize_detailed
from sim.calibration import calibrate

log = logging.getLogger("toy20")

#: The toy's facts: knots, spacing, end point and start speed.
KNOTS = 21
DT = 0.1
END = (2.0, 2.0, 0.0)
START_SPEED = 0.5
#: s, the authors' toy solve as issue 12 measured it on this machine kind (IPOPT, 53 iterations);
#: the ratios printed are against it — run their script beside this one for a same-machine figure
THEIRS_S = 1.0


def toy_reference(vehicle: Vehicle) -> Trajectory:
    """21 knots along (0, 0, 0) → (2, 2, 0), 0.1 s apart, constant twist between them, at rest at the end."""
    h = KNOTS - 1
    s = np.linspace(0.0, 1.0, KNOTS)
    pose = np.column_stack([END[0] * s, END[1] * s, np.zeros(KNOTS)])
    twist = np.zeros((KNOTS, 3))
    twist[:h, 0] = END[0] / (h * DT)
    twist[:h, 1] = END[1] / (h * DT)
    n = vehicle.n_wheels
    steer, speed, direction = np.zeros((KNOTS, n)), np.zeros((KNOTS, n)), np.ones((KNOTS, n))
    for k in range(KNOTS):
        ws = wheel_states(vehicle, *twist[k] if k < h else twist[h - 1])
        steer[k], speed[k], direction[k] = ws.steer, ws.speed if k < h else 0.0, ws.direction
    return Trajectory(
        t=DT * np.arange(KNOTS), pose=pose, twist=twist, steer=steer, speed=speed, direction=direction,
        phase=np.zeros(KNOTS, dtype=int), wheel_names=vehicle.wheel_names, method="search", vehicle=vehicle.name,
    )


def _one(ref: Trajectory, vehicle: Vehicle, method: str, solver: str) -> tuple[OptimizeResult, float]:
    base = optimizer_params(method)
    prm = replace(base, solver=replace(base.solver, solver=solver))
    c0 = time.process_time()
    res = optimize_detailed(
        ref, vehicle, start_state=StartState(0.0, 0.0, 0.0, vx=START_SPEED), goal=END, params=prm, method=method,
    )
    return res, time.process_time() - c0


def _line(label: str, res: OptimizeResult, cpu: float) -> str:
    return (
        f"  {label:<5} wall {res.total_s * 1e3:7.1f} ms  cpu {cpu * 1e3:7.1f} ms  solver {res.solve_s * 1e3:7.1f} ms  "
        f"build {res.build_s * 1e3:6.1f} ms  iterations {res.iterations:4d}  attempts {res.attempts}  "
        f"({res.status}; duration {res.trajectory.duration:.2f} s)"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", default="c-aws", help="method whose vehicle variant and settings to use")
    ap.add_argument("--vehicle", default=None, help="vehicle preset or .toml (default: the default preset)")
    ap.add_argument("--solvers", default="fatrop,ipopt", help="comma-separated: fatrop, ipopt")
    ap.add_argument("--repeat", type=int, default=10, help="warm solves per solver (default 10)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    print(calibrate())
    try:
        vehicle = vehicle_for_method(load_vehicle(args.vehicle), args.method)
        ref = toy_reference(vehicle)
        for solver in [s.strip() for s in args.solvers.split(",") if s.strip()]:
            print(f"{solver} ({args.method}, {vehicle.name}, {KNOTS} knots, start {START_SPEED} m/s, goal at rest):")
            res, cpu = _one(ref, vehicle, args.method, solver)
            print(_line("cold", res, cpu))
            warm = [_one(ref, vehicle, args.method, solver) for _ in range(max(args.repeat, 1))]
            print(_line("warm", warm[-1][0], warm[-1][1]))
            walls = np.array([r.total_s for r, _ in warm]) * 1e3
            cpus = np.array([c for _, c in warm]) * 1e3
            print(
                f"  warm x{len(warm)}: wall p50 {np.median(walls):.1f} ms (min {walls.min():.1f}), "
                f"cpu p50 {np.median(cpus):.1f} ms, iterations {sorted({r.iterations for r, _ in warm})}"
            )
            print(
                f"  vs the authors' {THEIRS_S:.2f} s: cold x{THEIRS_S / res.total_s:.1f} (cpu x{THEIRS_S / cpu:.1f}), "
                f"warm x{THEIRS_S * 1e3 / np.median(walls):.1f} (cpu x{THEIRS_S * 1e3 / np.median(cpus):.1f})"
            )
    except (StackError, ValueError) as exc:
        print(f"toy20: {exc}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
