"""Fault injection against a real ``caws launch --only vcu,sim`` (issue 10, VCU side).

kill -9 of the VCU under ``--restart on-failure`` with the E-stop latched and mid-crab, a relaunch
of the whole set, a synchronised spoofer on WHEEL_CMD_FL, and a second VCU on the same bus. Every
test runs on its own router port, robot name and state dir; the harness kills what it started by
PID (:mod:`sim.stack_probe`). Bounds are generous (a loaded 2-core machine), and
each is a promise of the README's safety section.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bridge.can.codec import WHEEL_CMD, WHEEL_FB, WHEELS
from bridge.pytest_plugin import free_loopback_port
from sim.stack_probe import LaunchedStack, poll

pytestmark = [pytest.mark.faults, pytest.mark.integration]


def _mode(st: LaunchedStack) -> str | None:
    s = st.status()
    return None if s is None else s["mode"]


def _speeds_since(st: LaunchedStack, t0: float) -> list[float]:
    return [abs(float(s["WHEEL_SPEED"])) for w in WHEELS for s, _t, _m in st.decoded(WHEEL_CMD[w], t0)]


def test_a_latched_estop_survives_a_vcu_kill_restart_and_a_relaunch(tmp_path: Path) -> None:
    port, robot = free_loopback_port(), "faults_latch"
    with LaunchedStack(port, robot, tmp_path) as st:
        st.wait_ready()
        st.twist = (1.0, 0.0, 0.0)
        poll(lambda: max(_speeds_since(st, time.monotonic() - 0.5), default=0) > 0.9, 60, "driving at 1 m/s")
        st.publish_estop(True)
        poll(lambda: _mode(st) == "ESTOP", 20, "mode ESTOP")
        poll(lambda: (got := _speeds_since(st, time.monotonic() - 0.3)) and max(got) == 0.0, 20, "stopped")
        _new, t_kill = st.restart_vcu()
        # the replacement's frames: 3 s of them, every speed zero, while fresh twists keep coming
        poll(lambda: len(st.decoded("WHEEL_CMD_FL", t_kill + 0.1)) >= 100, 90, "frames of the restarted VCU")
        speeds = _speeds_since(st, t_kill + 0.1)
        assert speeds and max(speeds) == 0.0, f"the restarted VCU drove: max {max(speeds)} m/s"
        assert _mode(st) == "ESTOP"
        # an explicit clear releases it (the streamed twists after the clear drive again)
        st.publish_estop(False)
        poll(lambda: max(_speeds_since(st, time.monotonic() - 0.5), default=0) > 0.5, 30, "driving after the clear")
        st.publish_estop(True)
        poll(lambda: _mode(st) == "ESTOP", 20, "latched again")
        poll(lambda: (tmp_path / robot / "vcu-estop.json").is_file(), 5, "latch file")
    # the whole launch restarted on the same state dir: still latched
    with LaunchedStack(free_loopback_port(), robot, tmp_path) as st2:
        st2.wait_ready()
        st2.twist = (1.0, 0.0, 0.0)
        t0 = time.monotonic()
        poll(lambda: len(st2.decoded("WHEEL_CMD_FL", t0)) >= 100, 90, "frames of the relaunched VCU")
        assert max(_speeds_since(st2, t0)) == 0.0 and _mode(st2) == "ESTOP"


def test_a_restarted_vcu_starts_from_the_measured_angles_mid_crab(tmp_path: Path) -> None:
    port, robot = free_loopback_port(), "faults_crab"
    with LaunchedStack(port, robot, tmp_path) as st:
        st.wait_ready()
        st.twist = (1.0, 0.6, 0.25)

        def settled() -> bool:
            fb = st.decoded(WHEEL_FB["FL"], time.monotonic() - 0.5)
            angles = [float(s["STEER_ANGLE"]) for s, _t, _m in fb]
            return len(angles) > 10 and max(angles) - min(angles) < 0.2 and abs(angles[-1]) > 10.0

        poll(settled, 60, "wheels settled in the crab")
        before = {w: float(st.decoded(WHEEL_FB[w])[-1][0]["STEER_ANGLE"]) for w in WHEELS}
        _new, t_kill = st.restart_vcu()
        poll(lambda: all(st.decoded(WHEEL_CMD[w], t_kill + 0.1) for w in WHEELS), 90, "restarted VCU frames")
        poll(lambda: len(st.decoded("WHEEL_CMD_FL", t_kill + 0.1)) >= 100, 60, "2 s of frames")
        for w in WHEELS:
            cmds = st.decoded(WHEEL_CMD[w], t_kill + 0.1)
            first, t_first, _m = cmds[0]
            fb = [s for s, t, _m in st.decoded(WHEEL_FB[w], t_kill) if t <= t_first]
            measured = float(fb[-1]["STEER_ANGLE"]) if fb else before[w]
            assert abs(float(first["STEER_ANGLE"]) - measured) <= 2.0, (w, first, measured)
            assert float(first["WHEEL_SPEED"]) == 0.0, (w, first)
            # no swing: the wheels stay near where they were (the same crab is streamed on)
            angles = [float(s["STEER_ANGLE"]) for s, _t, _m in st.decoded(WHEEL_FB[w], t_kill)]
            assert max(abs(a - before[w]) for a in angles) <= 3.0, (w, before[w], min(angles), max(angles))


def test_a_synchronised_spoofer_on_a_wheel_id_stops_the_robot_within_1_s(tmp_path: Path) -> None:
    port, robot = free_loopback_port(), "faults_spoof"
    with LaunchedStack(port, robot, tmp_path) as st:
        st.wait_ready()
        st.twist = (1.0, 0.3, 0.1)
        poll(lambda: max(_speeds_since(st, time.monotonic() - 0.5), default=0) > 0.5, 60, "driving")
        from bridge.can.bus import open_bus

        spoof_bus = open_bus("zenoh:vcan0", robot=robot, zenoh_port=port)
        stop = threading.Event()
        first_spoof: list[float] = []
        fl = st.codec.message_id(WHEEL_CMD["FL"])

        def spoofer() -> None:
            """Right after each VCU frame of FL: the same ID, its COUNTER + 1, a valid CRC."""
            while not stop.is_set():
                msg = spoof_bus.recv(0.1)
                if msg is None or msg.arbitration_id != fl:
                    continue
                counter = (msg.data[6] & 0x0F) + 1
                fake = st.codec.encode(WHEEL_CMD["FL"], {"STEER_ANGLE": 75.0, "WHEEL_SPEED": 2.5, "ENABLE": 1},
                                       counter=counter & 0x0F)
                spoof_bus.send(fake)
                if not first_spoof:
                    first_spoof.append(time.monotonic())

        th = threading.Thread(target=spoofer, daemon=True)
        th.start()
        try:
            poll(lambda: first_spoof, 10, "the spoofer started")
            def faulted_at() -> float | None:
                return next((t for sig, t, _m in st.decoded("VCU_STATUS", first_spoof[0])
                             if sig["FAULT_FOREIGN_CMD"] == 1 and sig["MODE"] in ("FAULT", 4)), None)

            t_fault = poll(faulted_at, 10, "VCU_STATUS with FAULT_FOREIGN_CMD and MODE FAULT")
            assert t_fault - first_spoof[0] <= 1.0, f"fault {t_fault - first_spoof[0]:.2f} s after the first spoof"
            poll(lambda: (st.status() or {}).get("faults", {}).get("foreign_cmd"), 5, "foreign_cmd in the zenoh status")
            # the VCU brings its own commands to zero (ramp at the acceleration limit: < 1 s from 1 m/s)
            poll(lambda: all(w["speed"] == 0.0 for w in (st.status() or {"wheels": [{"speed": 1}]})["wheels"]), 5,
                 "the VCU commands zero")
        finally:
            stop.set()
            th.join(2)
            spoof_bus.shutdown()


def test_a_second_vcu_on_the_same_bus_is_detected_by_both(tmp_path: Path) -> None:
    port, robot = free_loopback_port(), "faults_two"
    with LaunchedStack(port, robot, tmp_path) as st:
        st.wait_ready()
        env = {k: v for k, v in st.env.items() if not k.startswith("CAWS_LAUNCHER")}
        env["CAWS_STATE_DIR"] = str(tmp_path / "second")
        second = subprocess.Popen([sys.executable, "-m", "vcu", "--can", "zenoh:vcan0", "--robot", robot,
                                   "--zenoh-port", str(port)], env=env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, start_new_session=True)
        st.known_pids.add(second.pid)
        try:
            def both_faulted() -> bool:
                """Two VCUs each send VCU_STATUS at 50 Hz: ~100 frames a second; if one of them had
                not detected the other, about half of those would not carry the flag."""
                window = st.decoded("VCU_STATUS", time.monotonic() - 1.0)
                return len(window) >= 70 and all(s["FAULT_FOREIGN_CMD"] == 1 and s["MODE"] in ("FAULT", 4)
                                                  for s, _t, _m in window)

            poll(both_faulted, 60, "VCU_STATUS FAULT_FOREIGN_CMD from the VCUs")
            assert st.node_pids().get("vcu") is not None  # detected, not crashed
        finally:
            second.kill()
            second.wait(10)


def test_limits_hold_between_frames_as_stamped_on_the_bus_under_cpu_load(tmp_path: Path) -> None:
    """Hard twist reversals while two busy loops and process starts load both cores: every
    WHEEL_CMD change is within limit × (time since the previous frame *as stamped at send*), the
    independent checker allowing 0.5 ms of clock granularity only."""
    from sim.bus_check import LimitChecker

    port, robot = free_loopback_port(), "faults_clock"
    with LaunchedStack(port, robot, tmp_path, extra=()) as st:
        st.wait_ready()
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
        try:
            t0 = time.monotonic()
            twists = [(1.5, 0.0, 0.0), (-1.0, 1.2, 0.5), (0.0, 0.0, 0.6), (1.0, -1.0, -0.4)]
            k = 0
            while time.monotonic() - t0 < 6.0:
                st.twist = twists[k % len(twists)]
                k += 1
                subprocess.run([sys.executable, "-c", "import numpy"], check=False)
                time.sleep(0.3)
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        st.twist = None
        checker = LimitChecker("baggage_carrier", time_tolerance_s=0.0005)
        frames = [m for m, t in list(st.frames) if t >= t0]
        for m in frames:
            checker.add(m)
        report = checker.report()
        assert sum(report.frames.values()) > 4 * 150, report.frames
        assert report.ok, report.summary()
        # and no spurious stop: the host's load is not a wheel fault
        assert report.modes.get("FAULT", 0) == 0 and report.flags.get("FAULT_FB_STALE", 0) == 0, report
