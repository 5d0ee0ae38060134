"""The planner service as a process on loopback: it answers plan queries, survives malformed ones,
plans goals from the latest pose, and exits cleanly on SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from bridge.model.messages import Outbox, validate
from bridge.net.topics import Keys

pytestmark = pytest.mark.integration

KEYS = Keys("robot0")
START = {"x": 12.407198, "y": 5.285072, "yaw": -0.010012}
GOAL = {"x": 67.362503, "y": 4.937557, "yaw": -0.151903}


def _query(session, payload: bytes | None, timeout: float = 30.0) -> dict:
    replies = list(session.get(KEYS.plan, payload=payload, timeout=timeout))
    assert len(replies) == 1
    assert replies[0].ok is not None
    return validate("caws.trajectory/1", json.loads(replies[0].ok.payload.to_bytes()))


def _wait_alive(session, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        if list(session.liveliness().get(KEYS.alive("planner"), timeout=1.0)):
            return
        time.sleep(0.2)
    raise AssertionError("planner never declared its liveliness token")


def test_service_answers_queries_and_goals(router_port: int) -> None:
    from bridge.net.session import open_session

    env = {**os.environ, "CAWS_ROBOT": "robot0"}
    proc = subprocess.Popen([sys.executable, "-m", "planner"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        with open_session() as session:
            _wait_alive(session, proc)
            request = Outbox("caws.plan_request/1")
            # 1. A good request: a trajectory from the start to the goal.
            doc = _query(session, request.make(start=START, goal=GOAL, method="c-aws"))
            assert doc["ok"] is True and doc["method"] == "c-aws"
            assert (doc["knots"][0]["x"], doc["knots"][-1]["x"]) == (START["x"], GOAL["x"])
            # 2. Malformed requests get error replies; the service lives on.
            for bad in (b"not json", b"{}", json.dumps({"schema": "caws.plan_request/1"}).encode(), None,
                        request.make(start={"x": 1.0, "y": 2.0, "yaw": 0.0}, goal={"x": -50.0, "y": 2.0, "yaw": 0.0})):
                err = _query(session, bad)
                assert err["ok"] is False and err["error"]["code"] in ("bad_request", "outside_map")
            doc = _query(session, request.make(start=START, goal={**GOAL, "x": 24.5, "y": 44.0}))
            assert doc["error"]["code"] == "goal_occupied"
            doc = _query(session, request.make(start=START, goal=GOAL, method="s-aws"))
            assert doc["ok"] is True and all(abs(k["vy"]) < 1e-6 for k in doc["knots"])
            # 3. A goal: planned from the latest pose, published on planner/trajectory.
            got: list[dict] = []
            sub = session.declare_subscriber(KEYS.trajectory, lambda s: got.append(json.loads(s.payload.to_bytes())))
            pose = Outbox("caws.pose/1")
            session.put(KEYS.pose, pose.make(**START, vx=0.0, vy=0.0, wz=0.0))
            time.sleep(0.3)
            session.put(KEYS.goal, Outbox("caws.goal/1").make(**GOAL))
            deadline = time.monotonic() + 30.0
            while not got and time.monotonic() < deadline:
                time.sleep(0.05)
            sub.undeclare()
            assert got and got[0]["ok"] is True and got[0]["knots"][-1]["y"] == GOAL["y"]
            assert got[0]["knots"][0]["x"] == START["x"]
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def _children(pid: int) -> set[int]:
    """PIDs of the ``multiprocessing`` spawn children of ``pid`` (from /proc: the service's worker
    processes, not its resource tracker)."""
    out: set[int] = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii") as fh:
                stat = fh.read()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[-1].split()
        if len(fields) > 1 and int(fields[1]) == pid and fields[0] != "Z":
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as fh:
                    if b"spawn_main" in fh.read():
                        out.add(int(entry))
            except OSError:
                continue
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return fh.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:
        return False


def test_sigterm_during_startup_ends_service_and_workers(router_port: int, tmp_path) -> None:
    """A stop while the workers are still starting (compiling stage functions into an empty cache)
    ends the service and every worker, instead of waiting for them to become ready."""
    env = {**os.environ, "CAWS_ROBOT": "robot0", "CAWS_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.Popen([sys.executable, "-m", "planner", "--workers", "2"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 60.0
        while len(workers) < 2 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            workers |= _children(proc.pid)
            time.sleep(0.05)
        assert len(workers) >= 2, f"the service started {sorted(workers)} workers, expected 2"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        stderr = proc.stderr.read() if proc.stderr else ""
        # It really was start-up: the service says so, and no worker had reported ready.
        assert "stop requested while" in stderr, stderr
        assert "ready (pid" not in stderr, stderr
        end = time.monotonic() + 30.0
        while any(_alive(p) for p in workers) and time.monotonic() < end:
            time.sleep(0.1)
        assert not [p for p in workers if _alive(p)], "planner workers outlived the service"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        for p in workers:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
