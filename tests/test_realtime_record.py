"""The real-time runner pairs each pose with its own step's wheel feedback (by sender stamp).

The sim sends a step's WHEEL_FB frames and then its pose over two zenoh sessions; the pose often
arrives first. Scored with the angles present at *arrival*, each pose saw the previous step's
steering (20 ms stale) and the demo's slide ratio came out ~90× the lockstep figure. These tests
feed poses and frames in that overtaking order and check the record holds each step's own angles.
"""

from __future__ import annotations

from sim.realtime import _paired_wheels


def _pose(stamp: float, steer: list[float]) -> dict[str, object]:
    return {"stamp": stamp, "_steer": list(steer), "_speed": [0.0] * len(steer)}


def test_a_pose_that_overtakes_its_frames_gets_its_own_steps_angles() -> None:
    # step k at t = 0.02 k: frames stamped t (sent first), pose stamped t + 1e-5 (sent after);
    # the arrival snapshot (what on_pose stored) holds step k-1's angles
    poses = [_pose(0.02 * k + 1e-5, [0.1 * (k - 1)] * 2) for k in range(1, 6)]
    feedback = [(0.02 * k, i, 0.1 * k, 1.0 + k) for k in range(1, 6) for i in range(2)]
    out = _paired_wheels(poses, feedback)
    for k, p in zip(range(1, 6), out, strict=True):
        assert p["_steer"] == [0.1 * k, 0.1 * k]
        assert p["_speed"] == [1.0 + k, 1.0 + k]
    assert poses[0]["_steer"] == [0.0, 0.0]  # the inputs are not modified


def test_frames_sent_after_a_pose_are_not_used_and_a_wheel_without_frames_keeps_its_snapshot() -> None:
    poses = [_pose(1.0, [0.5, 0.7])]
    feedback = [(0.99, 0, 0.2, 1.0), (1.01, 0, 0.9, 2.0)]  # wheel 1 sent nothing yet
    (p,) = _paired_wheels(poses, feedback)
    assert p["_steer"] == [0.2, 0.7] and p["_speed"] == [1.0, 0.0]
