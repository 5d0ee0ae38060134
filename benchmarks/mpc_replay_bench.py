"""The follower's MPC problems of chosen bench trials, recorded and replayed against solver variants.

Why (issue 12: follower solve p99 ≤ 10 ms for every method): a closed-loop run changes as soon as
the solver does, so two solver settings never meet the same problems there. This script runs the
given trials in lockstep (:func:`sim.bench.run_trial`, deterministic), records every MPC problem
the follower posed (measured state, reference window, commanded wheel angles and the warm start
it had: the previous solution), then solves each recorded problem again with every variant,
interleaved problem by problem, restoring that problem's warm start each time. It prints per
variant:

* thread CPU per solve (p50, p90, p99, max) and the count over 10 ms: CPU, not wall time, so a
  busy machine moves the figures less;
* iterations (p50, p99, max), failures, IPOPT fallbacks, and the least-squares split of a solve's
  CPU into a fixed part per solve and a part per iteration;
* the largest deviation of each solution (states and controls) from the first variant's, and
  from the solution the closed loop got (0 for ``base``: the recording holds the whole warm start).

The first variant is the shipped MPC (``base``); each ``--variant NAME:KEY=VALUE,...`` changes it:
a KEY that is a field of :class:`planner.mpc.MpcParams` sets that field (``solver=ipopt``,
``fatrop_tol=1e-6``), ``fatrop.KEY`` adds a fatrop option, ``ipopt.KEY`` an IPOPT option to both
IPOPT instances and ``w.ipopt.KEY`` to the multiplier-warm-started one only, e.g.
``--variant ip:solver=ipopt --variant mu4:solver=ipopt,w.ipopt.mu_init=1e-4``. An IPOPT-only
variant warm-starts each problem with the multipliers of its own solve of the problem before
(when the follower had a previous solution there), as the closed loop would.
``--save``/``--load`` keep the recording (NumPy ``.npz`` plus the trials and method in it) so variants
can be compared without re-running the trials.

Usage: ``.venv/bin/python benchmarks/mpc_replay_bench.py --method omni --trials s0-e3,s0-e0
[--variant NAME:KEY=VALUE,...] [--save FILE | --load FILE]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from planner import mpc
from sim.calibration import calibrate

#: Trials where the committed bench's follower had its slowest solves (OMNI: the robot leaves the
#: MPC's prediction by ~1.5 m/s when the VCU clamps the planned wheel angles; W/O Smooth: starts).

#: The bench's default vehicle (BenchConfig's), whose followed kind the recording holds.
PRESET = "baggage_carrier"

DEFAULT_TRIALS = {"omni": "s0-e3,s0-e0,s0-e2", "search": "s0-e0,s0-e4,s0-e8", "c-aws": "s0-e3,s1-e5",
                  "s-aws": "s2-e6,s3-e8"}


def record(method: str, trials: list[str]) -> dict[str, Any]:
    """Run ``trials`` with ``method`` in lockstep and return every MPC problem the follower posed."""
    from sim.bench import BenchConfig, run_trial
    from sim.bench_trials import carpark_trials

    by_name = {t.name: t for t in carpark_trials()}
    unknown = [t for t in trials if t not in by_name]
    if unknown:
        raise SystemExit(f"unknown trial(s) {', '.join(unknown)}: names look like s0-e3 (start 0..9, end 0..9)")
    rows: list[dict[str, Any]] = []
    shape: list[Any] = []
    skipped: list[int] = []
    real = mpc.Mpc.solve

    def solve(self: mpc.Mpc, s0: np.ndarray, ref: np.ndarray, wheel_angles: np.ndarray | None = None) -> Any:
        if not shape:
            shape.extend([self.vehicle, self.params])
        if (self.vehicle, self.params) != tuple(shape):  # another MPC shape: not this recording's
            skipped.append(1)
            return real(self, s0, ref, wheel_angles)
        last = self._last
        row = {
            "s0": np.array(s0, dtype=float), "ref": np.array(ref, dtype=float),
            "wa": np.full(self.vehicle.n_wheels, np.nan) if wheel_angles is None else np.array(wheel_angles, float),
            "has_last": last is not None and last.ok,
            "last_states": last.states if last is not None else np.zeros((self.n + 1, 6)),
            "last_controls": last.controls if last is not None else np.zeros((self.n, 3)),
        }
        sol = real(self, s0, ref, wheel_angles)
        row["solution"] = np.concatenate([sol.states.ravel(), sol.controls.ravel()])
        rows.append(row)
        return sol

    mpc.Mpc.solve = solve  # type: ignore[method-assign]
    try:
        for name in trials:
            out = run_trial(by_name[name], method, BenchConfig(vehicle_name=PRESET))
            print(f"recorded {name} {method}: {out.get('follower', out.get('stage'))}, "
                  f"{len(out.get('solve_ms', []))} solves", flush=True)
    finally:
        mpc.Mpc.solve = real  # type: ignore[method-assign]
    if not rows:
        raise SystemExit("no MPC problem recorded (did every trial fail to plan?)")
    if skipped:
        print(f"({len(skipped)} solves of another MPC shape not recorded)")
    arrays = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    return {"arrays": arrays, "vehicle": shape[0], "params": shape[1], "method": method, "trials": trials}


def save(rec: dict[str, Any], path: Path) -> None:
    meta = {"method": rec["method"], "trials": rec["trials"], "vehicle": rec["vehicle"].name,
            "params": asdict(rec["params"]), "preset": PRESET}
    np.savez_compressed(path, meta=np.array(json.dumps(meta)), **rec["arrays"])


def load(path: Path) -> dict[str, Any]:
    from bridge.model.methods import followed_vehicle
    from bridge.model.vehicle import load_vehicle

    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        arrays = {k: z[k] for k in z.files if k != "meta"}
    # The recording names the planned vehicle's preset; the follower drove the method's own kind.
    vehicle = followed_vehicle(meta["method"], load_vehicle(meta["preset"]))
    if vehicle.name != meta["vehicle"]:
        raise SystemExit(f"{path}: recorded with vehicle {meta['vehicle']!r}, this build follows "
                         f"{meta['method']} with {vehicle.name!r}: record again")
    return {"arrays": arrays, "vehicle": vehicle, "params": _params(meta["params"]),
            "method": meta["method"], "trials": meta["trials"]}


def _params(saved: dict[str, Any]) -> mpc.MpcParams:
    """MpcParams from a recording's JSON (lists back to tuples; fields this build lacks dropped)."""
    fields = {f.name for f in dataclasses.fields(mpc.MpcParams)}
    return mpc.MpcParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items() if k in fields})


