"""Independent check of the VM scenario's ``candump -L vcan0`` recording (and its decoded twin).

Independent of the stack on purpose: it reads the DBC with cantools directly (not the project's
codec) and takes the limits from the paper's baggage carrier as numbers written here (not from
the vehicle loader), so a bug in either cannot hide itself.

Checks:
* every line is candump ``-L`` format ``(ts) vcan0 ID#DATA``; the timestamps never decrease over
  the whole log (one observer's recording, whatever sent the frames);
* WHEEL_CMD_* frames are present, some at non-zero speed (``caws twist`` drove);
* every WHEEL_CMD frame: |steer| <= 75°, |speed| <= 2.5 m/s;
* between consecutive frames of one wheel, on candump's timestamps: steering change <= π/3 rad/s
  and speed change <= 2.5 m/s² times (Δt + JITTER_S), plus one DBC quantum. JITTER_S is one VCU
  period (20 ms): the VCU limits on its own cycle clock and candump stamps the receive time, so
  a send delayed within a cycle (a loaded, emulated guest) makes the next stamped interval look
  shorter by up to that delay; the per-frame cap (limit × one period) is still enforced by it;
* the E-stop reached the bus: a VCU_STATUS with MODE = 3 (ESTOP), and the last command frame of
  every wheel has zero speed;
* the decoded file (``candump vcan0 | python -m cantools decode``) shows WHEEL_CMD signals.

Usage: python check_candump.py CANDUMP_LOG DECODED_TXT  (exit 0 when all hold; the last line says why not)
"""

from __future__ import annotations

import math
import re
import sys
from pathlib import Path

import cantools

STEER_MAX_DEG = 75.0
SPEED_MAX = 2.5
ACCEL_MAX = 2.5
STEER_RATE_DEGPS = math.degrees(math.pi / 3)
JITTER_S = 0.020
#: Frames at |speed| > 0.05 m/s required: 0.5 s of the 4 wheels' 50 Hz frames (the twist drives 4 s).
MIN_MOVING = 100
ANGLE_QUANTUM = 0.01
SPEED_QUANTUM = 0.001
MODE_ESTOP = 3
LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]*)$")


def check(log_path: Path, decoded_path: Path, dbc_path: Path) -> list[str]:
    """All violations found (empty: the recording passes)."""
    db = cantools.database.load_file(str(dbc_path), strict=True)
    cmd_ids = {db.get_message_by_name(f"WHEEL_CMD_{w}").frame_id: w for w in ("FL", "FR", "RL", "RR")}
    status_id = db.get_message_by_name("VCU_STATUS").frame_id
    problems: list[str] = []
    last_ts = -math.inf
    reorders = 0
    worst_reorder = 0.0
    last: dict[str, tuple[float, float, float]] = {}
    n_cmd = n_moving = 0
    modes: set[int] = set()
    worst_rate = worst_acc = 0.0
    lines = log_path.read_text().splitlines()
    if not lines:
        return [f"{log_path} is empty"]
    for i, text in enumerate(lines, 1):
        m = LINE.match(text)
        if not m:
            problems.append(f"line {i} is not candump -L format: {text!r}")
            continue
        ts, _chan, ident, data = float(m[1]), m[2], int(m[3], 16), bytes.fromhex(m[4])
        if ts < last_ts:
            reorders += 1
            worst_reorder = max(worst_reorder, last_ts - ts)
            problems.append(f"line {i}: timestamp {ts} is {last_ts - ts:.6f} s before an earlier line's")
        last_ts = max(last_ts, ts)
        if ident == status_id:
            modes.add(int(db.decode_message(ident, data, decode_choices=False)["MODE"]))
            continue
        wheel = cmd_ids.get(ident)
        if wheel is None:
            continue
        sig = db.decode_message(ident, data, decode_choices=False)
        angle, speed = float(sig["STEER_ANGLE"]), float(sig["WHEEL_SPEED"])
        n_cmd += 1
        n_moving += abs(speed) > 0.05
        if abs(angle) > STEER_MAX_DEG + 1e-9:
            problems.append(f"line {i}: {wheel} steer {angle}° beyond ±{STEER_MAX_DEG}°")
        if abs(speed) > SPEED_MAX + 1e-9:
            problems.append(f"line {i}: {wheel} speed {speed} m/s beyond {SPEED_MAX}")
        if wheel in last:
            t0, a0, s0 = last[wheel]
            dt = max(0.0, ts - t0) + JITTER_S
            rate_cap = STEER_RATE_DEGPS * dt + ANGLE_QUANTUM + 1e-9
            acc_cap = ACCEL_MAX * dt + SPEED_QUANTUM + 1e-9
            worst_rate = max(worst_rate, abs(angle - a0) / rate_cap)
            worst_acc = max(worst_acc, abs(speed - s0) / acc_cap)
            if abs(angle - a0) > rate_cap:
                problems.append(f"line {i}: {wheel} steer {a0}° -> {angle}° in {ts - t0:.4f} s: beyond the rate")
            if abs(speed - s0) > acc_cap:
                problems.append(f"line {i}: {wheel} speed {s0} -> {speed} m/s in {ts - t0:.4f} s: beyond the accel")
        last[wheel] = (ts, angle, speed)
    print(f"{len(lines)} frames, {n_cmd} WHEEL_CMD ({n_moving} at |speed| > 0.05 m/s), "
          f"VCU_STATUS modes {sorted(modes)}")
    print(f"timestamps: {reorders} line(s) stamped before an earlier line (by at most {worst_reorder * 1e6:.0f} µs)")
    print(f"worst steer change / allowed {worst_rate:.3f}, worst speed change / allowed {worst_acc:.3f} "
          f"(allowed = limit x (dt + {JITTER_S} s) + one quantum)")
    if n_cmd == 0:
        problems.append("no WHEEL_CMD frames recorded")
    elif n_moving < MIN_MOVING:
        problems.append(f"only {n_moving} WHEEL_CMD frames at non-zero speed (< {MIN_MOVING}): the twist did not drive")
    if MODE_ESTOP not in modes:
        problems.append("no VCU_STATUS with MODE = ESTOP (3) after caws estop")
    moving_at_end = [w for w, (_t, _a, s) in last.items() if s != 0.0]
    if moving_at_end:
        problems.append(f"wheels {moving_at_end} still commanded to move in the last frames (E-stop ramp missing)")
    decoded = decoded_path.read_text(errors="replace") if decoded_path.exists() else ""
    if not re.search(r"WHEEL_CMD_FL\(\s*STEER_ANGLE: [-0-9.]+ deg,\s*WHEEL_SPEED: [-0-9.]+ m/s", decoded):
        problems.append(f"{decoded_path} shows no decoded WHEEL_CMD_FL signals")
    else:
        print(f"decoded: {decoded.count('WHEEL_CMD_')} WHEEL_CMD messages in {decoded_path.name}")
    return problems


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: check_candump.py CANDUMP_LOG DECODED_TXT", file=sys.stderr)
        return 2
    dbc = Path(__file__).resolve().parents[2] / "dbc" / "caws.dbc"
    problems = check(Path(argv[0]), Path(argv[1]), dbc)
    for p in problems[:20]:
        print(p)
    if problems:
        print(f"FAILED: {len(problems)} problem(s); first: {problems[0]}")
        return 1
    print("OK: every WHEEL_CMD frame within the carrier's limits, timestamps non-decreasing, E-stop on the bus")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
