"""Planner service under load: concurrent mixed requests and memory over many varied requests.

Starts a zenoh router (in this process) and the real planner service (``python -m planner``, its
worker processes included) on a free loopback port, then prints:

1. a one-line machine calibration (a fixed pure-Python loop and a fixed NumPy loop), so figures
   from two machines can be compared;
2. ``--concurrent`` (default 50) requests sent at once — valid car-park pairs, bad payloads (not
   JSON, missing fields, deeply nested JSON), unusable poses and goals the search cannot reach —
   with reply latency p50/p99, the reply codes, and how many came after zenoh's 10 s timeout;
3. ``--sequential`` (default 150) varied requests one after another, then the RSS of the service
   and of each worker process (``/proc/<pid>/status``).

Usage: ``python benchmarks/planner_load_bench.py [--concurrent N] [--sequential N] [--workers W]
[-- planner flags...]``. Figures are for the machine it runs on; nothing here is asserted.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from bridge.model.maps import parking_lot_pairs
from bridge.model.messages import Outbox
from bridge.model.methods import REGISTRY
from bridge.net.topics import Keys
from sim.calibration import calibrate

#: The checkout (the planner service runs from here); the package itself is imported as installed.
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

KEYS = Keys("robot0")
QUERY_TIMEOUT_S = 10.0  #: zenoh's default query timeout
#: The methods the requests cycle through: every one with an optimizer stage, in name order (the
#: mix the README's figures were measured with).
OPTIMIZED_METHODS = sorted(m.name for m in REGISTRY if m.optimizer is not None)




def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def car_park_poses() -> tuple[list[dict[str, float]], list[dict[str, float]]]:
    """The paper's 10 start and 10 end poses of the car park."""
    starts: dict[int, dict[str, float]] = {}
    ends: dict[int, dict[str, float]] = {}
    for i, j, s, e in parking_lot_pairs():
        starts[i] = {"x": float(s[0]), "y": float(s[1]), "yaw": float(s[2])}
        ends[j] = {"x": float(e[0]), "y": float(e[1]), "yaw": float(e[2])}
    return [starts[i] for i in sorted(starts)], [ends[j] for j in sorted(ends)]


def nested(depth: int) -> bytes:
    return b'{"schema": "caws.plan_request/1", "start": ' + b"[" * depth + b"]" * depth + b"}"


def mixed_requests(n: int) -> list[tuple[str, bytes]]:
    """About half valid car-park pairs, the rest bad, unusable or unreachable; deterministic."""
    starts, ends = car_park_poses()
    box = Outbox("caws.plan_request/1")
    pairs = [(s, e) for s in starts for e in ends]
    methods = OPTIMIZED_METHODS
    valid = [("valid", box.make(start=s, goal=e, method=methods[i % 3])) for i, (s, e) in enumerate(pairs)]
    bad: list[tuple[str, bytes]] = [
        ("bad", b"not json"), ("bad", b"{}"), ("bad", json.dumps({"schema": "caws.plan_request/1"}).encode()),
        ("nested", nested(100_000)), ("nested", nested(5_000)), ("bad", b"\xff\xfe"),
        ("bad", json.dumps({"schema": "caws.plan_request/1", "seq": 0, "stamp": time.time(), "start": starts[0],
                            "goal": ends[0], "deadline_s": -1.0}).encode()),  # what Outbox would refuse
        ("bad", box.make(start=starts[0], goal=ends[0], vehicle="../../etc/passwd")),
        ("unusable", box.make(start=starts[0], goal={"x": -50.0, "y": 2.0, "yaw": 0.0})),
        ("unusable", box.make(start=starts[0], goal={"x": 24.5, "y": 44.0, "yaw": 0.0})),
    ]
    # U-turns on the spot for the bicycle preset (rear wheels locked): the search finds a path the
    # optimizer cannot make feasible (measured in-process: 8–27 s each to "optimization_failed")
    infeasible = [("infeasible", box.make(start=s, goal={**s, "yaw": s["yaw"] + math.pi}, vehicle="bicycle"))
                  for s in starts * 4]
    n_valid = n * 24 // 50
    n_bad = min(len(bad), n - n_valid)
    out = valid[:n_valid] + bad[:n_bad] + infeasible[: n - n_valid - n_bad]
    order = np.random.default_rng(3).permutation(len(out))
    return [out[i] for i in order]


def varied_requests(n: int) -> list[bytes]:
    """n distinct valid requests: car-park pairs × methods, then the pairs reversed."""
    starts, ends = car_park_poses()
    box = Outbox("caws.plan_request/1")
    pairs = [(s, e) for s in starts for e in ends] + [(e, s) for s in starts for e in ends]
    methods = OPTIMIZED_METHODS
    return [box.make(start=s, goal=e, method=methods[i % 3]) for i, (s, e) in enumerate(pairs[:n])]


