"""Closed-loop metrics of the paper's Table I and Table II, computed from a recorded run: two families.

Every run is scored twice, from the same :class:`RunRecord` and the same reference trajectory:

* the **project's** family (the fields of :class:`RunMetrics`), the definitions this project chose
  because they measure what each quantity is meant to measure;
* the **paper's** family (:attr:`RunMetrics.paper`, a :class:`PaperMetrics`), the definitions the
  paper's Table I was produced with, so that our numbers can stand beside the paper's.

The paper prints one formula only (λ) and it cannot have produced its table, so the paper family
follows the authors' code (``reference/authors-code.md`` §5, ``start_goal_analys_logs.py``):

==============  ==========================  ===============================  ============================  ==========
quantity        paper, as printed           authors' code                    project (RunMetrics)          paper col.
==============  ==========================  ===============================  ============================  ==========
Δ|d|, Δθ        "average tracking/heading   per reference point, the         per recorded sample, the      code (1)
                error", no formula          nearest recorded pose by xy;     reference at the same time
                                            mean ‖Δxy‖ and mean |wrap Δθ|    (lag counts as error)
λ               max_wheels v·cos(Δδ)        per sample, max over the front   the same form over *all*      code (2)
                                            two wheels of ‖v_w‖(1−cos 2Δδ);  wheels, samples while moving
                                            per-run mean and std
v, a, jerk      "Ave." v, a, jerk (m/s³)    per axis, mean |twist|, |Δv/Δt|  the same while moving, jerk   code (1)
                                            and |Δa| (jerk not /dt), all     divided by dt (true m/s³)
                                            samples incl. standstill
time to goal    "less time" (no column)     length of the recording: until   first time from which the     code (3)
                                            the follower is done, arrived    robot stays at the goal, at
                                            or not                           rest (None if never)
success (II)    "success rate"              IPOPT reported success           reached the goal, no          code (4)
                                                                             collision, no bus violation
==============  ==========================  ===============================  ============================  ==========

(1) the paper gives no formula; (2) the printed formula is a typo: a perfectly aligned wheel gives
λ = v ≈ 1 m/s, not the 0.008 of Table I, whereas the code's form is 0 for a perfect wheel; (3) the
authors record until the follower reports it is done, so the paper family's time is the time the
robot moves (start to the last sample above rest speed), reached or not; (4) computed per trial in
:mod:`sim.bench_report` (the trial has a trajectory from the optimizer).

Further details:

* **Front wheels** (the paper family's λ): the wheels at the vehicle's largest x (within 1 mm),
  i.e. the front axle: FL and FR on the paper's 4-wheel robots. A 6-wheel vehicle (FL, FR, ML,
  MR, RL, RR) is scored on its front axle too (FL, FR), which is what "the front two wheels" means
  there; a vehicle with one front wheel is scored on it. :attr:`PaperMetrics.front_wheels` names
  them.
* **δ_ref** is the direction the wheel's contact point must roll in for the recorded body twist,
  δ_real the measured steering angle; the factor 2 makes λ invariant to the 180° flip.
* **Jerk without dt**: |Δa| per sample depends on the record's sampling interval
  (:attr:`PaperMetrics.sample_period_s`; the authors' odometry rate is unknown): dividing it by
  that interval gives m/s³.
* **Time-indexed tracking** (project): the recorded pose at time t against the reference
  interpolated at t (held at its last knot after its end). The nearest-point form hides lag: a
  robot that runs late on the right path scores zero.
* **Slide ratio (physical)** (project family only): the largest lateral slip speed over all wheels
  (m/s), as the plant reports it (the kinematic plant's least-squares residual, or the contact
  slip the physics engine measures).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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


def slide_ratio_paper(
    vehicle: Vehicle, twist: np.ndarray, steer: np.ndarray, wheels: Sequence[int] | None = None
) -> np.ndarray:
    """(M,) λ per sample: max over ``wheels`` (default all: the project's λ; :func:`front_wheels`:
    the authors' code's) of ‖v_w‖(1 − cos 2(δ_real − δ_ref)) (see the module docstring)."""
    idx = np.arange(vehicle.n_wheels) if wheels is None else np.asarray(wheels, dtype=int)
    if twist.shape[0] == 0:
        return np.zeros(0)
    vx, vy, wz = (twist[:, i : i + 1] for i in range(3))
    vwx, vwy = wheel_velocity(vx, vy, wz, vehicle.positions[idx, 0], vehicle.positions[idx, 1])
    speed = np.hypot(vwx, vwy)
    delta_ref = np.arctan2(vwy, vwx)
    lam = speed * (1.0 - np.cos(2.0 * (steer[:, idx] - delta_ref)))
    return np.max(lam, axis=1)


#: m: wheels this close to the largest x are on the front axle
FRONT_AXLE_TOL_M = 1e-3


def front_wheels(vehicle: Vehicle) -> tuple[int, ...]:
    """Indices of the front axle's wheels: those at the largest x (see the module docstring)."""
    x = vehicle.positions[:, 0]
    return tuple(int(i) for i in np.flatnonzero(x >= x.max() - FRONT_AXLE_TOL_M))


