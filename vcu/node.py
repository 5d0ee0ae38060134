"""The VCU's real-time shell: zenoh in, CAN in and out, the clock. All behaviour is in :mod:`vcu.core`.

Threads and why:

* zenoh delivers twists and E-stop requests on its own threads; the callbacks only decode
  (:class:`~bridge.model.messages.Inbox`: bad payloads counted, logged once per burst), stamp the receive
  time and queue them (plus a wake-up of the cycle with ``--event-frames``);
* one CAN reader thread does ``bus.recv`` and queues frames with their receive time. It is a plain
  thread rather than a ``can.Notifier``: a bus that fails persistently (router gone, interface
  down) makes ``recv`` raise at once, and the Notifier would spin on it; here each error is
  counted, logged per burst and followed by a short back-off;
* the main thread runs the cycle on absolute deadlines (no drift; an overrun skips ahead rather
  than bursting frames), drains the queues, calls :meth:`VcuCore.step`, sends the frames, and
  publishes ``caws/<robot>/vcu/status`` at ``--status-rate`` and on every mode change.

With ``--event-frames`` a fresh twist also wakes the main thread for one extra, wheel-frames-only
step (at most one per cycle); see :mod:`vcu` for why that is opt-in.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import can

from bridge.burst_log import BurstLog
from bridge.errors import ConfigError
from bridge.model.messages import Inbox, Outbox
from bridge.net.topics import Keys
from bridge.shell.estop_latch import STATE_DIR_ENV, LatchStore, latch_path
from vcu.core import (
    DEFAULT_CMD_TIMEOUT_S,
    DEFAULT_PERIOD_S,
    FAULT_NAMES,
    LIMIT_NAMES,
    STATE_FAULTS,
    CommandInput,
    EstopRequest,
    FeedbackInput,
    Mode,
    RxFrame,
    StepOutput,
    TwistCommand,
    VcuConfig,
    VcuCore,
)

if TYPE_CHECKING:
    import zenoh


log = logging.getLogger(__name__)

NODE = "vcu"
DEFAULT_RATE_HZ = 1.0 / DEFAULT_PERIOD_S  #: the DBC's cycle of WHEEL_CMD_* / VCU_STATUS (50 Hz)
DEFAULT_STATUS_RATE_HZ = 10.0
#: Longest a single ``bus.send`` may block (s): a full socket buffer must not stall the cycle.
SEND_TIMEOUT_S = 0.002
#: Bound of each input queue; beyond it the oldest entries are dropped and counted (a cycle that
#: stalls for seconds must not grow memory without bound).
QUEUE_LIMIT = 4096
#: Event steps that sent nothing are retried this much later (s), at most EVENT_RETRIES times.
EVENT_RETRY_S = 0.001
EVENT_RETRIES = 2
#: Back-off of the CAN reader after a receive error (s).
RX_ERROR_BACKOFF_S = 0.05


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``python -m vcu`` and ``caws vcu`` (the launcher passes the common ones)."""
    from bridge.shell.node import add_common_arguments

    add_common_arguments(parser)
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                        help=f"cycle rate in Hz (default {DEFAULT_RATE_HZ:g}, "
                             f"the DBC's {DEFAULT_PERIOD_S * 1000:g} ms cycle)")
    parser.add_argument("--timeout", type=float, default=DEFAULT_CMD_TIMEOUT_S, metavar="SECONDS",
                        help=f"command watchdog: a twist older than this stops the vehicle "
                             f"(default {DEFAULT_CMD_TIMEOUT_S:g} s)")
    parser.add_argument("--no-feedback", action="store_true",
                        help="WHEEL_FB frames are informational only: losing them never stops the vehicle")
    parser.add_argument("--event-frames", action="store_true",
                        help="also send WHEEL_CMD frames at once on a fresh twist (lower latency; "
                             "frames no longer on a fixed cycle)")
    parser.add_argument("--realtime", type=int, nargs="?", const=10, default=None, metavar="PRIO",
                        help="run the cycle thread with SCHED_FIFO priority PRIO (default 10) for a steadier "
                             "cycle on a loaded host; needs CAP_SYS_NICE, else a warning")
    parser.add_argument("--status-rate", type=float, default=DEFAULT_STATUS_RATE_HZ,
                        help=f"rate of caws/<robot>/vcu/status in Hz (default {DEFAULT_STATUS_RATE_HZ:g}), "
                             "plus one on every mode change")
    parser.add_argument("--secure-estop", action="store_true",
                        help="take an E-stop CLEAR only from caws/<robot>/cmd/estop/clear (which access control "
                             "grants the operator alone); a clear on cmd/estop is then refused and counted. "
                             "The launcher sets it when access control is on")
    parser.add_argument("--state-dir", default=None, metavar="DIR",
                        help=f"where the E-stop latch is kept across restarts (default ${STATE_DIR_ENV}, "
                             "else $XDG_STATE_HOME/caws or ~/.local/state/caws)")


