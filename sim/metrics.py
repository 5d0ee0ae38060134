"""Closed-loop metrics of the paper's Table I and Table II, computed from a recorded run.

Definitions (and where they depart from the authors' code, ``reference/authors-code.md`` §5):

* **Tracking error Δ|d|** and **heading error Δθ** are indexed by *time*: the recorded pose at
  time t against the reference trajectory interpolated at the same t (held at its last knot after
  its end), not against the nearest reference point (which hides lag).
* **Slide ratio λ (paper)**: per sample, ``max_w ‖v_w‖·(1 − cos 2(δ_real − δ_ref))`` over *all*
  wheels, where δ_ref is the direction the wheel's contact point must roll in for the recorded body
  twist and δ_real the measured steering angle. The factor 2 makes it invariant to the 180° flip.
  (The printed formula ``max v·cos(Δδ)`` would be ≈ v for a perfect wheel, which cannot give the
  reported 0.008; the authors' code uses the form above, on the front wheels only.)
* **Slide ratio (physical)**: the largest lateral slip speed over all wheels (m/s): the residual
  of the least-squares body twist across each wheel's rolling direction.
* **Mean |v|, |a|, |jerk|** per body axis (x, y, yaw) over the motion (from the start until the
  goal is reached), with a and jerk as finite differences *divided by dt* (the authors' code
  forgot the second division, so its "m/s³" column is not a jerk).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from bridge.model.kinematics import wheel_velocity
from bridge.model.se2 import wrap_angle
from bridge.model.vehicle import Vehicle

#: Goal tolerances of a successful run (issue 6: within 0.1 m and 0.05 rad).
GOAL_TOL_M = 0.1
GOAL_TOL_RAD = 0.05


@dataclass(frozen=True)
class RunRecord:
    """What a closed-loop run recorded, sampled at times ``t`` (s, from the trajectory start)."""

    t: np.ndarray  #: (M,)
    pose: np.ndarray  #: (M, 3) world x, y (m), yaw (rad)
    twist: np.ndarray  #: (M, 3) measured body twist vx, vy (m/s), wz (rad/s)
    steer: np.ndarray  #: (M, N) measured wheel steering angles (rad)
    speed: np.ndarray  #: (M, N) measured wheel contact speeds (m/s, signed)
    lateral_slip: np.ndarray  #: (M, N) lateral slip speed per wheel (m/s)
    collision: np.ndarray  #: (M,) bool, footprint hit an occupied cell


def reference_at(t_ref: np.ndarray, pose_ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Reference poses at times ``t`` by linear interpolation (yaw unwrapped), held after the end."""
    yaw = np.unwrap(pose_ref[:, 2])
    tc = np.clip(t, t_ref[0], t_ref[-1])
    return np.column_stack(
        [np.interp(tc, t_ref, pose_ref[:, 0]), np.interp(tc, t_ref, pose_ref[:, 1]), np.interp(tc, t_ref, yaw)]
    )


def slide_ratio_paper(vehicle: Vehicle, twist: np.ndarray, steer: np.ndarray) -> np.ndarray:
    """(M,) the paper's λ per sample (see the module docstring)."""
    vx, vy, wz = (twist[:, i : i + 1] for i in range(3))
    vwx, vwy = wheel_velocity(vx, vy, wz, vehicle.positions[:, 0], vehicle.positions[:, 1])
    speed = np.hypot(vwx, vwy)
    delta_ref = np.arctan2(vwy, vwx)
    lam = speed * (1.0 - np.cos(2.0 * (steer - delta_ref)))
    return np.max(lam, axis=1)


