"""The follower's MPC problems of chosen bench trials, recorded and replayed against IPOPT variants.

Why (issue 12: follower solve p99 ≤ 10 ms for every method): a closed-loop run changes as soon as
the solver does, so two solver settings never meet the same problems there. This script runs the
given trials in lockstep (:func:`sim.bench.run_trial`, deterministic), records every MPC problem
the follower posed (measured state, reference window, commanded wheel angles and the warm start
it had: previous solution and multipliers), then solves each recorded problem again with every
variant, interleaved problem by problem, restoring that problem's warm start each time. It prints
per variant:

* thread CPU per solve (p50, p90, p99, max) and the count over 10 ms: CPU, not wall time, so a
  busy machine moves the figures less;
* IPOPT iterations (p50, p99, max), failures, and the least-squares split of a solve's CPU into a
  fixed part per solve and a part per iteration;
* the largest deviation of each solution (states and controls) from the first variant's, and
  from the solution the closed loop got (0 for ``base``: the recording holds the whole warm start).

The first variant is the shipped MPC (``base``); each ``--variant NAME:KEY=VALUE,...`` adds IPOPT
options to both solver instances (``w.KEY`` to the warm-start one only), e.g.
``--variant mu4:w.ipopt.mu_init=1e-4``. A variant named ``fatrop…`` solves the same NLP, stage-ordered,
with fatrop instead (:class:`FatropMpc`, its KEY=VALUE fatrop options, e.g.
``--variant fatrop:tol=1e-4,mu_init=1e-2``): an experiment, not the follower's solver.
``--save``/``--load`` keep the recording (NumPy ``.npz`` plus the trials and method in it) so variants
can be compared without re-running the trials.

``--closed-loop N`` instead follows the first N car-park pairs of every method in lockstep with the
fatrop MPC (IPOPT redoing a failed solve) and compares success, solve times and tracking with the
committed run's same trials.

Usage: ``.venv/bin/python benchmarks/mpc_replay_bench.py --method omni --trials s0-e3,s0-e0
[--variant NAME:KEY=VALUE,...] [--save FILE | --load FILE]`` or ``… --closed-loop 25``
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from planner import mpc
from sim.calibration import calibrate

#: Trials where the committed bench's follower had its slowest solves (OMNI: the robot leaves the
#: MPC's prediction by ~1.5 m/s when the VCU clamps the planned wheel angles; W/O Smooth: starts).
#: A variant whose name starts with this solves with fatrop (:class:`FatropMpc`; its KEY=VALUE are
#: fatrop options, e.g. ``fatrop:tol=1e-4,mu_init=1e-2``), the others with the shipped IPOPT MPC.
FATROP = "fatrop"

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
            "warm": self._lam_x is not None and self._lam_g is not None,
            "lam_x": np.asarray(self._lam_x if self._lam_x is not None else np.zeros(self._nx), float).ravel(),
            "lam_g": np.asarray(self._lam_g if self._lam_g is not None else np.zeros(len(self._lbg)), float).ravel(),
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
    return {"arrays": arrays, "vehicle": vehicle, "params": mpc.MpcParams(**meta["params"]),
            "method": meta["method"], "trials": meta["trials"]}


def _variant_mpc(vehicle: Any, params: mpc.MpcParams, extra: dict[str, Any]) -> mpc.Mpc:
    """An Mpc whose two IPOPT instances get ``extra`` options (``w.`` keys: the warm one only)."""
    both = {k: v for k, v in extra.items() if not k.startswith("w.")}
    warm_only = {k[2:]: v for k, v in extra.items() if k.startswith("w.")}

    class Variant(mpc.Mpc):
        def solver_options(self) -> tuple[dict[str, Any], dict[str, Any]]:
            cold, warm = super().solver_options()
            return {**cold, **both}, {**warm, **both, **warm_only}

    mpc._BUILT.clear()  # a fresh NLP per variant: the cache is keyed by shape, not by options
    return Variant(vehicle, params)


class FatropMpc(mpc.Mpc):
    """The shipped MPC's NLP (same rows, cost and bounds, :class:`planner.mpc.Mpc`'s own builders)
    in fatrop's stage order, solved by fatrop from the shifted previous solution (fatrop takes no
    multiplier warm start). An experiment of this benchmark, not the follower's solver.

    Stage k < N holds the state s_k and the controls u_k plus the slacks of knot k (knot 0 has
    none, the last stage also carries knot N's); its rows are knot k's wheel rows, and the last
    stage's also knot N's, written with s_N = Φ(s_{N−1}, u_{N−1}) (exact: the dynamics are the
    double integrator), so every row is stage-local as fatrop's structure needs. The measured state
    is fixed by the bounds of s_0.
    """

    def __init__(self, vehicle: Any, params: mpc.MpcParams, options: dict[str, Any]) -> None:
        self._fatrop_options = dict(options)
        # built outside the process's MPC cache, which is keyed by shape only (it would hand this
        # NLP to an IPOPT Mpc of the same shape, or that one's to this)
        mpc._BUILT.clear()
        super().__init__(vehicle, params)
        mpc._BUILT.clear()

    def _build(self) -> Any:
        import casadi as ca

        p, n, veh = self.params, self.n, self.vehicle
        S = [ca.SX.sym(f"s{k}", 6) for k in range(n + 1)]
        U = [ca.SX.sym(f"u{k}", 3) for k in range(n)]
        E = [ca.SX.sym(f"e{k}", 4) for k in range(n + 1)]  # E[k]: knot k's slacks (E[0] unused)
        s0, ref = ca.SX.sym("s0", 6), ca.SX.sym("ref", 6, n + 1)
        line = ca.SX.sym("line", 2, veh.n_wheels)

        s_rows = ca.horzcat(*S[:n], self.step(S[n - 1], U[n - 1]))  # knot N's rows in stage N-1's variables
        u_mat, e_mat = ca.horzcat(*U), ca.horzcat(*E[1:])
        g: list[Any] = []
        lbg: list[float] = []
        ubg: list[float] = []
        equality: list[bool] = []
        ng: list[int] = []
        cost: Any = 0
        self.rate_rows = 0
        parts: list[Any] = []
        nu: list[int] = []
        idx_s: list[np.ndarray] = []
        idx_u: list[np.ndarray] = []
        idx_e: list[np.ndarray] = []
        off = 0
        for k in range(n):
            g.append(S[k + 1] - self.step(S[k], U[k]))
            lbg += [0.0] * 6
            ubg += [0.0] * 6
            equality += [True] * 6
            cost += self.control_cost(U[k])
            rows = mpc._Rows()
            knots = ([k] if k >= 1 else []) + ([n] if k == n - 1 else [])
            for kk in knots:
                self._wheel_rows(rows, kk, s_rows, u_mat, e_mat[:, kk - 1], line)
                cost += p.w_slack * ca.sum1(E[kk])
            if rows.g:
                g.append(ca.vertcat(*rows.g))
                lbg += rows.lb
                ubg += rows.ub
                equality += [lo == hi for lo, hi in zip(rows.lb, rows.ub, strict=True)]
            ng.append(len(rows.lb))
            parts += [S[k], U[k]]
            idx_s.append(off + np.arange(6))
            idx_u.append(off + 6 + np.arange(3))
            off += 9
            for kk in knots:
                parts.append(E[kk])
                idx_e.append(off + np.arange(4))
                off += 4
            nu.append(3 + 4 * len(knots))
        parts.append(S[n])
        idx_s.append(off + np.arange(6))
        cost = self._add_tracking_cost(cost, ca.horzcat(*S), ref)
        x = ca.vertcat(*parts)
        nx = int(x.shape[0])
        lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
        rate = p.margin * veh.max_yaw_rate
        for k in range(1, n + 1):
            lbx[idx_s[k][5]], ubx[idx_s[k][5]] = -rate, rate
        for k in range(n):
            lbx[idx_u[k][2]], ubx[idx_u[k][2]] = -veh.max_yaw_accel, veh.max_yaw_accel
        for ii in idx_e:
            lbx[ii] = 0.0
        nlp = {"x": x, "p": ca.vertcat(s0, ca.vec(ref), ca.vec(line)), "f": cost, "g": ca.vertcat(*g)}
        opts: dict[str, Any] = {
                "print_time": False, "error_on_fail": False, "structure_detection": "manual", "N": n,
                "nx": [6] * (n + 1), "nu": [*nu, 0], "ng": [*ng, 0], "equality": equality,
                "fatrop": {"print_level": 0, **self._fatrop_options}}
        solver = ca.nlpsol("follower_mpc_fatrop", "fatrop", nlp, opts)
        self._layout = (np.array(idx_s), np.array(idx_u), np.concatenate(idx_e))
        return mpc._Built(solver, solver, lbx, ubx, np.array(lbg), np.array(ubg), nx, 6 * (n + 1), self.rate_rows)

    def solve(self, s0: np.ndarray, ref: np.ndarray, wheel_angles: np.ndarray | None = None) -> mpc.MpcSolution:
        n = self.n
        idx_s, idx_u, idx_e = self._layout
        guess = self.initial_guess(s0, ref)
        x0 = np.zeros(self._nx)
        x0[idx_s.ravel()] = guess[: 6 * (n + 1)]
        x0[idx_u.ravel()] = guess[6 * (n + 1): 6 * (n + 1) + 3 * n]
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[idx_s[0]] = ubx[idx_s[0]] = s0
        ang = np.mean(self.vehicle.steer_limits, axis=1) if wheel_angles is None else np.asarray(wheel_angles)
        pv = np.concatenate([s0, ref.T.reshape(-1), np.column_stack([np.cos(ang), np.sin(ang)]).reshape(-1)])
        t0 = time.perf_counter()
        out = self._cold(x0=x0, p=pv, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        solve_s = time.perf_counter() - t0
        stats = self._cold.stats()
        x = np.asarray(out["x"]).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(x)))
        sol = mpc.MpcSolution(x[idx_s.ravel()].reshape(n + 1, 6), x[idx_u.ravel()].reshape(n, 3), ok,
                              str(stats.get("return_status", "?")), solve_s, float(np.max(x[idx_e])))
        if ok:
            self._last = sol
        return sol


class _FatropWithFallback(FatropMpc):
    """:class:`FatropMpc` whose failed solves are redone by the shipped IPOPT MPC (cold), as a
    follower built on fatrop would have to; the solve time is the sum."""

    #: the fatrop options of every instance (the follower builds them itself: set before the run)
    options: ClassVar[dict[str, Any]] = {}
    fallbacks: ClassVar[int] = 0

    def __init__(self, vehicle: Any, params: mpc.MpcParams) -> None:
        super().__init__(vehicle, params, self.options)
        self._ipopt = mpc.Mpc(vehicle, params)

    def solve(self, s0: np.ndarray, ref: np.ndarray, wheel_angles: np.ndarray | None = None) -> mpc.MpcSolution:
        sol = super().solve(s0, ref, wheel_angles)
        if sol.ok:
            return sol
        type(self).fallbacks += 1
        self._ipopt.reset()
        self._ipopt._last = self._last
        again = self._ipopt.solve(s0, ref, wheel_angles)
        out = mpc.MpcSolution(again.states, again.controls, again.ok, again.status, sol.solve_s + again.solve_s,
                              again.max_slack)
        if out.ok:
            self._last = out
        return out

    def reset(self) -> None:
        super().reset()
        self._ipopt.reset()


def closed_loop(methods: list[str], n_pairs: int, options: dict[str, Any]) -> list[str]:
    """The first ``n_pairs`` car-park trials of each method followed with the fatrop MPC (IPOPT
    fallback) in lockstep, one process, against the committed run's same trials (IPOPT, 2 jobs on the
    2 cores: its timings carry the other job's load)."""
    import planner.follower as follower_mod
    from sim.bench import BenchConfig, run_trial
    from sim.bench_trials import carpark_trials

    committed_path = Path(__file__).resolve().parent / "results" / "carpark" / "default" / "results.json"
    committed = {(t["trial"], t["method"]): t for t in json.loads(committed_path.read_text())["trials"]}
    _FatropWithFallback.options = options
    real = follower_mod.Mpc
    follower_mod.Mpc = _FatropWithFallback  # type: ignore[misc,assignment]
    lines = []
    try:
        for method in methods:
            _FatropWithFallback.fallbacks = 0
            ours: list[float] = []
            theirs: list[float] = []
            ok = ok_base = 0
            err: list[tuple[float, float]] = []
            for trial in carpark_trials()[:n_pairs]:
                r = run_trial(trial, method, BenchConfig(vehicle_name=PRESET))
                c = committed[(trial.name, method)]
                ours += r.get("solve_ms", [])
                theirs += c.get("solve_ms", [])
                ok += bool(r.get("ok"))
                ok_base += bool(c.get("ok"))
                if r.get("ok") and c.get("ok"):
                    err.append((r["metrics"]["tracking_error_m"], c["metrics"]["tracking_error_m"]))
            a, b = np.array(ours), np.array(theirs)
            e = np.array(err).reshape(-1, 2)
            lines.append(
                f"{method:6s} {n_pairs} trials: success {ok} (committed {ok_base}); solve p50/p99 "
                f"{np.percentile(a, 50):.2f}/{np.percentile(a, 99):.2f} ms (committed {np.percentile(b, 50):.2f}/"
                f"{np.percentile(b, 99):.2f}), over 10 ms {int((a > 10).sum())}/{a.size} ({int((b > 10).sum())}/"
                f"{b.size}); tracking error on {len(e)} pairs both reached {e[:, 0].mean():.4f} m "
                f"({e[:, 1].mean():.4f}); IPOPT fallbacks {_FatropWithFallback.fallbacks}")
    finally:
        follower_mod.Mpc = real  # type: ignore[misc]
    return lines


def _value(text: str) -> Any:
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


def replay(rec: dict[str, Any], variants: list[tuple[str, dict[str, Any]]]) -> tuple[list[str], np.ndarray]:
    """Solve every recorded problem with every variant; the report lines, and per variant and
    problem the largest deviation from the solution recorded in the closed loop."""
    a = rec["arrays"]
    mpcs = [(name, FatropMpc(rec["vehicle"], rec["params"], extra) if name.startswith(FATROP)
             else _variant_mpc(rec["vehicle"], rec["params"], extra)) for name, extra in variants]
    n = len(a["s0"])
    cpu = np.zeros((len(mpcs), n))
    iters = np.zeros((len(mpcs), n), dtype=int)
    ok = np.zeros((len(mpcs), n), dtype=bool)
    sols: list[list[np.ndarray]] = [[] for _ in mpcs]
    for i in range(n):
        wa = None if np.isnan(a["wa"][i]).all() else a["wa"][i]
        for j, (_, m) in enumerate(mpcs):
            m.reset()
            if a["has_last"][i]:
                m._last = mpc.MpcSolution(a["last_states"][i], a["last_controls"][i], True, "recorded", 0.0, 0.0)
            if a["warm"][i]:
                m._lam_x, m._lam_g = a["lam_x"][i], a["lam_g"][i]
            solver = m._warm if a["warm"][i] else m._cold
            c0 = time.thread_time()
            sol = m.solve(a["s0"][i], a["ref"][i], wa)
            cpu[j, i] = (time.thread_time() - c0) * 1e3
            iters[j, i] = int(solver.stats().get("iter_count", 0))
            ok[j, i] = sol.ok
            sols[j].append(np.concatenate([sol.states.ravel(), sol.controls.ravel()]))
    lines = []
    ref_sol = np.array(sols[0])
    recorded = np.abs(np.array(sols) - a["solution"][None]).max(axis=2)
    for j, (name, _) in enumerate(mpcs):
        t, it = cpu[j], iters[j]
        fixed, per_it = np.polyfit(it.astype(float), t, 1)[::-1] if np.ptp(it) > 0 else (float(np.mean(t)), 0.0)
        dev = np.abs(np.array(sols[j]) - ref_sol).max(axis=1)
        lines.append(
            f"{name:10s} {n} solves: CPU p50 {np.percentile(t, 50):.2f} p90 {np.percentile(t, 90):.2f} "
            f"p99 {np.percentile(t, 99):.2f} max {t.max():.1f} ms, {int((t > 10).sum())} over 10 ms; "
            f"iterations p50 {np.percentile(it, 50):.0f} p99 {np.percentile(it, 99):.0f} max {it.max()}; "
            f"{int((~ok[j]).sum())} failed; CPU ≈ {fixed:.2f} ms + {per_it:.2f} ms/iteration; "
            f"deviation from {mpcs[0][0]} p50 {np.median(dev):.1e} max {dev.max():.1e}, "
            f"from the closed loop's max {recorded[j].max():.1e}")
    return lines, recorded


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="omni", help="omni, s-aws, search (W/O Smooth) or c-aws (default omni)")
    ap.add_argument("--trials", default=None, help="comma-separated car-park trials, e.g. s0-e3,s0-e0 "
                    "(default: the method's slowest in the committed bench)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                    help="IPOPT options added to the shipped MPC (w.KEY: the warm-start instance only)")
    ap.add_argument("--save", type=Path, help="write the recording here (.npz)")
    ap.add_argument("--load", type=Path, help="replay this recording instead of running trials")
    ap.add_argument("--closed-loop", type=int, default=0, metavar="N",
                    help="instead: follow the first N car-park pairs of every method with the fatrop MPC "
                         "(the fatrop variant's options, IPOPT fallback) and compare with the committed run")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    print(calibrate(), flush=True)
    if args.closed_loop:
        named = dict(parse_variant(v) for v in args.variant)
        options = next((o for k, o in named.items() if k.startswith(FATROP)), {"tol": 1e-4, "mu_init": 1e-2})
        for line in closed_loop(list(DEFAULT_TRIALS), args.closed_loop, options):
            print("  " + line, flush=True)
        return 0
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
    lines, _ = replay(rec, variants)
    for line in lines:
        print("  " + line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
