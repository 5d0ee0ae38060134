"""Multi-host benchmark: twist → wheel frame latency and CAN frame rate between namespace hosts.

Two hosts are network namespaces on one Linux bridge (``sim/netns.py``): host ``a``
runs ``caws launch --only vcu,sim`` (the vehicle, its router listening on its address), host
``b`` runs ``caws launch --router-only`` peered with it and the measuring probes
(``tests/helpers/mh_probe.py``). Each link mode is a fresh pair of hosts:

* ``tls``: ``--listen tls/…`` / ``--connect tls/…`` with ``--tls PKI --host NAME`` (mutual TLS,
  role ACL; the probes present role certificates: ``follower`` for the twists, ``observer`` to
  watch, ``bridge`` on the vehicle host for the flood);
* ``tcp``: plain ``tcp/…`` endpoints, no ``--tls`` (the launcher warns; no ACL).

Per mode it prints:

* **latency**: a step twist put on b → the first ``WHEEL_CMD_FL`` frame reflecting it received
  on b (the twist crosses b → a, the frame a → b), p50 / p99 / max over ``--samples`` steps; the
  same from a probe on a (local: the VCU's own cycle wait, no link) as the baseline; ``tx`` is to
  the frame's send stamp (the VCU's wall clock: namespaces share the machine's clock), so
  ``rx − tx`` is the frame's a → b transport. The VCU sends on its fixed 20 ms cycle, so ~0–20 ms
  of every figure is waiting for the next cycle.
* **frame rate**: WHEEL_CMD frames/s of the VCU's stream as received on b over ``--watch`` s;
* **flood** (``--flood-rate``, 0 to skip): a ``bridge``-role probe on a puts marked frames at that
  rate for ``--flood-seconds``; sent/s on a against received/s and the share received on b, and
  the VCU's WHEEL_CMD rate seen on b during the flood.

Run as root (network namespaces): ``.venv/bin/python benchmarks/multihost_bench.py
[--samples 40] [--modes tls,tcp] [--flood-rate 2000]``. Namespaces and every process started are
removed at the end, also on Ctrl-C, SIGTERM or an error. This is a script: it prints figures.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from sim import netns
from sim.calibration import calibrate

#: the checkout: the probes (tests/helpers/mh_probe.py) run from it, as ``python -m`` in each host
ROOT = Path(__file__).resolve().parents[1]

log = logging.getLogger("multihost_bench")
PY = sys.executable
PORT = 7448
ROBOT = "mhb"
READY_S = 180.0


def _percentile(values: list[float], q: float) -> float:
    """Nearest-rank percentile of ``values`` (nan when empty)."""
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))]


def _stats(values: list[float]) -> str:
    if not values:
        return "no samples"
    return (f"p50 {_percentile(values, 50):.1f} ms, p99 {_percentile(values, 99):.1f} ms, "
            f"max {max(values):.1f} ms (n={len(values)})")


class Probe:
    """A probe process in a host namespace; its JSON stdout lines are collected by a thread."""

    def __init__(self, hosts: netns.Hosts, host: str, env: dict[str, str], *args: str) -> None:
        self.proc = subprocess.Popen(hosts.argv(host, [PY, "-m", "tests.helpers.mh_probe", *args]),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                     cwd=str(ROOT), start_new_session=True)
        hosts.procs.append(self.proc)  # Hosts.close() stops it by pid, whatever happens here
        self.items: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            try:
                item = json.loads(raw)
            except ValueError:
                continue
            with self._lock:
                self.items.append(item)

    def snapshot(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.items)

    def finish(self, timeout: float) -> list[dict[str, Any]]:
        """Wait for the probe to exit by itself (stopped at ``timeout``); its lines."""
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            netns.stop(self.proc)
        self._t.join(5.0)
        if self.proc.returncode not in (0, None):
            err = self.proc.stderr.read() if self.proc.stderr else ""
            log.warning("probe %s exited %s: %s", self.proc.args[4:7], self.proc.returncode, err.strip()[-300:])
        return self.snapshot()


def _env(tmp: Path) -> dict[str, str]:
    drop = ("ZENOH_CONFIG", "CAWS_TLS_DIR", "CAWS_TLS_ROLE", "CAWS_ZENOH_PORT", "CAWS_ROBOT")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update({"PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1", "CAWS_STATE_DIR": str(tmp / "state")})
    return env


def _as(env: dict[str, str], pki: Path | None, role: str) -> dict[str, str]:
    return env if pki is None else {**env, "CAWS_TLS_DIR": str(pki), "CAWS_TLS_ROLE": role}


def _frame_rate(items: list[dict[str, Any]]) -> tuple[float, float]:
    """(WHEEL_CMD frames/s, marked frames/s) over the probe's 0.2 s windows, first one dropped."""
    items = [x for x in items if "n" in x][1:]
    if len(items) < 2:
        return float("nan"), float("nan")
    span = items[-1]["t"] - items[0]["t"]
    body = items[1:]  # the windows that end inside the span
    return sum(x["n"] for x in body) / span, sum(x["marked"] for x in body) / span


