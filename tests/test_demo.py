"""`caws demo` (the README's main job) runs end to end on the zenoh virtual bus and exits 0."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import free_port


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