def query(session: Any, payload: bytes, timeout: float = QUERY_TIMEOUT_S) -> tuple[str, float]:
    """(reply code or "ok" / "no reply", seconds)."""
    t0 = time.perf_counter()
    code = "no reply"
    for reply in session.get(KEYS.plan, payload=payload, timeout=timeout):
        if reply.ok is None:
            code = "error reply"
            continue
        doc = json.loads(reply.ok.payload.to_bytes())
        code = "ok" if doc.get("ok") else doc["error"]["code"]
    return code, time.perf_counter() - t0


def rss_tree(pid: int) -> dict[int, int]:
    """RSS bytes of ``pid`` and every descendant."""
    out: dict[int, int] = {}
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status", encoding="ascii") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        out[p] = int(line.split()[1]) * 1024
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children", encoding="ascii") as fh:
                    todo += [int(c) for c in fh.read().split()]
        except OSError:
            continue
    return out


def wait_alive(session: Any, proc: subprocess.Popen[bytes], timeout: float = 300.0) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise SystemExit(f"planner exited with {proc.returncode} during start-up")
        if list(session.liveliness().get(KEYS.alive("planner"), timeout=1.0)):
            return time.monotonic() - t0
        time.sleep(0.2)
    raise SystemExit("planner not alive within the start-up timeout")


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--concurrent", type=int, default=50)
    ap.add_argument("--sequential", type=int, default=150)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("planner_args", nargs="*", help="extra flags for python -m planner (after --)")
    args = ap.parse_args(argv)
    print(calibrate(), flush=True)

    from bridge.net.session import PORT_ENV, host_router, open_session

    port = free_port()
    os.environ[PORT_ENV] = str(port)
    os.environ.pop("ZENOH_CONFIG", None)
    cmd = [sys.executable, "-m", "planner", *args.planner_args]
    if args.workers is not None:
        cmd += ["--workers", str(args.workers)]
    with host_router(port), open_session() as session:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            print(f"planner up in {wait_alive(session, proc):.1f} s; RSS after start "
                  f"{sum(rss_tree(proc.pid).values()) / 2**20:.0f} MB ({len(rss_tree(proc.pid))} processes)",
                  flush=True)
            if args.concurrent:
                reqs = mixed_requests(args.concurrent)
                results: list[tuple[str, str, float]] = []
                lock = threading.Lock()

                def one(kind: str, payload: bytes) -> None:
                    code, dt = query(session, payload, timeout=QUERY_TIMEOUT_S + 20.0)
                    with lock:
                        results.append((kind, code, dt))

                threads = [threading.Thread(target=one, args=r) for r in reqs]
                t0 = time.perf_counter()
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                wall = time.perf_counter() - t0
                lat = [dt for _, _, dt in results]
                late = sum(dt > QUERY_TIMEOUT_S for dt in lat)
                print(f"{len(reqs)} concurrent requests in {wall:.1f} s: latency p50 {pct(lat, 50):.2f} s, "
                      f"p99 {pct(lat, 99):.2f} s, max {max(lat):.2f} s; {late} replies after {QUERY_TIMEOUT_S:g} s")
                print("  reply codes:", dict(collections.Counter(c for _, c, _ in results).most_common()))
                for kind in ("valid", "bad", "nested", "unusable", "infeasible"):
                    got = [(c, dt) for k, c, dt in results if k == kind]
                    if got:
                        counts = dict(collections.Counter(c for c, _ in got))
                        print(f"  {kind:10s} n={len(got):2d} p50 {pct([d for _, d in got], 50):.2f} s "
                              f"max {max(d for _, d in got):.2f} s codes {counts}")
            if args.sequential:
                reqs_s = varied_requests(args.sequential)
                codes: collections.Counter[str] = collections.Counter()
                t0 = time.perf_counter()
                for i, payload in enumerate(reqs_s):
                    code, _ = query(session, payload, timeout=60.0)
                    codes[code] += 1
                    if (i + 1) % 50 == 0:
                        tree = rss_tree(proc.pid)
                        print(f"  after {i + 1} sequential: RSS total {sum(tree.values()) / 2**20:.0f} MB "
                              f"({', '.join(f'{v / 2**20:.0f}' for v in tree.values())} MB)", flush=True)
                tree = rss_tree(proc.pid)
                print(f"{len(reqs_s)} sequential varied requests in {time.perf_counter() - t0:.0f} s, codes "
                      f"{dict(codes)}; RSS service {tree.get(proc.pid, 0) / 2**20:.0f} MB, workers "
                      f"{', '.join(f'{v / 2**20:.0f}' for p, v in tree.items() if p != proc.pid)} MB, "
                      f"total {sum(tree.values()) / 2**20:.0f} MB")
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