@dataclass(frozen=True)
class RunMetrics:
    """Table I row (one run) plus the success verdict."""

    tracking_error_m: float  #: mean Δ|d| over time
    heading_error_rad: float  #: mean |Δθ| over time
    max_tracking_error_m: float
    slide_ratio: float  #: mean over samples of the paper's λ
    slide_ratio_std: float
    slip_speed_mean: float  #: m/s, mean over samples of the largest lateral slip speed
    slip_speed_max: float  #: m/s
    mean_abs_v: tuple[float, float, float]  #: vx, vy (m/s), wz (rad/s)
    mean_abs_a: tuple[float, float, float]  #: m/s², m/s², rad/s²
    mean_abs_jerk: tuple[float, float, float]  #: m/s³, m/s³, rad/s³
    time_to_goal_s: float | None  #: first time within the goal tolerance and at rest, None if never
    final_position_error_m: float
    final_heading_error_rad: float
    collided: bool
    reached: bool

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def evaluate(
    vehicle: Vehicle,
    record: RunRecord,
    t_ref: np.ndarray,
    pose_ref: np.ndarray,
    goal: tuple[float, float, float],
    *,
    rest_speed: float = 0.05,
) -> RunMetrics:
    """Compute the metrics of one run against its reference trajectory and goal."""
    t = np.asarray(record.t, dtype=float)
    ref = reference_at(t_ref, pose_ref, t)
    pos_err = np.hypot(record.pose[:, 0] - ref[:, 0], record.pose[:, 1] - ref[:, 1])
    yaw_err = np.abs(wrap_angle(record.pose[:, 2] - ref[:, 2]))
    gx, gy, gyaw = goal
    dist_goal = np.hypot(record.pose[:, 0] - gx, record.pose[:, 1] - gy)
    yaw_goal = np.abs(wrap_angle(record.pose[:, 2] - gyaw))
    moving = np.hypot(record.twist[:, 0], record.twist[:, 1]) + np.abs(record.twist[:, 2])
    at_goal = (dist_goal <= GOAL_TOL_M) & (yaw_goal <= GOAL_TOL_RAD) & (moving <= rest_speed)
    # arrival: the first sample from which the robot stays at the goal until the end
    time_to_goal = None
    if at_goal[-1]:
        idx = len(at_goal) - 1
        while idx > 0 and at_goal[idx - 1]:
            idx -= 1
        time_to_goal = float(t[idx] - t[0])
    end = len(t) if time_to_goal is None else max(int(np.searchsorted(t, t[0] + time_to_goal)) + 1, 2)
    tw = record.twist[:end]
    tt = t[:end]
    mean_acc = mean_jerk = np.zeros(3)
    if len(tt) >= 3:
        acc = np.diff(tw, axis=0) / np.diff(tt)[:, None]
        t_acc = 0.5 * (tt[1:] + tt[:-1])
        jerk = np.diff(acc, axis=0) / np.diff(t_acc)[:, None]
        mean_acc, mean_jerk = np.mean(np.abs(acc), axis=0), np.mean(np.abs(jerk), axis=0)
    lam = slide_ratio_paper(vehicle, record.twist[:end], record.steer[:end])
    slip = np.max(np.abs(record.lateral_slip[:end]), axis=1) if record.lateral_slip.size else np.zeros(end)
    collided = bool(np.any(record.collision))
    reached = time_to_goal is not None and not collided

    def triple(a: np.ndarray) -> tuple[float, float, float]:
        return (float(a[0]), float(a[1]), float(a[2]))

    return RunMetrics(
        tracking_error_m=float(np.mean(pos_err)),
        heading_error_rad=float(np.mean(yaw_err)),
        max_tracking_error_m=float(np.max(pos_err)),
        slide_ratio=float(np.mean(lam)),
        slide_ratio_std=float(np.std(lam)),
        slip_speed_mean=float(np.mean(slip)),
        slip_speed_max=float(np.max(slip)) if slip.size else 0.0,
        mean_abs_v=triple(np.mean(np.abs(tw), axis=0)),
        mean_abs_a=triple(mean_acc),
        mean_abs_jerk=triple(mean_jerk),
        time_to_goal_s=time_to_goal,
        final_position_error_m=float(dist_goal[-1]),
        final_heading_error_rad=float(yaw_goal[-1]),
        collided=collided,
        reached=reached,
    )


def summarize(values: list[float]) -> dict[str, float]:
    """mean, std, p50, p95 of a list (NaN when empty)."""
    if not values:
        return {"mean": math.nan, "std": math.nan, "p50": math.nan, "p95": math.nan, "n": 0}
    a = np.asarray(values, dtype=float)
    return {
        "mean": float(np.mean(a)), "std": float(np.std(a)),
        "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)), "n": int(a.size),
    }
