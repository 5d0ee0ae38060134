"""VCU emulator: body twist → per-wheel steer/speed on CAN, within every limit of the vehicle file.

Modules: :mod:`vcu.stages` (the limiting pipeline, one pure function per stage), :mod:`vcu.core`
(:class:`~vcu.core.VcuCore`, the deterministic cycle, and the entry point ``caws.cores: vcu``) with
:mod:`vcu.interface` (inputs, outputs, modes and status names from the DBC), :mod:`vcu.config`
(tunables, the cycle from the DBC), :mod:`vcu.supervisor` (E-stop, faults, mode) and
:mod:`vcu.transmit` (sent-frame reference, encoding); :mod:`vcu.node` (the real-time shell: zenoh,
CAN, clock), :mod:`vcu.command` (``caws vcu``); ``python -m vcu`` runs the node.

Decisions (why, not just what):

* **Limits on raw DBC values.** Every limit is applied to the integers the frame carries (0.01°,
  0.001 m/s), from the last frame that was *actually sent*, with ``dt = min(t − t_sent, period)``.
  So each frame is within the angle, rate, speed and acceleration limits relative to the frame
  before it on the bus — per frame (``limit × period``) and per elapsed time — and rounding cannot
  push one over. A frame that failed to send is rolled back (values and COUNTER): the receiver
  sees the next frame as the direct successor of the last one it got, in sequence.
* **Acceleration: one common fraction for all wheels**, so the twist keeps its shape while
  speeding up or ramping down (timeout, E-stop): the robot stops along its current arc. The wheel
  with the largest change sets the pace (:func:`vcu.stages.limit_accel`).
* **Steering angles never wrap** (servos have stops); the flip picks the linearly nearer angle,
  and a wheel of range ≥ 180° stays at its limit until the wanted line is 10° past it
  (:data:`bridge.model.kinematics.FLIP_HYSTERESIS`): a ±90° crab whose line grazes 90° must not
  swing every wheel round while the robot stands.
* **Command validation**: non-finite, or beyond twice a vehicle limit (|v|, |wz|, any wheel's
  contact speed) → rejected, ``FAULT_CMD_INVALID`` until the next valid twist, the last good one
  kept (its age keeps growing, so a stream of garbage times out). Up to twice the limits a twist is
  a saturating wish: scaled down, LIMIT flagged.
* **Modes**: ESTOP > FAULT > INIT > TIMEOUT > ACTIVE; in all but ACTIVE the wheels ramp to 0 at the
  acceleration limit and the steering is held. ``INIT`` means "no usable command": at start-up,
  and again after an E-stop clear or a recovered fault — only a twist *received after* that
  moment is obeyed (a commander that died meanwhile must not be resumed; the DBC: "the VCU then
  waits for a fresh command"). In INIT the set-point angle slews (rate-limited) to the measured
  angle when feedback is valid, so the first ACTIVE frame starts where the wheels are.
  ``ENABLE`` is 1 while ACTIVE or while a ramp to standstill is still under way, else 0.
* **E-stop**: latched from zenoh (``caws.estop/1``, ``engage``) or CAN (``ESTOP.REQUEST``); requests
  from both are applied in receive order. A CAN ENGAGE is honoured even with a bad COUNTER (a
  replayed stop can only stop the robot); a CAN CLEAR only in sequence on a live ESTOP stream
  (good COUNTER and a previous valid ESTOP frame within 1 s), because a lone replayed CLEAR after
  silence would pass the counter check (the first frame after a timeout resynchronises); a sender
  repeats its request every 100 ms (DBC), so its second CLEAR clears. A bad CRC drops the frame.
* **Feedback**: CRC / COUNTER errors in WHEEL_FB raise ``FAULT_FB_CRC`` / ``FAULT_FB_COUNTER``
  (events, reported in the next VCU_STATUS) and are counted; they alone do not stop the vehicle —
  the frame is dropped and the next one replaces it. Losing feedback that had been seen (stale
  after 10 cycles, or the counter hysteresis of :meth:`~bridge.can.codec.FrameReceiver.valid`), or
  a module reporting STEER_FAULT / DRIVE_FAULT, is safety-relevant: a wheel that can no longer be
  observed, or says it cannot steer or drive, must not be driven → MODE FAULT (ramp to 0, hold
  steering), cleared when feedback is healthy again, then INIT until a fresh twist. A wheel never
  heard from does not block operation (VCU alone, sim still starting); ``--no-feedback`` makes
  feedback purely informational.
* **Send errors** are counted, flagged (``FAULT_CAN_TX``) and retried next cycle; a frame is never
  resent late, the next cycle's frame supersedes it.
* **Event-triggered wheel frames (``--event-frames``, off by default).** With the fixed 20 ms cycle
  a new twist waits up to one period for its first frame (measured p99 ≈ 21 ms). With the option, a
  *changed* twist (a republished identical one does not count) triggers one extra set of WHEEL_CMD
  frames at once: at most one sent set per cycle, only if a set-point changes (right after a
  cyclic frame less than one raw unit may be allowed; the step is retried 1 ms later, twice at
  most), VCU_STATUS stays cyclic and the cyclic schedule is not re-phased. Every limit still holds
  — it is measured from the last frame with the real elapsed time — but the frames are then no
  longer on the fixed cycle DESIGN §5 promises wheel modules (a module that paces itself by frame
  arrival would mis-time), hence opt-in. Bus load: +4 frames per changed twist (≤ 10 Hz from a
  follower).
* **``--realtime [PRIO]``** (opt-in): SCHED_FIFO for the cycle thread only; on a loaded host it cuts
  the cycle jitter from the fair scheduler's milliseconds to well under one.
* **Yaw rate**: the twist is scaled (shape kept) to the vehicle's yaw-rate limit; CAN has no
  yaw-rate flag, so it is reported on ``LIMIT_WHEEL_SPEED`` (zenoh status: ``yaw_rate``). S-AWS's
  dropped vy is reported on ``LIMIT_STEER_ANGLE`` (zenoh: ``vy_dropped``).
"""