def _variant_mpc(vehicle: Any, params: mpc.MpcParams, extra: dict[str, Any]) -> mpc.Mpc:
    """The shipped Mpc changed by ``extra``: MpcParams fields, ``fatrop.`` options, ``ipopt.``
    options (``w.ipopt.``: the multiplier-warm-started IPOPT instance only)."""
    fields = {f.name for f in dataclasses.fields(mpc.MpcParams)}
    unknown = [k for k in extra if k not in fields and not k.startswith(("fatrop.", "ipopt.", "w.ipopt."))]
    if unknown:
        raise SystemExit(f"--variant key(s) {', '.join(unknown)}: use an MpcParams field "
                         f"({', '.join(sorted(fields))}) or fatrop.KEY / ipopt.KEY / w.ipopt.KEY")
    changes = {k: v for k, v in extra.items() if k in fields}
    fatrop = {k[7:]: v for k, v in extra.items() if k.startswith("fatrop.")}
    both = {k: v for k, v in extra.items() if k.startswith("ipopt.")}
    warm_only = {k[2:]: v for k, v in extra.items() if k.startswith("w.ipopt.")}

    class Variant(mpc.Mpc):
        def solver_options(self) -> tuple[dict[str, Any], dict[str, Any]]:
            cold, warm = super().solver_options()
            return {**cold, **both}, {**warm, **both, **warm_only}

        def fatrop_options(self) -> dict[str, Any]:
            opts = super().fatrop_options()
            return {**opts, "fatrop": {**opts["fatrop"], **fatrop}}

    mpc._BUILT.clear()  # a fresh NLP per variant: the cache is keyed by shape, not by options
    try:
        return Variant(vehicle, dataclasses.replace(params, **changes))
    finally:
        mpc._BUILT.clear()


def _value(text: str) -> Any:
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    name, _, body = spec.partition(":")
    if not name or not body:
        raise SystemExit(f"--variant {spec!r}: expected NAME:KEY=VALUE[,KEY=VALUE...]")
    opts = {}
    for item in body.split(","):
        key, eq, value = item.partition("=")
        if not eq:
            raise SystemExit(f"--variant {spec!r}: {item!r} is not KEY=VALUE")
        opts[key.strip()] = _value(value.strip())
    return name, opts