@dataclass(frozen=True)
class PaperMetrics:
    """Table I row (one run) by the paper's definitions, as the authors' code computes them (see the
    module docstring's table)."""

    tracking_error_m: float  #: mean over reference points of the distance to the nearest recorded pose
    heading_error_rad: float  #: mean over reference points of |wrap Δθ| at that nearest pose
    max_tracking_error_m: float  #: the largest of those distances
    slide_ratio: float  #: mean over all samples of λ over the front wheels
    slide_ratio_std: float
    mean_abs_v: tuple[float, float, float]  #: vx, vy (m/s), wz (rad/s), every sample
    mean_abs_a: tuple[float, float, float]  #: |Δv/Δt|: m/s², m/s², rad/s²
    mean_abs_jerk: tuple[float, float, float]  #: |Δa| per sample (not divided by dt): m/s², m/s², rad/s²
    time_to_goal_s: float  #: s, from the first sample until the robot last moved (arrived or not)
    sample_period_s: float  #: s, median interval of the record (the jerk above depends on it)
    front_wheels: tuple[str, ...]  #: the wheels λ is taken over


@dataclass(frozen=True)
class RunMetrics:
    """Table I row (one run) plus the success verdict: the project's definitions, with the paper's
    in :attr:`paper` (``to_json`` nests it as a dict)."""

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
    paper: PaperMetrics | None = None  #: the same run by the paper's definitions

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def nearest_point_errors(pose: np.ndarray, pose_ref: np.ndarray, chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Per reference point: the distance to the nearest recorded pose by xy, and |wrap Δθ| there.

    The authors' tracking error (module docstring). Pure; ``chunk`` bounds the memory (reference
    points × samples distances at a time).
    """
    if len(pose_ref) == 0 or len(pose) == 0:
        return np.zeros(0), np.zeros(0)
    dist = np.empty(len(pose_ref))
    nearest = np.empty(len(pose_ref), dtype=int)
    for lo in range(0, len(pose_ref), chunk):
        ref = pose_ref[lo : lo + chunk]
        d = np.hypot(ref[:, None, 0] - pose[None, :, 0], ref[:, None, 1] - pose[None, :, 1])
        j = np.argmin(d, axis=1)
        nearest[lo : lo + chunk] = j
        dist[lo : lo + chunk] = d[np.arange(len(ref)), j]
    heading = np.abs(wrap_angle(pose[nearest, 2] - pose_ref[:, 2]))
    return dist, heading


def _triple(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def evaluate_paper(
    vehicle: Vehicle, record: RunRecord, pose_ref: np.ndarray, *, rest_speed: float = 0.05
) -> PaperMetrics:
    """The paper family of one run (module docstring): every sample of the record, standstill included."""
    t = np.asarray(record.t, dtype=float)
    pose_ref = np.asarray(pose_ref, dtype=float)
    dist, heading = nearest_point_errors(np.asarray(record.pose, dtype=float), pose_ref)
    tw = np.asarray(record.twist, dtype=float)
    mean_v = np.mean(np.abs(tw), axis=0) if len(tw) else np.zeros(3)
    mean_acc = mean_jerk = np.zeros(3)
    if len(t) >= 2:
        acc = np.diff(tw, axis=0) / np.diff(t)[:, None]
        mean_acc = np.mean(np.abs(acc), axis=0)
        if len(acc) >= 2:
            mean_jerk = np.mean(np.abs(np.diff(acc, axis=0)), axis=0)
    front = front_wheels(vehicle)
    lam = slide_ratio_paper(vehicle, tw, np.asarray(record.steer, dtype=float), front)
    moving: np.ndarray = np.flatnonzero(np.hypot(tw[:, 0], tw[:, 1]) + np.abs(tw[:, 2]) > rest_speed)
    motion_s = 0.0
    if moving.size:
        motion_s = float(t[min(int(moving[-1]) + 1, len(t) - 1)] - t[0])

    def mean_or_nan(a: np.ndarray) -> float:
        return float(np.mean(a)) if a.size else math.nan

    return PaperMetrics(
        tracking_error_m=mean_or_nan(dist),
        heading_error_rad=mean_or_nan(heading),
        max_tracking_error_m=float(np.max(dist)) if dist.size else math.nan,
        slide_ratio=mean_or_nan(lam),
        slide_ratio_std=float(np.std(lam)) if lam.size else math.nan,
        mean_abs_v=_triple(mean_v),
        mean_abs_a=_triple(mean_acc),
        mean_abs_jerk=_triple(mean_jerk),
        time_to_goal_s=motion_s,
        sample_period_s=float(np.median(np.diff(t))) if len(t) >= 2 else math.nan,
        front_wheels=tuple(vehicle.wheel_names[i] for i in front),
    )


def evaluate(
    vehicle: Vehicle,
    record: RunRecord,
    t_ref: np.ndarray,
    pose_ref: np.ndarray,
    goal: tuple[float, float, float],
    *,
    rest_speed: float = 0.05,
) -> RunMetrics:
    """Compute the metrics of one run against its reference trajectory and goal: the project's
    family, with the paper's in ``paper`` (``t_ref`` is not used there: the authors' errors are
    by nearest point)."""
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

    return RunMetrics(
        tracking_error_m=float(np.mean(pos_err)),
        heading_error_rad=float(np.mean(yaw_err)),
        max_tracking_error_m=float(np.max(pos_err)),
        slide_ratio=float(np.mean(lam)),
        slide_ratio_std=float(np.std(lam)),
        slip_speed_mean=float(np.mean(slip)),
        slip_speed_max=float(np.max(slip)) if slip.size else 0.0,
        mean_abs_v=_triple(np.mean(np.abs(tw), axis=0)),
        mean_abs_a=_triple(mean_acc),
        mean_abs_jerk=_triple(mean_jerk),
        time_to_goal_s=time_to_goal,
        final_position_error_m=float(dist_goal[-1]),
        final_heading_error_rad=float(yaw_goal[-1]),
        collided=collided,
        reached=reached,
        paper=evaluate_paper(vehicle, record, pose_ref, rest_speed=rest_speed),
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
