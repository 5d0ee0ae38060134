"""``python -m sim`` as a real OS process on the zenoh virtual CAN bus.

The test plays the VCU: it sends ``WHEEL_CMD_*`` frames (computed with
:func:`bridge.model.kinematics.wheel_states` for a body twist) from its own bus instance, listens to the
sim's ``WHEEL_FB_*`` frames and ``caws/<robot>/state/pose``, and compares them with what it worked
out by hand. Conditions are polled with generous deadlines; nothing waits on a fixed sleep.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from bridge.can.codec import WHEEL_CMD, WHEEL_FB, WHEELS, CanCodec, FrameReceiver
from bridge.model.kinematics import wheel_states
from bridge.model.messages import Inbox, Outbox
from bridge.model.vehicle import load_vehicle
from bridge.net.topics import Keys

pytestmark = pytest.mark.integration

VEHICLE = load_vehicle("baggage_carrier")
KEYS = Keys("simtest")
CHANNEL = "vcan0"
READY_TIMEOUT = 30.0
CMD_PERIOD = 0.02
TAU_DRIVE = 0.10  # SimParams default, for the hand calculation


def wait_for(cond: Callable[[], Any], timeout: float, what: str) -> Any:
    """Poll ``cond`` until it returns something truthy; fail naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.01)


class SimProcess:
    """One ``python -m sim`` child (own process group), its log, and a clean stop."""

    def __init__(self, port: int, *args: str) -> None:
        self.log = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 - lives as long as the child
        argv = [sys.executable, "-m", "sim", "--robot", KEYS.robot, "--zenoh-port", str(port),
                "--can", f"zenoh:{CHANNEL}", *args]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=self.log,
                                     stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def output(self) -> str:
        self.log.seek(0)
        return self.log.read()

    def stop(self) -> int:
        """SIGINT, then SIGKILL to this child's own group if it does not exit in 10 s."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        return self.proc.returncode


class Harness:
    """The test's side of the bus and of zenoh: WHEEL_CMD sender, FB and pose recorders."""

    def __init__(self, session: Any) -> None:
        from bridge.can.bus import open_bus

        self.session = session
        self.codec = CanCodec()
        self.lock = threading.Lock()
        self.poses: list[dict[str, Any]] = []
        self.feedback: list[can.Message] = []
        self.alive = threading.Event()
        inbox = Inbox("caws.pose/1", KEYS.pose)

        def on_pose(sample: Any) -> None:
            msg = inbox.decode(sample.payload.to_bytes())
            if msg is not None:
                with self.lock:
                    self.poses.append(msg)

        self._subs = [
            session.declare_subscriber(KEYS.pose, on_pose),
            session.liveliness().declare_subscriber(KEYS.alive("sim"), lambda s: self.alive.set(), history=True),
        ]
        self.bus = open_bus(f"zenoh:{CHANNEL}")
        outer = self

        class _Fb(can.Listener):
            def on_message_received(self, msg: can.Message) -> None:
                with outer.lock:
                    outer.feedback.append(msg)

        self.notifier = can.Notifier(self.bus, [_Fb()], timeout=0.1)
        self._sender: threading.Thread | None = None
        self._stop_sending = threading.Event()
        self.sent_at: list[float] = []  # wall clock (time.time(), the pose stamps' clock)

    def close(self) -> None:
        self.stop_sending()
        self.notifier.stop()
        self.bus.shutdown()
        for sub in self._subs:
            sub.undeclare()

    def wait_ready(self, sim: SimProcess) -> None:
        def ready() -> bool:
            if sim.proc.poll() is not None:
                pytest.fail(f"sim exited with {sim.proc.returncode}:\n{sim.output()}")
            return self.alive.is_set() and bool(self.last_pose())

        wait_for(ready, READY_TIMEOUT, "the sim's liveliness token and first pose")
        assert self.bus.wait_for_peers(10.0), "the sim never subscribed to the CAN channel"

    def last_pose(self) -> dict[str, Any] | None:
        with self.lock:
            return self.poses[-1] if self.poses else None

    def poses_since(self, stamp: float) -> list[dict[str, Any]]:
        with self.lock:
            return [p for p in self.poses if p["stamp"] >= stamp]

    def frames(self, name: str, since: float = 0.0) -> list[can.Message]:
        fid = self.codec.message_id(name)
        with self.lock:
            return [m for m in self.feedback if m.arbitration_id == fid and m.timestamp >= since]

    def send(self, steer: list[float], speed: list[float], enable: bool = True,
             corrupt: str | None = None) -> None:
        """One WHEEL_CMD frame per wheel (``corrupt``: that message goes out with a bad CHECKSUM)."""
        by_name = dict(zip(VEHICLE.wheel_names, zip(steer, speed, strict=True), strict=True))
        for w in WHEELS:
            a, s = by_name[w]
            msg = self.codec.encode(WHEEL_CMD[w], {"STEER_ANGLE": math.degrees(a), "WHEEL_SPEED": s,
                                                   "ENABLE": int(enable)})
            if corrupt == WHEEL_CMD[w]:
                msg.data[7] ^= 0x5A
            self.bus.send(msg)
        self.sent_at.append(time.time())

    def start_sending(self, profile: Callable[[float], tuple[Any, ...] | None]) -> None:
        """Send ``profile(t)`` (arguments of :meth:`send`) at 50 Hz on absolute deadlines, t from the
        first frame; None ends it."""
        self._stop_sending.clear()

        def loop() -> None:
            t0 = time.monotonic()
            k = 0
            while not self._stop_sending.is_set():
                cmd = profile(k * CMD_PERIOD)
                if cmd is None:
                    return
                self.send(*cmd)
                k += 1
                self._stop_sending.wait(max(0.0, t0 + k * CMD_PERIOD - time.monotonic()))

        self._sender = threading.Thread(target=loop, daemon=True)
        self._sender.start()

    def wait_sent(self, timeout: float) -> None:
        assert self._sender is not None
        self._sender.join(timeout)
        assert not self._sender.is_alive(), "the command sender did not finish"

    def stop_sending(self) -> None:
        self._stop_sending.set()
        if self._sender is not None:
            self._sender.join(5.0)


