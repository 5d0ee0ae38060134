"""The stack across hosts: network-namespace hosts, one router per host, mutual TLS, role ACL.

Hosts are network namespaces on one bridge (sim/netns.py); every address lives inside
them. ``mesh``: host a runs ``vcu,sim`` (the vehicle), b ``planner,follower``, c the operator's
router only, d has no router and no certificate. ``pair``: a runs robots r1 and r2 (one launcher,
one router each, peered), b a router only; a follower-role probe on b streams twists.

What is checked is what a user sees: wheel frames on a's zenoh CAN bus (decoded with the DBC,
tests/helpers/mh_probe.py ``frames``), exit codes and ``caws status`` output. Conditions are
polled with generous bounds; nothing asserts a precise time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from sim import netns
from sim.stack_probe import poll

pytestmark = [pytest.mark.multihost, pytest.mark.integration]
_WHY = netns.unavailable()
if _WHY is not None:
    pytestmark.append(pytest.mark.skip(reason=f"multihost tests need network namespaces: {_WHY}"))

PY = sys.executable
ROOT = str(Path(__file__).resolve().parents[1])
TLS_PORT = 7448
READY_S = 150.0


def _env(tmp: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("ZENOH_CONFIG", "CAWS_TLS_DIR", "CAWS_TLS_ROLE",
                                                           "CAWS_ZENOH_PORT", "CAWS_ROBOT")}
    env.update({"PYTHONPATH": ROOT, "PYTHONUNBUFFERED": "1", "CAWS_STATE_DIR": str(tmp / "state"), **extra})
    return env


def _role(env: dict[str, str], pki: Path, role: str) -> dict[str, str]:
    return {**env, "CAWS_TLS_DIR": str(pki), "CAWS_TLS_ROLE": role}


class Lines:
    """JSON lines of a probe's stdout, read by a thread."""

    def __init__(self, proc: subprocess.Popen[Any]) -> None:
        self.items: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._t.start()

    def _read(self, proc: subprocess.Popen[Any]) -> None:
        for raw in proc.stdout:
            try:
                item = json.loads(raw)
            except ValueError:
                continue
            with self._lock:
                self.items.append(item)

    def since(self, n: int) -> list[dict[str, Any]]:
        with self._lock:
            return self.items[n:]

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)


def _probe(hosts: netns.Hosts, host: str, env: dict[str, str], *args: str) -> Lines:
    proc = subprocess.Popen(hosts.argv(host, [PY, "-m", "tests.helpers.mh_probe", *args]), stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env, cwd=ROOT, start_new_session=True)
    hosts.procs.append(proc)
    return Lines(proc)


def _poll(cond: Callable[[], Any], timeout: float, what: str) -> Any:
    return poll(cond, timeout, what, every=0.2)  # each try may start a process (caws status)


def _launch(hosts: netns.Hosts, host: str, env: dict[str, str], log: Path, *args: str) -> subprocess.Popen[Any]:
    return hosts.popen(host, [PY, "-m", "bridge.cli", "launch", *args], env=env, log=log, cwd=ROOT)


def _status(hosts: netns.Hosts, host: str, env: dict[str, str], robot: str, need: str,
            wait: float = READY_S) -> subprocess.CompletedProcess[str]:
    return hosts.run(host, [PY, "-m", "bridge.cli", "status", "--robot", robot, "--wait", str(wait), "--need", need],
                     env=env, timeout=wait + 60, cwd=ROOT)


def _certs(hosts: netns.Hosts, pki: Path, vehicle: str, others: list[str]) -> None:
    argv = [PY, "-m", "bridge.cli", "certs", str(pki), "--host", f"{vehicle}={hosts.addr[vehicle]}:vehicle"]
    for h in others:
        argv += ["--host", f"{h}={hosts.addr[h]}"]
    subprocess.run(argv, check=True, capture_output=True, cwd=ROOT)


