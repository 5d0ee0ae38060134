"""`caws <node>` logs like `python -m <node>`: INFO by default, and `-v` counts wherever it stands."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.integration


def _run_vcu(port: int, *flags: str) -> str:
    env = {**os.environ, "CAWS_ZENOH_PORT": str(port)}
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", *flags], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60
        assert proc.stdout is not None
        for line in proc.stdout:  # the VCU says "ready" once its liveliness token is declared
            lines.append(line)
            if "vcu: ready:" in line or time.monotonic() > deadline:
                break
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
    return "".join(lines) + (out or "")


def test_caws_node_logs_info_by_default_and_top_level_verbose_counts(router_port: int) -> None:
    text = _run_vcu(router_port, "vcu", "--can", "zenoh:vcan0")
    assert "I vcu: ready:" in text and "D vcu:" not in text, text
    text = _run_vcu(router_port, "-v", "vcu", "--can", "zenoh:vcan0")  # -v before the subcommand: debug
    assert "I vcu: ready:" in text and "D " in text, text