def replay(rec: dict[str, Any],
           variants: list[tuple[str, dict[str, Any]]]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Solve every recorded problem with every variant; the report lines, and per variant and
    problem the largest deviation from the solution recorded in the closed loop and from the first
    variant's."""
    a = rec["arrays"]
    mpcs = [(name, _variant_mpc(rec["vehicle"], rec["params"], extra)) for name, extra in variants]
    n = len(a["s0"])
    cpu = np.zeros((len(mpcs), n))
    iters = np.zeros((len(mpcs), n), dtype=int)
    ok = np.zeros((len(mpcs), n), dtype=bool)
    fallbacks = np.zeros(len(mpcs), dtype=int)
    sols: list[list[np.ndarray]] = [[] for _ in mpcs]
    for i in range(n):
        wa = None if np.isnan(a["wa"][i]).all() else a["wa"][i]
        for j, (_, m) in enumerate(mpcs):
            lam = (m._lam_x, m._lam_g)  # this variant's own, from its solve of the problem before
            m.reset()
            if a["has_last"][i]:
                m._last = mpc.MpcSolution(a["last_states"][i], a["last_controls"][i], True, "recorded", 0.0, 0.0)
                m._lam_x, m._lam_g = lam
            c0 = time.thread_time()
            sol = m.solve(a["s0"][i], a["ref"][i], wa)
            cpu[j, i] = (time.thread_time() - c0) * 1e3
            iters[j, i] = sol.iterations
            ok[j, i] = sol.ok
            fallbacks[j] += sol.fallback
            sols[j].append(np.concatenate([sol.states.ravel(), sol.controls.ravel()]))
    lines = []
    ref_sol = np.array(sols[0])
    recorded = np.abs(np.array(sols) - a["solution"][None]).max(axis=2)
    from_first = np.abs(np.array(sols) - ref_sol[None]).max(axis=2)
    for j, (name, _) in enumerate(mpcs):
        t, it = cpu[j], iters[j]
        fixed, per_it = np.polyfit(it.astype(float), t, 1)[::-1] if np.ptp(it) > 0 else (float(np.mean(t)), 0.0)
        dev = from_first[j]
        lines.append(
            f"{name:10s} {n} solves: CPU p50 {np.percentile(t, 50):.2f} p90 {np.percentile(t, 90):.2f} "
            f"p99 {np.percentile(t, 99):.2f} max {t.max():.1f} ms, {int((t > 10).sum())} over 10 ms; "
            f"iterations p50 {np.percentile(it, 50):.0f} p99 {np.percentile(it, 99):.0f} max {it.max()}; "
            f"{int((~ok[j]).sum())} failed, {fallbacks[j]} IPOPT fallbacks; "
            f"CPU ≈ {fixed:.2f} ms + {per_it:.2f} ms/iteration; "
            f"deviation from {mpcs[0][0]} p50 {np.median(dev):.1e} max {dev.max():.1e}, "
            f"from the closed loop's max {recorded[j].max():.1e}")
    return lines, recorded, from_first


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="omni", help="omni, s-aws, search (W/O Smooth) or c-aws (default omni)")
    ap.add_argument("--trials", default=None, help="comma-separated car-park trials, e.g. s0-e3,s0-e0 "
                    "(default: the method's slowest in the committed bench)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                    help="a change of the shipped MPC: MpcParams fields, fatrop.KEY, ipopt.KEY, w.ipopt.KEY")
    ap.add_argument("--save", type=Path, help="write the recording here (.npz)")
    ap.add_argument("--load", type=Path, help="replay this recording instead of running trials")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    print(calibrate(), flush=True)
    if args.load is not None:
        if not args.load.exists():
            raise SystemExit(f"--load {args.load}: no such file (make one with --save)")
        rec = load(args.load)
    else:
        if args.method not in DEFAULT_TRIALS:
            raise SystemExit(f"--method {args.method!r}: use one of {', '.join(DEFAULT_TRIALS)}")
        trials = [t.strip() for t in (args.trials or DEFAULT_TRIALS[args.method]).split(",") if t.strip()]
        rec = record(args.method, trials)
        if args.save is not None:
            save(rec, args.save)
            print(f"saved {len(rec['arrays']['s0'])} problems to {args.save}")
    variants: list[tuple[str, dict[str, Any]]] = [("base", {})] + [parse_variant(v) for v in args.variant]
    print(f"{rec['method']} on {', '.join(rec['trials'])}:")
    lines, _, _ = replay(rec, variants)
    for line in lines:
        print("  " + line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
