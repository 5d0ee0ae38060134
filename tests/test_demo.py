"""`caws demo` (the README's main job) runs end to end on the zenoh virtual bus and exits 0."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.net import free_port


@pytest.mark.integration
def test_caws_demo_short_scenario(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    port = free_port()
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "demo", "--scenario", "short", "--can", "zenoh:vcan0",
         "--zenoh-port", str(port), "--out", str(out), "--quiet"],
        capture_output=True, text=True, timeout=400, env=dict(os.environ, CAWS_ZENOH_PORT=str(port)),
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "CAN bus zenoh:vcan0" in proc.stdout and "follower arrived" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["follower"] == "arrived" and summary["bus_violations"] == {}
    assert summary["metrics"]["reached"]
    assert summary["peak_steer_deg"] <= 75.0 + 1e-6
    log = (out / "candump.log").read_text().splitlines()
    assert len(log) > 100 and all(line.startswith("(") for line in log[:50])
    assert (out / "demo.png").read_bytes()[:4] == b"\x89PNG"
    # the MCAP beside the candump log: the same frames (one bus reader feeds both) and the stack's keys
    reader_mod = pytest.importorskip("mcap.reader")
    with open(out / "run.mcap", "rb") as f:
        reader = reader_mod.make_reader(f)
        summary_mcap = reader.get_summary()
        by_topic: dict[str, int] = {}
        for _schema, channel, _msg in reader.iter_messages():
            by_topic[channel.topic] = by_topic.get(channel.topic, 0) + 1
    assert by_topic["caws/robot0/can/vcan0/frames"] == len(log)
    assert by_topic["caws/robot0/planner/trajectory"] >= 1 and by_topic["caws/robot0/state/pose"] > 100
    stats = summary_mcap.statistics
    seconds = (stats.message_end_time - stats.message_start_time) / 1e9
    # the follower and the VCU publish their status at 10 Hz: at least half of that over the recording
    assert by_topic["caws/robot0/follower/status"] > 10
    assert by_topic["caws/robot0/vcu/status"] >= 5.0 * seconds > 10, (by_topic, seconds)
    assert summary_mcap.statistics.message_count == sum(by_topic.values())
    assert "run.mcap" in proc.stdout


@pytest.mark.parametrize(("argv", "words"), [
    (["--start", "1000,1000,0"], "--start: start pose (1000.000, 1000.000, 0.0000) is outside the map"),
    (["--goal", "0,0,0"], "--goal: goal pose (0.000, 0.000, 0.0000) is in collision"),
    (["--vehicle", "no_such_car"], "unknown vehicle preset 'no_such_car'"),
    (["--can", "bogus:x"], "CAN bus spec 'bogus:x' is not valid"),
    (["--can", "virtual:x"], "does not cross processes"),
    (["--timeout", "0"], "--timeout"),
    (["--out", "/proc/caws-demo-test"], "is not writable"),
])
def test_demo_validates_every_argument_before_anything_starts(tmp_path: Path, argv: list[str], words: str) -> None:
    """One line, exit 2, nothing started (no bus line, no node log) and nothing written."""
    out = tmp_path / "demo"
    args = ["--out", str(out), *argv] if "--out" not in argv else argv
    port = free_port()
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "demo", "--zenoh-port", str(port), *args],
        capture_output=True, text=True, timeout=120, env=dict(os.environ, CAWS_ZENOH_PORT=str(port)),
    )
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("caws demo: error: ") and words in lines[0], proc.stderr
    assert not out.exists() and not (tmp_path / "candump.log").exists()


def test_demo_bus_line_says_why_once() -> None:
    from sim.demo import choose_bus

    spec, why = choose_bus(None)
    if spec == "zenoh:vcan0":  # this host has no usable vcan0: the reason, stated once
        assert why.count("SocketCAN") <= 1 and "here (" not in why, why
        assert why.endswith("so the zenoh virtual bus")
    else:
        assert (spec, why) == ("socketcan:vcan0", "vcan0 is up")
    assert choose_bus("zenoh:vcan0") == ("zenoh:vcan0", "as asked")
