"""Plant simulator of the C-AWS stack.

* the pure core: :mod:`sim.plant` (wheel modules' physics on a rigid body), :mod:`sim.actuators`
  (set-points and the closed-form servo/drive response), :mod:`sim.collision` (footprint against
  the map), :mod:`sim.wheel_can` (the wheel modules' CAN side), :mod:`sim.core`
  (:class:`~sim.core.SimCore`: both on a fixed clock, what the lockstep runner steps with a
  simulated clock) and :mod:`sim.params` (the tunables);
* :mod:`sim.node` — the real-time shell (``python -m sim``, ``caws sim``): CAN bus, zenoh pose and
  reset, liveliness.
* :mod:`sim.metrics` — closed-loop metrics of a recorded run.

Nothing here is imported by ``bridge``, ``vcu`` or ``planner`` (DESIGN §2); the launcher starts
``python -m sim``.
"""
