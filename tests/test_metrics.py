"""Closed-loop metrics against closed-form runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.model.kinematics import wheel_states
from bridge.model.vehicle import load_vehicle
from sim.metrics import RunRecord, evaluate, reference_at, slide_ratio_paper, summarize

V = load_vehicle("baggage_carrier")


def _record(t: np.ndarray, pose: np.ndarray, twist: np.ndarray, steer: np.ndarray | None = None) -> RunRecord:
    m = len(t)
    if steer is None:
        steer = np.array([wheel_states(V, *tw).steer for tw in twist])
    speed = np.array([wheel_states(V, *tw).speed for tw in twist])
    return RunRecord(t, pose, twist, steer, speed, np.zeros((m, 4)), np.zeros(m, dtype=bool))


def test_reference_interpolation_unwraps_and_holds() -> None:
    t_ref = np.array([0.0, 1.0])
    pose_ref = np.array([[0.0, 0.0, 3.0], [1.0, 0.0, -3.0]])  # +0.283 rad through ±π
    r = reference_at(t_ref, pose_ref, np.array([0.5, 2.0]))
    assert r[0, 0] == pytest.approx(0.5)
    assert math.cos(r[0, 2]) == pytest.approx(math.cos(3.0 + (2 * math.pi - 6.0) / 2))
    assert r[1, 0] == pytest.approx(1.0)


def test_constant_lag_gives_that_tracking_error_and_linear_accel() -> None:
    # reference: 1 m/s along x; robot: the same, 0.2 s late -> 0.2 m error while moving
    t = np.linspace(0.0, 10.0, 1001)
    t_ref = np.array([0.0, 5.0])
    pose_ref = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    x = np.clip(t - 0.2, 0.0, 5.0)
    v = np.where((t > 0.2) & (t < 5.2), 1.0, 0.0)
    pose = np.column_stack([x, np.zeros_like(t), np.zeros_like(t)])
    twist = np.column_stack([v, np.zeros_like(t), np.zeros_like(t)])
    m = evaluate(V, _record(t, pose, twist), t_ref, pose_ref, (5.0, 0.0, 0.0))
    assert m.max_tracking_error_m == pytest.approx(0.2, abs=0.011)
    assert m.reached and m.time_to_goal_s == pytest.approx(5.1, abs=0.11)  # within 0.1 m of the goal at rest
    assert m.heading_error_rad == 0.0
    assert m.mean_abs_v[0] > 0.9


def test_jerk_is_divided_by_dt() -> None:
    # v = t^2 / 2 -> a = t, jerk = 1 everywhere: independent of the sampling interval
    for n in (101, 1001):
        t = np.linspace(0.0, 2.0, n)
        twist = np.column_stack([0.5 * t**2, np.zeros_like(t), np.zeros_like(t)])
        pose = np.column_stack([t**3 / 6, np.zeros_like(t), np.zeros_like(t)])
        m = evaluate(V, _record(t, pose, twist), t, pose, (100.0, 0.0, 0.0))
        assert m.mean_abs_jerk[0] == pytest.approx(1.0, rel=1e-6)
        assert m.mean_abs_a[0] == pytest.approx(1.0, rel=0.02)
        assert not m.reached and m.time_to_goal_s is None


def test_slide_ratio_zero_for_ideal_wheels_flip_invariant_and_positive_for_misaligned() -> None:
    twist = np.array([[1.0, 0.2, 0.1], [-1.0, 0.0, 0.0]])
    ideal = np.array([wheel_states(V, *tw).steer for tw in twist])
    assert np.allclose(slide_ratio_paper(V, twist, ideal), 0.0, atol=1e-12)
    assert np.allclose(slide_ratio_paper(V, twist, ideal + math.pi), 0.0, atol=1e-12)
    off = ideal + math.radians(10)
    lam = slide_ratio_paper(V, twist, off)
    assert np.all(lam > 0)
    # closed form for the straight reverse: speed 1, Δδ = 10° → 1 − cos 20°
    assert lam[1] == pytest.approx(1 - math.cos(math.radians(20)))


def test_summarize() -> None:
    s = summarize([1.0, 2.0, 3.0])
    assert s["mean"] == 2.0 and s["p50"] == 2.0 and s["n"] == 3
    assert math.isnan(summarize([])["mean"])
