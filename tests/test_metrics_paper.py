"""The paper family of metrics (the authors' code's definitions) against closed-form runs.

Each test pins one way the paper family differs from the project's, with a run whose answer is
known without running the code: nearest-point errors (no lag), front-wheel λ, jerk without dt,
standstill samples included.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bridge.model.kinematics import wheel_states
from bridge.model.vehicle import load_vehicle
from sim.metrics import RunRecord, evaluate, evaluate_paper, front_wheels, nearest_point_errors

V = load_vehicle("baggage_carrier")


def _record(t: np.ndarray, pose: np.ndarray, twist: np.ndarray, steer: np.ndarray | None = None,
            vehicle: object = V) -> RunRecord:
    m = len(t)
    if steer is None:
        steer = np.array([wheel_states(vehicle, *tw).steer for tw in twist])
    speed = np.array([wheel_states(vehicle, *tw).speed for tw in twist])
    n = steer.shape[1]
    return RunRecord(t, pose, twist, steer, speed, np.zeros((m, n)), np.zeros(m, dtype=bool))


def _straight(offset_y: float = 0.0, lag_s: float = 0.0, yaw: float = 0.0, rest_s: float = 0.0):
    """1 m/s along x for 5 s (then ``rest_s`` at rest), sampled every 10 ms; the reference a knot per 0.5 m."""
    dt = 0.01
    t = np.round(np.arange(0.0, 5.0 + lag_s + rest_s + dt / 2, dt), 9)
    x = np.clip(t - lag_s, 0.0, 5.0)
    v = np.where((t >= lag_s) & (t < 5.0 + lag_s), 1.0, 0.0)
    pose = np.column_stack([x, np.full_like(t, offset_y), np.full_like(t, yaw)])
    twist = np.column_stack([v, np.zeros_like(t), np.zeros_like(t)])
    t_ref = np.arange(0.0, 5.01, 0.5)
    pose_ref = np.column_stack([t_ref, np.zeros_like(t_ref), np.zeros_like(t_ref)])
    return t, pose, twist, t_ref, pose_ref


def test_nearest_point_error_is_the_lateral_offset_and_the_heading_offset() -> None:
    t, pose, twist, _, pose_ref = _straight(offset_y=0.3, yaw=0.1)
    p = evaluate_paper(V, _record(t, pose, twist), pose_ref)
    # every knot has a recorded pose right beside it, 0.3 m to the side, 0.1 rad off
    assert p.tracking_error_m == pytest.approx(0.3, abs=1e-9)
    assert p.max_tracking_error_m == pytest.approx(0.3, abs=1e-9)
    assert p.heading_error_rad == pytest.approx(0.1, abs=1e-9)


def test_nearest_point_error_ignores_lag_where_the_time_indexed_one_counts_it() -> None:
    # 0.5 s late on the right path: the authors' nearest-point error is 0, the project's 0.5 m while moving
    t, pose, twist, t_ref, pose_ref = _straight(lag_s=0.5)
    m = evaluate(V, _record(t, pose, twist), t_ref, pose_ref, (5.0, 0.0, 0.0))
    assert m.paper is not None
    assert m.paper.tracking_error_m == pytest.approx(0.0, abs=1e-9)
    assert m.max_tracking_error_m == pytest.approx(0.5, abs=0.011)


def test_heading_error_wraps_through_pi() -> None:
    pose = np.array([[0.0, 0.0, math.pi - 0.05]])
    pose_ref = np.array([[0.0, 0.0, -math.pi + 0.05]])
    dist, heading = nearest_point_errors(pose, pose_ref)
    assert dist[0] == 0.0 and heading[0] == pytest.approx(0.1)


def test_nearest_point_search_in_chunks_matches_one_block() -> None:
    rng = np.random.default_rng(4)
    pose = rng.normal(size=(300, 3))
    ref = rng.normal(size=(77, 3))
    a = nearest_point_errors(pose, ref)
    b = nearest_point_errors(pose, ref, chunk=10)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    brute = [min(math.hypot(r[0] - q[0], r[1] - q[1]) for q in pose) for r in ref]
    assert np.allclose(a[0], brute)


def test_jerk_without_dt_is_the_project_jerk_times_dt() -> None:
    # v = t²/2: forward differences give a = t + dt/2 exactly, so |Δa| = dt and Δa/dt = 1
    for dt in (0.02, 0.005):
        t = np.arange(0.0, 2.0 + dt / 2, dt)
        twist = np.column_stack([0.5 * t**2, np.zeros_like(t), np.zeros_like(t)])
        pose = np.column_stack([t**3 / 6, np.zeros_like(t), np.zeros_like(t)])
        m = evaluate(V, _record(t, pose, twist), t, pose, (100.0, 0.0, 0.0))
        assert m.paper is not None
        assert m.mean_abs_jerk[0] == pytest.approx(1.0, rel=1e-6)
        assert m.paper.mean_abs_jerk[0] == pytest.approx(dt, rel=1e-6)
        assert m.paper.mean_abs_jerk[0] == pytest.approx(m.mean_abs_jerk[0] * dt, rel=1e-6)
        assert m.paper.sample_period_s == pytest.approx(dt)
        assert m.paper.mean_abs_a[0] == pytest.approx(1.0, rel=1e-6)  # mean of t_k + dt/2, t_k in [0, 2 − dt]


def test_front_wheel_slide_ratio_ignores_a_rear_wheel_error() -> None:
    assert [V.wheel_names[i] for i in front_wheels(V)] == ["FL", "FR"]
    twist = np.array([[1.0, 0.0, 0.0]] * 3)
    t = np.array([0.0, 0.1, 0.2])
    pose = np.column_stack([t, np.zeros(3), np.zeros(3)])
    steer = np.zeros((3, 4))
    rl = V.wheel_names.index("RL")
    steer[:, rl] = math.radians(10)
    m = evaluate(V, _record(t, pose, twist, steer), t, pose, (100.0, 0.0, 0.0))
    assert m.paper is not None and m.paper.front_wheels == ("FL", "FR")
    # the project's λ (all wheels) sees the rear wheel: 1 m/s × (1 − cos 20°); the paper's does not
    assert m.slide_ratio == pytest.approx(1 - math.cos(math.radians(20)))
    assert m.paper.slide_ratio == 0.0 and m.paper.slide_ratio_std == 0.0
    # the same error on a front wheel counts in both
    steer[:, rl] = 0.0
    steer[:, V.wheel_names.index("FR")] = math.radians(10)
    m = evaluate(V, _record(t, pose, twist, steer), t, pose, (100.0, 0.0, 0.0))
    assert m.paper is not None
    assert m.paper.slide_ratio == pytest.approx(1 - math.cos(math.radians(20)))
    assert m.paper.slide_ratio == pytest.approx(m.slide_ratio)


def test_a_six_wheeler_is_scored_on_its_front_axle(tmp_path: Path) -> None:
    from tests.helpers.six_wheels import write_six_wheeler

    _, path = write_six_wheeler(tmp_path)
    six = load_vehicle(str(path))
    assert [six.wheel_names[i] for i in front_wheels(six)] == ["FL", "FR"]
    twist = np.array([[1.0, 0.0, 0.0]] * 2)
    steer = np.zeros((2, 6))
    steer[:, six.wheel_names.index("ML")] = math.radians(30)  # a middle wheel error: not a front wheel
    t = np.array([0.0, 0.1])
    pose = np.column_stack([t, np.zeros(2), np.zeros(2)])
    p = evaluate_paper(six, _record(t, pose, twist, steer, vehicle=six), pose)
    assert p.slide_ratio == 0.0 and p.front_wheels == ("FL", "FR")


def test_standstill_counts_in_the_paper_means_and_the_time_is_the_motion() -> None:
    # 5 s at 1 m/s, then 5 s at rest on the goal
    t, pose, twist, t_ref, pose_ref = _straight(rest_s=5.0)
    m = evaluate(V, _record(t, pose, twist), t_ref, pose_ref, (5.0, 0.0, 0.0))
    assert m.paper is not None and m.reached
    assert m.mean_abs_v[0] == pytest.approx(1.0, abs=0.01)  # project: while moving
    assert m.paper.mean_abs_v[0] == pytest.approx(500 / 1001, abs=1e-9)  # paper: 500 of 1001 samples move
    assert m.paper.time_to_goal_s == pytest.approx(5.0, abs=1e-9)  # came to rest at t = 5 s
    assert m.time_to_goal_s == pytest.approx(5.0, abs=1e-9)  # at the goal and at rest from t = 5 s


def test_time_to_goal_of_the_paper_family_does_not_need_the_goal() -> None:
    # stops 2 m short: the project says never arrived, the paper family still times the motion
    t, pose, twist, t_ref, pose_ref = _straight(rest_s=1.0)
    m = evaluate(V, _record(t, pose, twist), t_ref, pose_ref, (7.0, 0.0, 0.0))
    assert m.paper is not None
    assert m.time_to_goal_s is None and not m.reached
    assert m.paper.time_to_goal_s == pytest.approx(5.0, abs=1e-9)


def test_to_json_nests_the_paper_family_and_keeps_the_project_fields() -> None:
    t, pose, twist, t_ref, pose_ref = _straight(offset_y=0.2, rest_s=1.0)
    m = evaluate(V, _record(t, pose, twist), t_ref, pose_ref, (5.0, 0.2, 0.0))
    doc = json.loads(json.dumps(m.to_json()))
    for key in ("tracking_error_m", "heading_error_rad", "slide_ratio", "slide_ratio_std", "slip_speed_max",
                "mean_abs_v", "mean_abs_a", "mean_abs_jerk", "time_to_goal_s", "collided", "reached"):
        assert key in doc, key
    assert doc["paper"]["tracking_error_m"] == pytest.approx(0.2, abs=1e-9)
    assert doc["paper"]["front_wheels"] == ["FL", "FR"]
    assert len(doc["paper"]["mean_abs_jerk"]) == 3