@pytest.fixture
def stack(router_port: int) -> Iterator[Callable[..., tuple[SimProcess, Harness]]]:
    """Start a sim process (flags as arguments) plus the test's harness; both torn down at the end."""
    from bridge.net.session import open_session

    procs: list[SimProcess] = []
    harnesses: list[Harness] = []
    with open_session(router_port) as session:

        def start(*args: str) -> tuple[SimProcess, Harness]:
            h = Harness(session)
            harnesses.append(h)
            sim = SimProcess(router_port, *args)
            procs.append(sim)
            h.wait_ready(sim)
            return sim, h

        try:
            yield start
        finally:
            for h in harnesses:
                h.close()
            for p in procs:
                p.stop()
                p.log.close()


def arc(x0: float, y0: float, th0: float, v: float, w: float, t: float) -> tuple[float, float, float]:
    """Hand-integrated pose after driving forward at v with yaw rate w for t (circle of radius v/w)."""
    r = v / w
    cx, cy = x0 - r * math.sin(th0), y0 + r * math.cos(th0)
    th = th0 + w * t
    return cx + r * math.sin(th), cy - r * math.cos(th), th


def angle_diff(a: float, b: float) -> float:
    return math.atan2(math.sin(a - b), math.cos(a - b))


# --------------------------------------------------------------------------------------------------


