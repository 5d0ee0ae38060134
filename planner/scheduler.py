"""The planner service's pure side: request parsing, load limits and the deadline scheduler.

Nothing here reads a clock or touches zenoh or a process: time is passed in, so the service's
promises under load (one reply per query within its deadline, a bounded queue, earliest deadline
first, a newer goal superseding the waiting one) are testable without a running service.
:mod:`planner.service` is the shell that drives it; :mod:`planner.workers` plans the jobs.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from bridge.errors import ConfigError, MessageError

#: s, a request's default deadline: inside zenoh's default query timeout (10 s) with room for the
#: reply's way back on a loaded machine.
DEFAULT_DEADLINE_S = 8.0
#: s: a worker's "cancelled" / search "timeout" this close to a job's deadline is that deadline
#: (the worker's budget is computed when the job is sent, a little before the service's timer)
DEADLINE_SLACK_S = 0.25
#: s, the longest deadline a request may ask for (it must also raise its own query timeout).
MAX_DEADLINE_S = 120.0
#: bytes, the largest plan request accepted (a request is a few hundred bytes).
MAX_REQUEST_BYTES = 64 * 1024


@dataclass(frozen=True)
class ServiceLimits:
    """The service's load bounds (flags of ``caws planner``)."""

    workers: int = 2  #: planning processes (the machine's cores)
    queue: int = 16  #: requests that may wait for a worker; one more is answered ``busy``
    deadline_s: float = DEFAULT_DEADLINE_S  #: default deadline of a request or goal
    max_deadline_s: float = MAX_DEADLINE_S
    #: s after a deadline: a worker still planning the expired job is killed and replaced
    cancel_grace_s: float = 1.0
    #: s, a queued request with less time left than this is answered ``deadline`` instead of started
    min_start_s: float = 0.05
    #: s a goal received before any pose waits for the first one before it is answered ``no_pose``
    pose_wait_s: float = 5.0
    worker_rss_mb: float = 450.0  #: an idle worker above this RSS is replaced (a backstop for the caches)
    max_request_bytes: int = MAX_REQUEST_BYTES

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ConfigError(f"--workers must be at least 1, got {self.workers}")
        if self.queue < 0:
            raise ConfigError(f"--queue must be 0 or more, got {self.queue}")
        if not (math.isfinite(self.deadline_s) and 0.0 < self.deadline_s <= self.max_deadline_s):
            raise ConfigError(f"--deadline must be in (0, {self.max_deadline_s:g}] s, got {self.deadline_s!r}")
        if not (math.isfinite(self.pose_wait_s) and self.pose_wait_s >= 0.0):
            raise ConfigError(f"--pose-wait must be 0 or more seconds, got {self.pose_wait_s!r}")
        if not (math.isfinite(self.worker_rss_mb) and self.worker_rss_mb > 0.0):
            raise ConfigError(f"--worker-rss-mb must be a positive number, got {self.worker_rss_mb!r}")


