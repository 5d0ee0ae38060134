"""``caws goal`` and what it needs: the goal watcher's outcomes (pure), the pose helpers of
``bridge.model.poses`` against hand-computed geometry, the planner waiting for a first pose, and the
README's acceptance run — ``caws launch --can zenoh:vcan0`` then ``caws goal 44,30,1.57 --wait``
exits 0 with the robot at the goal — with real processes."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge.errors import ConfigError
from bridge.model.maps import PARKING_LOT_DIR, OccupancyMap, load_map, parking_lot_map_path
from bridge.model.poses import check_pose, default_start, inspect_pose, parse_pose
from bridge.model.vehicle import load_vehicle
from bridge.tools.goal import (
    EXIT_BAD_INPUT,
    EXIT_FOLLOW_FAILED,
    EXIT_NO_STACK,
    EXIT_OK,
    EXIT_PLAN_FAILED,
    EXIT_TIMEOUT,
    GoalWatch,
    missing_stack,
)
from sim.stack_probe import descendants as _children
from sim.stack_probe import poll as _poll
from sim.stack_probe import stop_process

GOAL = (44.0, 30.0, 1.57)
CARRIER = load_vehicle("baggage_carrier")  # footprint box 3.62 m × 2.20 m about the centre


def _traj(end: tuple[float, float, float], ok: bool = True) -> dict[str, Any]:
    knots = [{"t": 0.0, "x": 12.0, "y": 5.0, "yaw": 0.0}, {"t": 20.0, "x": end[0], "y": end[1], "yaw": end[2]}]
    return {"ok": ok, "method": "c-aws", "knots": knots, "timing": {"search_s": 0.1, "optimize_s": 0.2}}


def _status(state: str, progress: float = 0.5, err: float | None = 0.02, reason: str = "") -> dict[str, Any]:
    return {"state": state, "progress": progress, "tracking_error_m": err, "reason": reason}


# ------------------------------------------------------------------ the watcher (pure)


def test_arrival_counts_only_after_this_goals_trajectory_was_followed() -> None:
    w = GoalWatch(GOAL, wait=True, sent_at=0.0, timeout_s=100.0)
    w.on_status(_status("arrived", 1.0), 0.1)  # the previous goal's arrival: before our plan
    w.on_trajectory(_traj(GOAL), 1.0)
    w.on_status(_status("arrived", 1.0), 1.05)  # still the old state, published before the follower took it
    assert w.check(1.1) is None
    w.on_status(_status("tracking", 0.1, 0.03), 1.2)
    w.on_status(_status("tracking", 0.6, 0.08), 10.0)
    assert w.check(10.0) is None and w.progress_line() is not None and "60.0 %" in w.progress_line()
    w.on_status(_status("arrived", 1.0, 0.01), 25.0)
    out = w.check(25.0)
    assert out is not None and out.code == EXIT_OK
    assert "arrived after 25.0 s" in out.message and "0.080 m" in out.message  # the largest error seen
    assert [e.split(":")[0] for e in w.events()] == ["planned", "following"]


def test_plan_failures_map_to_input_or_plan_exit_codes() -> None:
    for code, expected in (("goal_occupied", EXIT_BAD_INPUT), ("outside_map", EXIT_BAD_INPUT),
                           ("no_path", EXIT_PLAN_FAILED), ("start_occupied", EXIT_PLAN_FAILED),
                           ("no_pose", EXIT_PLAN_FAILED)):
        w = GoalWatch(GOAL, wait=True, sent_at=0.0, timeout_s=100.0)
        w.on_trajectory({"ok": False, "error": {"code": code, "message": "why"}}, 1.0)
        out = w.check(1.0)
        assert out is not None and out.code == expected and f"({code}): why" in out.message


def test_other_goals_trajectories_are_ignored_and_a_replacement_ends_the_wait() -> None:
    w = GoalWatch(GOAL, wait=True, sent_at=0.0, timeout_s=100.0)
    w.on_trajectory(_traj((30.0, 10.0, 0.0)), 0.5)  # ends elsewhere: someone else's goal
    assert w.trajectory is None and w.ignored == 1 and w.check(0.5) is None
    w.on_trajectory(_traj((44.0, 30.0, 1.57 - 2 * math.pi)), 1.0)  # the same yaw, unwrapped differently
    assert w.trajectory is not None
    w.on_status(_status("tracking"), 1.5)
    w.on_trajectory(_traj((30.0, 10.0, 0.0)), 2.0)
    out = w.check(2.0)
    assert out is not None and out.code == EXIT_FOLLOW_FAILED and "replaced" in out.message


def test_follower_failure_and_disappearance_end_with_their_reason() -> None:
    w = GoalWatch(GOAL, wait=True, sent_at=0.0, timeout_s=100.0)
    w.on_trajectory(_traj(GOAL), 1.0)
    w.on_status(_status("tracking"), 1.1)
    w.on_status(_status("failed", reason="left the tolerance tube"), 5.0)
    out = w.check(5.0)
    assert out is not None and out.code == EXIT_FOLLOW_FAILED and "left the tolerance tube" in out.message
    w = GoalWatch(GOAL, wait=True, sent_at=0.0, timeout_s=100.0)
    w.on_trajectory(_traj(GOAL), 1.0)
    w.on_nodes({"planner", "sim", "vcu"})
    out = w.check(1.5)
    assert out is not None and out.code == EXIT_FOLLOW_FAILED and "follower went away" in out.message


def test_time_bounds_answer_follow_start_and_arrival() -> None:
    w = GoalWatch(GOAL, wait=True, sent_at=0.0, timeout_s=30.0)
    assert w.check(29.9) is None
    out = w.check(30.0)
    assert out is not None and out.code == EXIT_TIMEOUT and "no answer from the planner" in out.message
    w = GoalWatch(GOAL, wait=True, sent_at=0.0, timeout_s=300.0)
    w.on_trajectory(_traj(GOAL), 1.0)
    out = w.check(12.0)  # planned, but no follower status saying it follows, 11 s on
    assert out is not None and out.code == EXIT_FOLLOW_FAILED and "did not start following" in out.message
    w = GoalWatch(GOAL, wait=True, sent_at=0.0, timeout_s=60.0)
    w.on_trajectory(_traj(GOAL), 1.0)
    w.on_status(_status("tracking", 0.4), 2.0)
    out = w.check(60.0)
    assert out is not None and out.code == EXIT_TIMEOUT and "not arrived within 60 s (tracking, 40 %)" in out.message


def test_without_wait_the_plan_is_the_answer() -> None:
    w = GoalWatch(GOAL, wait=False, sent_at=0.0, timeout_s=20.0)
    w.on_trajectory(_traj(GOAL), 1.5)
    out = w.check(1.5)
    assert out is not None and out.code == EXIT_OK and "planned after 1.5 s" in out.message
    assert missing_stack({"planner", "sim"}, wait=False) is None
    why = missing_stack({"planner", "sim"}, wait=True)
    assert why is not None and "no follower alive" in why and "planner, sim" in why
    why = missing_stack(set(), wait=True)
    assert why is not None and "no planner and no follower" in why and "nodes alive: none" in why


# ------------------------------------------------------------------ poses (hand-computed geometry)


def _grid(occupied_cells: list[tuple[int, int]], rows: int = 40, cols: int = 40, res: float = 0.5) -> OccupancyMap:
    occ = np.zeros((rows, cols), dtype=bool)
    for r, c in occupied_cells:
        occ[r, c] = True
    return OccupancyMap(occ, res, source="test.yaml")


def test_parse_pose_takes_negative_numbers_and_names_what_is_wrong() -> None:
    assert parse_pose("-5,2,0") == (-5.0, 2.0, 0.0)
    assert parse_pose(" 1.5, -2 ,3e-1") == (1.5, -2.0, 0.3)
    for bad, words in (("1,2", "X,Y,YAW"), ("a,b,c", "three numbers"), ("1,inf,0", "not finite")):
        with pytest.raises(ConfigError, match=words):
            parse_pose(bad, "goal")


def test_footprint_check_against_hand_placed_cells() -> None:
    # robot at (10, 10), yaw 0: the box spans x 8.19…11.81, y 8.90…11.10 (3.62 m × 2.20 m)
    pose = (10.0, 10.0, 0.0)
    # cell (row 18, col 24) covers x 12.0…12.5, y 9.0…9.5: 0.19 m beyond the front edge
    near = inspect_pose(_grid([(18, 24)]), CARRIER, pose)
    assert near.free and near.clearance_m == pytest.approx(0.19, abs=1e-9)
    # cell (row 18, col 23) covers x 11.5…12.0: overlaps the front edge (x 11.81)
    hit = inspect_pose(_grid([(18, 23)]), CARRIER, pose)
    assert not hit.free and hit.hits == 1 and hit.hit_at == (11.75, 9.25)
    # turned by 90°: the box spans x 8.90…11.10, y 8.19…11.81, so the same cell is clear by 0.40 m
    turned = inspect_pose(_grid([(18, 23)]), CARRIER, (10.0, 10.0, math.pi / 2))
    assert turned.free and turned.clearance_m == pytest.approx(0.40, abs=1e-9)
    # 20 m × 20 m map: at x = 1.5 the rear edge (x −0.31) is outside
    assert not inspect_pose(_grid([]), CARRIER, (1.5, 10.0, 0.0)).inside
    with pytest.raises(ConfigError, match="does not fit inside the map"):
        check_pose(_grid([]), CARRIER, (1.5, 10.0, 0.0), "--start")
    with pytest.raises(ConfigError, match=r"overlaps 1 occupied cell\(s\).*\(11\.8, 9\.2\)"):
        check_pose(_grid([(18, 23)]), CARRIER, pose, "--start")


def test_default_start_is_the_car_parks_first_start_pose_or_a_free_scan(tmp_path: Path) -> None:
    with (PARKING_LOT_DIR / "poses.csv").open(newline="") as fh:
        first = next(r for r in csv.DictReader(fh) if r["set"] == "start" and r["index"] == "0")
    grid = load_map(parking_lot_map_path())
    assert default_start(grid, CARRIER, parking_lot_map_path()) == (
        float(first["x_m"]), float(first["y_m"]), float(first["yaw_rad"]))
    # a map with no poses file: a wall of occupied cells along x = 5 m; the scan picks a free pose
    shutil.copy(PARKING_LOT_DIR / "map.yaml", tmp_path / "map.yaml")
    walled = _grid([(r, 10) for r in range(40)])
    x, y, yaw = default_start(walled, CARRIER, tmp_path / "map.yaml")
    # independent check: every point of the footprint (dense samples) is on a free cell of the map
    half = (1.81, 1.10) if yaw == 0.0 else (1.10, 1.81)
    xs, ys = np.meshgrid(np.linspace(x - half[0], x + half[0], 60), np.linspace(y - half[1], y + half[1], 60))
    assert (xs.min() >= 0 and ys.min() >= 0 and xs.max() <= 20 and ys.max() <= 20)
    assert not walled.occupied[(ys // 0.5).astype(int).clip(0, 39), (xs // 0.5).astype(int).clip(0, 39)].any()


# ------------------------------------------------------------------ command line, no stack


def _caws(*args: str, port: int, timeout: float = 60.0, env: dict[str, str] | None = None
          ) -> subprocess.CompletedProcess[str]:
    full = {**os.environ, "CAWS_ZENOH_PORT": str(port), **(env or {})}
    full.pop("ZENOH_CONFIG", None)
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=full)


def test_goal_command_line_errors_and_no_stack() -> None:
    from tests.helpers.net import free_port

    port = free_port()
    out = _caws("goal", "1,2", port=port)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "X,Y,YAW" in out.stderr
    out = _caws("goal", "-5,2,nan", port=port)  # a negative first number is a pose, not an option
    assert out.returncode == 2 and "not finite" in out.stderr and "Traceback" not in out.stderr
    out = _caws("goal", "-5,2,0", "--wait", port=port)
    assert out.returncode == EXIT_NO_STACK and "no stack running" in out.stderr and "router" in out.stderr
    from bridge.net.session import host_router

    with host_router(port):  # a router, but nothing on it
        out = _caws("goal", "44,30,1.57", port=port)
    assert out.returncode == EXIT_NO_STACK and "no planner alive (nodes alive: none)" in out.stderr


# ------------------------------------------------------------------ the planner's wait for a pose






@pytest.fixture
def planners(router_port: int) -> Iterator[Callable[..., subprocess.Popen[str]]]:
    """Factory: a ``python -m planner`` process for a robot of its own on the test's router."""
    started: list[tuple[subprocess.Popen[str], list[int]]] = []

    def start(robot: str, *flags: str) -> subprocess.Popen[str]:
        env = {**os.environ, "CAWS_ROBOT": robot}
        env.pop("ZENOH_CONFIG", None)
        proc = subprocess.Popen([sys.executable, "-m", "planner", "--workers", "1", *flags], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        started.append((proc, []))
        return proc

    try:
        yield start
    finally:
        for proc, kids in started:
            kids += _children(proc.pid)
            stop_process(proc, pids=kids)  # then its worker, by PID, in case it outlived the service


@pytest.mark.integration
def test_planner_waits_for_the_first_pose_and_says_no_pose_only_when_none_comes(planners: Any) -> None:
    """Robot ``early``: a goal before any pose, the pose 1 s later → a trajectory from that pose.
    Robot ``lost``: a goal and no pose at all → ``no_pose``, only once its 2 s pose wait is over."""
    from bridge.model.messages import Outbox
    from bridge.net.session import open_session
    from bridge.net.topics import Keys

    procs = {"early": planners("early"), "lost": planners("lost", "--pose-wait", "2")}
    keys = {name: Keys(name) for name in procs}
    got: dict[str, list[tuple[float, dict[str, Any]]]] = {name: [] for name in procs}
    start = {"x": 12.407198, "y": 5.285072, "yaw": -0.010012}
    with open_session() as session:
        def alive() -> bool:
            for proc in procs.values():
                assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            return all(list(session.liveliness().get(k.alive("planner"), timeout=1.0)) for k in keys.values())

        _poll(alive, 240.0, "both planners alive")
        subs = [session.declare_subscriber(
            k.trajectory, lambda s, n=name: got[n].append((time.monotonic(), json.loads(s.payload.to_bytes())))
        ) for name, k in keys.items()]
        sent = time.monotonic()
        for k in keys.values():
            session.put(k.goal, Outbox("caws.goal/1").make(x=GOAL[0], y=GOAL[1], yaw=GOAL[2]))
        time.sleep(1.0)  # the pose comes late (the wait being tested), not as the assertion
        assert not got["early"], "the planner answered before the pose came"
        session.put(keys["early"].pose, Outbox("caws.pose/1").make(**start, vx=0.0, vy=0.0, wz=0.0))
        _poll(lambda: got["early"] and got["lost"], 60.0, "both planners answered")
        for s in subs:
            s.undeclare()
    (_, early), = got["early"]
    assert early["ok"] is True, early
    assert (early["knots"][0]["x"], early["knots"][0]["y"]) == (start["x"], start["y"])
    assert (early["knots"][-1]["x"], early["knots"][-1]["y"]) == GOAL[:2]
    (t_lost, lost), = got["lost"]
    assert lost["ok"] is False and lost["error"]["code"] == "no_pose"
    assert "within 2 s" in lost["error"]["message"]
    assert t_lost - sent >= 2.0  # not before its wait was over (a lower bound the service guarantees)


def test_scheduler_holds_a_goal_back_while_queries_go_on() -> None:
    from planner.service import Job, Scheduler

    s = Scheduler(4)
    goal = Job(1, "goal", 10.0, 0.0)
    query = Job(2, "query", 5.0, 0.0)
    s.submit_goal(goal)
    s.submit(query)
    assert s.next(goals=False) is query and s.next(goals=False) is None
    assert s.next() is goal


# ------------------------------------------------------------------ acceptance: the README's two commands


def _caws_exe() -> list[str]:
    """The installed ``caws`` console script (what the README runs), else the module."""
    exe = Path(sys.executable).with_name("caws")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "bridge.cli"]