def test_the_sim_closes_the_loop_constant_twist_for_5_s_follows_the_hand_integrated_arc(stack) -> None:
    x0, y0, th0 = 1.0, 2.0, 0.5
    sim, h = stack("--x", str(x0), "--y", str(y0), "--yaw", str(th0))
    start = h.last_pose()
    assert (start["x"], start["y"], start["yaw"]) == pytest.approx((x0, y0, th0), abs=1e-12)

    v, w = 0.5, 0.2
    ws = wheel_states(VEHICLE, v, 0.0, w)
    steer, speed = [float(a) for a in ws.steer], [float(s) for s in ws.speed]
    presteer_s, drive_s = 1.0, 5.0
    n_pre, n_drive = round(presteer_s / CMD_PERIOD), round(drive_s / CMD_PERIOD)

    def profile(t: float) -> tuple[list[float], list[float]] | None:
        k = round(t / CMD_PERIOD)
        if k < n_pre:
            return steer, [0.0] * 4  # turn the wheels first, standing still
        if k < n_pre + n_drive:
            return steer, speed
        return None

    h.start_sending(profile)
    h.wait_sent(presteer_s + drive_s + 10.0)
    t_drive = h.sent_at[n_pre]  # wall clock of the first frame with speed
    t_end = h.sent_at[-1] + CMD_PERIOD  # the set-point was held until here

    before = [p for p in h.poses_since(start["stamp"]) if p["stamp"] < t_drive]
    assert len(before) > 30
    assert all(math.hypot(p["x"] - x0, p["y"] - y0) < 1e-9 for p in before)  # steering alone moves nothing

    pose = wait_for(lambda: [p for p in h.poses_since(t_end - 0.05) if p["stamp"] < t_end], 5.0,
                    "a pose at the end of the 5 s drive")[-1]
    # Hand integration: the arc of radius v/w from the start pose for the time the wheels were
    # driven, less the drive's lag. A drive that ramps at a (accel limit) until its error is a·τ and
    # then lags exponentially (τ) trails a step to speed s by (s·t1 − a·t1²/2 + a·τ²)/s seconds,
    # t1 = (s − a·τ)/a; the body follows the mean of its wheels. Plus ~1 physics tick (10 ms) from
    # frame arrival to the first tick that uses it.
    a, tau = VEHICLE.max_wheel_accel, TAU_DRIVE
    lags = []
    for s_i in speed:
        t1 = max(0.0, (s_i - a * tau) / a)
        lags.append((s_i * t1 - a * t1 * t1 / 2 + a * tau * tau) / s_i)
    lag = sum(lags) / len(lags) + 0.01
    assert 0.12 < lag < 0.16
    t_moving = pose["stamp"] - t_drive
    assert t_moving == pytest.approx(drive_s, abs=0.2)
    ex, ey, eth = arc(x0, y0, th0, v, w, t_moving - lag)
    # 0.04 m = 80 ms of timing slack at 0.5 m/s (scheduling of two processes on a loaded machine)
    assert math.hypot(pose["x"] - ex, pose["y"] - ey) < 0.04, (pose, (ex, ey, eth))
    assert abs(angle_diff(pose["yaw"], eth)) < 0.016
    # timing-free check: the pose is on the circle around the hand-computed centre
    r = v / w
    cx, cy = x0 - r * math.sin(th0), y0 + r * math.cos(th0)
    assert math.hypot(pose["x"] - cx, pose["y"] - cy) == pytest.approx(r, abs=0.01)
    assert abs(angle_diff(pose["yaw"], math.atan2(pose["y"] - cy, pose["x"] - cx) + math.pi / 2)) < 0.01
    assert (pose["vx"], pose["vy"], pose["wz"]) == pytest.approx((v, 0.0, w), abs=3e-3)
    assert pose["max_lateral_slip"] < 5e-3  # consistent wheel set-points: DBC rounding only
    assert "collision" not in pose  # no map given
    assert sim.stop() == 0, sim.output()


def test_reset_teleports_the_sim_with_the_wheels_at_rest(stack) -> None:
    sim, h = stack()
    ws = wheel_states(VEHICLE, 1.0, 0.0, 0.3)
    h.start_sending(lambda t: ([float(a) for a in ws.steer], [float(s) for s in ws.speed]) if t < 1.5 else None)
    h.wait_sent(10.0)
    moving = h.last_pose()
    assert moving["vx"] > 0.5 and math.hypot(moving["x"], moving["y"]) > 0.5

    t_reset = time.time()
    h.session.put(KEYS.sim_reset, Outbox("caws.sim_reset/1").make(x=5.0, y=-3.0, yaw=1.0))
    at_reset = wait_for(
        lambda: [p for p in h.poses_since(t_reset) if (p["x"], p["y"]) == (5.0, -3.0)], 5.0, "the reset pose"
    )[0]
    assert at_reset["yaw"] == pytest.approx(1.0, abs=1e-12)
    assert (at_reset["vx"], at_reset["vy"], at_reset["wz"]) == (0.0, 0.0, 0.0)
    # wheels at rest: the feedback shows zero speed and steering, and the pose stays put
    t_check = at_reset["stamp"] + 0.1
    fb = wait_for(lambda: [h.frames(WHEEL_FB[w], since=t_check) for w in WHEELS]
                  if all(h.frames(WHEEL_FB[w], since=t_check) for w in WHEELS) else None, 5.0, "feedback after reset")
    for frames in fb:
        decoded = h.codec.decode(frames[0])
        assert decoded["WHEEL_SPEED"] == 0.0 and decoded["STEER_ANGLE"] == 0.0
    later = wait_for(lambda: h.poses_since(at_reset["stamp"] + 0.5), 5.0, "poses after the reset")
    assert all((p["x"], p["y"], p["yaw"]) == (5.0, -3.0, at_reset["yaw"]) for p in later)  # exactly
    assert sim.stop() == 0, sim.output()