class RequestRejected(Exception):
    """A request answered without planning: ``code`` and a message for the error document."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class PlanRequest:
    """A decoded, validated plan request."""

    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    method: str | None
    vehicle: str | None
    deadline_s: float


def parse_plan_request(payload: bytes | None, limits: ServiceLimits | None = None) -> PlanRequest:
    """A ``caws.plan_request/1`` payload → :class:`PlanRequest`.

    :raises RequestRejected: ``bad_request`` for anything that is not a valid request (empty, too
        large, not JSON, nested too deeply for the decoder, invalid fields, unknown vehicle preset,
        a ``deadline_s`` that is not a number in (0, max]).
    """
    from bridge.model.messages import decode
    from bridge.model.vehicle import preset_names

    lim = limits or ServiceLimits()
    if payload is None or len(payload) == 0:
        raise RequestRejected("bad_request", "empty query: send a caws.plan_request/1 document as the payload")
    if len(payload) > lim.max_request_bytes:
        raise RequestRejected("bad_request", f"plan request of {len(payload)} bytes exceeds {lim.max_request_bytes}")
    try:
        req = decode("caws.plan_request/1", payload)
    except MessageError as exc:
        raise RequestRejected("bad_request", f"bad plan request: {exc}") from None
    except RecursionError:
        raise RequestRejected("bad_request", "bad plan request: JSON nested too deeply") from None
    except Exception as exc:  # whatever the decoder trips over, the query gets an answer
        raise RequestRejected("bad_request", f"bad plan request: {type(exc).__name__}: {exc}") from None
    deadline = req.get("deadline_s", lim.deadline_s)
    if (isinstance(deadline, bool) or not isinstance(deadline, (int, float)) or not math.isfinite(deadline)
            or not 0.0 < deadline <= lim.max_deadline_s):
        raise RequestRejected("bad_request", f"bad plan request: deadline_s must be a number of seconds in "
                                             f"(0, {lim.max_deadline_s:g}], got {deadline!r}")
    vehicle = req.get("vehicle")
    if vehicle is not None and vehicle not in preset_names():  # presets only: a request must not name files
        raise RequestRejected("bad_request",
                              f"unknown vehicle preset {vehicle!r}; presets: {', '.join(preset_names())}")
    s, g = req["start"], req["goal"]
    return PlanRequest((float(s["x"]), float(s["y"]), float(s["yaw"])), (float(g["x"]), float(g["y"]), float(g["yaw"])),
                       req.get("method"), vehicle, float(deadline))


# --------------------------------------------------------------------------- the pure scheduler


@dataclass
class Job:
    """One request or goal on its way through the service."""

    id: int
    kind: str  #: "query" or "goal"
    deadline: float  #: monotonic s
    received: float  #: monotonic s
    request: PlanRequest | None = None  #: queries
    goal: dict[str, Any] | None = None  #: goals (the validated caws.goal/1 message)
    answer: Callable[[dict[str, Any]], None] | None = field(default=None, repr=False)
    answered: bool = False
    superseded: bool = False
    waits_for_pose: bool = False  #: a goal received before any pose (its deadline starts with the pose)


class Scheduler:
    """Bounded earliest-deadline-first queue of queries plus a one-slot goal (a newer goal replaces
    the waiting one). Pure: every method takes the time; not thread-safe (the service locks)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._heap: list[tuple[float, int, Job]] = []
        self.goal: Job | None = None

    def __len__(self) -> int:
        return len(self._heap)

    def submit(self, job: Job) -> bool:
        """Queue a query; False (nothing queued) when ``capacity`` are already waiting."""
        if len(self._heap) >= self.capacity:
            return False
        heapq.heappush(self._heap, (job.deadline, job.id, job))
        return True

    def submit_goal(self, job: Job) -> Job | None:
        """Hold the newest goal; returns the goal it superseded, if one was waiting."""
        old, self.goal = self.goal, job
        return old

    def expired(self, now: float, min_start_s: float = 0.0) -> list[Job]:
        """Remove and return the waiting jobs with less than ``min_start_s`` left before their deadline."""
        out = []
        while self._heap and self._heap[0][0] - now < min_start_s:
            out.append(heapq.heappop(self._heap)[2])
        if self.goal is not None and self.goal.deadline - now < min_start_s:
            out.append(self.goal)
            self.goal = None
        return out

    def next(self, goals: bool = True) -> Job | None:
        """The job to start now: the waiting goal first (it drives the robot), else the query with
        the earliest deadline. ``goals=False``: queries only (the goal cannot start yet: no pose)."""
        if goals and self.goal is not None:
            job, self.goal = self.goal, None
            return job
        if self._heap:
            return heapq.heappop(self._heap)[2]
        return None

    def drain(self) -> list[Job]:
        """Remove and return everything waiting (shutdown)."""
        out = [j for _, _, j in self._heap]
        self._heap.clear()
        if self.goal is not None:
            out.append(self.goal)
            self.goal = None
        return out
