"""``caws goal X,Y,YAW [--method M] [--wait] [--timeout S]``: send the running stack to a goal pose.

It publishes one ``caws.goal/1`` on ``caws/<robot>/goal`` and watches what follows:
``caws/<robot>/planner/trajectory`` (planned, or the plan's failure code) and, with ``--wait``,
``caws/<robot>/follower/status`` (following, progress, tracking error) until the follower reports
*arrived* or *failed*. Without ``--wait`` it returns once the planner answered.

Exit codes (a script can tell them apart):

====  =====================================================================================
0     arrived (``--wait``), or planned (without ``--wait``)
2     bad input: malformed pose or option, or the planner refused the goal itself
      (``invalid_pose``, ``outside_map``, ``goal_occupied``, ``bad_request``)
3     the plan failed for another reason (its code: ``no_path``, ``start_occupied``, ``no_pose``,
      ``deadline``, ``busy``, ``timeout`` …)
4     the follower failed or stopped (its reason), went away, or another goal replaced this one
5     timeout: no answer or no arrival within ``--timeout``
6     no stack running: no router on the port, or no planner (and, with ``--wait``, no follower)
130   interrupted (Ctrl-C; the robot keeps driving: ``caws estop`` stops it)
====  =====================================================================================

Functional core / thin shell: :class:`GoalWatch` turns the messages and the time into the outcome
(pure, tested without zenoh); :func:`run` owns the session and prints.

Poses are ``X,Y,YAW`` in metres and radians; a negative first number works as ``caws goal -5,2,0``
or ``caws goal -- -5,2,0``.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from bridge.model.se2 import wrap_angle

if TYPE_CHECKING:
    import zenoh

    from bridge.net.topics import Keys


log = logging.getLogger(__name__)

HELP = "send the running stack to a goal pose X,Y,YAW; --wait: until the robot arrives"

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_PLAN_FAILED = 3
EXIT_FOLLOW_FAILED = 4
EXIT_TIMEOUT = 5
EXIT_NO_STACK = 6
EXIT_INTERRUPTED = 130

#: plan failure codes that are about the goal the user gave (exit 2, like ``caws plan``)
GOAL_INPUT_CODES = frozenset({"invalid_pose", "outside_map", "goal_occupied", "bad_request"})
#: s, default bound with ``--wait`` (a car-park manoeuvre drives 15–30 s) and without it (the
#: planner's default deadline of 8 s plus its wait for a first pose of 5 s, with room)
DEFAULT_WAIT_TIMEOUT_S = 300.0
DEFAULT_ANSWER_TIMEOUT_S = 20.0
#: s after the trajectory within which the follower must report that it follows it
FOLLOW_START_S = 10.0
#: m / rad: a trajectory ends at this goal when its last knot is this close (the planner puts the
#: goal itself there; the tolerance only absorbs JSON round trips)
GOAL_MATCH_M = 1e-3
GOAL_MATCH_RAD = 1e-3

# argparse takes "-5,2,0" for an option (its negative-number rule knows only plain numbers): on this
# command's parser, which has no option that starts with "-<digit>", such a token is a value.
_POSE_LIKE = re.compile(r"^-\.?\d")


@dataclass(frozen=True)
class Outcome:
    """How the command ends: exit code and the one line that says why."""

    code: int
    message: str


@dataclass
class GoalWatch:
    """What the stack did with one goal, from the messages seen (pure: time is passed in).

    Feed it trajectory documents, follower statuses and the set of live nodes; :meth:`check` gives
    the :class:`Outcome` once there is one. A status counts only after the trajectory arrived and
    the follower reported *tracking* (an *arrived* left over from the previous goal is not this
    goal's arrival).
    """

    goal: tuple[float, float, float]
    wait: bool
    sent_at: float  #: monotonic s
    timeout_s: float
    trajectory: dict[str, Any] | None = None
    planned_at: float | None = None
    tracking: bool = False
    status: dict[str, Any] | None = None
    max_error_m: float = 0.0
    outcome: Outcome | None = None
    ignored: int = 0  #: trajectories of other goals seen before ours
    _events: list[str] = field(default_factory=list)

    def events(self) -> list[str]:
        """Lines to show since the last call (planned, following)."""
        out, self._events = self._events, []
        return out

    def _end(self, code: int, message: str) -> None:
        if self.outcome is None:
            self.outcome = Outcome(code, message)

    def ends_at_goal(self, doc: dict[str, Any]) -> bool:
        knots = doc.get("knots") or []
        if not knots:
            return False
        k = knots[-1]
        gx, gy, gyaw = self.goal
        return (math.hypot(k["x"] - gx, k["y"] - gy) <= GOAL_MATCH_M
                and abs(wrap_angle(k["yaw"] - gyaw)) <= GOAL_MATCH_RAD)

    def on_trajectory(self, doc: dict[str, Any], now: float) -> None:
        if self.outcome is not None:
            return
        if self.trajectory is not None:
            if doc.get("ok"):  # a newer goal (someone else's) replaced ours at the follower
                self._end(EXIT_FOLLOW_FAILED, "another goal's trajectory replaced this one at the follower")
            return
        if not doc.get("ok"):
            err = doc.get("error") or {}
            code = str(err.get("code", "?"))
            exit_code = EXIT_BAD_INPUT if code in GOAL_INPUT_CODES else EXIT_PLAN_FAILED
            self._end(exit_code, f"plan failed ({code}): {err.get('message', '')}")
            return
        if not self.ends_at_goal(doc):
            self.ignored += 1
            return
        self.trajectory, self.planned_at = doc, now
        knots = doc["knots"]
        timing = doc.get("timing") or {}
        self._events.append(
            f"planned: {knots[-1]['t']:.1f} s, {len(knots)} knots ({doc.get('method', '?')}; search "
            f"{timing.get('search_s', 0.0):.2f} s, optimize {timing.get('optimize_s', 0.0):.2f} s)"
        )
        if not self.wait:
            self._end(EXIT_OK, f"planned after {now - self.sent_at:.1f} s; the follower drives it "
                               f"(caws status shows its progress)")

    def on_status(self, msg: dict[str, Any], now: float) -> None:
        if self.outcome is not None or self.trajectory is None:
            return
        state = msg.get("state")
        if state == "tracking" and not self.tracking:
            self.tracking = True
            self._events.append("following")
        if not self.tracking:
            return
        self.status = msg
        err = msg.get("tracking_error_m")
        if err is not None:
            self.max_error_m = max(self.max_error_m, float(err))
        if state == "arrived":
            self._end(EXIT_OK, f"arrived after {now - self.sent_at:.1f} s "
                               f"(tracking error max {self.max_error_m:.3f} m)")
        elif state in ("failed", "stopped"):
            reason = msg.get("reason") or "no reason given"
            self._end(EXIT_FOLLOW_FAILED, f"follower {state}: {reason}")

    def on_nodes(self, alive: set[str]) -> None:
        """The live nodes changed: a follower gone while it drives our goal ends the wait."""
        if self.outcome is None and self.wait and self.trajectory is not None and "follower" not in alive:
            self._end(EXIT_FOLLOW_FAILED, "the follower went away (its liveliness token is gone)")

    def check(self, now: float) -> Outcome | None:
        """The outcome, if any, after the time bounds are applied."""
        if self.outcome is None:
            if self.trajectory is None and now - self.sent_at >= self.timeout_s:
                self._end(EXIT_TIMEOUT, f"no answer from the planner within {self.timeout_s:g} s")
            elif (self.trajectory is not None and not self.tracking and self.planned_at is not None
                  and now - self.planned_at >= min(FOLLOW_START_S, self.timeout_s)):
                self._end(EXIT_FOLLOW_FAILED, f"the follower did not start following within "
                                              f"{min(FOLLOW_START_S, self.timeout_s):g} s of the plan")
            elif now - self.sent_at >= self.timeout_s:
                where = ""
                if self.status is not None:
                    where = f" ({self.status['state']}, {100 * self.status['progress']:.0f} %)"
                self._end(EXIT_TIMEOUT, f"not arrived within {self.timeout_s:g} s{where}")
        return self.outcome

    def progress_line(self) -> str | None:
        """``[ 42.0 %] tracking  error 0.021 m`` for the latest status, or None before one."""
        st = self.status
        if st is None:
            return None
        err = st.get("tracking_error_m")
        return f"[{100 * st['progress']:5.1f} %] {st['state']:9s} error {err if err is not None else 0.0:5.3f} m"


def required_nodes(wait: bool) -> tuple[str, ...]:
    """Nodes that must be alive: the planner plans the goal, the follower drives it."""
    return ("planner", "follower") if wait else ("planner",)


def missing_stack(alive: set[str], wait: bool) -> str | None:
    """Why this stack cannot take the goal (None: it can). Pure."""
    need = [n for n in required_nodes(wait) if n not in alive]
    if not need:
        return None
    seen = ", ".join(sorted(alive)) if alive else "none"
    return (f"no {' and no '.join(need)} alive (nodes alive: {seen}); start the stack with "
            f"`caws launch --can zenoh:vcan0`, or point at it with --zenoh-port / --robot")


def _timeout(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: give a positive number of seconds")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bridge.model.messages import METHODS

    parser._negative_number_matcher = _POSE_LIKE  # "-5,2,0" is the goal, not an option (see above)
    parser.add_argument("pose", metavar="X,Y,YAW", help="goal pose (m, m, rad)")
    parser.add_argument("--method", choices=METHODS, default=None,
                        help="planning method (default: the planner's, c-aws)")
    parser.add_argument("--wait", action="store_true",
                        help="follow the drive and exit 0 on arrival, non-zero with the reason")
    parser.add_argument("--timeout", type=_timeout, default=None, metavar="S",
                        help=f"seconds allowed (default {DEFAULT_WAIT_TIMEOUT_S:g} with --wait, "
                             f"else {DEFAULT_ANSWER_TIMEOUT_S:g} for the planner's answer)")
    parser.add_argument("--robot", default=None, help="robot name (default $CAWS_ROBOT or robot0)")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port (default 7447)")


#: s: how long `caws goal` keeps looking for the planner (and follower) tokens before it says
#: "no stack running" (right after `caws launch` reported ready they may reach a new session late)
ALIVE_SETTLE_S = 5.0


def _alive_now(session: zenoh.Session, keys: Keys, timeout: float = 2.0) -> set[str]:
    names = set()
    for reply in session.liveliness().get(keys.alive_all, timeout=timeout):
        if reply.ok is not None:
            names.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return names


def _say(text: str) -> None:
    print(f"caws goal: {text}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from bridge.errors import ConfigError
    from bridge.model.messages import Inbox, Outbox
    from bridge.model.poses import format_pose, parse_pose
    from bridge.net.session import flush_to_router, open_session
    from bridge.net.topics import Keys, resolve_robot
    from bridge.shell.node import stop_event

    goal = parse_pose(args.pose, "goal")
    keys = Keys(resolve_robot(args.robot))
    timeout = args.timeout or (DEFAULT_WAIT_TIMEOUT_S if args.wait else DEFAULT_ANSWER_TIMEOUT_S)
    out = Outbox("caws.goal/1")
    extra = {"method": args.method} if args.method else {}
    payload = out.make(x=goal[0], y=goal[1], yaw=goal[2], **extra)  # validated before anything is sent
    try:
        session = open_session(args.zenoh_port)
    except ConfigError as exc:
        _say(f"no stack running: {exc}")
        return EXIT_NO_STACK

    lock = threading.Lock()
    wake = threading.Event()
    alive: set[str] = set()
    pose: dict[str, Any] = {}
    watch: GoalWatch | None = None
    boxes = {"traj": Inbox("caws.trajectory/1", keys.trajectory),
             "status": Inbox("caws.follower_status/1", keys.follower_status),
             "pose": Inbox("caws.pose/1", keys.pose)}

    def on_traj(sample: zenoh.Sample) -> None:
        msg = boxes["traj"].decode_sample(sample)
        if msg is not None:
            with lock:
                if watch is not None:
                    watch.on_trajectory(msg, time.monotonic())
            wake.set()

    def on_status(sample: zenoh.Sample) -> None:
        msg = boxes["status"].decode_sample(sample)
        if msg is not None:
            with lock:
                if watch is not None:
                    watch.on_status(msg, time.monotonic())
            wake.set()

    def on_pose(sample: zenoh.Sample) -> None:
        msg = boxes["pose"].decode_sample(sample)
        if msg is not None:
            with lock:
                pose.update(msg)

    def on_alive(sample: zenoh.Sample) -> None:
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        with lock:
            (alive.add if str(sample.kind).endswith("PUT") else alive.discard)(node)
            if watch is not None:
                watch.on_nodes(set(alive))
        wake.set()

    stop = stop_event()
    rc = EXIT_OK
    with session:
        subs = [session.declare_subscriber(keys.trajectory, on_traj),
                session.declare_subscriber(keys.follower_status, on_status),
                session.declare_subscriber(keys.pose, on_pose)]
        live_sub = session.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True)
        try:
            # a session that has just connected may hear of the tokens a moment late (the history of
            # the subscriber, the router's answer): look again for a short while before giving up
            settle_until = time.monotonic() + ALIVE_SETTLE_S
            while True:
                present = _alive_now(session, keys, timeout=1.0)
                with lock:
                    alive |= present
                    why = missing_stack(set(alive), args.wait)
                if why is None or time.monotonic() >= settle_until:
                    break
                wake.wait(0.2)
                wake.clear()
            if why is not None:
                _say(f"no stack running: {why}")
                return EXIT_NO_STACK
            with lock:
                watch = GoalWatch(goal, args.wait, time.monotonic(), timeout)
            session.put(keys.goal, payload)
            flush_to_router(session, 2.0)
            what = f" ({args.method})" if args.method else ""
            _say(f"goal {format_pose(goal)}{what} sent on {keys.goal}")
            rc = _watch(watch, lock, wake, stop, pose)
        finally:
            live_sub.undeclare()
            for s in subs:
                s.undeclare()
    return rc


def _watch(watch: GoalWatch, lock: threading.Lock, wake: threading.Event, stop: threading.Event,
           pose: dict[str, Any]) -> int:
    """Print the goal's events and progress until its outcome (the shell's loop)."""
    tty = sys.stderr.isatty()
    last_line = 0.0
    shown_progress = False
    while True:
        wake.wait(0.2)
        wake.clear()
        now = time.monotonic()
        with lock:
            events = watch.events()
            outcome = watch.check(now)
            line = watch.progress_line() if watch.tracking else None
            here = dict(pose)
        for e in events:
            if shown_progress and tty:
                sys.stderr.write("\n")
                shown_progress = False
            _say(e)
        if line is not None and outcome is None and (tty or now - last_line >= 2.0):
            last_line = now
            sys.stderr.write(("\r" + line) if tty else (line + "\n"))
            sys.stderr.flush()
            shown_progress = True
        if stop.is_set() and outcome is None:
            if shown_progress and tty:
                sys.stderr.write("\n")
            _say("interrupted; the robot keeps driving to the goal (`caws estop` stops it)")
            return EXIT_INTERRUPTED
        if outcome is not None:
            if shown_progress and tty:
                sys.stderr.write("\n")
            msg = outcome.message
            if outcome.code == EXIT_OK and watch.wait and here:
                gx, gy, gyaw = watch.goal
                msg += (f"; at ({here['x']:.3f}, {here['y']:.3f}, {here['yaw']:.3f}), "
                        f"{math.hypot(here['x'] - gx, here['y'] - gy):.3f} m and "
                        f"{abs(wrap_angle(here['yaw'] - gyaw)):.3f} rad from the goal")
            _say(msg if outcome.code == EXIT_OK else f"error: {msg}")
            return outcome.code