@pytest.fixture(scope="module")
def mesh(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("mesh")
    hosts = netns.Hosts(["a", "b", "c", "d"])
    try:
        pki = tmp / "pki"
        _certs(hosts, pki, "a", ["b", "c"])
        env = _env(tmp)
        a, b = hosts.addr["a"], hosts.addr["b"]
        tls = ["--tls", str(pki)]
        _launch(hosts, "a", env, tmp / "a.log", "--can", "zenoh:vcan0", "--robot", "r1", "--only", "vcu,sim",
                "--listen", f"tls/{a}:{TLS_PORT}", *tls, "--host", "a")
        _launch(hosts, "b", env, tmp / "b.log", "--can", "zenoh:vcan0", "--robot", "r1",
                "--only", "planner,follower", "--listen", f"tls/{b}:{TLS_PORT}", "--connect", f"tls/{a}:{TLS_PORT}",
                *tls, "--host", "b")
        _launch(hosts, "c", env, tmp / "c.log", "--router-only", "--robot", "r1",
                "--connect", f"tls/{a}:{TLS_PORT}", "--connect", f"tls/{b}:{TLS_PORT}", *tls, "--host", "c")
        res = _status(hosts, "c", _role(env, pki, "operator"), "r1", "vcu,sim,planner,follower")
        logs = "\n".join((tmp / f"{h}.log").read_text()[-1500:] for h in "abc")
        assert res.returncode == 0, f"stack not ready from c: {res.stderr[-800:]}\n{logs}"
        yield {"hosts": hosts, "pki": pki, "env": env, "tmp": tmp}
    finally:
        hosts.close()


def test_every_listener_is_inside_its_namespace(mesh: dict[str, Any]) -> None:
    hosts: netns.Hosts = mesh["hosts"]
    root = subprocess.run(["ss", "-Hltun"], capture_output=True, text=True, check=False).stdout
    for h in ("a", "b", "c"):
        lines = hosts.listeners(h)
        assert lines, f"host {h} listens nowhere"
        for line in lines:
            local = line.split()[4]
            addr = local.rsplit(":", 1)[0]
            assert addr in ("127.0.0.1", hosts.addr[h]), f"host {h} listens on {local} (not its own address)"
    for h in hosts.names:
        assert hosts.addr[h] not in root, f"{hosts.addr[h]} is bound in the machine's own namespace"
    assert not hosts.listeners("d")


def test_uncertified_host_can_neither_subscribe_nor_publish(mesh: dict[str, Any]) -> None:
    hosts: netns.Hosts = mesh["hosts"]
    a = hosts.addr["a"]
    env = mesh["env"]
    # no certificate at all: plain TCP to the TLS port, and TLS without a client certificate
    for ep, e in ((f"tcp/{a}:{TLS_PORT}", env), (f"tls/{a}:{TLS_PORT}", env)):
        res = hosts.run("d", [PY, "-m", "tests.helpers.mh_probe", "join", "--connect", ep, "--robot", "r1"],
                        env=e, timeout=90, cwd=ROOT)
        out = [json.loads(x) for x in res.stdout.splitlines() if x.startswith("{")]
        assert out and out[-1]["open"] is False, f"{ep}: an uncertified client joined: {res.stdout} {res.stderr}"


def test_certificate_of_another_ca_cannot_join(mesh: dict[str, Any]) -> None:
    hosts: netns.Hosts = mesh["hosts"]
    foreign = mesh["tmp"] / "foreign-pki"
    _certs(hosts, foreign, "d", [])
    env = _role(mesh["env"], foreign, "follower")
    res = hosts.run("d", [PY, "-m", "tests.helpers.mh_probe", "join", "--connect", f"tls/{hosts.addr['a']}:{TLS_PORT}",
                          "--robot", "r1"], env=env, timeout=90, cwd=ROOT)
    out = [json.loads(x) for x in res.stdout.splitlines() if x.startswith("{")]
    assert out and out[-1]["open"] is False, f"a foreign-CA follower joined: {res.stdout} {res.stderr}"


def test_unauthorised_twist_is_denied_and_counted(mesh: dict[str, Any]) -> None:
    hosts: netns.Hosts = mesh["hosts"]
    env, pki = mesh["env"], mesh["pki"]
    frames = _probe(hosts, "a", _role(env, pki, "observer"), "frames", "--robot", "r1", "--seconds", "60")
    _poll(lambda: any(f["n"] > 0 for f in frames.since(0)), 60, "wheel frames seen on a's bus")
    start = len(frames)
    res = hosts.run("b", [PY, "-m", "tests.helpers.mh_probe", "twist", "--robot", "r1", "--seconds", "3",
                          "--vx", "0.5"], env=_role(env, pki, "planner"), timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    after = frames.since(start)
    assert after and max(f["max_speed"] for f in after) < 1e-6, "a planner-identity twist moved the wheels"

    def denied() -> str | None:
        r = hosts.run("c", [PY, "-m", "bridge.cli", "status", "--robot", "r1", "--once", "--timeout", "2.5"],
                      env=_role(env, pki, "operator"), timeout=60, cwd=ROOT)
        line = next((x for x in r.stdout.splitlines() if x.startswith("acl b:")), "")
        return line if "planner put caws/r1/cmd/body_twist" in line else None

    line = _poll(denied, 30, "caws status on c showing b's router's denials")
    count = int(line.split("denied ", 1)[1].split()[0])
    assert count >= 25, f"30 twists sent, {count} counted: {line}"


def test_can_keys_are_written_only_from_the_vehicle_host(mesh: dict[str, Any]) -> None:
    hosts: netns.Hosts = mesh["hosts"]
    env, pki = mesh["env"], mesh["pki"]
    frames = _probe(hosts, "a", _role(env, pki, "observer"), "frames", "--robot", "r1", "--seconds", "60")
    _poll(lambda: len(frames) > 0, 60, "the frame watcher running")
    for host, role in (("b", "vcu"), ("c", "operator")):
        start = len(frames)
        res = hosts.run(host, [PY, "-m", "tests.helpers.mh_probe", "inject", "--robot", "r1", "--seconds", "2"],
                        env=_role(env, pki, role), timeout=60, cwd=ROOT)
        assert res.returncode == 0, res.stderr
        time.sleep(0.5)  # frames in flight have landed (the check is on a count of zero)
        assert sum(f["marked"] for f in frames.since(start)) == 0, f"{role} on {host} wrote a's CAN bus"
    res = hosts.run("a", [PY, "-m", "tests.helpers.mh_probe", "inject", "--robot", "r1", "--seconds", "2"],
                    env=_role(env, pki, "bridge"), timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    _poll(lambda: sum(f["marked"] for f in frames.since(0)) > 0, 20, "the bridge role's frames on a's bus")


def test_goal_from_c_is_planned_on_b_and_driven_on_a(mesh: dict[str, Any]) -> None:
    hosts: netns.Hosts = mesh["hosts"]
    env, pki = mesh["env"], mesh["pki"]
    frames = _probe(hosts, "a", _role(env, pki, "observer"), "frames", "--robot", "r1", "--seconds", "120")
    res = hosts.run("c", [PY, "-m", "bridge.cli", "goal", "44,30,1.57", "--robot", "r1", "--timeout", "60"],
                    env=_role(env, pki, "operator"), timeout=120, cwd=ROOT)
    assert res.returncode == 0, f"caws goal from c: {res.returncode} {res.stdout} {res.stderr}"
    _poll(lambda: any(f["max_speed"] > 0.05 for f in frames.since(0)), 60, "wheel speed commanded on a's bus")


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("pair")
    hosts = netns.Hosts(["a", "b"])
    try:
        pki = tmp / "pki"
        _certs(hosts, pki, "a", ["b"])
        env = _env(tmp)
        a = hosts.addr["a"]
        tls = ["--tls", str(pki), "--host"]
        _launch(hosts, "a", env, tmp / "a1.log", "--can", "zenoh:vcan0", "--robot", "r1", "--only", "vcu,sim",
                "--listen", f"tls/{a}:{TLS_PORT}", *tls, "a")
        _launch(hosts, "a", env, tmp / "a2.log", "--can", "zenoh:vcan0", "--robot", "r2", "--only", "vcu,sim",
                "--zenoh-port", "7457", "--connect", f"tls/{a}:{TLS_PORT}", *tls, "a")
        _launch(hosts, "b", env, tmp / "b.log", "--router-only", "--robot", "r1", "--connect", f"tls/{a}:{TLS_PORT}",
                *tls, "b")
        op = _role(env, pki, "operator")
        for robot in ("r1", "r2"):
            res = _status(hosts, "b", op, robot, "vcu,sim")
            assert res.returncode == 0, f"{robot} not ready from b: {res.stderr[-800:]}"
        yield {"hosts": hosts, "pki": pki, "env": env, "tmp": tmp}
    finally:
        hosts.close()


def _frames_both(p: dict[str, Any]) -> dict[str, Lines]:
    env = {**_role(p["env"], p["pki"], "observer")}
    return {"r1": _probe(p["hosts"], "a", env, "frames", "--robot", "r1", "--seconds", "150"),
            "r2": _probe(p["hosts"], "a", {**env, "CAWS_ZENOH_PORT": "7457"}, "frames", "--robot", "r2",
                         "--seconds", "150")}


def test_one_robots_commands_never_reach_the_other(pair: dict[str, Any]) -> None:
    hosts: netns.Hosts = pair["hosts"]
    frames = _frames_both(pair)
    _poll(lambda: len(frames["r1"]) > 0 and len(frames["r2"]) > 0, 60, "both frame watchers running")
    for robot, other in (("r1", "r2"), ("r2", "r1")):
        s_robot, s_other = len(frames[robot]), len(frames[other])
        twist = _probe(hosts, "b", _role(pair["env"], pair["pki"], "follower"), "twist", "--robot", robot,
                       "--seconds", "6", "--vx", "0.5")
        _poll(lambda r=robot, s=s_robot: any(f["max_speed"] > 0.05 for f in frames[r].since(s)), 30,
              f"{robot} driven by its twists")
        _poll(lambda t=twist: any(x.get("sent", 0) >= 50 for x in t.since(0)), 30, "the twist stream ran")
        moved = [f for f in frames[other].since(s_other) if f["max_speed"] > 1e-6]
        assert not moved, f"{robot}'s twists reached {other}: {moved[:3]}"
        _poll(lambda r=robot: (lambda fs: fs and all(f["max_speed"] < 1e-6 for f in fs[-5:]))(frames[r].since(0)),
              30, f"{robot} back at standstill")


def test_link_cut_stops_the_vcu_within_its_watchdog_and_driving_resumes(pair: dict[str, Any]) -> None:
    hosts: netns.Hosts = pair["hosts"]
    frames = _frames_both(pair)["r1"]
    _probe(hosts, "b", _role(pair["env"], pair["pki"], "follower"), "twist", "--robot", "r1", "--seconds", "120",
           "--vx", "0.5")
    _poll(lambda: any(f["max_speed"] > 0.05 for f in frames.since(0)), 30, "r1 driving on b's twists")
    hosts.link("b", up=False)
    try:
        cut = len(frames)
        # 0.3 s command timeout, then a ramp at the acceleration limit: at standstill well within 5 s
        _poll(lambda: (lambda fs: len(fs) >= 3 and all(f["max_speed"] < 1e-6 and f["n"] > 0 for f in fs[-3:]))(
            frames.since(cut)), 10, "r1's wheels stopped after the link cut")
    finally:
        hosts.link("b", up=True)
    back = len(frames)
    _poll(lambda: any(f["max_speed"] > 0.05 for f in frames.since(back)), 60, "driving resumed after the link returned")


def test_anyone_engages_the_estop_but_only_the_operator_clears_it(pair: dict[str, Any]) -> None:
    hosts: netns.Hosts = pair["hosts"]
    env = _role(pair["env"], pair["pki"], "observer")
    res = hosts.run("b", [PY, "-m", "tests.helpers.mh_probe", "estop", "--robot", "r2"], env=env, timeout=60,
                    cwd=ROOT)
    assert res.returncode == 0, res.stderr

    def estop() -> bool:
        r = hosts.run("b", [PY, "-m", "bridge.cli", "status", "--robot", "r2", "--once", "--timeout", "2"],
                      env=env, timeout=60, cwd=ROOT)
        return "vcu: mode ESTOP" in r.stdout

    _poll(estop, 30, "r2's VCU in ESTOP after an observer's engage from b")

    # only the operator clears: an observer's clear on the clear key is denied by the ACL, and one on
    # cmd/estop (which anyone may put) is refused by the VCU (--secure-estop, set by the launcher)
    for extra in ([], ["--on-estop-key"]):
        res = hosts.run("b", [PY, "-m", "tests.helpers.mh_probe", "estop-clear", "--robot", "r2", *extra], env=env,
                        timeout=60, cwd=ROOT)
        assert res.returncode == 0, res.stderr
    # a safety property is a "never": watch a bounded window (the clears above were sent within 1 s each)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        assert estop(), "a non-operator identity cleared r2's E-stop"
    op = _role(pair["env"], pair["pki"], "operator")
    res = hosts.run("b", [PY, "-m", "tests.helpers.mh_probe", "estop-clear", "--robot", "r2"], env=op, timeout=60,
                    cwd=ROOT)
    assert res.returncode == 0, res.stderr
    _poll(lambda: not estop(), 30, "r2's E-stop cleared by the operator")
