"""Plant simulator of the C-AWS stack.

* :mod:`sim.plant` — the pure core: wheel modules (steering servo, drive, watchdog) on a rigid
  body, the CAN adapter of the wheel modules, and :class:`~sim.plant.SimCore` that the lockstep
  benchmark steps with a simulated clock.
* :mod:`sim.node` — the real-time shell (``python -m sim``, ``caws sim``): CAN bus, zenoh pose and
  reset, liveliness.
* :mod:`sim.metrics` — closed-loop metrics of a recorded run.

Nothing here is imported by ``bridge``, ``vcu`` or ``planner`` (DESIGN §2); the launcher starts
``python -m sim``.
"""
