"""Planner worker processes: each plans one request at a time; the service keeps a pool of them.

Why processes: a plan is CPU-bound Python, NumPy and CasADi work (the GIL, and CasADi solvers that
are not re-entrant), so threads would not use the second core, and a solver call cannot be
interrupted from outside. A worker that does not stop after its deadline is killed (by PID: it is
the service's own child) and replaced. Workers start with the ``spawn`` method: the service holds
an open zenoh session, and zenoh sessions are not fork-safe.

Protocol over one duplex pipe per worker (pickled tuples):

* worker → service: ``("ready", pid, startup_s)`` once the map, the search tables and the stage
  functions are loaded; ``("done", job_id, document)`` per job; ``("failed", message)`` when it
  cannot start (then it exits).
* service → worker: ``("plan", job_id, start, goal, method, vehicle, budget_s)``; ``("exit",)``.

Cancellation: a shared integer (``cancel``) the service sets to the id of the job to give up; the
search polls it and the optimizer checks it between attempts, together with the job's own budget.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING, Protocol

from planner.scheduler import Job

if TYPE_CHECKING:
    from bridge.model.vehicle import Vehicle
    from planner.core import PlannerCore
    from planner.search import SearchParams

log = logging.getLogger(__name__)


class CancelFlag(Protocol):
    """The shared integer (``multiprocessing`` ``RawValue("q")``) naming the job to give up."""

    value: int


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker needs to set itself up (plain values: it crosses a process boundary)."""

    map_path: str
    vehicle: str
    method: str
    max_time_s: float | None = None  #: search time budget per plan (None: the search's default)
    nlp_cache_entries: int | None = None
    nlp_cache_bytes: int | None = None
    map_memo_entries: int | None = None
    map_memo_bytes: int | None = None
    log_level: int = logging.INFO
    warm_stages: bool = True  #: load/compile the NLP stage functions before "ready"


def worker_main(conn: Connection, cancel: CancelFlag, config: WorkerConfig) -> None:
    """Entry point of a worker process (``multiprocessing`` spawn target)."""
    import signal

    # Ctrl-C reaches the whole process group: the service answers what is pending and then tells
    # its workers to exit, so they must not die of the SIGINT first.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=config.log_level, format=f"%(levelname).1s planner-worker[{os.getpid()}]: %(message)s")
    parent = os.getppid()
    try:
        core, params = _setup(config)
    except Exception as exc:  # reported to the service, which exits with one line
        log.debug("worker set-up failed", exc_info=True)
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", os.getpid(), time.monotonic() - _T0))
    while True:
        if not conn.poll(1.0):
            if os.getppid() != parent:  # the service died without telling us: do not linger
                return
            continue
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg[0] == "exit":
            return
        if msg[0] != "plan":
            log.warning("unknown message %r", msg[0])
            continue
        _, job_id, start, goal, method, vehicle, budget_s = msg
        deadline = time.monotonic() + float(budget_s)

        def should_cancel(job_id: int = job_id, deadline: float = deadline) -> bool:
            return cancel.value == job_id or time.monotonic() > deadline

        search = params
        if budget_s < params.max_time_s:
            search = replace(params, max_time_s=max(float(budget_s), 1e-3))
        doc = core.plan_document(start, goal, method, vehicle, should_cancel=should_cancel, params=search)
        try:
            conn.send(("done", job_id, doc))
        except (BrokenPipeError, OSError):
            return


_T0 = time.monotonic()


def _setup(config: WorkerConfig) -> tuple[PlannerCore, SearchParams]:
    from bridge.model.maps import load_map
    from bridge.model.vehicle import load_vehicle
    from planner import cache, ocp
    from planner.core import PlannerCore
    from planner.search import SearchParams

    ocp.configure_cache(config.nlp_cache_entries, config.nlp_cache_bytes)
    grid = load_map(config.map_path)
    cache.map_memo(grid, config.map_memo_entries, config.map_memo_bytes)
    vehicle = load_vehicle(config.vehicle)
    params = SearchParams(max_time_s=config.max_time_s) if config.max_time_s is not None else SearchParams()
    core = PlannerCore(grid, vehicle, config.method, params)
    if config.warm_stages:
        _warm(vehicle)
    return core, params


def _warm(vehicle: Vehicle) -> None:
    """Stage functions of the variants every plan with obstacles uses (from the disk cache after
    the first process; compiled otherwise), so no request pays for them."""
    from bridge.model.methods import REGISTRY
    from planner.methods import optimizer_params
    from planner.optimizer import warmup

    for record in REGISTRY:
        if record.optimizer is None:  # the raw search path: nothing to compile
            continue
        try:
            variant = record.variant(vehicle)
        except Exception:  # e.g. S-AWS for a vehicle that cannot steer symmetrically
            continue
        warmup(variant, optimizer_params(record.name), obstacles=(True,))


# --------------------------------------------------------------------------- the service's side


@dataclass
class Worker:
    """The service's handle of one worker process."""

    index: int
    process: BaseProcess
    conn: Connection
    cancel: CancelFlag
    started: float  #: monotonic time of the spawn
    ready: bool = False
    job: Job | None = None  #: the job being planned (None: idle)
    job_started: float = 0.0
    jobs_done: int = 0

    @property
    def pid(self) -> int | None:
        return self.process.pid

    @property
    def idle(self) -> bool:
        return self.ready and self.job is None

    def send_job(self, job_id: int, start: Sequence[float], goal: Sequence[float], method: str | None,
                 vehicle: str | None, budget_s: float) -> None:
        self.cancel.value = 0
        self.conn.send(("plan", job_id, tuple(start), tuple(goal), method, vehicle, float(budget_s)))

    def kill(self) -> None:
        """SIGKILL this worker (our own child, by PID) and reap it."""
        try:
            if self.process.is_alive():
                self.process.kill()
            self.process.join(timeout=5.0)
        except (OSError, ValueError):  # pragma: no cover - already reaped
            pass
        try:
            self.conn.close()
        except OSError:  # pragma: no cover
            pass

    def stop(self, timeout: float = 3.0) -> None:
        """Ask the worker to exit; kill it if it does not within ``timeout``."""
        try:
            self.conn.send(("exit",))
        except (OSError, ValueError):
            pass
        self.process.join(timeout=timeout)
        self.kill()


def spawn_worker(index: int, config: WorkerConfig) -> Worker:
    """Start one worker process (spawn start method)."""
    ctx = mp.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe(duplex=True)
    cancel = ctx.RawValue("q", 0)
    proc = ctx.Process(target=worker_main, args=(child_conn, cancel, config), name=f"planner-worker-{index}",
                       daemon=True)
    proc.start()
    child_conn.close()
    return Worker(index, proc, parent_conn, cancel, time.monotonic())


def rss_bytes(pid: int) -> int:
    """Resident set size of a process from ``/proc/<pid>/status`` (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return 0
    return 0
