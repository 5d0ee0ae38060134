"""The planner service: plans on request over zenoh, with deadlines, a bounded queue and worker processes.

Interface (keys from :class:`bridge.net.topics.Keys`, payloads from :mod:`bridge.model.messages`):

* queryable ``caws/<robot>/planner/plan``: a ``caws.plan_request/1`` (start, goal, optional method,
  vehicle preset and ``deadline_s``) is answered with exactly one ``caws.trajectory/1`` document — the
  trajectory, or ``{"ok": false, "error": {"code", "message"}}`` with a coded reason (README,
  "Trajectory JSON": ``bad_request``, ``busy``, ``deadline``, ``unavailable``, the planner's own codes);
* subscriber ``caws/<robot>/goal`` (``caws.goal/1``): plans from the latest ``caws/<robot>/state/pose``
  and publishes the result (trajectory or error document) on ``caws/<robot>/planner/trajectory``; a
  newer goal supersedes the one waiting or being planned (whose result is then not published); a goal
  that arrives before any pose waits for the first one up to ``pose_wait_s`` (default 5 s: a stack
  just started, whose sim has not published yet) and is answered ``no_pose`` only if none comes;
* liveliness token ``caws/<robot>/alive/planner`` once every worker is ready.

Promises under load (issue 10): every query gets one reply within its deadline (default
:data:`DEFAULT_DEADLINE_S`, inside zenoh's default 10 s query timeout; a request may ask for another
with ``deadline_s``); at most ``queue`` requests wait — beyond that a request is answered ``busy`` at
once; a request whose deadline passes is answered ``deadline`` at once and its worker is told to
give up (and is killed and replaced if it has not within ``cancel_grace_s``); requests are planned
earliest deadline first by ``workers`` processes (spawned, one per core by default); a payload that
cannot be decoded for any reason (also a RecursionError of deeply nested JSON) is ``bad_request``.
Memory: every cache is a bounded LRU (:mod:`planner.cache`); a worker whose RSS exceeds
``worker_rss_mb`` anyway is replaced once idle.

Functional core / thin shell: :func:`parse_plan_request` and :class:`Scheduler` are pure (time is
passed in); :class:`planner.core.PlannerCore` (inside the workers, :mod:`planner.workers`) turns
requests into documents and never raises; :func:`serve` owns the session, the declarations, the
worker pool and one dispatcher thread (zenoh's callback threads only decode, enqueue or answer at
once). SIGINT/SIGTERM answer whatever is
pending (``unavailable``), stop the workers and exit 0.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

from bridge.errors import ConfigError, StackError
from planner.scheduler import (
    DEADLINE_SLACK_S,
    DEFAULT_DEADLINE_S,
    MAX_DEADLINE_S,
    Job,
    PlanRequest,
    RequestRejected,
    Scheduler,
    ServiceLimits,
    parse_plan_request,
)
from planner.workers import Worker, WorkerConfig, rss_bytes, spawn_worker

if TYPE_CHECKING:
    import zenoh

    from bridge.net.topics import Keys

log = logging.getLogger(__name__)

HELP = "planner service: answers plan requests and goals over zenoh"
NODE = "planner"
#: Re-exported: the pure side (:mod:`planner.scheduler`) under the names the service has always had.
__all__ = [
    "DEADLINE_SLACK_S", "DEFAULT_DEADLINE_S", "HELP", "MAX_DEADLINE_S", "NODE", "Job", "PlanRequest",
    "RequestRejected", "Scheduler", "Service", "ServiceLimits", "add_arguments", "main", "parse_plan_request",
    "run", "serve",
]

# --------------------------------------------------------------------------- the shell


class _Declared(Protocol):
    """A zenoh declaration (publisher, queryable, subscriber): undeclared at shutdown."""

    def undeclare(self) -> object: ...


def _encode(doc: dict[str, Any], seq: int) -> bytes:
    from bridge.model.messages import encode

    return encode("caws.trajectory/1", {**doc, "seq": seq, "stamp": time.time()})


class _Inputs:
    """The latest pose and goal decoding, without the planning core (the service plans in workers)."""

    def __init__(self) -> None:
        from bridge.model.messages import Inbox

        self.pose_inbox = Inbox("caws.pose/1", "state/pose")
        self.goal_inbox = Inbox("caws.goal/1", "goal")
        self.latest_pose: tuple[float, float, float] | None = None

    def on_pose(self, payload: bytes) -> None:
        msg = self.pose_inbox.decode(payload)
        if msg is not None:
            self.latest_pose = (msg["x"], msg["y"], msg["yaw"])


class Service:
    """The running service: scheduler, worker pool and answers (the dispatcher runs :meth:`run`)."""

    def __init__(self, config: WorkerConfig, limits: ServiceLimits, publish: Callable[[bytes], None]) -> None:
        self.config = config
        self.limits = limits
        self._publish = publish
        self._lock = threading.Lock()
        self.scheduler = Scheduler(limits.queue)
        self.inputs = _Inputs()
        self._ids = itertools.count(1)
        self._seq = itertools.count(1)
        self.counters: dict[str, int] = {"queries": 0, "goals": 0, "busy": 0, "deadline": 0, "bad_request": 0,
                                         "answered": 0, "worker_restarts": 0}
        self._spawn = spawn_worker
        self.workers = [spawn_worker(i, config) for i in range(limits.workers)]

    # ------------------------------------------------------------------ start-up

    def wait_ready(self, timeout: float = 300.0, stop: threading.Event | None = None) -> bool:
        """Block until every worker reported ready, or ``stop`` is set.

        Start-up (compiling stage functions, building tables) takes seconds to minutes: a SIGTERM in
        that time must end the service and its workers, not wait for them to become ready first.
        Returns False when ``stop`` ended the wait (the caller then shuts down), True when ready.

        :raises StackError: a worker failed to start (its reason), or none within ``timeout``.
        """
        end = time.monotonic() + timeout
        while not all(w.ready for w in self.workers):
            if stop is not None and stop.is_set():
                log.info("stop requested while %d of %d workers were still starting",
                         sum(not w.ready for w in self.workers), len(self.workers))
                return False
            if time.monotonic() > end:
                raise StackError(f"planner workers not ready within {timeout:g} s")
            self._poll(0.2, starting=True)
        return True

    # ------------------------------------------------------------------ inputs (zenoh threads)

    def _reply_doc(self, job: Job, doc: dict[str, Any]) -> None:
        """Answer a job exactly once (query reply, or goal publication unless superseded)."""
        with self._lock:
            if job.answered:
                return
            job.answered = True
            self.counters["answered"] += 1
        code = None if doc.get("ok") else doc.get("error", {}).get("code")
        if code in ("busy", "deadline", "bad_request"):
            with self._lock:
                self.counters[code] += 1
        if job.superseded:
            return
        try:
            assert job.answer is not None
            job.answer(doc)
        except Exception:  # a reply that cannot be sent (client gone) must not stop the service
            log.exception("could not answer %s %d", job.kind, job.id)

    def submit_query(self, payload: bytes | None, answer: Callable[[dict[str, Any]], None]) -> Job:
        """Decode and queue a query, or answer it at once (bad request, queue full)."""
        from bridge.model.trajectory import error_document

        now = time.monotonic()
        job = Job(next(self._ids), "query", now + self.limits.deadline_s, now, answer=answer)
        with self._lock:
            self.counters["queries"] += 1
        try:
            job.request = parse_plan_request(payload, self.limits)
        except RequestRejected as exc:
            log.info("query %d rejected: %s", job.id, exc)
            self._reply_doc(job, error_document(exc.code, str(exc)))
            return job
        job.deadline = now + job.request.deadline_s
        with self._lock:
            queued = self.scheduler.submit(job)
            waiting, planning = len(self.scheduler), sum(w.job is not None for w in self.workers)
        if not queued:
            self._reply_doc(job, error_document(
                "busy", f"planner busy: {waiting} requests waiting and {planning} being planned; retry later"))
        return job

    def submit_goal(self, payload: bytes) -> Job | None:
        """Decode a goal; it supersedes the waiting or running one (a goal before any pose waits for one)."""
        msg = self.inputs.goal_inbox.decode(payload)
        if msg is None:
            return None
        now = time.monotonic()
        job = Job(next(self._ids), "goal", now + self.limits.deadline_s, now, goal=msg,
                  answer=lambda doc: self._publish(_encode(doc, next(self._seq))))
        if self.inputs.latest_pose is None:
            # the pose wait comes before the deadline: :meth:`step` answers ``no_pose`` when it ends,
            # and a pose in time restarts the deadline from its arrival
            job.waits_for_pose = True
            job.deadline = now + self.limits.pose_wait_s + self.limits.deadline_s
            log.info("goal %d before any pose: waiting up to %.3g s for the first one on state/pose",
                     job.id, self.limits.pose_wait_s)
        with self._lock:
            self.counters["goals"] += 1
            old = self.scheduler.submit_goal(job)
            if old is not None:
                old.superseded = True
                old.answered = True
            for w in self.workers:
                if w.job is not None and w.job.kind == "goal" and not w.job.answered:
                    w.job.superseded = True
                    w.job.answered = True
                    w.cancel.value = w.job.id
        return job

    def _goal_pose_wait(self, now: float) -> tuple[bool, Job | None]:
        """(whether the waiting goal may start, the goal to answer ``no_pose``): a goal received before
        any pose is held until one arrives (its deadline then counts from the pose), or until
        ``pose_wait_s`` has passed. Call with the lock held."""
        goal = self.scheduler.goal
        if goal is None or not goal.waits_for_pose:
            return True, None
        if self.inputs.latest_pose is not None:
            goal.waits_for_pose = False
            goal.deadline = min(goal.deadline, now + self.limits.deadline_s)
            log.info("goal %d: first pose after %.2f s", goal.id, now - goal.received)
            return True, None
        if now - goal.received >= self.limits.pose_wait_s:
            self.scheduler.goal = None
            return False, goal
        return False, None

    # ------------------------------------------------------------------ the dispatcher

    def run(self, stop: threading.Event) -> None:
        """Dispatch, collect and enforce deadlines until ``stop`` is set; then answer what is left."""
        try:
            while not stop.is_set():
                self.step()
        finally:
            self.shutdown()

    def step(self, wait_s: float = 0.05) -> None:
        """One dispatcher round: expire, start, collect, police the running jobs."""
        from bridge.model.trajectory import error_document

        now = time.monotonic()
        with self._lock:
            expired = self.scheduler.expired(now, self.limits.min_start_s)
            goal_ready, no_pose = self._goal_pose_wait(now)
        for old in expired:
            self._reply_doc(old, self._deadline_doc(old, now, started=False))
        if no_pose is not None:
            self._reply_doc(no_pose, error_document(
                "no_pose", f"no pose received on state/pose within {self.limits.pose_wait_s:.3g} s of the goal: "
                           f"cannot plan to it (is the sim, or a localizer, running?)"))
        for w in self.workers:
            if not w.idle:
                continue
            with self._lock:
                job = self.scheduler.next(goals=goal_ready)
                if job is None:
                    break
                w.job, w.job_started = job, now
            try:
                self._start(w, job, now)
            except (OSError, ValueError) as exc:  # the worker's pipe broke: it died
                log.warning("worker %d (pid %s) unreachable: %s", w.index, w.pid, exc)
                self._reply_doc(job, error_document("internal_error", "planner worker died; retry"))
                self._restart(w)
        self._poll(wait_s)
        now = time.monotonic()
        for w in self.workers:
            job = w.job
            if job is None:
                continue
            if now >= job.deadline and not job.answered:
                self._reply_doc(job, self._deadline_doc(job, now, started=True))
            if now >= job.deadline or job.superseded:
                w.cancel.value = job.id
            if now >= job.deadline + self.limits.cancel_grace_s:
                log.warning("worker %d (pid %s) still planning %s %d %.1f s past its deadline: replacing it",
                            w.index, w.pid, job.kind, job.id, now - job.deadline)
                self._restart(w)

    def _start(self, w: Worker, job: Job, now: float) -> None:
        budget = max(job.deadline - now, 1e-3)
        if job.kind == "query":
            req = job.request
            assert req is not None
            w.send_job(job.id, req.start, req.goal, req.method, req.vehicle, budget)
        else:
            pose = self.inputs.latest_pose
            assert job.goal is not None and pose is not None
            w.send_job(job.id, pose, (job.goal["x"], job.goal["y"], job.goal["yaw"]), job.goal.get("method"), None,
                       budget)

    def _deadline_doc(self, job: Job, now: float, *, started: bool) -> dict[str, Any]:
        from bridge.model.trajectory import error_document

        total = job.deadline - job.received
        where = "while planning" if started else "while waiting for a worker"
        return error_document("deadline", f"no result within the deadline of {total:.3g} s ({where}, "
                                          f"{now - job.received:.2f} s after receipt); retry or allow more deadline_s")

    def _poll(self, timeout: float, starting: bool = False) -> None:
        """Collect worker messages (results, ready, failures); notice dead workers."""
        from multiprocessing.connection import wait

        from bridge.model.trajectory import error_document

        conns = {w.conn: w for w in self.workers}
        try:
            ready: list[object] = list(wait(list(conns), timeout=timeout))
        except OSError:
            ready = list(conns)
        for conn in ready:
            w = next(w for c, w in conns.items() if c is conn)
            try:
                msg = w.conn.recv()
            except (EOFError, OSError):
                job = w.job
                log.warning("planner worker %d (pid %s) died (exit code %s)", w.index, w.pid, w.process.exitcode)
                if starting:
                    raise StackError(f"planner worker {w.index} exited during start-up "
                                     f"(exit code {w.process.exitcode}); see its log above") from None
                if job is not None:
                    self._reply_doc(job, error_document("internal_error", "planner worker died while planning; retry"))
                self._restart(w)
                continue
            if msg[0] == "ready":
                w.ready = True
                log.info("planner worker %d ready (pid %s, %.1f s)", w.index, msg[1], msg[2])
            elif msg[0] == "failed":
                raise StackError(f"planner worker could not start: {msg[1]}")
            elif msg[0] == "done":
                _, job_id, doc = msg
                job = w.job
                if job is None or job.id != job_id:  # a late result of a job already given up
                    continue
                w.job = None
                w.jobs_done += 1
                now = time.monotonic()
                code = None if doc.get("ok") else doc.get("error", {}).get("code")
                if code in ("cancelled", "timeout") and now >= job.deadline - DEADLINE_SLACK_S:
                    # the worker gave up on the deadline (its cancel flag, or the search budget the
                    # deadline set) a moment before the service's own timer did: the requester is
                    # told the same thing either way
                    doc = self._deadline_doc(job, now, started=True)
                self._reply_doc(job, doc)
                rss = rss_bytes(w.pid or 0)
                if rss > self.limits.worker_rss_mb * 1024 * 1024:
                    log.warning("planner worker %d RSS %.0f MB exceeds %.0f MB: replacing it", w.index,
                                rss / 2**20, self.limits.worker_rss_mb)
                    self._restart(w)

    def _restart(self, w: Worker) -> None:
        """Kill a worker (our child, by PID) and start its replacement in the same slot."""
        w.kill()
        with self._lock:
            self.counters["worker_restarts"] += 1
        self.workers[w.index] = self._spawn(w.index, self.config)

    def shutdown(self) -> None:
        """Answer everything pending or running with ``unavailable`` and stop the workers."""
        from bridge.model.trajectory import error_document

        with self._lock:
            left = self.scheduler.drain()
        left += [w.job for w in self.workers if w.job is not None]
        for job in left:
            self._reply_doc(job, error_document("unavailable", "planner shutting down"))
        for w in self.workers:
            w.stop()
        log.info("stopped after %s", self.counters)


def serve(config: WorkerConfig, limits: ServiceLimits, keys: Keys, stop: threading.Event) -> None:
    """Start the workers, declare the interface on a session and work until ``stop`` is set."""
    from bridge.net.session import open_session
    from bridge.shell.node import declare_alive

    with open_session() as session:
        publisher = session.declare_publisher(keys.trajectory)
        service = Service(config, limits, publisher.put)
        try:
            ready = service.wait_ready(stop=stop)
        except BaseException:
            service.shutdown()
            raise
        if not ready:
            service.shutdown()
            return

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else None

            def answer(doc: dict[str, Any], query: zenoh.Query = query) -> None:
                try:
                    query.reply(keys.plan, _encode(doc, next(service._seq)))
                finally:
                    query.drop()

            try:
                service.submit_query(payload, answer)
            except Exception:  # never leave a query without its one reply
                log.exception("failed to take a query")
                from bridge.model.trajectory import error_document

                answer(error_document("internal_error", "the planner could not take this query"))

        def on_goal(sample: zenoh.Sample) -> None:
            try:
                service.submit_goal(sample.payload.to_bytes())
            except Exception:
                log.exception("failed to take a goal")

        def on_pose(sample: zenoh.Sample) -> None:
            service.inputs.on_pose(sample.payload.to_bytes())

        declared: list[_Declared] = [
            publisher,
            session.declare_queryable(keys.plan, on_query),
            session.declare_subscriber(keys.goal, on_goal),
            session.declare_subscriber(keys.pose, on_pose),
        ]
        token = declare_alive(session, keys, NODE)
        log.info("planner ready: %d workers, queue %d, default deadline %.3g s", limits.workers, limits.queue,
                 limits.deadline_s)
        try:
            service.run(stop)
        finally:
            token.undeclare()
            for d in declared:
                try:
                    d.undeclare()
                except Exception:  # pragma: no cover - already gone at session close
                    pass


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bridge.model.methods import DEFAULT_METHOD, NAMES
    from bridge.shell.node import add_common_arguments

    d = ServiceLimits()
    add_common_arguments(parser, can=False)
    parser.add_argument("--map", metavar="MAP.yaml", default=None, help="map (default: the shipped car park)")
    parser.add_argument("--method", choices=NAMES, default=DEFAULT_METHOD,
                        help=f"method when a request names none (default: {DEFAULT_METHOD})")
    parser.add_argument("--max-time", type=float, default=None, metavar="S", help="search time budget per plan")
    parser.add_argument("--workers", type=int, default=d.workers, help=f"planning processes (default {d.workers})")
    parser.add_argument("--queue", type=int, default=d.queue,
                        help=f"requests that may wait; more are answered 'busy' (default {d.queue})")
    parser.add_argument("--deadline", type=float, default=d.deadline_s, metavar="S",
                        help=f"default deadline per request and goal (default {d.deadline_s:g} s)")
    parser.add_argument("--pose-wait", type=float, default=d.pose_wait_s, metavar="S",
                        help="a goal before any pose waits this long for the first one, then is answered "
                             f"no_pose (default {d.pose_wait_s:g} s)")
    parser.add_argument("--cancel-grace", type=float, default=d.cancel_grace_s, metavar="S",
                        help="a worker still busy this long past a deadline is replaced "
                             f"(default {d.cancel_grace_s:g} s)")
    parser.add_argument("--worker-rss-mb", type=float, default=d.worker_rss_mb, metavar="MB",
                        help=f"an idle worker above this RSS is replaced (default {d.worker_rss_mb:g})")
    parser.add_argument("--nlp-cache", type=int, default=None, metavar="N",
                        help="NLPs cached per worker (default planner.ocp.NLP_CACHE_ENTRIES)")
    parser.add_argument("--nlp-cache-mb", type=float, default=None, metavar="MB",
                        help="estimated MB of NLPs cached per worker (default planner.ocp.NLP_CACHE_BYTES)")
    parser.add_argument("--map-memo", type=int, default=None, metavar="N",
                        help="entries of the map's memo per worker (default planner.cache.MAP_MEMO_ENTRIES)")


def _positive(value: float | None, flag: str) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{flag} must be a positive number, got {value!r}")


def run(args: argparse.Namespace) -> int:
    import logging as _logging

    from bridge.model.maps import load_map, parking_lot_map_path
    from bridge.model.vehicle import load_vehicle
    from bridge.shell.node import apply_common, stop_event

    keys = apply_common(args)
    stop = stop_event()
    for value, flag in ((args.max_time, "--max-time"), (args.nlp_cache_mb, "--nlp-cache-mb"),
                        (args.cancel_grace, "--cancel-grace"), (args.nlp_cache, "--nlp-cache"),
                        (args.map_memo, "--map-memo")):
        _positive(value, flag)
    limits = ServiceLimits(workers=args.workers, queue=args.queue, deadline_s=args.deadline,
                           cancel_grace_s=args.cancel_grace, worker_rss_mb=args.worker_rss_mb,
                           pose_wait_s=args.pose_wait)
    map_path = str(args.map or parking_lot_map_path())
    grid = load_map(map_path)  # bad input: one line here, before any worker starts
    vehicle = load_vehicle(args.vehicle)
    config = WorkerConfig(
        map_path=map_path, vehicle=args.vehicle or vehicle.name, method=args.method, max_time_s=args.max_time,
        nlp_cache_entries=args.nlp_cache,
        nlp_cache_bytes=int(args.nlp_cache_mb * 2**20) if args.nlp_cache_mb is not None else None,
        map_memo_entries=args.map_memo, log_level=_logging.getLogger().getEffectiveLevel(),
    )
    log.info("planner on %s with %s, default method %s", grid.source, vehicle.name, args.method)
    serve(config, limits, keys, stop)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m planner``."""
    from bridge.shell.node import node_main

    return node_main("planner", HELP, add_arguments, run, argv)