def run_mode(mode: str, args: argparse.Namespace, tmp: Path) -> None:
    """One fresh pair of namespace hosts for ``mode`` (``tls`` or ``tcp``); prints its figures."""
    hosts = netns.Hosts(["a", "b"], tag="mb")
    try:
        a, b = hosts.addr["a"], hosts.addr["b"]
        env = _env(tmp / mode)
        pki: Path | None = None
        tls_a: list[str] = []
        tls_b: list[str] = []
        if mode == "tls":
            pki = tmp / mode / "pki"
            subprocess.run([PY, "-m", "bridge.cli", "certs", str(pki), "--host", f"a={a}:vehicle", "--host",
                            f"b={b}"], check=True, capture_output=True, cwd=str(ROOT))
            tls_a = ["--tls", str(pki), "--host", "a"]
            tls_b = ["--tls", str(pki), "--host", "b"]
        logs = tmp / mode
        logs.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        hosts.popen("a", [PY, "-m", "bridge.cli", "launch", "--can", "zenoh:vcan0", "--robot", ROBOT, "--only",
                          "vcu,sim", "--listen", f"{mode}/{a}:{PORT}", *tls_a], env=env, log=logs / "a.log",
                    cwd=str(ROOT))
        hosts.popen("b", [PY, "-m", "bridge.cli", "launch", "--router-only", "--robot", ROBOT, "--connect",
                          f"{mode}/{a}:{PORT}", *tls_b], env=env, log=logs / "b.log", cwd=str(ROOT))
        res = hosts.run("b", [PY, "-m", "bridge.cli", "status", "--robot", ROBOT, "--wait", str(READY_S), "--need",
                              "vcu,sim"], env=_as(env, pki, "operator"), timeout=READY_S + 60, cwd=str(ROOT))
        if res.returncode != 0:
            tail = "\n".join((logs / f"{h}.log").read_text()[-1200:] for h in "ab")
            raise RuntimeError(f"{mode}: vcu,sim not ready from b: {res.stderr.strip()[-400:]}\n{tail}")
        print(f"[{mode}] vcu,sim ready from b {time.monotonic() - t0:.1f} s after the launches", flush=True)

        lat_args = ("latency", "--robot", ROBOT, "--samples", str(args.samples), "--vx", "0.3")
        results: dict[str, list[dict[str, Any]]] = {}
        for host in ("a", "b"):
            p = Probe(hosts, host, _as(env, pki, "follower"), *lat_args)
            results[host] = p.finish(timeout=args.samples * 6.0 + 60)
        for host, label in (("a", "local on a (baseline)"), ("b", "across b -> a -> b")):
            items = [x for x in results[host] if "i" in x]
            rx = [x["ms"] for x in items if x["ms"] is not None]
            tx = [x["tx_ms"] for x in items if x["tx_ms"] is not None]
            missed = sum(1 for x in items if x["ms"] is None)
            print(f"[{mode}] latency {label}: rx {_stats(rx)}; tx (frame stamp) {_stats(tx)}; "
                  f"missed {missed} of {len(items)}", flush=True)
        legs = [x["ms"] - x["tx_ms"] for x in results["b"] if x.get("ms") is not None]
        print(f"[{mode}] frame transport a -> b (rx - tx, on b): {_stats(legs)}", flush=True)

        watch = Probe(hosts, "b", _as(env, pki, "observer"), "frames", "--robot", ROBOT, "--seconds",
                      str(args.watch))
        fps, _ = _frame_rate(watch.finish(timeout=args.watch + 60))
        print(f"[{mode}] VCU WHEEL_CMD stream received on b: {fps:.1f} frames/s over {args.watch:g} s", flush=True)

        if args.flood_rate > 0:
            watch = Probe(hosts, "b", _as(env, pki, "observer"), "frames", "--robot", ROBOT, "--seconds",
                          str(args.flood_seconds + 4))
            deadline = time.monotonic() + 60
            while not watch.snapshot() and time.monotonic() < deadline:
                time.sleep(0.2)
            flood = Probe(hosts, "a", _as(env, pki, "bridge"), "inject", "--robot", ROBOT, "--seconds",
                          str(args.flood_seconds), "--rate", str(args.flood_rate))
            sent_items = [x for x in flood.finish(timeout=args.flood_seconds + 60) if "sent" in x]
            seen = watch.finish(timeout=args.flood_seconds + 60)
            marked = sum(x.get("marked", 0) for x in seen)
            wheel_fps, _ = _frame_rate(seen)
            if sent_items:
                sent, secs = sent_items[-1]["sent"], sent_items[-1]["seconds"]
                print(f"[{mode}] flood from a at {args.flood_rate:g}/s asked: sent {sent} in {secs:.1f} s "
                      f"({sent / secs:.0f}/s); received on b {marked} ({100.0 * marked / max(sent, 1):.1f} %); "
                      f"VCU WHEEL_CMD on b meanwhile {wheel_fps:.1f} frames/s", flush=True)
            else:
                print(f"[{mode}] flood: the injector reported nothing (see warnings)", flush=True)
    finally:
        hosts.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--modes", default="tls,tcp", help="comma list of tls, tcp (default both)")
    p.add_argument("--samples", type=int, default=40, help="latency steps per probe (default 40)")
    p.add_argument("--watch", type=float, default=10.0, help="seconds of the frame-rate watch (default 10)")
    p.add_argument("--flood-rate", type=float, default=2000.0, help="flood frames/s from a (0: no flood)")
    p.add_argument("--flood-seconds", type=float, default=5.0)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in ("tls", "tcp")]
    if bad or not modes:
        print(f"multihost_bench: --modes takes tls and/or tcp, not {','.join(bad) or 'nothing'}", file=sys.stderr)
        return 2
    if args.samples < 1 or args.watch <= 0 or args.flood_seconds <= 0 or args.flood_rate < 0:
        print("multihost_bench: --samples ≥ 1, --watch and --flood-seconds > 0, --flood-rate ≥ 0", file=sys.stderr)
        return 2
    why = netns.unavailable()
    if why is not None:
        print(f"multihost_bench: needs network namespaces: {why} (run as root)", file=sys.stderr)
        return 2

    def _term(signum: int, _frame: Any) -> None:
        raise SystemExit(128 + signum)  # unwinds through the finally blocks: namespaces removed

    signal.signal(signal.SIGTERM, _term)
    print(calibrate(), flush=True)
    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} (1/5/15 min)",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="caws-mhb-") as tmp:
        try:
            for mode in modes:
                run_mode(mode, args, Path(tmp))
        except KeyboardInterrupt:
            print("multihost_bench: interrupted (namespaces removed)", file=sys.stderr)
            return 130
        except RuntimeError as exc:
            print(f"multihost_bench: {exc}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
