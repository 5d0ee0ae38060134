"""Scheduling priority for the nodes that keep time (the VCU and the wheel-module sim).

Why: on a busy 2-core host a process start or a frame flood left the emulated wheel modules
unscheduled for up to ~216 ms, past the DBC's 10-cycle (200 ms) feedback timeout, and the VCU
stopped the robot for a fault that was the host's, not the wheels'. Lowering the nice value of
the two 50 Hz processes (all their threads: call this before any thread or zenoh session exists,
since Linux threads inherit it from the thread that creates them) keeps their cycles on time
without touching the thresholds that detect a real loss of feedback.

Needs CAP_SYS_NICE (root has it); without it the node says so once and runs at normal priority.
A nice value is fair-share weight, not real time: a node that spun would slow the host, not
freeze it (``--realtime`` of the VCU is the stronger, opt-in SCHED_FIFO).
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)

#: The nice value the VCU and sim ask for (the planner and follower stay at 0: their bursts of
#: work must not delay the cycles).
TIMEKEEPER_NICE = -10


def raise_priority(nice: int = TIMEKEEPER_NICE) -> bool:
    """Set the calling thread's nice value to ``nice`` (inherited by threads it creates later).

    Returns whether it took effect; never raises.
    """
    if not hasattr(os, "setpriority"):
        return False
    try:
        current = os.getpriority(os.PRIO_PROCESS, 0)
        if current <= nice:
            return True
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError as exc:
        log.info("running at normal priority (nice %d needs CAP_SYS_NICE: %s)", nice, exc.strerror or exc)
        return False
    log.info("nice %d: the cycle keeps time on a loaded host", nice)
    return True
