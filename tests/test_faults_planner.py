"""The planner keeps its promises under load and bad input (issue 10): every query gets one coded
reply within its deadline, a full queue answers ``busy`` at once, an expired request is answered
``deadline`` and its worker given back, deeply nested JSON is a ``bad_request``, a newer goal
supersedes the one being planned, and memory stays bounded by the cache limits.

The process tests run the real service (``python -m planner`` and its spawned workers) against a
router hosted here; every process started is stopped by PID, also on failure. Time bounds are
generous (2 loaded cores) and nothing asserts precise timing.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from bridge.model.maps import load_parking_lot, parking_lot_pairs
from bridge.model.messages import Outbox, validate
from bridge.net.topics import Keys
from planner.cache import BoundedLru, map_memo
from planner.scheduler import Job, PlanRequest, RequestRejected, Scheduler, ServiceLimits, parse_plan_request
from sim.stack_probe import descendants as _children
from sim.stack_probe import rss_bytes as _rss
from sim.stack_probe import stop_process

pytestmark = pytest.mark.faults

KEYS = Keys("robot0")
PAIRS = parking_lot_pairs()
STARTS = load_parking_lot().starts
REQ = Outbox("caws.plan_request/1")
CODES = {"bad_request", "busy", "deadline", "outside_map", "goal_occupied", "start_occupied", "invalid_pose",
         "no_path", "timeout", "cancelled", "optimization_failed", "internal_error", "unavailable"}


def pose(p: np.ndarray, dyaw: float = 0.0) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "yaw": float(p[2]) + dyaw}


def nested(depth: int) -> bytes:
    return b'{"schema": "caws.plan_request/1", "start": ' + b"[" * depth + b"]" * depth + b"}"


#: Car-park starts where the bicycle's U-turn on the spot has a search path that the optimizer
#: cannot make feasible. Measured in-process at adae520, loaded 2-core machine: all four attempts
#: fail in 6.2–7.2 s warm (19 s cold) from starts 1, 3 and 4; from the seven others the U-turn is
#: planned in 1.3–3.2 s (since the bicycle fixes of f808cff), so they must not be used here.
UNPLANNABLE_U_TURN_STARTS = (1, 3, 4)


def u_turn(i: int, deadline_s: float | None = None) -> bytes:
    """A U-turn on the spot for the bicycle preset that runs into any deadline of a few seconds: the
    search finds a path, the optimizer cannot make it feasible (:data:`UNPLANNABLE_U_TURN_STARTS`)."""
    s = STARTS[UNPLANNABLE_U_TURN_STARTS[i % len(UNPLANNABLE_U_TURN_STARTS)]]
    extra = {} if deadline_s is None else {"deadline_s": deadline_s}
    return REQ.make(start=pose(s), goal=pose(s, math.pi), vehicle="bicycle", **extra)


def valid(i: int) -> bytes:
    _, _, s, e = PAIRS[i * 7 % len(PAIRS)]
    return REQ.make(start=pose(s), goal=pose(e), method="c-aws")


# --------------------------------------------------------------------------- pure parts


def unchecked(**fields: object) -> bytes:
    """A plan request as a client that does not validate might send it (Outbox would refuse)."""
    return json.dumps({"schema": "caws.plan_request/1", "seq": 0, "stamp": time.time(), **fields}).encode()


def test_any_undecodable_payload_is_a_bad_request() -> None:
    for bad in (None, b"", b"not json", b"\xff\xfe", b"{}", nested(100_000), b"[" * 50_000,
                REQ.make(start={"x": 1.0, "y": 2.0, "yaw": 0.0}, goal={"x": 1.0, "y": 2.0, "yaw": 0.0}, vehicle="../x"),
                REQ.make(start={"x": 1.0, "y": 2.0, "yaw": 0.0}, goal={"x": 1.0, "y": 2.0, "yaw": 0.0}, deadline_s=0),
                unchecked(start={"x": 1.0, "y": 2.0, "yaw": 0.0}, goal={"x": 1.0, "y": 2, "yaw": 0.0}, deadline_s=1e9),
                unchecked(start={"x": 1.0, "y": 2.0, "yaw": 0.0}, goal={"x": 1.0, "y": 2, "yaw": 0.0}, deadline_s="5"),
                b" " * (ServiceLimits().max_request_bytes + 1)):
        with pytest.raises(RequestRejected) as info:
            parse_plan_request(bad)
        assert info.value.code == "bad_request" and str(info.value)
    req = parse_plan_request(REQ.make(start={"x": 1.0, "y": 2.0, "yaw": 0.0}, goal={"x": 3.0, "y": 4.0, "yaw": 0.5},
                                      deadline_s=2.5))
    assert req == PlanRequest((1.0, 2.0, 0.0), (3.0, 4.0, 0.5), None, None, 2.5)
    default = parse_plan_request(REQ.make(start={"x": 1.0, "y": 2.0, "yaw": 0.0},
                                          goal={"x": 3.0, "y": 4.0, "yaw": 0.5}))
    assert default.deadline_s == ServiceLimits().deadline_s < 10.0  # inside zenoh's default query timeout


def test_scheduler_is_bounded_earliest_deadline_first_and_a_goal_supersedes() -> None:
    sch = Scheduler(3)
    jobs = [Job(i, "query", deadline=d, received=0.0) for i, d in enumerate((5.0, 2.0, 9.0, 1.0))]
    assert [sch.submit(j) for j in jobs] == [True, True, True, False]  # the 4th: busy
    assert sch.expired(now=1.9, min_start_s=0.05) == []
    assert [j.id for j in sch.expired(now=1.96, min_start_s=0.05)] == [1]  # 2.0 - 1.96 < 0.05
    g1, g2 = Job(10, "goal", 20.0, 0.0), Job(11, "goal", 21.0, 0.0)
    assert sch.submit_goal(g1) is None and sch.submit_goal(g2) is g1
    assert [sch.next().id, sch.next().id, sch.next().id, sch.next()] == [11, 0, 2, None]  # goal first, then EDF


def test_bounded_lru_evicts_least_recent_by_count_and_bytes() -> None:
    c = BoundedLru(3, 100, sizer=lambda k, v: v, name="t")
    c["a"], c["b"], c["c"] = 10, 10, 10
    assert c["a"] == 10  # a is now the most recent
    c["d"] = 10  # count bound: b (least recent) goes
    assert list(c) == ["c", "a", "d"] and c.bytes == 30
    c["e"] = 70  # count bound again: c goes; 10 + 10 + 70 bytes fit
    assert list(c) == ["a", "d", "e"] and c.bytes == 90
    c["f"] = 15  # count: a goes; then 10 + 70 + 15 = 95 fits, but a byte budget of 90 would not
    assert list(c) == ["d", "e", "f"] and c.bytes == 95
    c.resize(max_bytes=90)  # byte bound: d (least recent) goes
    assert list(c) == ["e", "f"] and c.bytes == 85 and c.evictions == 4
    c["huge"] = 500  # larger than the budget alone: kept alone (its caller is about to use it)
    assert list(c) == ["huge"] and c.bytes == 500
    arr = BoundedLru(10, 10_000)
    arr["x"] = np.zeros(1000)  # 8000 bytes, estimated exactly
    assert arr.bytes == 8000


def test_map_memo_bounds_the_maps_own_cache() -> None:
    from bridge.model.maps import load_map, parking_lot_map_path

    grid = load_map(parking_lot_map_path())
    grid.cache()["old"] = np.zeros(10)
    memo = map_memo(grid, max_entries=4)
    assert grid.cache() is memo and memo["old"].shape == (10,)
    for i in range(10):
        grid.cache()[("goal", i)] = np.zeros(100)
    assert len(grid.cache()) == 4 and ("goal", 9) in grid.cache() and "old" not in grid.cache()


# --------------------------------------------------------------------------- the real service






class Planner:
    """A planner process on a router of its own, with a session to talk to it."""

    def __init__(self, session: Any, proc: subprocess.Popen[str]) -> None:
        self.session, self.proc = session, proc

    def query(self, payload: bytes | None, timeout: float = 30.0) -> tuple[dict[str, Any] | None, float]:
        """(the one reply's document or None, seconds until it came)."""
        t0 = time.monotonic()
        docs = [validate("caws.trajectory/1", json.loads(r.ok.payload.to_bytes()))
                for r in self.session.get(KEYS.plan, payload=payload, timeout=timeout) if r.ok is not None]
        assert len(docs) <= 1
        return (docs[0] if docs else None), time.monotonic() - t0

    def rss(self) -> int:
        return _rss([self.proc.pid, *_children(self.proc.pid)])


@pytest.fixture
def planner(request: pytest.FixtureRequest) -> Iterator[Any]:
    """Factory: ``planner(*flags)`` starts ``python -m planner`` with flags on a fresh router."""
    from bridge.net.session import host_router, open_session
    from tests.helpers.net import free_port

    started: list[tuple[subprocess.Popen[str], list[int]]] = []
    contexts: list[Any] = []

    def start(*flags: str) -> Planner:
        port = free_port()
        router = host_router(port)
        contexts.append(router)
        session = open_session(port)
        contexts.append(session)
        env = {**os.environ, "CAWS_ZENOH_PORT": str(port), "CAWS_ROBOT": "robot0"}
        env.pop("ZENOH_CONFIG", None)
        proc = subprocess.Popen([sys.executable, "-m", "planner", *flags], env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        kids: list[int] = []
        started.append((proc, kids))
        end = time.monotonic() + 240.0  # a machine without the compiled stage functions builds them first
        while time.monotonic() < end:
            assert proc.poll() is None, f"planner exited {proc.returncode}: {proc.stderr.read()[-2000:]}"
            kids[:] = _children(proc.pid)
            if list(session.liveliness().get(KEYS.alive("planner"), timeout=1.0)):
                kids[:] = _children(proc.pid)
                return Planner(session, proc)
            time.sleep(0.3)
        raise AssertionError("planner never declared its liveliness token")

    try:
        yield start
    finally:
        for proc, kids in started:
            kids += [k for k in _children(proc.pid) if k not in kids]
            stop_process(proc, pids=kids)  # then workers: gone with their service; make sure, by PID
        for ctx in reversed(contexts):
            ctx.close()


@pytest.mark.integration
def test_concurrent_mixed_requests_all_get_a_coded_reply_within_their_deadline(planner: Any) -> None:
    """22 requests sent at once (in this order, without waiting) to 2 workers and a queue of 4,
    default deadline 3 s: 6 U-turns the optimizer cannot make feasible, then valid pairs, bad and
    nested payloads and an unusable goal. Each gets exactly one reply, with a result or a coded
    reason, before zenoh's 10 s timeout; no more than workers + queue are admitted, the rest are
    answered busy at once; the service still plans afterwards."""
    p = planner("--workers", "2", "--queue", "4", "--deadline", "3", "--cancel-grace", "1")
    reqs: list[tuple[str, bytes | None]] = [("infeasible", u_turn(i)) for i in range(6)]
    reqs += [("valid", valid(i)) for i in range(8)]
    reqs += [("bad", b"not json"), ("bad", b"{}"), ("bad", None), ("nested", nested(100_000)),
             ("nested", nested(3000)), ("unusable", REQ.make(start=pose(PAIRS[0][2]),
                                                             goal={"x": -50.0, "y": 2.0, "yaw": 0.0}))]
    reqs += [("infeasible", u_turn(i)) for i in range(6, 8)]
    replies: dict[int, list[tuple[dict[str, Any] | None, float]]] = {i: [] for i in range(len(reqs))}
    sent: dict[int, float] = {}
    lock = threading.Lock()

    def on_reply(i: int) -> Any:
        def cb(reply: Any) -> None:
            doc = None if reply.ok is None else validate("caws.trajectory/1", json.loads(reply.ok.payload.to_bytes()))
            with lock:
                replies[i].append((doc, time.monotonic() - sent[i]))
        return cb

    for i, (_, payload) in enumerate(reqs):  # one session, in order: the service receives them in order
        sent[i] = time.monotonic()
        p.session.get(KEYS.plan, on_reply(i), payload=payload, timeout=30.0)
    end = time.monotonic() + 45.0
    while time.monotonic() < end and not all(replies.values()):
        time.sleep(0.1)
    time.sleep(0.5)  # a second reply to any query would show now (not an assertion on timing)
    with lock:
        got = {i: list(r) for i, r in replies.items()}
    codes: list[str] = []
    for i, (kind, _) in enumerate(reqs):
        assert len(got[i]) == 1, f"request {i} ({kind}): {len(got[i])} replies"
        doc, dt = got[i][0]
        assert doc is not None, f"request {i} ({kind}): an error reply instead of a document"
        assert dt < 9.0, f"request {i} ({kind}): reply after {dt:.1f} s (deadline 3 s, zenoh's timeout 10 s)"
        if not doc["ok"]:
            assert doc["error"]["code"] in CODES and doc["error"]["message"], doc
        code = "ok" if doc["ok"] else doc["error"]["code"]
        codes.append(code)
        if kind in ("bad", "nested"):
            assert code == "bad_request"
        elif kind == "infeasible":
            # the search's own time budget ("timeout") may run out first on a loaded machine
            assert code in ("deadline", "busy", "optimization_failed", "timeout")
        if code == "busy":
            assert dt < 3.0, f"request {i}: busy only after {dt:.1f} s"
    summary = repr(list(zip([k for k, _ in reqs], codes, strict=True)))
    # The first two U-turns hold both workers for their whole 3 s deadline, so at most 2 planning
    # + 4 waiting of the 16 requests that need a worker were admitted; the others were busy at once.
    admitted = [i for i, (k, _) in enumerate(reqs) if k not in ("bad", "nested") and codes[i] != "busy"]
    assert 4 <= len(admitted) <= 6, summary
    assert codes[0] == codes[1] == "deadline", summary  # planned until the deadline, then given up
    assert all(codes[i] == "deadline" for i in admitted if reqs[i][0] == "infeasible"), summary
    # the workers that were given up were replaced: a valid request is planned afterwards
    doc, _ = p.query(valid(3), timeout=60.0)
    assert doc is not None and doc["ok"] is True
    assert p.proc.poll() is None


@pytest.mark.integration
def test_a_request_deadline_is_honoured_and_a_newer_goal_supersedes(planner: Any) -> None:
    """A request that asks for 1.5 s and cannot finish in time is answered ``deadline`` at about
    its deadline (not at the service's default); goals: the newer one is planned and published,
    the superseded one never is."""
    p = planner("--workers", "2", "--deadline", "8", "--cancel-grace", "1")
    doc, dt = p.query(u_turn(0, deadline_s=1.5), timeout=30.0)
    assert doc is not None and doc["error"]["code"] == "deadline" and "1.5 s" in doc["error"]["message"]
    assert dt < 6.0  # well before the service's default deadline of 8 s
    got: list[dict[str, Any]] = []
    sub = p.session.declare_subscriber(KEYS.trajectory, lambda s: got.append(json.loads(s.payload.to_bytes())))
    try:
        _, _, s, e_a = PAIRS[0]
        e_b = PAIRS[5][3]
        p.session.put(KEYS.pose, Outbox("caws.pose/1").make(**pose(s), vx=0.0, vy=0.0, wz=0.0))
        time.sleep(0.5)  # the pose must be there before the goals (not an assertion on timing)
        goals = Outbox("caws.goal/1")
        p.session.put(KEYS.goal, goals.make(**pose(e_a)))
        p.session.put(KEYS.goal, goals.make(**pose(e_b)))
        end = time.monotonic() + 40.0
        while not got and time.monotonic() < end:
            time.sleep(0.05)
        assert got, "no trajectory published for the goals"
        # whatever else might still come: give a superseded result time to (wrongly) appear
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            time.sleep(0.1)
    finally:
        sub.undeclare()
    assert len(got) == 1 and got[0]["ok"] is True
    assert (got[0]["knots"][-1]["x"], got[0]["knots"][-1]["y"]) == (float(e_b[0]), float(e_b[1]))


@pytest.mark.integration
def test_memory_stays_bounded_by_the_cache_limits(planner: Any) -> None:
    """12 varied requests (a new NLP horizon almost every time) on one worker whose NLP cache holds
    2: the RSS of service + worker after them stays within 150 MB of what it was after the first
    two (unbounded, each new horizon kept ~40 MB: +400 MB here)."""
    p = planner("--workers", "1", "--nlp-cache", "2", "--nlp-cache-mb", "100", "--map-memo", "16")
    pairs = [(s, e) for _, _, s, e in PAIRS[::8]][:12]
    rss = []
    for i, (s, e) in enumerate(pairs):
        doc, _ = p.query(REQ.make(start=pose(s), goal=pose(e), method="c-aws"), timeout=60.0)
        assert doc is not None and doc["ok"] is True, doc
        if i in (1, len(pairs) - 1):
            rss.append(p.rss())
    growth = rss[1] - rss[0]
    assert growth < 150 * 2**20, f"RSS grew by {growth / 2**20:.0f} MB over {len(pairs) - 2} new horizons"
