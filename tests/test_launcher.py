"""The launcher: readiness by liveliness, death reported, clean stop with no orphan."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridge.errors import ConfigError, StackError
from bridge.shell.launch import NODES, LaunchConfig, Launcher, select_nodes

BRIDGE_ARGS = {"bridge": ["--channel", "mirror0"]}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); read its state
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def test_select_nodes_validates_names() -> None:
    with pytest.raises(ConfigError, match="unknown node 'teleporter'"):
        select_nodes(["teleporter"])
    assert [n.name for n in select_nodes(["bridge"])] == ["bridge"]
    assert "bridge" not in [n.name for n in select_nodes(without=["bridge"])]


@pytest.mark.integration
def test_kill_9_of_a_child_is_reported(caws_router: int) -> None:
    cfg = LaunchConfig(nodes=[NODES["bridge"]], can="zenoh:vcan0", zenoh_port=caws_router, node_args=BRIDGE_ARGS)
    with Launcher(cfg, host_router_here=False) as launcher:
        launcher.start_all()
        launcher.wait_ready(60)
        assert "bridge" in launcher.alive_nodes()
        pid = launcher.children["bridge"].pid
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 30
        failures: list[str] = []
        while not failures and time.monotonic() < deadline:
            failures = launcher.check()
            time.sleep(0.05)
        assert failures and "SIGKILL" in failures[0] and "bridge" in failures[0]
        # the token of the dead node disappears too
        deadline = time.monotonic() + 30
        while "bridge" in launcher.alive_nodes() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "bridge" not in launcher.alive_nodes()


@pytest.mark.integration
def test_restart_policy_restarts_a_dead_child(caws_router: int) -> None:
    cfg = LaunchConfig(
        nodes=[NODES["bridge"]], can="zenoh:vcan0", zenoh_port=caws_router, node_args=BRIDGE_ARGS,
        restart="on-failure",
    )
    with Launcher(cfg, host_router_here=False) as launcher:
        launcher.start_all()
        launcher.wait_ready(60)
        first = launcher.children["bridge"].pid
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while launcher.children["bridge"].pid == first and time.monotonic() < deadline:
            assert launcher.check() == []
            time.sleep(0.05)
        assert launcher.children["bridge"].pid != first
        assert launcher.children["bridge"].restarts == 1
        launcher.wait_ready(60)


@pytest.mark.integration
def test_stop_leaves_no_process_behind(caws_router: int) -> None:
    cfg = LaunchConfig(nodes=[NODES["bridge"]], can="zenoh:vcan0", zenoh_port=caws_router, node_args=BRIDGE_ARGS)
    launcher = Launcher(cfg, host_router_here=False)
    launcher.start_router()
    launcher.start_all()
    launcher.wait_ready(60)
    pids = [c.pid for c in launcher.children.values()]
    t0 = time.monotonic()
    launcher.stop()
    assert time.monotonic() - t0 < 20
    assert not any(_alive(p) for p in pids)


@pytest.mark.integration
def test_caws_launch_sigint_stops_everything(tmp_path: Path) -> None:
    from tests.helpers.net import free_port

    port = free_port()
    env = dict(os.environ, CAWS_ZENOH_PORT=str(port))
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "launch", "--can", "zenoh:vcan0", "--zenoh-port", str(port),
         "--only", "vcu,sim"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, start_new_session=True, text=True,
    )
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 120
        assert proc.stdout is not None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "ready" in line and "caws launch" in line:
                break
        assert any("caws launch: ready" in ln for ln in lines), "".join(lines)
        children = [int(p) for p in subprocess.run(
            ["ps", "-o", "pid=", "--ppid", str(proc.pid)], capture_output=True, text=True
        ).stdout.split()]
        assert len(children) == 2
        os.kill(proc.pid, signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, "".join(lines) + rest
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in children)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_launch_refuses_missing_socketcan_with_the_fix() -> None:
    from bridge.can.bus import socketcan_available

    if socketcan_available("vcan0")[0]:
        pytest.skip("vcan0 exists on this host")
    out = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "launch", "--can", "socketcan:vcan0"],
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 2
    assert "modprobe vcan" in out.stderr and "zenoh:vcan0" in out.stderr
    assert "Traceback" not in out.stderr


# -- nodes die with their launcher; a launch refuses while nodes of the robot live (issue 10) --

def test_guard_launcher_refuses_when_the_parent_is_not_the_launcher() -> None:
    from bridge.shell.node import guard_launcher

    env = {"CAWS_LAUNCHER_PID": str(os.getppid() + 999_999)}  # not our parent: the launcher is gone
    assert guard_launcher(env) is False
    assert "CAWS_LAUNCHER_PID" not in env  # never inherited by what the node starts
    env = {"CAWS_LAUNCHER_PID": str(os.getppid())}
    assert guard_launcher(env) is True
    assert guard_launcher({}) is True  # started by hand: nothing to watch


def test_a_node_whose_launcher_is_gone_does_not_start() -> None:
    env = dict(os.environ, CAWS_LAUNCHER_PID="1", CAWS_ZENOH_PORT="9")  # pid 1 is never our parent
    proc = subprocess.run(
        [sys.executable, "-m", "bridge", "--can", "zenoh:vcan0", "--channel", "m0"],
        env=env, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 1, proc.stderr
    assert "launcher (pid 1)" in proc.stderr and "Traceback" not in proc.stderr


def test_find_launched_nodes_sees_a_process_with_the_launchers_environment() -> None:
    from bridge.shell.launch import _refusal, find_launched_nodes
    from tests.helpers.net import free_port

    port = free_port()
    env = dict(os.environ, CAWS_LAUNCHER_PID="1", CAWS_ROBOT="scan-test", CAWS_ZENOH_PORT=str(port))
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], env=env)
    try:
        found = find_launched_nodes("scan-test", port)
        assert [p for p, _ in found] == [proc.pid]
        assert find_launched_nodes("other-robot", port) == []
        assert find_launched_nodes("scan-test", port + 1) == []
        line = _refusal("scan-test", port, found)
        assert str(proc.pid) in line and "\n" not in line and "--zenoh-port" in line
    finally:
        proc.kill()
        proc.wait()
    assert find_launched_nodes("scan-test", port) == []


@pytest.mark.integration
def test_launched_node_stops_when_the_launcher_token_goes(caws_router: int) -> None:
    """The liveliness watch alone (the parent, this test, stays alive, so no parent-death signal)."""
    from bridge.net.session import open_session

    with open_session(caws_router) as session:
        token = session.liveliness().declare_token("caws/robot0/alive/launcher")
        env = dict(os.environ, CAWS_LAUNCHER_PID=str(os.getpid()), CAWS_ROBOT="robot0")
        proc = subprocess.Popen(
            [sys.executable, "-m", "bridge", "--can", "zenoh:vcan0", "--channel", "m1",
             "--zenoh-port", str(caws_router)],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        )
        try:
            seen: list[str] = []
            sub = session.liveliness().declare_subscriber(
                "caws/robot0/alive/bridge", lambda s: seen.append(str(s.kind)), history=True
            )
            deadline = time.monotonic() + 60
            while not any(k.endswith("PUT") for k in seen) and time.monotonic() < deadline:
                assert proc.poll() is None, proc.communicate()[0]
                time.sleep(0.1)
            assert any(k.endswith("PUT") for k in seen), "the node never became ready"
            token.undeclare()
            out, _ = proc.communicate(timeout=30)
            assert proc.returncode == 0, out
            assert "launcher" in out and "gone" in out
            sub.undeclare()
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


@pytest.mark.integration
def test_second_launcher_on_the_same_router_refuses(caws_router: int) -> None:
    cfg = LaunchConfig(nodes=[NODES["bridge"]], can="zenoh:vcan0", zenoh_port=caws_router, node_args=BRIDGE_ARGS)
    with Launcher(cfg, host_router_here=False) as first:
        first.start_all()
        first.wait_ready(60)
        second = Launcher(cfg, host_router_here=False)
        with pytest.raises(StackError, match="already running") as info:
            second.start_router()
        assert str(first.children["bridge"].pid) in str(info.value)  # found in /proc by its env
        assert second.session is None  # nothing left open


# ------------------------------------------------------------------ issue 16: the start pose


def _launch_cli(*args: str, port: int, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "CAWS_ZENOH_PORT": str(port)}
    env.pop("ZENOH_CONFIG", None)
    return subprocess.run([sys.executable, "-m", "bridge.cli", "launch", "--can", "zenoh:vcan0", *args],
                          capture_output=True, text=True, timeout=timeout, env=env)


def test_launch_refuses_a_bad_start_pose_before_starting_anything() -> None:
    """Outside the map, on an obstacle, malformed, a negative x: one line, exit 2, and no router
    (the "router on" line comes first when anything starts)."""
    from bridge.shell.launch import find_launched_nodes
    from tests.helpers.net import free_port

    port = free_port()
    cases = (
        (["--start", "1000,1000,0"], "does not fit inside the map"),
        (["--start=-5,2,0"], "does not fit inside the map"),
        (["--start", "-5,2,0"], "does not fit inside the map"),
        (["--start", "30,25,0"], "overlaps 6 occupied cell(s)"),  # a parked car of the shipped map
        (["--start", "1,2"], "X,Y,YAW"),
        (["--start", "1,2,nan"], "not finite"),
        (["--only", "vcu", "--start", "12,5,0"], "the sim is not started"),
        (["--map", "/nonexistent/map.yaml"], "map file does not exist"),
    )
    for args, words in cases:
        out = _launch_cli(*args, port=port)
        assert out.returncode == 2, (args, out.stderr)
        assert out.stderr.strip().count("\n") == 0 and words in out.stderr, (args, out.stderr)
        assert "router on" not in out.stderr and "Traceback" not in out.stderr
    assert not find_launched_nodes("robot0", port)


def test_the_start_pose_reaches_only_the_sim_in_the_equals_form() -> None:
    cfg = LaunchConfig(nodes=[NODES["sim"], NODES["vcu"]], can="zenoh:vcan0", start=(-5.0, 2.5, -0.25), zenoh_port=1)
    launcher = Launcher(cfg, host_router_here=False)
    try:
        sim, vcu = launcher._argv(NODES["sim"]), launcher._argv(NODES["vcu"])
    finally:
        launcher.stop()
    assert sim[-3:] == ["--x=-5.0", "--y=2.5", "--yaw=-0.25"]
    assert not any(a.startswith(("--x", "--y", "--yaw")) for a in vcu)


@pytest.mark.integration
def test_launch_start_puts_the_simulated_robot_there(tmp_path: Path) -> None:
    """``caws launch --only sim,vcu --start X,Y,YAW``: the sim's pose stream starts at that pose."""
    import json

    from bridge.net.session import open_session
    from bridge.net.topics import Keys
    from tests.helpers.net import free_port

    port = free_port()
    env = {**os.environ, "CAWS_ZENOH_PORT": str(port), "CAWS_STATE_DIR": str(tmp_path)}
    env.pop("ZENOH_CONFIG", None)
    start = (24.204651, 19.849705, -0.01)  # start 1 of the car park's poses.csv
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "launch", "--can", "zenoh:vcan0", "--only", "sim,vcu",
                             "--start", ",".join(map(str, start))], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
    lines: list[str] = []
    import threading

    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
    reader.start()
    pids: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while "caws launch: ready" not in "".join(lines) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "caws launch: ready" in "".join(lines), "".join(lines)
        from bridge.shell.launch import find_launched_nodes

        pids |= {pid for pid, _ in find_launched_nodes("robot0", port)}
        poses: list[dict] = []
        with open_session(port) as session:
            sub = session.declare_subscriber(Keys().pose, lambda s: poses.append(json.loads(s.payload.to_bytes())))
            deadline = time.monotonic() + 30
            while not poses and time.monotonic() < deadline:
                time.sleep(0.05)
            sub.undeclare()
        assert poses, "no pose from the sim"
        p = poses[0]
        assert (p["x"], p["y"], p["yaw"]) == pytest.approx(start, abs=1e-6)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
        for pid in pids:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        reader.join(timeout=5)
