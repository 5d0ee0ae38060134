"""Benchmark of the trajectory optimizer (convergence, times, trajectory duration).

Synthetic suite (default): seeded random search-like paths — chains of straight, crab, arc,
turn-in-place and reverse segments, with phase boundaries (zero-twist keyframes) where the search
would stop to re-steer — of 20 to 150 knots, optionally with obstacle boxes placed 0.25–1.5 m from
the path's swept footprint. Every result must pass the verifier (the optimizer guarantees it or
raises), so "converged" means "returned a verified trajectory".

Car park (``--carpark``): the paper's 10 × 10 start/goal pairs (``bridge.model.maps.parking_lot_pairs``),
searched with ``planner.search`` for the method's vehicle variant (``planner.methods``) and optimized
with the map's distance field as obstacles.

Reported per method: convergence rate; optimize time per whole trajectory and per 20 reference
steps (the paper's normalisation) as p50/p95, for the first call of each NLP shape (includes the
build) and for a repeated call (NLP cached: the planner service's steady state); headless (solver)
time; build time; trajectory duration / reference duration. Timings on a shared 2-core machine are
noisy: medians are the numbers to quote.

Usage::

    .venv/bin/python benchmarks/optimize_bench.py                    # synthetic, 3 methods
    .venv/bin/python benchmarks/optimize_bench.py --n 40 --obstacles --solver ipopt
    .venv/bin/python benchmarks/optimize_bench.py --carpark          # the paper's 100 pairs
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from bridge.errors import PlannerError, StackError
from bridge.model.kinematics import twist_feasible, wheel_velocity
from bridge.model.methods import REGISTRY
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, load_vehicle
from planner import ocp
from planner.methods import vehicle_for_method
from planner.optimizer import OptimizerParams, optimize_detailed
from sim.calibration import calibrate
from sim.synthetic_paths import edt_field, search_like

#: The methods with an optimizer stage, from the registry (their vehicles derive from the carrier).
METHODS = [m.name for m in REGISTRY if m.optimizer is not None]
log = logging.getLogger("optimize_bench")


@dataclass
class Case:
    name: str
    reference: Trajectory
    field: Any = None
    vehicle: Vehicle | None = None  #: None: the method's preset (synthetic suite)


@dataclass
class Stats:
    method: str
    n: int = 0
    ok: int = 0
    failures: list[str] = field(default_factory=list)
    first: list[float] = field(default_factory=list)  #: s, optimize time of the first call (incl. build)
    warm: list[float] = field(default_factory=list)  #: s, optimize time of a repeated call
    headless: list[float] = field(default_factory=list)
    build: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    iters: list[int] = field(default_factory=list)
    attempts: list[int] = field(default_factory=list)
    ratio: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        def pct(v: list[float], q: float) -> float:
            return float(np.percentile(v, q)) if v else float("nan")

        per20 = [t * 20.0 / s for t, s in zip(self.warm, self.steps, strict=False)]
        per20_first = [t * 20.0 / s for t, s in zip(self.first, self.steps, strict=False)]
        return {
            "method": self.method,
            "cases": self.n,
            "converged_verified": self.ok,
            "rate": self.ok / self.n if self.n else float("nan"),
            "first_call_s": {"p50": pct(self.first, 50), "p95": pct(self.first, 95)},
            "warm_call_s": {"p50": pct(self.warm, 50), "p95": pct(self.warm, 95)},
            "warm_per20_s": {"p50": pct(per20, 50), "p95": pct(per20, 95)},
            "first_per20_s": {"p50": pct(per20_first, 50), "p95": pct(per20_first, 95)},
            "headless_s": {"p50": pct(self.headless, 50), "p95": pct(self.headless, 95)},
            "build_s": {"p50": pct(self.build, 50), "p95": pct(self.build, 95), "max": max(self.build, default=0.0)},
            "iterations": {"p50": pct(self.iters, 50), "p95": pct(self.iters, 95)},
            "retries": sum(a > 1 for a in self.attempts),
            "duration_ratio": {"p50": pct(self.ratio, 50), "min": min(self.ratio, default=float("nan")),
                               "max": max(self.ratio, default=float("nan"))},
            "knots": {"min": min(self.steps, default=0), "max": max(self.steps, default=0)},
            "failures": self.failures[:10],
        }


# --------------------------------------------------------------------------- synthetic paths


def _segment(rng: np.random.Generator, vehicle: Vehicle, kind: str) -> tuple[float, float, float]:
    """A feasible body twist of the given kind, scaled to ≤ 90 % of the wheel speed limit."""
    for _ in range(100):
        if kind == "straight":
            tw = (rng.uniform(1.0, 2.5), 0.0, 0.0)
        elif kind == "reverse":
            tw = (-rng.uniform(0.8, 2.0), 0.0, 0.0)
        elif kind == "crab":
            a = rng.uniform(-1.2, 1.2)
            s = rng.uniform(0.8, 2.0)
            tw = (s * math.cos(a), s * math.sin(a), 0.0)
        elif kind == "arc":
            tw = (rng.uniform(1.0, 2.2), 0.0, rng.choice([-1, 1]) * rng.uniform(0.15, 0.5))
        else:  # turn in place
            tw = (0.0, 0.0, rng.choice([-1, 1]) * rng.uniform(0.3, 0.8))
        if vehicle.symmetric:
            tw = (tw[0], 0.0, tw[2])
        px, py = vehicle.positions[:, 0], vehicle.positions[:, 1]
        sp = float(np.max(np.hypot(*wheel_velocity(tw[0], tw[1], tw[2], px, py))))
        if sp > 0.9 * vehicle.max_wheel_speed:
            f = 0.9 * vehicle.max_wheel_speed / sp
            tw = (tw[0] * f, tw[1] * f, tw[2] * f)
        if abs(tw[2]) <= 0.9 * vehicle.max_yaw_rate and twist_feasible(vehicle, *tw):
            return tw
    return (1.5, 0.0, 0.0)


def synthetic_cases(vehicle: Vehicle, n: int, seed: int, obstacles: bool) -> list[Case]:
    """``n`` random search-like paths of 20–150 knots (lengths spread evenly)."""
    rng = np.random.default_rng(seed)
    kinds = ["straight", "crab", "arc", "turn", "reverse", "arc", "straight"]
    targets = np.linspace(20, 150, n).astype(int) if n > 1 else np.array([60])
    cases = []
    for i, target in enumerate(targets):
        segs: list[tuple[float, float, float, float]] = []
        knots = 1
        prev = None
        while knots < target:
            kind = str(rng.choice(kinds))
            tw = _segment(rng, vehicle, kind)
            if prev is not None:
                # the search stops to re-steer when the rolling direction reverses or jumps far
                dv = math.atan2(tw[1], tw[0] or 1e-9) - math.atan2(prev[1], prev[0] or 1e-9)
                reverses = tw[0] * prev[0] < 0
                swings = abs(math.remainder(dv, 2 * math.pi)) > 0.9
                spins = (tw[2] != 0) != (prev[2] != 0) and (tw[0] == 0 or prev[0] == 0)
                if reverses or swings or spins:
                    segs.append((0.0, 0.0, 0.0, float(rng.uniform(0.5, 1.5))))
                    knots += 1
            dur = float(rng.uniform(1.5, 5.0))
            segs.append((*tw, dur))
            knots = search_like(vehicle, segs).n_knots
            prev = tw
        ref = search_like(vehicle, segs, start=(0.0, 0.0, float(rng.uniform(-math.pi, math.pi))))
        fld = _obstacles_near(ref, vehicle, rng) if obstacles else None
        cases.append(Case(f"{vehicle.name}-{i:03d}-K{ref.n_knots}", ref, fld))
    return cases


def _obstacles_near(ref: Trajectory, vehicle: Vehicle, rng: np.random.Generator) -> Any:
    """Boxes 0.25–1.5 m from the path's swept footprint (kept only if that clear)."""
    from shapely import affinity
    from shapely.geometry import Polygon, box
    from shapely.ops import unary_union

    fp = Polygon(vehicle.footprint)
    sweep = unary_union(
        [affinity.translate(affinity.rotate(fp, p[2], origin=(0, 0), use_radians=True), p[0], p[1]) for p in ref.pose]
    )
    x0, y0, x1, y1 = sweep.bounds
    boxes = []
    for _ in range(200):
        if len(boxes) >= 8:
            break
        cx, cy = rng.uniform(x0 - 2, x1 + 2), rng.uniform(y0 - 2, y1 + 2)
        w, h = rng.uniform(0.5, 2.5), rng.uniform(0.5, 2.5)
        b = box(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
        if 0.25 <= sweep.distance(b) <= 1.5:
            boxes.append((cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2))
    pad = 5.0
    return edt_field(boxes, extent=(x0 - pad, x1 + pad, y0 - pad, y1 + pad), resolution=0.05)


# --------------------------------------------------------------------------- car park


def carpark_cases(method: str) -> list[Case]:
    """The paper's 100 start/goal pairs in the car park, searched by ``planner.search`` with the
    method's vehicle variant (as ``planner.methods.plan`` does), obstacles from the map's field."""
    from bridge.model.maps import load_parking_lot, parking_lot_pairs
    from planner.methods import vehicle_for_method
    from planner.search import search

    lot = load_parking_lot()
    vehicle = vehicle_for_method(load_vehicle("baggage_carrier"), method)
    dfield = lot.map.distance_field()

    def clearance(pts: np.ndarray) -> np.ndarray:
        return dfield.clearance(pts[:, 0], pts[:, 1])

    cases = []
    for i, j, s, e in parking_lot_pairs(lot):
        try:
            found = search(lot.map, vehicle, s, e, method=method)
        except StackError as exc:  # search failures and unusable poses
            log.warning("search %d→%d failed (%s): not counted", i, j, exc)
            continue
        cases.append(Case(f"carpark-{i}-{j}-K{found.trajectory.n_knots}", found.trajectory, clearance, vehicle))
    return cases


# --------------------------------------------------------------------------- runner


def run(method: str, cases: list[Case], params: OptimizerParams) -> Stats:
    st = Stats(method)
    for case in cases:
        vehicle = case.vehicle or vehicle_for_method(load_vehicle("baggage_carrier"), method)
        st.n += 1
        prm = params
        if case.vehicle is not None:  # car park: the method's own settings, as planner.methods.plan uses
            from planner.methods import optimizer_params

            prm = replace(optimizer_params(method), solver=params.solver, buckets=params.buckets)
        try:
            first = optimize_detailed(case.reference, vehicle, distance_field=case.field, params=prm, method=method)
            again = optimize_detailed(case.reference, vehicle, distance_field=case.field, params=prm, method=method)
        except PlannerError as exc:
            st.failures.append(f"{case.name}: {str(exc)[:240]}")
            log.info("%s %s failed: %s", method, case.name, exc)
            continue
        st.ok += 1
        st.first.append(first.total_s)
        st.warm.append(again.total_s)
        st.headless.append(again.solve_s)
        st.build.append(first.build_s)
        st.steps.append(case.reference.n_knots - 1)
        st.iters.append(again.iterations)
        st.attempts.append(again.attempts)
        st.ratio.append(again.trajectory.duration / case.reference.duration)
        log.debug(
            "%s %s: %.3f s (first %.3f, build %.3f)", method, case.name, again.total_s, first.total_s, first.build_s
        )
    return st


def main(argv: list[str] | None = None) -> int:
    print(calibrate(), flush=True)  # one line: how fast this machine is (sim.calibration)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=30, help="synthetic paths per method (default 30)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--methods", default="c-aws,omni,s-aws")
    ap.add_argument("--obstacles", action="store_true", help="add boxes near every synthetic path")
    ap.add_argument("--solver", default=None, help="fatrop (default) or ipopt")
    ap.add_argument("--hessian", default=None, help="IPOPT: exact or limited-memory")
    ap.add_argument("--fatrop-mu-init", type=float, default=None, help="fatrop's initial barrier (default 1.0)")
    ap.add_argument("--mu-oracle", default=None, help="IPOPT's adaptive barrier oracle (default loqo)")
    ap.add_argument("--no-compile", action="store_true", help="stage functions in the CasADi VM")
    ap.add_argument("--assembly", default=None, help="stage (default) or sx (one expanded SX NLP)")
    ap.add_argument("--buckets", action="store_true", help="pad horizons to ocp.DEFAULT_BUCKETS (default: exact)")
    ap.add_argument("--cold", action="store_true", help="clear the in-memory NLP caches before each method")
    ap.add_argument("--carpark", action="store_true", help="the paper's 100 car-park pairs (search + optimize)")
    ap.add_argument("--json", type=Path, default=None, help="write the summary here")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(message)s")
    params = OptimizerParams()
    sopts = params.solver
    if args.solver:
        sopts = replace(sopts, solver=args.solver)
    if args.hessian:
        sopts = replace(sopts, hessian_approximation=args.hessian)
    if args.fatrop_mu_init is not None:
        sopts = replace(sopts, fatrop_mu_init=args.fatrop_mu_init)
    if args.mu_oracle:
        sopts = replace(sopts, mu_oracle=args.mu_oracle)
    if args.no_compile:
        sopts = replace(sopts, compile=False)
    if args.assembly:
        sopts = replace(sopts, assembly=args.assembly)
    params = replace(params, solver=sopts)
    if args.buckets:
        params = replace(params, buckets=ocp.DEFAULT_BUCKETS)
    out = []
    for method in args.methods.split(","):
        vehicle = vehicle_for_method(load_vehicle("baggage_carrier"), method)
        if args.cold:
            ocp.clear_cache(stages=True)
        t0 = time.perf_counter()
        cases = carpark_cases(method) if args.carpark else synthetic_cases(vehicle, args.n, args.seed, args.obstacles)
        st = run(method, cases, params)
        summ = st.summary()
        summ["wall_s"] = time.perf_counter() - t0
        out.append(summ)
        print(
            f"{method:6s} {summ['converged_verified']:3d}/{summ['cases']:3d} ok "
            f"| first p50 {summ['first_call_s']['p50'] * 1e3:6.1f} ms p95 {summ['first_call_s']['p95'] * 1e3:6.1f} "
            f"| warm p50 {summ['warm_call_s']['p50'] * 1e3:6.1f} ms p95 {summ['warm_call_s']['p95'] * 1e3:6.1f} "
            f"| per20 p50 {summ['warm_per20_s']['p50'] * 1e3:5.1f} ms "
            f"| headless p50 {summ['headless_s']['p50'] * 1e3:6.1f} ms "
            f"| build p50 {summ['build_s']['p50'] * 1e3:5.1f} max {summ['build_s']['max'] * 1e3:6.1f} ms "
            f"| it p50 {summ['iterations']['p50']:.0f} | retries {summ['retries']} "
            f"| T/T_ref p50 {summ['duration_ratio']['p50']:.2f} | knots {summ['knots']['min']}-{summ['knots']['max']}",
            flush=True,
        )
        for f in summ["failures"]:
            print("   FAIL", f)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
