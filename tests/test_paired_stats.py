"""Paired statistics (sim.paired_stats) on data whose answer is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.paired_stats import (
    MetricSpec,
    bootstrap_mean_ci,
    compare,
    metric_value,
    paired_table,
    paired_values,
    verdict,
)


def test_all_wins_give_an_interval_on_our_side_and_holds() -> None:
    base = np.linspace(1.0, 2.0, 20)
    ours = base - np.linspace(0.1, 0.3, 20)  # better (lower) on every pair, by 0.1 to 0.3
    s = compare(ours, base, "lower")
    assert (s.n, s.wins, s.losses, s.ties) == (20, 20, 0, 0)
    assert s.mean_diff == pytest.approx(-0.2)
    # the mean of resampled differences can never leave the range of the differences
    assert -0.3 <= s.ci_low < s.mean_diff < s.ci_high <= -0.1
    assert s.verdict == "holds"


def test_the_same_data_with_higher_better_is_reversed() -> None:
    base = np.linspace(1.0, 2.0, 20)
    s = compare(base - 0.2, base, "higher")
    assert (s.wins, s.losses) == (0, 20) and s.verdict == "reversed"


def test_symmetric_noise_gives_an_interval_containing_zero() -> None:
    # differences ±1 alternating: mean 0 exactly; a bootstrap interval must straddle 0
    base = np.full(40, 5.0)
    ours = base + np.tile([1.0, -1.0], 20)
    s = compare(ours, base, "lower")
    assert s.mean_diff == 0.0 and s.wins == 20 and s.losses == 20
    assert s.ci_low < 0.0 < s.ci_high and s.verdict == "not shown"
    # the percentile interval of a ±1 mean over 40 pairs: about ±1.96/√40 = ±0.31
    assert s.ci_high == pytest.approx(1.96 / math.sqrt(40), abs=0.05)


def test_interval_of_a_shifted_sample_matches_the_normal_approximation() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(0.5, 1.0, 400)  # the CI of the mean: about 0.5 ± 1.96/20
    low, high = bootstrap_mean_ci(d)
    m, half = float(np.mean(d)), 1.96 * float(np.std(d)) / 20.0
    assert low == pytest.approx(m - half, abs=0.02) and high == pytest.approx(m + half, abs=0.02)
    assert compare(d, np.zeros_like(d), "lower").verdict == "reversed"  # clearly > 0: C-AWS worse


def test_deterministic_for_a_seed_and_different_for_another() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=30), rng.normal(size=30)
    s1, s2 = compare(a, b, "lower"), compare(a, b, "lower")
    assert s1 == s2
    s3 = compare(a, b, "lower", seed=99)
    assert (s3.ci_low, s3.ci_high) != (s1.ci_low, s1.ci_high)
    assert s3.mean_diff == s1.mean_diff


def test_ties_are_counted_and_are_not_wins() -> None:
    s = compare([1.0, 2.0, 3.0, 1e-7], [1.0, 2.5, 3.0 + 1e-12, 1e-7 + 1e-22], "lower")
    assert (s.n, s.wins, s.losses, s.ties) == (4, 1, 0, 3)
    # all equal: a zero-width interval at 0 contains 0
    s = compare([1.0, 2.0] * 3, [1.0, 2.0] * 3, "lower")
    assert s.ties == 6 and s.ci_low == s.ci_high == 0.0 and s.verdict == "not shown"


def test_tiny_samples_do_not_crash_and_give_no_verdict_below_six_pairs() -> None:
    s0 = compare([], [], "lower")
    assert s0.n == 0 and math.isnan(s0.mean_diff) and math.isnan(s0.ci_low) and s0.verdict == "too few pairs"
    s1 = compare([1.0], [2.0], "lower")
    assert (s1.n, s1.wins) == (1, 1) and s1.mean_diff == -1.0
    assert math.isnan(s1.ci_low) and s1.verdict == "too few pairs"
    s2 = compare([1.0, 1.5], [2.0, 2.0], "lower")
    assert (s2.wins, s2.mean_diff) == (2, -0.75) and math.isnan(s2.ci_high) and s2.verdict == "too few pairs"
    # with the threshold lowered, two pairs get an interval: resampled means are −1, −0.75 or −0.5 only
    s2 = compare([1.0, 1.5], [2.0, 2.0], "lower", min_pairs=2)
    assert -1.0 <= s2.ci_low <= s2.ci_high <= -0.5 and s2.verdict == "holds"
    # five wins of five: still no verdict; six: an interval, and it holds
    assert compare([1.0] * 5, [2.0] * 5, "lower").verdict == "too few pairs"
    assert compare([1.0] * 6, [2.0] * 6, "lower").verdict == "holds"


def test_verdict_rules() -> None:
    assert verdict(-2.0, -1.0, "lower", 10) == "holds"
    assert verdict(1.0, 2.0, "lower", 10) == "reversed"
    assert verdict(1.0, 2.0, "higher", 10) == "holds"
    assert verdict(-1.0, 0.0, "lower", 10) == "not shown"  # touching 0 is containing it
    assert verdict(-1.0, 1.0, "higher", 10) == "not shown"
    assert verdict(-2.0, -1.0, "lower", 1) == "too few pairs"
    assert verdict(-2.0, -1.0, "lower", 5) == "too few pairs" and verdict(-2.0, -1.0, "lower", 6) == "holds"


def test_bad_input_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="equally long"):
        compare([1.0, 2.0], [1.0], "lower")
    with pytest.raises(ValueError, match="'lower' or 'higher'"):
        compare([1.0], [1.0], "smaller")  # type: ignore[arg-type]


def _trial(name: str, method: str, err: float | None, ok: bool = True) -> dict:
    m = {"tracking_error_m": err, "mean_abs_jerk": [0.1, 0.2, 0.3], "paper": {"slide_ratio": 0.01}}
    return {"trial": name, "method": method, "ok": ok, "metrics": m}


def test_pairs_are_the_trials_both_methods_succeeded_on() -> None:
    spec = MetricSpec("err", "Δ|d|", ("tracking_error_m",), "lower")
    results = [
        _trial("a", "c-aws", 0.1), _trial("a", "omni", 0.3),
        _trial("b", "c-aws", 0.2), _trial("b", "omni", 0.1, ok=False),  # baseline failed: not a pair
        _trial("c", "c-aws", 0.2, ok=False), _trial("c", "omni", 0.1),  # ours failed: not a pair
        _trial("d", "c-aws", 0.1), _trial("d", "omni", None),  # no value: not a pair
        _trial("e", "c-aws", 0.5), _trial("e", "omni", 0.4),
        _trial("f", "c-aws", 0.1),  # baseline not run
    ]
    names, a, b = paired_values(results, "c-aws", "omni", spec, lambda r: bool(r.get("ok")))
    assert names == ["a", "e"] and a == [0.1, 0.5] and b == [0.3, 0.4]
    table = paired_table(results, [spec], ours="c-aws", baselines=["omni", "s-aws"],
                         eligible=lambda r: bool(r.get("ok")))
    assert list(table) == ["omni"]  # s-aws has no trials
    row = table["omni"]["err"]
    assert (row["n"], row["wins"], row["losses"]) == (2, 1, 1)
    assert row["mean_diff"] == pytest.approx(-0.05)


def test_metric_value_follows_paths_and_rejects_non_numbers() -> None:
    r = _trial("a", "c-aws", 0.1)
    assert metric_value(r, ("mean_abs_jerk", 2)) == 0.3
    assert metric_value(r, ("paper", "slide_ratio")) == 0.01
    assert metric_value(r, ("paper", "missing")) is None
    assert metric_value(r, ("mean_abs_jerk", 7)) is None
    assert metric_value({"metrics": {"x": float("nan")}}, ("x",)) is None
    assert metric_value({"metrics": {"x": True}}, ("x",)) is None
    assert metric_value({}, ("x",)) is None
