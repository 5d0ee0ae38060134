"""Real time against lockstep: one car-park trajectory followed both ways, metrics side by side,
and the diagnostics that explain where the two differ.

Why: the real-time ``caws demo`` reported a slide ratio λ about 100× the lockstep figure for the
same manoeuvre, and twice the tracking error on a loaded machine. Both runs use the same cores
(follower, VCU, sim); what differs is the clocks and the transport between them. This script
plans one pair once, follows the *same* trajectory document

* in lockstep (:func:`sim.closed_loop.run_lockstep`: one simulated clock, zero latency), and
* in real time through the demo's process set (:func:`sim.realtime.run_realtime`, router + sim +
  VCU + follower on the zenoh virtual CAN bus), recording every key and frame to MCAP,

and prints both metric sets, then what the MCAP recording shows about the real-time loop:

* follower step period and jitter, solves over the 80 ms deadline (late steps);
* pose age at each follower step (the follower's step start against the newest pose stamp);
* pose transport (sender stamp to this process's receive time);
* VCU cycle period and jitter (``WHEEL_CMD_FL`` sender stamps);
* command latency: follower twist stamp to the first ``WHEEL_CMD_FL`` frame sent after it;
* the record the metrics see: samples, span, and the trajectory-clock origin the runner infers
  from the follower's status (its stamp is taken after the solve, progress before it);
* λ re-scored: the real-time record's wheel angles come from the newest ``WHEEL_FB`` frame the
  recorder had decoded when the pose arrived; pairing each pose instead with the ``WHEEL_FB``
  frames the sim sent in the same step (by sender stamp) shows how much of λ is that pairing.
  The lockstep λ is re-scored the other way: with the angles one feedback cycle (20 ms) older.

Findings (this machine, 2 cores; the demo's pair s1-e1, C-AWS, lockstep λ 4.78e-7 and tracking
error 0.0175 m; every figure from a run of this script, raw outputs summarised in the issue-13 report):

1. **λ ~90× in real time is a measurement artefact, not slip.** The real-time runner
   (``sim/realtime.py``, ``_Recorder.on_pose``) gives each pose the wheel angles of the newest
   ``WHEEL_FB`` frames decoded *when the pose arrives*. The sim sends a step's feedback frames and
   then its pose, but over two zenoh sessions (the CAN bus's and the node's), and the pose
   usually overtakes them (637 of 784 poses on one run, by 0.4 ms median, while its sender stamp
   follows the frames' by 0.01 ms): the record pairs it with the previous step's angles, 20 ms
   stale. λ as recorded 4.2e-5 … 4.6e-5 in five unloaded runs; the same records with each pose
   paired with its own step's frames (by sender stamp) 4.8e-7 … 5.8e-7; and the lockstep record
   with angles one feedback cycle stale scores 5.47e-5. Fix (sim's owner): pair by sender stamp
   when the record is built, not at arrival; with that change tried on a copy of ``sim`` (two
   runs, with the follower fixes below) the runner recorded λ 5.09e-7 and 5.15e-7.
2. **Twice (up to 5.6×) the tracking error was the record's clock.** The runner puts the run on
   the trajectory's clock from the first follower status, t0 = stamp − progress·duration; the
   follower stamped a status *after* the step's solve, and that first solve is a cold one
   (12–60 ms measured, longer on a loaded machine), so the whole record was shifted late by it.
   Before the fix: 0.0271 and 0.0508 m unloaded, 0.0334 m with 2 busy processes, 0.0980 and
   0.0245 m with 3 (first solve 60 ms in the 0.098 m run); the same records on time 0.015–0.023 m.
   Fixed in the follower (a status is stamped with its step's time): 0.0160, 0.0168 m unloaded,
   0.0159 m with 2 busy processes, 0.0182, 0.0155 m with 3.
3. **Pose age** at a follower step is the phase between the sim's 50 Hz output and the
   follower's 10 Hz loop: 2.8–16.9 ms mean per run, nearly constant within a run (both run on absolute
   deadlines), 0 in lockstep. The follower now dates a pose by its stamp and moves it on to the
   step time with its own twist (``planner.follower.predict_pose``).
4. **Command latency** (follower twist stamp → next ``WHEEL_CMD`` frame) is the VCU's 50 Hz
   phase: 3.8–14.2 ms mean per run, 0 in lockstep. Inherent to an unsynchronised VCU cycle (the
   VCU's ``--event-frames`` sends at once instead); the follower's command lead (0.1 s) is tuned
   without it. Under load the VCU cycle stretches (max 44–58 ms seen) and λ with the right
   pairing was 0.99e-6 … 3.4e-6 in the three loaded runs before the follower fixes, 0.50e-6 …
   0.65e-6 in the three after (too few runs to credit the fixes with it): real slip, small
   against the artefact.
5. **The dynamic (MuJoCo) plant** (``--plant dynamic``, one run): lockstep λ 1.94e-6, real time
   as recorded 4.54e-5, paired by sender stamp 1.96e-6; tracking error 0.0188 m against 0.0185 m.

``--solve-pairs`` (issue 12, lockstep, 14 car-park pairs, thread CPU time and solver iterations
per solve, machine shared with other work): OMNI followed *with* the steering-rate rows
(``--rate-rows-always``, the follower before) p99 110.5 ms CPU, 102 iterations, 3 solves at the
iteration limit, 13 of 14 arrived; *without* them (now) p99 26.7 ms, 27 iterations, none at the
limit, 11 of 14 arrived (s5-e5 and s3-e2 now leave the tube on heading, 0.70 and 0.72 rad), and
on the 11 pairs both finish λ is lower on 7 and the tracking error on 9. C-AWS unchanged (same
iterations, p99 5, the same printed metrics on all 14 pairs).

Usage::

    .venv/bin/python benchmarks/realtime_vs_lockstep.py [--scenario default|short] [--method c-aws]
        [--plant kinematic|dynamic] [--load N] [--keep DIR] [--timeout 300]

A script: it prints figures (first line: the machine calibration of :mod:`sim.calibration`).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import numpy as np

from bridge.can.codec import WHEEL_CMD, WHEEL_FB, CanCodec
from bridge.model.maps import load_map, load_parking_lot, parking_lot_map_path
from bridge.model.methods import NAMES
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, load_vehicle
from sim.calibration import calibrate
from sim.closed_loop import LockstepParams, core_module, run_lockstep
from sim.demo import SCENARIOS
from sim.metrics import RunMetrics, RunRecord, evaluate, slide_ratio_paper
from sim.params import PLANTS, SimParams
from sim.realtime import RealtimeResult, run_realtime


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(values: Sequence[float] | np.ndarray, q: float) -> float:
    a = np.asarray(values, dtype=float)
    return float(np.percentile(a, q)) if a.size else math.nan


def dist(values: Sequence[float] | np.ndarray, unit: str = "ms", scale: float = 1000.0) -> str:
    """``mean / p50 / p95 / max`` of ``values`` (s) in ``unit``."""
    a = np.asarray(values, dtype=float) * scale
    if not a.size:
        return "n/a"
    return (f"mean {np.mean(a):6.2f}  p50 {pct(a, 50):6.2f}  p95 {pct(a, 95):6.2f}  "
            f"max {np.max(a):6.2f} {unit} (n={a.size})")


# ----------------------------------------------------------------------------- MCAP reading


def read_mcap(path: Path) -> dict[str, list[tuple[float, float, Any]]]:
    """topic → [(receive time, sender stamp, decoded JSON document)], in file order."""
    from mcap.reader import make_reader

    out: dict[str, list[tuple[float, float, Any]]] = {}
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=True):
            doc = json.loads(msg.data)
            out.setdefault(channel.topic, []).append((msg.log_time * 1e-9, msg.publish_time * 1e-9, doc))
    return out


def frames_of(topics: dict[str, list[tuple[float, float, Any]]], codec: CanCodec
              ) -> list[tuple[float, float, str, dict[str, Any]]]:
    """[(receive time, sender stamp, message name, signals)] of the decodable wheel frames."""
    out = []
    for topic, rows in topics.items():
        if not topic.endswith("/frames"):
            continue
        for log_t, _pub, doc in rows:
            msg = can.Message(arbitration_id=doc["id"], data=bytes.fromhex(doc["data"]),
                              is_extended_id=doc["extended"], timestamp=doc["timestamp"])
            name = codec.message_name(msg.arbitration_id)
            if name is None or not (name.startswith("WHEEL_FB_") or name.startswith("WHEEL_CMD_")):
                continue
            try:
                sig = codec.decode(msg).signals
            except Exception:
                continue
            out.append((log_t, float(doc["timestamp"]), name, dict(sig)))
    return out


# ----------------------------------------------------------------------------- diagnostics


def lockstep_stale_lambda(vehicle: Vehicle, rec: RunRecord, lag_samples: int = 1) -> float:
    """Mean λ of a lockstep record with each sample's wheel angles taken ``lag_samples`` output
    cycles earlier: what a recorder that pairs a pose with the previous feedback frame scores."""
    steer = np.vstack([np.repeat(rec.steer[:1], lag_samples, axis=0), rec.steer[:-lag_samples]])
    return float(np.mean(slide_ratio_paper(vehicle, rec.twist, steer)))


def realtime_paired_lambda(vehicle: Vehicle, res: RealtimeResult, m: RunMetrics,
                           frames: list[tuple[float, float, str, dict[str, Any]]],
                           poses: list[tuple[float, float, Any]]) -> tuple[float, float, int]:
    """(λ with the recorder's pairing, λ with same-step pairing, poses paired) over the real-time
    record's samples up to arrival (as :func:`sim.metrics.evaluate`)."""
    idx = {WHEEL_FB[w.name]: i for i, w in enumerate(vehicle.wheels)}
    fb = sorted((ts, idx[name], math.radians(float(sig["STEER_ANGLE"])))
                for _rx, ts, name, sig in frames if name in idx)
    fb_t = np.array([f[0] for f in fb])
    rec = res.record
    end = len(rec.t)
    if m.time_to_goal_s is not None:
        end = max(int(np.searchsorted(rec.t, rec.t[0] + m.time_to_goal_s)) + 1, 2)
    # the record's samples are the poses with stamp >= t_start - 0.05 in arrival order; match
    # them by (x, y) against the MCAP's pose documents (same payloads) to get their stamps
    by_xy = {(round(doc["x"], 9), round(doc["y"], 9)): pub for _rx, pub, doc in poses}
    steer = rec.steer[:end].copy()
    paired = 0
    for k in range(end):
        stamp = by_xy.get((round(float(rec.pose[k, 0]), 9), round(float(rec.pose[k, 1]), 9)))
        if stamp is None:
            continue
        lo = int(np.searchsorted(fb_t, stamp - 0.010, side="right"))
        hi = int(np.searchsorted(fb_t, stamp + 1e-4, side="right"))
        found = {fb[j][1]: fb[j][2] for j in range(lo, hi)}
        if len(found) == vehicle.n_wheels:
            steer[k] = [found[i] for i in range(vehicle.n_wheels)]
            paired += 1
    lam_rec = float(np.mean(slide_ratio_paper(vehicle, rec.twist[:end], rec.steer[:end])))
    lam_pair = float(np.mean(slide_ratio_paper(vehicle, rec.twist[:end], steer)))
    return lam_rec, lam_pair, paired


def pose_overtakes_feedback(vehicle: Vehicle, frames: list[tuple[float, float, str, dict[str, Any]]],
                            poses: list[tuple[float, float, Any]]) -> tuple[int, int]:
    """(poses received before the last of their own step's WHEEL_FB frames, poses with a full
    step of frames): how often the recorder's arrival-time pairing takes the previous step's."""
    fb = sorted((ts, rx) for rx, ts, name, _sig in frames if name.startswith("WHEEL_FB_"))
    ts = np.array([f[0] for f in fb])
    rx = np.array([f[1] for f in fb])
    overtaken = total = 0
    for pose_rx, stamp, _doc in poses:
        lo = int(np.searchsorted(ts, stamp - 0.010, side="right"))
        hi = int(np.searchsorted(ts, stamp + 1e-4, side="right"))
        if hi - lo == vehicle.n_wheels:
            total += 1
            overtaken += bool(pose_rx < rx[lo:hi].max())
    return overtaken, total


def realtime_diagnostics(vehicle: Vehicle, res: RealtimeResult, m: RunMetrics, mcap_path: Path,
                         traj: Trajectory, goal: tuple[float, float, float], after_solve: bool) -> list[str]:
    topics = read_mcap(mcap_path)
    codec = CanCodec()
    robot = next((t.split("/")[1] for t in topics if t.startswith("caws/")), "robot0")
    base = f"caws/{robot}"
    poses = topics.get(f"{base}/state/pose", [])
    twists = topics.get(f"{base}/cmd/body_twist", [])
    statuses = topics.get(f"{base}/follower/status", [])
    frames = frames_of(topics, codec)
    lines = []
    # follower steps: a tracking status is published right after the step's solve
    tracking = [(pub, doc) for _rx, pub, doc in statuses if doc["state"] == "tracking"]
    # the follower stamps a status with its step's time (planner.follower._Outputs); a follower
    # from before that stamped it after the solve (--status-after-solve)
    starts = [pub - (doc.get("solve_ms") or 0.0) / 1000.0 * after_solve for pub, doc in tracking]
    periods = np.diff(starts)
    solves = [doc["solve_ms"] / 1000.0 for _pub, doc in tracking if doc.get("solve_ms") is not None]
    lines.append(f"  follower step period   {dist(periods)}; |period − 100 ms| p95 "
                 f"{pct(np.abs(periods - 0.1) * 1000, 95):.2f} ms")
    lines.append(f"  follower solve (wall)  {dist(solves)}; over the 80 ms deadline: "
                 f"{sum(s > 0.08 for s in solves)} of {len(solves)}")
    pose_stamps = np.array(sorted(pub for _rx, pub, _doc in poses))
    ages = []
    for s in starts:
        j = int(np.searchsorted(pose_stamps, s, side="right")) - 1
        if j >= 0:
            ages.append(s - pose_stamps[j])
    lines.append(f"  pose age at a step     {dist(ages)}  (lockstep: 0: a step and a pose share a tick)")
    lines.append(f"  pose transport         {dist([rx - pub for rx, pub, _d in poses])}")
    pose_periods = np.diff(pose_stamps)
    lines.append(f"  pose period (sim)      {dist(pose_periods)}")
    cmd = sorted(ts for _rx, ts, name, _s in frames if name == WHEEL_CMD["FL"])
    cmd_periods = np.diff(cmd)
    lines.append(f"  VCU cycle (CMD_FL)     {dist(cmd_periods)}; |period − 20 ms| p95 "
                 f"{pct(np.abs(cmd_periods - 0.02) * 1000, 95):.2f} ms")
    cmd_t = np.array(cmd)
    lat = []
    for _rx, pub, _doc in twists:
        j = int(np.searchsorted(cmd_t, pub, side="right"))
        if j < len(cmd_t):
            lat.append(cmd_t[j] - pub)
    lines.append(f"  twist → next CMD frame {dist(lat)}  (lockstep: 0: the VCU ticks with the follower)")
    # the trajectory-clock origin: the runner takes the first tracking status inside the plan,
    # t0 = stamp − progress·duration; the stamp is after the solve, progress before it
    first = next(((pub, doc) for pub, doc in tracking if 0.0 < doc["progress"] < 1.0), None)
    rec = res.record
    if first is not None:
        late = (first[1].get("solve_ms") or 0.0) / 1000.0
        shifted = replace(rec, t=rec.t + late) if after_solve else replace(rec, t=rec.t - late)
        m2 = evaluate(vehicle, shifted, traj.t, traj.pose, goal)
        fixed, other = (m2, m) if after_solve else (m, m2)
        lines.append(f"  record clock origin    a status stamped after its solve puts it late by that solve "
                     f"({late * 1e3:.2f} ms here): tracking error {other.tracking_error_m:.4f} m late, "
                     f"{fixed.tracking_error_m:.4f} m on time")
    lines.append(f"  record samples         {len(rec.t)} over {rec.t[-1] - rec.t[0]:.2f} s "
                 f"(trajectory {traj.duration:.2f} s); sample interval {dist(np.diff(rec.t))}")
    overtaken, n_steps = pose_overtakes_feedback(vehicle, frames, poses)
    lines.append(f"  pose before its frames {overtaken} of {n_steps} poses reached this recorder before the last of "
                 "the WHEEL_FB frames the sim sent just ahead of it in the same step")
    lam_rec, lam_pair, paired = realtime_paired_lambda(vehicle, res, m, frames, poses)
    lines.append(f"  λ as recorded          {lam_rec:.3g}  (the runner's pairing of poses and WHEEL_FB angles)")
    lines.append(f"  λ same-step pairing    {lam_pair:.3g}  ({paired} samples paired with the WHEEL_FB "
                 "frames the sim sent in the pose's step)")
    return lines


# ----------------------------------------------------------------------------- solve times


def _instrument_mpc() -> list[tuple[float, int]]:
    """Wrap the follower MPC's solve in this process to record (thread CPU s, solver iterations)
    per call: wall time swings with whatever else the machine runs, these do not."""
    from planner.mpc import Mpc

    seen: list[tuple[float, int]] = []
    real = Mpc.solve

    def solve(self: Any, *a: Any, **kw: Any) -> Any:
        c0 = time.thread_time()
        sol = real(self, *a, **kw)
        seen.append((time.thread_time() - c0, sol.iterations))
        return sol

    Mpc.solve = solve  # type: ignore[method-assign]
    return seen


def solve_stats(pairs: list[str], vehicle_arg: str | None, methods: list[str], rate_rows_always: bool) -> int:
    """Follower MPC solve times (perf_counter around the solver, in this process) per method over
    lockstep runs of ``pairs``: issue 12's OMNI p99, and what the change does to the runs."""
    if rate_rows_always:
        import planner.follower as follower_mod

        follower_mod._bounds_steer_rate = lambda method: True
    cpu = _instrument_mpc()
    vehicle = load_vehicle(vehicle_arg)
    lot = load_parking_lot()
    grid = load_map(parking_lot_map_path())
    planner_core = core_module("planner")
    for method in methods:
        cpu.clear()
        times: list[float] = []
        late = 0
        arrived = 0
        for name in pairs:
            i, j = (int(part[1:]) for part in name.strip().split("-"))
            start = tuple(float(v) for v in lot.starts[i])
            goal = tuple(float(v) for v in lot.ends[j])
            try:
                traj = planner_core.plan(grid, start, goal, vehicle, method)
            except Exception as exc:  # a pair a method cannot plan: said, not fatal
                print(f"  {method} {name}: no plan ({type(exc).__name__}: {exc})")
                continue
            run = run_lockstep(vehicle, traj, start_pose=start, grid=grid)  # type: ignore[arg-type]
            times += run.solve_times
            late += run.late_steps
            arrived += run.follower_state == "arrived"
            m = evaluate(vehicle, run.record, traj.t, traj.pose, goal)  # type: ignore[arg-type]
            print(f"  {method} {name}: {run.follower_state}, {len(run.solve_times)} solves, "
                  f"p50 {pct(run.solve_times, 50) * 1e3:.2f} ms, p99 {pct(run.solve_times, 99) * 1e3:.2f} ms, "
                  f"λ {m.slide_ratio:.3g}, tracking {m.tracking_error_m:.4f} m", flush=True)
        cpu_s = [c for c, _i in cpu]
        iters = [i for _c, i in cpu]
        print(f"{method}: follower solve CPU (thread time) p50 {pct(cpu_s, 50) * 1e3:.2f} ms, "
              f"p99 {pct(cpu_s, 99) * 1e3:.2f} ms; iterations p50 {pct(iters, 50):.0f}, "
              f"p99 {pct(iters, 99):.0f}, max {max(iters, default=0)}", flush=True)
        print(f"{method}: follower solve p50 {pct(times, 50) * 1e3:.2f} ms, p99 {pct(times, 99) * 1e3:.2f} ms, "
              f"max {max(times, default=math.nan) * 1e3:.2f} ms over {len(times)} solves "
              f"({len(pairs)} pairs, {arrived} arrived), failed solves {late}", flush=True)
    return 0


# ----------------------------------------------------------------------------- main


def metrics_table(rows: list[tuple[str, RunMetrics | None]]) -> list[str]:
    def f(m: RunMetrics | None, name: str) -> str:
        if m is None:
            return "—"
        v = getattr(m, name)
        return "not reached" if v is None else f"{v:.4g}"

    fields = [("slide ratio λ (paper)", "slide_ratio"), ("λ std", "slide_ratio_std"),
              ("max lateral slip (m/s)", "slip_speed_max"), ("mean slip (m/s)", "slip_speed_mean"),
              ("tracking error (m)", "tracking_error_m"), ("max tracking error (m)", "max_tracking_error_m"),
              ("heading error (rad)", "heading_error_rad"), ("time to goal (s)", "time_to_goal_s"),
              ("final error (m)", "final_position_error_m")]
    head = f"  {'metric':26s}" + "".join(f"{label:>16s}" for label, _m in rows)
    out = [head]
    for title, name in fields:
        out.append(f"  {title:26s}" + "".join(f"{f(m, name):>16s}" for _l, m in rows))
    return out


def main(argv: list[str] | None = None) -> int:
    print(calibrate(), flush=True)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", choices=sorted(SCENARIOS), default="default",
                    help="the demo's car-park pair (default: start 1 → end 1)")
    ap.add_argument("--method", choices=NAMES, default="c-aws")
    ap.add_argument("--vehicle", default=None, help="vehicle preset or .toml (default baggage_carrier)")
    ap.add_argument("--timeout", type=float, default=300.0, help="s allowed for the real-time run")
    ap.add_argument("--keep", default=None, help="keep the MCAP recording and node logs in this directory")
    ap.add_argument("--lockstep-only", action="store_true", help="skip the real-time run")
    ap.add_argument("--solve-pairs", default=None, metavar="sI-eJ,...",
                    help="instead: follow these car-park pairs in lockstep with every smoothed method "
                         "and print the follower's solve-time p50/p99 per method (issue 12)")
    ap.add_argument("--plant", choices=PLANTS, default="kinematic",
                    help="the sim's physics in both runs (default kinematic)")
    ap.add_argument("--load", type=int, default=0, metavar="N",
                    help="N busy-loop processes during the real-time run (a loaded machine)")
    ap.add_argument("--status-after-solve", action="store_true",
                    help="the follower under test stamps its status after the solve (before issue 13's fix)")
    ap.add_argument("--methods", default="omni,s-aws,c-aws", help="with --solve-pairs: which methods")
    ap.add_argument("--rate-rows-always", action="store_true",
                    help="with --solve-pairs: follow every method with the MPC's steering-rate rows (the "
                         "follower before issue 12), for an A/B in one checkout")
    args = ap.parse_args(argv)
    if args.solve_pairs:
        return solve_stats(args.solve_pairs.split(","), args.vehicle, args.methods.split(","), args.rate_rows_always)

    vehicle = load_vehicle(args.vehicle)
    lot = load_parking_lot()
    i, j = SCENARIOS[args.scenario]
    start = tuple(float(v) for v in lot.starts[i])
    goal = tuple(float(v) for v in lot.ends[j])
    grid = load_map(parking_lot_map_path())
    t0 = time.perf_counter()
    traj: Trajectory = core_module("planner").plan(grid, start, goal, vehicle, args.method)
    print(f"plan: {args.method} s{i}-e{j} ({args.plant} plant), {traj.n_knots} knots, {traj.duration:.2f} s "
          f"({time.perf_counter() - t0:.1f} s wall)", flush=True)

    ls = run_lockstep(vehicle, traj, start_pose=start, grid=grid,  # type: ignore[arg-type]
                      params=LockstepParams(sim=SimParams(plant=args.plant)))
    m_ls = evaluate(vehicle, ls.record, traj.t, traj.pose, goal)  # type: ignore[arg-type]
    print(f"lockstep: follower {ls.follower_state}, {ls.wall_time_s:.1f} s wall, solve p50/p99 "
          f"{pct(ls.solve_times, 50) * 1e3:.2f}/{pct(ls.solve_times, 99) * 1e3:.2f} ms, "
          f"late steps {ls.late_steps}", flush=True)
    rows: list[tuple[str, RunMetrics | None]] = [("lockstep", m_ls)]
    diag: list[str] = []
    m_rt: RunMetrics | None = None
    if not args.lockstep_only:
        keep = Path(args.keep) if args.keep else None
        with tempfile.TemporaryDirectory(prefix="caws-rt-vs-ls-") as tmp:
            out_dir = keep or Path(tmp)
            out_dir.mkdir(parents=True, exist_ok=True)
            mcap_path = out_dir / "run.mcap"
            sink = io.StringIO()
            t1 = time.monotonic()
            hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
            try:
                rt = run_realtime(
                    vehicle, trajectory=traj.to_json(), start_pose=start, can="zenoh:vcan0",  # type: ignore[arg-type]
                    vehicle_arg=args.vehicle, map_path=str(parking_lot_map_path()), zenoh_port=free_port(),
                    timeout_s=args.timeout, mcap_path=mcap_path, output=sink, plant=args.plant,
                )
            finally:
                for hog in hogs:  # ours, by PID
                    hog.kill()
                    hog.wait()
            if keep is not None:
                (keep / "nodes.log").write_text(sink.getvalue())
            m_rt = evaluate(vehicle, rt.record, traj.t, traj.pose, goal)  # type: ignore[arg-type]
            solves = [s / 1000.0 for s in rt.solve_ms]
            print(f"real time ({args.load} busy processes): follower {rt.follower_state}, "
                  f"{time.monotonic() - t1:.1f} s wall, solve p50/p99 "
                  f"{pct(solves, 50) * 1e3:.2f}/{pct(solves, 99) * 1e3:.2f} ms (wall clock), "
                  f"bus violations {rt.bus_violations}", flush=True)
            rows.append(("real time", m_rt))
            diag = realtime_diagnostics(vehicle, rt, m_rt, mcap_path, traj, goal,  # type: ignore[arg-type]
                                        args.status_after_solve)
    print()
    print("\n".join(metrics_table(rows)))
    print()
    print("lockstep diagnostics:")
    print(f"  λ with angles 1 feedback cycle (20 ms) stale: {lockstep_stale_lambda(vehicle, ls.record):.3g} "
          f"(as recorded {m_ls.slide_ratio:.3g})")
    print(f"  record samples         {len(ls.record.t)} over {ls.record.t[-1] - ls.record.t[0]:.2f} s")
    if diag:
        print("real-time diagnostics:")
        print("\n".join(diag))
    return 0


if __name__ == "__main__":
    sys.exit(main())