@pytest.mark.integration
def test_readme_launch_then_goal_wait_arrives(tmp_path: Path) -> None:
    from bridge.model.messages import Inbox
    from bridge.net.session import open_session
    from bridge.net.topics import Keys
    from bridge.shell.launch import find_launched_nodes
    from tests.helpers.net import free_port

    port = free_port()
    env = {**os.environ, "CAWS_STATE_DIR": str(tmp_path / "state"), "CAWS_ZENOH_PORT": str(port)}
    env.pop("ZENOH_CONFIG", None)
    env.pop("CAWS_ROBOT", None)
    lines: list[str] = []
    launch = subprocess.Popen([*_caws_exe(), "launch", "--can", "zenoh:vcan0", "--zenoh-port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                              start_new_session=True, cwd=tmp_path)
    reader = threading.Thread(target=lambda: lines.extend(iter(launch.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
    reader.start()
    node_pids: set[int] = set()

    def log() -> str:
        return "".join(lines)

    try:
        _poll(lambda: "caws launch: ready" in log() or launch.poll() is not None, 240.0, "caws launch ready")
        assert "caws launch: ready" in log(), log()
        node_pids |= {pid for pid, _ in find_launched_nodes("robot0", port)}
        assert "start 12.407,5.285,-0.010" in log()  # the car park's first start pose, by default
        status = subprocess.run([*_caws_exe(), "status", "--wait", "120", "--need", "vcu,sim,planner,follower"],
                                capture_output=True, text=True, env=env, timeout=180)
        assert status.returncode == 0, status.stderr
        goal = subprocess.run([*_caws_exe(), "goal", "44,30,1.57", "--wait"], capture_output=True, text=True,
                              env=env, timeout=600)
        assert goal.returncode == 0, goal.stderr + "\n" + log()[-4000:]
        assert "planned:" in goal.stderr and "following" in goal.stderr and "arrived after" in goal.stderr
        # the robot is at the goal, as the sim reports it (independently of caws goal's own reading)
        poses: list[dict[str, Any]] = []
        inbox = Inbox("caws.pose/1", Keys().pose)

        def on_pose(sample: Any) -> None:
            msg = inbox.decode_sample(sample)
            if msg is not None:
                poses.append(msg)

        with open_session(port) as session:
            sub = session.declare_subscriber(Keys().pose, on_pose)
            _poll(lambda: len(poses) >= 5, 30.0, "poses from the sim")
            sub.undeclare()
        p = poses[-1]
        assert math.hypot(p["x"] - GOAL[0], p["y"] - GOAL[1]) < 0.1
        assert abs((p["yaw"] - GOAL[2] + math.pi) % (2 * math.pi) - math.pi) < 0.05
        assert math.hypot(p["vx"], p["vy"]) < 0.05
        assert "no pose received" not in log()  # the planner waited for the pose (issue 16)
    finally:
        node_pids |= {pid for pid, _ in find_launched_nodes("robot0", port)}
        if launch.poll() is None:
            os.killpg(launch.pid, signal.SIGINT)  # the launcher stops its nodes
            try:
                launch.wait(timeout=60)
            except subprocess.TimeoutExpired:
                launch.kill()
                launch.wait(timeout=10)
        for pid in node_pids | set(_children(launch.pid)):
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        reader.join(timeout=5)
