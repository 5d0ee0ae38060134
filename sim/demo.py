"""``caws demo``: the whole stack on one command — plan a manoeuvre in the paper's car park and
follow it in real time through the process set (router, sim, VCU, planner, follower) on CAN.

It uses SocketCAN ``vcan0`` when it is up, else the zenoh virtual CAN bus, and says which. It
prints a progress line while the robot drives, then a summary (time to goal, tracking error, peak
steering angle seen on the bus against its limit, slide ratio), and writes a plot (PNG), a
candump-format log of all CAN traffic, an MCAP recording of every stack key and frame (``run.mcap``,
with the ``record`` extra) and a JSON summary. Every argument is checked before anything starts.
Exit 0 when the robot arrived with no limit violation on the bus.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.errors import ConfigError
from bridge.model.methods import DEFAULT_METHOD, NAMES

if TYPE_CHECKING:
    from bridge.model.vehicle import Vehicle

HELP = "run the whole stack: plan in the car park and follow it in real time over CAN (the main demo)"

#: (start index, end index) of the paper's poses; "short" is quick enough for CI.
SCENARIOS = {"default": (1, 1), "short": (0, 6)}


Pose = tuple[float, float, float]


def _pose(text: str) -> Pose:
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y,YAW (metres, radians)") from None
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: expected three finite numbers X,Y,YAW")
    return vals[0], vals[1], vals[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--can", default=None, metavar="SPEC",
                        help="CAN bus (default: socketcan:vcan0 when it is up, else zenoh:vcan0)")
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), default="default",
                        help="which car-park manoeuvre (default: default; short: for CI)")
    parser.add_argument("--start", type=_pose, default=None, help="start pose X,Y,YAW (overrides --scenario)")
    parser.add_argument("--goal", type=_pose, default=None, help="goal pose X,Y,YAW (overrides --scenario)")
    parser.add_argument("--method", choices=NAMES, default=DEFAULT_METHOD,
                        help=f"planning method (default: {DEFAULT_METHOD})")
    parser.add_argument("--vehicle", default=None, help="vehicle preset or .toml (default baggage_carrier)")
    parser.add_argument("--plant", choices=("kinematic", "dynamic"), default="kinematic",
                        help="the sim's physics: kinematic (default; light enough for real time on 2 cores) "
                             "or dynamic (MuJoCo rigid body with tyre friction, docs/plant.md)")
    parser.add_argument("--out", default="caws-demo", help="output directory (default ./caws-demo)")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port on 127.0.0.1 (default 7447)")
    parser.add_argument("--timeout", type=float, default=240.0, help="seconds allowed for the whole run")
    parser.add_argument("--quiet", action="store_true", help="no node logs, no progress line")


def choose_bus(spec: str | None) -> tuple[str, str]:
    """(bus spec, why) — SocketCAN when vcan0 is up, else the zenoh virtual bus."""
    from bridge.can.bus import parse_bus_spec, socketcan_available

    if spec:
        parsed = parse_bus_spec(spec)
        if parsed.interface == "virtual":
            raise ConfigError("--can virtual:… does not cross processes; use zenoh:vcan0 or socketcan:vcan0")
        if parsed.interface == "socketcan":
            ok, reason = socketcan_available(parsed.channel)
            if not ok:
                raise ConfigError(f"--can {spec}: {reason}; create vcan0 (see README) or use --can zenoh:vcan0")
        return str(parsed), "as asked"
    ok, reason = socketcan_available("vcan0")
    if ok:
        return "socketcan:vcan0", "vcan0 is up"
    # `reason` already says what is missing ("no SocketCAN on this host: …"): say it once
    return "zenoh:vcan0", f"{reason}, so the zenoh virtual bus"


def _check_out_dir(out: Path) -> None:
    """The output directory is (or can be created as) a writable directory — checked before the
    stack starts, without creating anything."""
    import tempfile

    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory; give a directory")
    probe = out.absolute()
    while not probe.exists():
        probe = probe.parent
    try:  # a real attempt (os.access says yes to root everywhere, even on /proc); removed at once
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as exc:
        raise ConfigError(f"--out {out}: {probe} is not writable ({exc.strerror or exc}); "
                          "give a directory you can write to") from None


def validate(args: argparse.Namespace) -> tuple[Vehicle, tuple[str, str], Pose, Pose]:
    """Every argument, before anything starts: (vehicle, (bus spec, why), start, goal).

    Poses get the planner's own checks — inside the map, footprint collision-free — through the
    planner core registered in the ``caws.cores`` entry points (as the lockstep loop finds it;
    sim does not import planner), the same validation ``caws plan`` applies.

    :raises ConfigError: with one line naming the argument and the fix (exit 2).
    """
    from bridge.errors import StackError
    from bridge.model.maps import load_map, load_parking_lot, parking_lot_map_path
    from bridge.model.vehicle import load_vehicle
    from sim.closed_loop import core_module

    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise ConfigError(f"--timeout {args.timeout}: must be a positive number of seconds")
    if args.zenoh_port is not None and not 0 < args.zenoh_port < 65536:
        raise ConfigError(f"--zenoh-port {args.zenoh_port}: must be a TCP port, 1..65535")
    vehicle = load_vehicle(args.vehicle)
    if getattr(args, "plant", "kinematic") == "dynamic":
        from sim.dynamics import DynamicPlant

        DynamicPlant(vehicle)  # mujoco installed and the [dynamics] table buildable: one line if not
    bus = choose_bus(args.can)
    _check_out_dir(Path(args.out))
    lot = load_parking_lot()
    i, j = SCENARIOS[args.scenario]
    start: Pose = args.start or _as_pose(lot.starts[i])
    goal: Pose = args.goal or _as_pose(lot.ends[j])
    planner = core_module("planner")
    try:
        # validates method, vehicle variant and both poses, then stops before the first expansion
        planner.plan_detailed(load_map(parking_lot_map_path()), start, goal, vehicle, args.method,
                              should_cancel=lambda: True, optimize=False)
    except StackError as exc:
        if planner.is_bad_input(exc):
            option = {"start": "--start", "goal": "--goal"}.get(getattr(exc, "role", ""), "--start/--goal")
            raise ConfigError(f"{option}: {exc}") from None
        if getattr(exc, "code", "") != "cancelled":
            raise
    return vehicle, bus, start, goal


def _as_pose(values: Any) -> Pose:
    x, y, yaw = (float(v) for v in values)
    return x, y, yaw


class _Progress:
    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def __call__(self, status: dict[str, Any], pose: dict[str, Any] | None) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if not self.tty and now - self.last < 2.0:
            return
        self.last = now
        speed = math.hypot(pose["vx"], pose["vy"]) if pose else 0.0
        err = status.get("tracking_error_m")
        line = (f"[{100 * status['progress']:5.1f} %] {status['state']:9s} "
                f"error {err if err is not None else 0.0:5.3f} m  speed {speed:4.2f} m/s")
        sys.stderr.write(("\r" + line) if self.tty else (line + "\n"))
        sys.stderr.flush()

    def done(self) -> None:
        if self.tty and not self.quiet:
            sys.stderr.write("\n")


def run(args: argparse.Namespace) -> int:
    import io

    import numpy as np

    from bridge.model.maps import load_parking_lot, parking_lot_map_path
    from sim.metrics import evaluate
    from sim.plots import plot_run
    from sim.realtime import run_realtime

    vehicle, (can, why), start, goal = validate(args)
    lot = load_parking_lot()
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror or exc})") from None
    mcap_path: Path | None = out / "run.mcap"
    try:
        import mcap  # noqa: F401  (the optional `record` extra)
    except ImportError:
        print("caws demo: no run.mcap: the mcap package is missing (pip install 'caws-stack[record]')")
        mcap_path = None
    print(f"caws demo: CAN bus {can} ({why})")
    print(f"caws demo: {vehicle.name}, method {args.method}, {getattr(args, 'plant', 'kinematic')} plant, "
          f"car park start {start} → goal {goal}")
    progress = _Progress(args.quiet)
    sink = io.StringIO() if args.quiet else None
    t0 = time.monotonic()
    result = run_realtime(
        vehicle, goal=goal, method=args.method, start_pose=start, can=can, vehicle_arg=args.vehicle,
        map_path=str(parking_lot_map_path()), zenoh_port=args.zenoh_port, timeout_s=args.timeout,
        candump_path=out / "candump.log", mcap_path=mcap_path, on_progress=progress, output=sink,
        plant=getattr(args, "plant", "kinematic"),
    )
    progress.done()
    traj = result.trajectory or {}
    knots = traj.get("knots", [])
    ref = np.array([[k["t"], k["x"], k["y"], k["yaw"]] for k in knots]) if knots else np.zeros((0, 4))
    rec = result.record
    m = evaluate(vehicle, rec, ref[:, 0], ref[:, 1:], goal) if len(ref) and len(rec.t) else None
    limit_deg = max(math.degrees(max(abs(w.steer_min), abs(w.steer_max))) for w in vehicle.wheels)
    timing = traj.get("timing", {})
    reason = f": {result.follower_reason}" if result.follower_reason else ""
    print(f"caws demo: follower {result.follower_state}{reason}")
    if m is not None:
        ttg = f"{m.time_to_goal_s:.1f} s" if m.time_to_goal_s is not None else "not reached"
        print(f"  time to goal        {ttg} (planned {ref[-1, 0]:.1f} s, {len(knots)} knots; "
              f"search {timing.get('search_s', 0):.3f} s, optimize {timing.get('optimize_s', 0):.3f} s)")
        print(f"  tracking error      mean {m.tracking_error_m:.3f} m, max {m.max_tracking_error_m:.3f} m; "
              f"heading mean {m.heading_error_rad:.3f} rad")
        print(f"  final error         {m.final_position_error_m:.3f} m, {m.final_heading_error_rad:.3f} rad")
        print(f"  slide ratio         {m.slide_ratio:.3g} ± {m.slide_ratio_std:.3g} (paper's λ); "
              f"max lateral slip {m.slip_speed_max:.3f} m/s")
    print(f"  peak steering (bus) {result.peak_steer_fraction * limit_deg:.2f}° of ±{limit_deg:.0f}° limit; "
          f"{result.frames} frames, limit violations {result.limit_violations}")
    plot = plot_run(out / "demo.png", lot.map, vehicle, ref[:, 1:] if len(ref) else rec.pose[:1], rec.pose,
                    rec.steer, t=rec.t, title=f"caws demo: {args.method} on {can}")
    summary = {
        "bus": can, "follower": result.follower_state, "reason": result.follower_reason,
        "metrics": m.to_json() if m else None, "bus_violations": result.bus_violations,
        "peak_steer_deg": result.peak_steer_fraction * limit_deg, "frames": result.frames,
        "timing": timing, "wall_s": time.monotonic() - t0, "plant": getattr(args, "plant", "kinematic"),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    mcap_note = f", {mcap_path}" if mcap_path is not None else ""
    print(f"  wrote {plot}, {out / 'candump.log'}{mcap_note}, {out / 'summary.json'}")
    ok = result.follower_state == "arrived" and result.limit_violations == 0 and (m is None or not m.collided)
    return 0 if ok else 1