def test_wheel_watchdog_stops_the_sim_when_frames_stop(stack) -> None:
    sim, h = stack()
    h.start_sending(lambda t: ([0.0] * 4, [1.0] * 4) if t < 1.5 else None)
    h.wait_sent(10.0)
    t_last = h.sent_at[-1]
    assert h.last_pose()["vx"] > 0.9

    def timed_out() -> list[can.Message] | None:
        firsts = []
        for w in WHEELS:
            hits = [m for m in h.frames(WHEEL_FB[w], since=t_last) if h.codec.decode(m)["FAULT"] == "CMD_TIMEOUT"]
            if not hits:
                return None
            firsts.append(hits[0])
        return firsts

    firsts = wait_for(timed_out, 5.0, "FAULT = CMD_TIMEOUT on every wheel")
    for m in firsts:  # nominal 0.2 s (10 cycles) after the last frame; generous for scheduling
        assert 0.15 < m.timestamp - t_last < 0.6
    stopped = wait_for(lambda: [p for p in h.poses_since(t_last) if p["vx"] == 0.0], 5.0, "the body at rest")[0]
    # braking at 2.5 m/s² from 1 m/s takes 0.4 s after the 0.2 s timeout
    assert 0.45 < stopped["stamp"] - t_last < 1.2
    final = wait_for(lambda: h.poses_since(stopped["stamp"] + 0.3), 5.0, "poses after the stop")
    assert all((p["x"], p["y"]) == (stopped["x"], stopped["y"]) for p in final)
    fb = h.codec.decode(h.frames(WHEEL_FB["FL"])[-1])
    assert fb["WHEEL_SPEED"] == 0.0 and fb["STEER_ANGLE"] == 0.0 and fb["FAULT"] == "CMD_TIMEOUT"
    assert sim.stop() == 0, sim.output()


def test_feedback_frames_arrive_at_50_hz_with_valid_crc_and_counters(stack) -> None:
    sim, h = stack()
    a, s = math.radians(20.0), 0.8
    # At 1.2 s one FR frame goes out with a bad CRC. The next FR frame is ignored too: its COUNTER
    # skips a value (the codec advanced it for the corrupted one). Both show as CMD_INVALID.
    k_bad = 60

    def profile(t: float) -> tuple[list[float], list[float], bool, str | None] | None:
        k = round(t / CMD_PERIOD)
        return ([a] * 4, [s] * 4, True, "WHEEL_CMD_FR" if k == k_bad else None) if k < 100 else None

    h.start_sending(profile)
    h.wait_sent(10.0)
    t_from, t_bad = h.sent_at[0], h.sent_at[k_bad - 1]

    rx = FrameReceiver(h.codec, [WHEEL_FB[w] for w in WHEELS])
    with h.lock:
        frames = list(h.feedback)
    for m in frames:
        rx.receive(m, m.timestamp)  # raises on any CRC, DLC, range or counter error
    assert rx.stats.errors == 0 and rx.stats.accepted == len(frames)
    for w in WHEELS:
        window = [m for m in h.frames(WHEEL_FB[w]) if t_from + 0.5 <= m.timestamp < t_from + 1.5]
        assert 40 <= len(window) <= 60, f"{w}: {len(window)} frames in 1 s"
        steady = h.codec.decode(window[-1])
        assert steady["STEER_ANGLE"] == pytest.approx(20.0, abs=0.01)
        assert steady["WHEEL_SPEED"] == pytest.approx(s, abs=0.002)
        assert steady["FAULT"] == "NONE"
    def faults(w: str) -> list[str]:
        return [str(h.codec.decode(m)["FAULT"]) for m in h.frames(WHEEL_FB[w], t_bad) if m.timestamp < t_bad + 0.4]

    fr = faults("FR")
    assert 1 <= fr.count("CMD_INVALID") <= 2 and fr[-1] == "NONE", fr
    assert fr[: fr.index("CMD_INVALID")] == ["NONE"] * fr.index("CMD_INVALID")
    for w in ("FL", "RL", "RR"):
        assert set(faults(w)) == {"NONE"}
    assert sim.stop() == 0, sim.output()
    assert "rejected 2," in sim.output()  # the CRC error and the counter gap it caused


def test_map_reports_collisions_in_the_pose(stack, tmp_path) -> None:
    # 20 m x 10 m map, 1 m cells, a wall at x in [8, 9]; the box's front edge starts at 3 + 1.81 m
    from PIL import Image

    img = Image.new("L", (20, 10), 255)
    for row in range(10):
        img.putpixel((8, row), 0)
    img.save(tmp_path / "wall.png")
    (tmp_path / "wall.yaml").write_text(
        "image: wall.png\nresolution: 1.0\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    sim, h = stack("--map", str(tmp_path / "wall.yaml"), "--x", "3", "--y", "5")
    assert h.last_pose()["collision"] is False
    h.start_sending(lambda t: ([0.0] * 4, [1.5] * 4) if t < 3.0 else None)
    hit = wait_for(lambda: [p for p in h.poses_since(0.0) if p["collision"]], 10.0, "a collision")[0]
    assert hit["x"] + 1.81 == pytest.approx(8.0, abs=0.05)
    h.stop_sending()
    assert sim.stop() == 0, sim.output()
    assert "collision at" in sim.output()


def test_bad_arguments_exit_with_2() -> None:
    out = subprocess.run([sys.executable, "-m", "sim", "--vehicle", "no_such_vehicle", "--can", "zenoh:vcan0"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "unknown vehicle preset" in out.stderr