def _drain(q: deque[Any]) -> tuple[Any, ...]:
    out = []
    while True:
        try:
            out.append(q.popleft())
        except IndexError:
            return tuple(out)


@dataclass
class ShellCounters:
    """What the shell itself counts (the core counts the rest)."""

    cycles: int = 0
    event_steps: int = 0
    overruns: int = 0  #: cycles that started more than one period late (deadlines skipped)
    tx_frames: int = 0
    tx_errors: int = 0
    rx_errors: int = 0  #: bus.recv raised
    queue_overflow: int = 0  #: inputs dropped because a queue was full
    step_errors: int = 0  #: unexpected exceptions in a cycle (a bug; the loop goes on)
    status_published: int = 0


class VcuNode:
    """Runs a :class:`VcuCore` against a zenoh session and a python-can bus.

    :param core: the core.
    :param session: an open zenoh session (the caller closes it).
    :param bus: an open python-can bus (the caller shuts it down, after :meth:`close`).
    :param keys: the robot's keys.
    :param event_frames: see the module docstring.
    :param status_rate_hz: zenoh status rate.
    :param clock: monotonic clock (s).
    :param latch: where the E-stop latch is persisted (None: not persisted, e.g. in tests of the shell).
    :param wall_clock: the wall clock the publishers' ``stamp`` is on.
    """

    def __init__(
        self,
        core: VcuCore,
        session: zenoh.Session,
        bus: can.BusABC,
        keys: Keys,
        *,
        event_frames: bool = False,
        secure_estop: bool = False,
        status_rate_hz: float = DEFAULT_STATUS_RATE_HZ,
        clock: Callable[[], float] = time.monotonic,
        latch: LatchStore | None = None,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if not (math.isfinite(status_rate_hz) and status_rate_hz > 0):
            raise ConfigError(f"--status-rate must be > 0 Hz, got {status_rate_hz!r}")
        self.core = core
        self.session = session
        self.bus = bus
        self.keys = keys
        self.event_frames = event_frames
        #: clears only on the operator's key (cmd/estop/clear); engages on either key
        self.secure_estop = secure_estop
        self.clock = clock
        self.wall_clock = wall_clock
        self.latch = latch
        self._latched = core.estop_latched
        self._tx_times: dict[str, float] = {}
        self._twists_rejected_seen = 0
        self.counters = ShellCounters()
        self._status_every = max(1, round(1.0 / (status_rate_hz * core.config.period_s)))
        self._twists: deque[TwistCommand] = deque()
        self._estops: deque[EstopRequest] = deque()
        self._frames: deque[RxFrame] = deque()
        self._wake = threading.Condition()
        self._fresh = False
        self._last_values: tuple[float, float, float, bool] | None = None
        self._tx_failed: frozenset[str] = frozenset()
        self._closing = threading.Event()
        self._reader: threading.Thread | None = None
        self._subs: list[Any] = []
        self._status_pub: Any = None
        self._status_out = Outbox("caws.vcu_status/1")
        self._twist_inbox = Inbox("caws.body_twist/1", keys.body_twist)
        self._estop_inbox = Inbox("caws.estop/1", keys.estop)
        self._clear_inbox = Inbox("caws.estop/1", keys.estop_clear)
        #: clears refused because they came on cmd/estop while --secure-estop is on
        self.clears_refused = 0
        self._burst = BurstLog(log)
        self._last_published_mode: Mode | None = None
        self._acc_limits = dict.fromkeys(LIMIT_NAMES, False)
        self._acc_faults = dict.fromkeys(FAULT_NAMES, False)
        self._cycles_since_status = 0
        self.last_output: StepOutput | None = None

    # ---- inputs ------------------------------------------------------------------------------

    def _push(self, q: deque[Any], item: Any) -> None:
        if len(q) >= QUEUE_LIMIT:
            q.popleft()
            self.counters.queue_overflow += 1
            self._burst.warning("queue", "input queue full (cycle stalled?): dropping the oldest input")
        q.append(item)

    def _on_twist(self, sample: zenoh.Sample) -> None:
        t = self.clock()
        msg = self._twist_inbox.decode_sample(sample)  # size, nesting, stamp window, seq order
        if msg is None:
            return
        sent_t = t - max(0.0, self.wall_clock() - float(msg["stamp"]))  # its stamp on our clock
        twist = TwistCommand(msg["vx"], msg["vy"], msg["wz"], t, bool(msg.get("align", False)), sent_t)
        self._push(self._twists, twist)
        values = (twist.vx, twist.vy, twist.wz, twist.align)
        if self.event_frames and values != self._last_values:  # a follower republishing: no event
            self._last_values = values
            with self._wake:
                self._fresh = True
                self._wake.notify()

    def _on_estop(self, sample: zenoh.Sample) -> None:
        self._take_estop(self._estop_inbox.decode_sample(sample), clear_allowed=not self.secure_estop)

    def _on_estop_clear(self, sample: zenoh.Sample) -> None:
        self._take_estop(self._clear_inbox.decode_sample(sample), clear_allowed=True)

    def _take_estop(self, msg: dict[str, Any] | None, *, clear_allowed: bool) -> None:
        t = self.clock()
        if msg is None:
            return
        engage = bool(msg["engage"])
        if not engage and not clear_allowed:
            self.clears_refused += 1
            self._burst.warning("clear", "E-stop CLEAR on %s refused: with --secure-estop only %s clears",
                                self.keys.estop, self.keys.estop_clear)
            return
        self._push(self._estops, EstopRequest(engage, t, f"zenoh {msg.get('source', '')}".strip()))

    def _read_bus(self) -> None:
        while not self._closing.is_set():
            try:
                msg = self.bus.recv(timeout=0.2)
            except Exception as exc:  # a bus error must not end reception
                if self._closing.is_set():
                    return
                self.counters.rx_errors += 1
                self._burst.warning("rx", "CAN receive error: %s", exc)
                self._closing.wait(RX_ERROR_BACKOFF_S)
                continue
            if msg is not None:
                self._push(self._frames, RxFrame(msg, self.clock()))

    # ---- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Subscribe, declare the status publisher, start the CAN reader."""
        s = self.session
        self._status_pub = s.declare_publisher(self.keys.vcu_status)
        self._subs = [
            s.declare_subscriber(self.keys.body_twist, self._on_twist),
            s.declare_subscriber(self.keys.estop, self._on_estop),
            s.declare_subscriber(self.keys.estop_clear, self._on_estop_clear),
        ]
        self._reader = threading.Thread(target=self._read_bus, name="vcu-can-rx", daemon=True)
        self._reader.start()

    def close(self) -> None:
        """Undeclare everything and stop the reader (idempotent). Shut the bus down after this."""
        self._closing.set()
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception as exc:  # best effort at shutdown
                log.debug("undeclare: %s", exc)
        self._subs = []
        if self._status_pub is not None:
            try:
                self._status_pub.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
            self._status_pub = None

    def join_reader(self, timeout: float = 2.0) -> None:
        """Wait for the CAN reader to end (after the bus was shut down)."""
        if self._reader is not None:
            self._reader.join(timeout)

    # ---- the cycle ---------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Cycle until ``stop`` is set.

        Event steps (``--event-frames``): at most one *sent* set of event frames per cycle. A step
        right after a frame may allow less than one raw unit of change (a_max·dt < 1 mm/s below
        0.4 ms) and send nothing; it is retried after :data:`EVENT_RETRY_S`, twice at most.
        """
        period = self.core.config.period_s
        next_t = self.clock()
        event_used = False
        retry_at: float | None = None
        retries = 0
        while not stop.is_set():
            with self._wake:
                while True:
                    now = self.clock()
                    if now >= next_t or stop.is_set():
                        cyclic = True
                        break
                    if not event_used and (self._fresh or (retry_at is not None and now >= retry_at)):
                        cyclic = False
                        if self._fresh:
                            retries = 0
                        break
                    wake_at = next_t if retry_at is None or event_used else min(next_t, retry_at)
                    self._wake.wait(wake_at - now)
                self._fresh = False
            if stop.is_set():
                break
            out = None
            try:
                out = self.cycle(cyclic)
            except Exception:  # a bug in one cycle must not end the VCU
                self.counters.step_errors += 1
                log.exception("VCU cycle failed (%d so far)", self.counters.step_errors)
            if not cyclic:
                if out is not None and out.frames:
                    event_used, retry_at = True, None
                elif retries < EVENT_RETRIES:
                    retries += 1
                    retry_at = self.clock() + EVENT_RETRY_S
                else:
                    retry_at = None
                continue
            event_used, retry_at = False, None
            next_t += period
            late = self.clock() - next_t
            if late > 0:
                skipped = int(late / period) + 1
                next_t += period * skipped
                self.counters.overruns += 1
                self._burst.warning("overrun", "cycle overran: %d deadline(s) skipped", skipped)

    def cycle(self, cyclic: bool = True) -> StepOutput:
        """One step: drain inputs, run the core, send its frames, publish the status if due."""
        rejected = self._twist_inbox.rejected
        command = CommandInput(twists=_drain(self._twists), estops=_drain(self._estops),
                               rejected=rejected - self._twists_rejected_seen)
        self._twists_rejected_seen = rejected
        feedback = FeedbackInput(frames=_drain(self._frames), tx_failed=self._tx_failed, tx_times=self._tx_times)
        t = self.clock()  # after draining: every input's receive time is <= t
        out = self.core.step(command, feedback, t, cyclic=cyclic)
        self.last_output = out
        if self.core.estop_latched != self._latched:
            self._latched = self.core.estop_latched
            if self.latch is not None:
                self.latch.set(self._latched, f"mode {out.status.mode.name}")
        failed = []
        tx_times: dict[str, float] = {}
        for msg in out.frames:
            try:
                self.bus.send(msg, timeout=SEND_TIMEOUT_S)
            except Exception as exc:  # reported via FAULT_CAN_TX, retried next cycle
                self.counters.tx_errors += 1
                name = self.core.codec.message_name(msg.arbitration_id) or hex(msg.arbitration_id)
                failed.append(name)
                self._burst.warning("tx", "CAN send of %s failed: %s (%d errors so far)", name, exc,
                                    self.counters.tx_errors)
            else:
                self.counters.tx_frames += 1
                sent_name = self.core.codec.message_name(msg.arbitration_id)
                if sent_name is not None:
                    tx_times[sent_name] = self.clock()  # the next frame's limits count from here
        self._tx_failed = frozenset(failed)
        self._tx_times = tx_times
        if cyclic:
            self.counters.cycles += 1
        else:
            self.counters.event_steps += 1
        self._status(out, cyclic)
        return out

    # ---- zenoh status ------------------------------------------------------------------------

    def status_counters(self) -> dict[str, int]:
        """Core, receiver and shell counters, plus the rejected zenoh payloads."""
        c = self.counters
        return {
            **self.core.counters,
            "cycles": c.cycles,
            "event_steps": c.event_steps,
            "overruns": c.overruns,
            "tx_frames": c.tx_frames,
            "tx_errors": c.tx_errors,
            "rx_errors": c.rx_errors,
            "queue_overflow": c.queue_overflow,
            "step_errors": c.step_errors,
            "twist_payloads_rejected": self._twist_inbox.rejected,
            "estop_payloads_rejected": self._estop_inbox.rejected + self._clear_inbox.rejected,
            "estop_clears_refused": self.clears_refused,
            # by reason: too_large, too_deep, not_json, schema, stale, future, replay, error
            **{f"twist_rejected_{k}": v for k, v in sorted(self._twist_inbox.reasons.items())},
            **{f"estop_rejected_{k}": v for k, v in sorted(self._estop_inbox.reasons.items())},
        }

    def _status(self, out: StepOutput, cyclic: bool) -> None:
        st = out.status
        for k, v in st.limits.items():
            self._acc_limits[k] = self._acc_limits[k] or v
        for k, v in st.faults.items():
            self._acc_faults[k] = self._acc_faults[k] or v
        if not cyclic:
            return
        self._cycles_since_status += 1
        changed = st.mode is not self._last_published_mode
        if not changed and self._cycles_since_status < self._status_every:
            return
        fields = st.to_message()
        fields["limits"] = dict(self._acc_limits)
        # state faults as they are now, event faults if any happened since the last message
        fields["faults"] = {k: (st.faults[k] if k in STATE_FAULTS else v)
                            for k, v in self._acc_faults.items()}
        fields["counters"] = self.status_counters()
        try:
            if self._status_pub is not None:
                self._status_pub.put(self._status_out.make(**fields))
                self.counters.status_published += 1
        except Exception as exc:  # status is best effort; the CAN cycle goes on
            self._burst.warning("status", "cannot publish the VCU status: %s", exc)
        if changed:
            log.info("mode %s", st.mode.name)
        self._last_published_mode = st.mode
        self._cycles_since_status = 0
        self._acc_limits = dict.fromkeys(LIMIT_NAMES, False)
        self._acc_faults = dict.fromkeys(FAULT_NAMES, False)


def make_realtime(priority: int) -> bool:
    """Give the calling thread SCHED_FIFO ``priority`` (Linux). Threads started later inherit it,
    so call it from the cycle thread after the helpers are running. Returns whether it worked.

    Why opt-in: it takes the cycle off the host's fair scheduler (cycle jitter then stays below a
    millisecond on a busy machine), but it needs privileges and a real-time thread that ever spun
    would starve a core (the kernel's RT throttling leaves 5 %).
    """
    if not hasattr(os, "sched_setscheduler"):
        log.warning("--realtime: not supported on this platform; running with normal priority")
        return False
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise ConfigError(f"--realtime priority must be in {lo}..{hi}, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.warning("--realtime: cannot set SCHED_FIFO %d (%s); running with normal priority", priority, exc)
        return False
    log.info("cycle thread runs with SCHED_FIFO priority %d", priority)
    return True


def run(args: argparse.Namespace) -> int:
    """Run the VCU node until SIGINT/SIGTERM; returns the exit code.

    :raises ConfigError: bad flags, vehicle or bus spec (exit code 2 in the callers).
    """
    from bridge.can.bus import DEFAULT_SPEC, open_bus
    from bridge.model.vehicle import load_vehicle
    from bridge.net.session import open_session
    from bridge.shell.node import apply_common, declare_alive, stop_event
    from bridge.shell.sched import raise_priority

    keys = apply_common(args)
    raise_priority()  # before any thread or session: they inherit it
    if not (math.isfinite(args.rate) and 1.0 <= args.rate <= 1000.0):
        raise ConfigError(f"--rate must be in 1..1000 Hz, got {args.rate!r}")
    vehicle = load_vehicle(args.vehicle)
    config = VcuConfig(period_s=1.0 / args.rate, cmd_timeout_s=args.timeout, expect_feedback=not args.no_feedback)
    latch = LatchStore(latch_path(keys.robot, args.state_dir))
    core = VcuCore(vehicle, config, estop_latched=latch.load(), start_t=time.monotonic())
    spec = args.can or DEFAULT_SPEC
    stop = stop_event()
    bus_kwargs: dict[str, Any] = {}
    if spec.startswith("zenoh:"):
        bus_kwargs = {"robot": keys.robot, "zenoh_port": args.zenoh_port}
    with open_session(args.zenoh_port) as session:
        bus = open_bus(spec, can_filters=core.can_filters(), **bus_kwargs)
        node = VcuNode(core, session, bus, keys, event_frames=args.event_frames, status_rate_hz=args.status_rate,
                       latch=latch, secure_estop=args.secure_estop)
        token = None
        try:
            node.start()
            token = declare_alive(session, keys, NODE)
            log.info(
                "vehicle %s, bus %s, %g Hz, command timeout %g s, feedback %s, event frames %s",
                vehicle.name, spec, args.rate, args.timeout,
                "informational" if args.no_feedback else "expected", "on" if args.event_frames else "off",
            )
            if args.realtime is not None:
                make_realtime(args.realtime)  # after start(): the reader and zenoh threads stay normal
            node.run(stop)
        finally:
            node.close()
            if token is not None:
                try:
                    token.undeclare()
                except Exception as exc:  # best effort at shutdown
                    log.debug("undeclare token: %s", exc)
            bus.shutdown()
            node.join_reader()
            latch.close()
            c = node.counters
            log.info("stopped after %d cycles (%d overruns, %d tx errors)", c.cycles, c.overruns, c.tx_errors)
    return 0
