"""Paired statistics: C-AWS against each baseline over the same start-goal pairs.

The benchmark runs every method on the same pairs, so the comparison that says most is the paired
one: per pair, the difference C-AWS − baseline of a metric, over the pairs both methods succeeded
on. Pairs differ far more from each other (a 4 m straight against a 40 m manoeuvre) than the
methods do on one pair, so unpaired means and standard deviations hide what the paired
differences show.

Per metric and baseline:

* **n**: the pairs both succeeded on (and both have a finite value of the metric);
* **wins / losses / ties**: pairs on which C-AWS is better / worse / equal. "Better" is the
  metric's direction: ``"lower"`` for errors, slide ratios, accelerations, jerks and times,
  ``"higher"`` for speeds. Equal means within ``1e-9`` relative (``1e-12`` absolute);
* **mean difference** C-AWS − baseline (negative favours C-AWS for a "lower" metric);
* **95 % interval** of that mean by a percentile bootstrap: ``n_boot`` resamples of the n pairs
  with replacement, from a fixed seed, so the same data always give the same interval;
* **verdict** on the paper's ordering (C-AWS better than the baseline): ``"holds"`` when the
  interval excludes 0 on C-AWS's side, ``"not shown"`` when it contains 0, ``"reversed"`` when it
  excludes 0 on the baseline's side, ``"too few pairs"`` below ``min_pairs`` (default 6, no
  interval computed). Why 6: a percentile bootstrap of a handful of pairs is far too narrow (of one
  pair it is that pair's difference, an interval of zero width that "excludes 0" on no evidence),
  and below 6 pairs no ordering can be shown at the 5 % level even when C-AWS wins every pair
  (two-sided sign test: 2·2⁻⁵ = 0.0625 at 5 pairs, 0.031 at 6).

Everything here is pure and deterministic (numpy only).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

Better = Literal["lower", "higher"]

#: default bootstrap resamples and seed (fixed: the interval is part of a committed report)
N_BOOT = 10_000
SEED = 13
#: fewest pairs an interval and a verdict are given on (module docstring)
MIN_PAIRS = 6
#: two values are a tie within this relative / absolute difference
TIE_RTOL = 1e-9
TIE_ATOL = 1e-12


@dataclass(frozen=True)
class PairedStat:
    """One metric, C-AWS against one baseline (see the module docstring)."""

    n: int
    wins: int
    losses: int
    ties: int
    mean_diff: float  #: mean of C-AWS − baseline (NaN when n = 0)
    ci_low: float  #: 95 % bootstrap interval of mean_diff (NaN below ``min_pairs``)
    ci_high: float
    better: Better
    verdict: str  #: "holds", "not shown", "reversed" or "too few pairs"

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def bootstrap_mean_ci(diff: np.ndarray, *, n_boot: int = N_BOOT, seed: int = SEED,
                      level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``diff``: deterministic for a given seed."""
    d = np.asarray(diff, dtype=float)
    if d.size == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    step = max(1, 2_000_000 // d.size)  # bounded memory: n_boot × n indices at most 2 M at a time
    for lo in range(0, n_boot, step):
        hi = min(n_boot, lo + step)
        means[lo:hi] = d[rng.integers(0, d.size, size=(hi - lo, d.size))].mean(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return float(low), float(high)


def verdict(ci_low: float, ci_high: float, better: Better, n: int, min_pairs: int = MIN_PAIRS) -> str:
    """The paper's ordering (C-AWS better) by the interval of C-AWS − baseline (module docstring)."""
    if n < min_pairs or not (math.isfinite(ci_low) and math.isfinite(ci_high)):
        return "too few pairs"
    if ci_low <= 0.0 <= ci_high:
        return "not shown"
    favours_ours = ci_high < 0.0 if better == "lower" else ci_low > 0.0
    return "holds" if favours_ours else "reversed"


def compare(ours: Sequence[float], base: Sequence[float], better: Better, *, n_boot: int = N_BOOT,
            seed: int = SEED, min_pairs: int = MIN_PAIRS) -> PairedStat:
    """Paired comparison of two equally long series (pair i of ``ours`` against pair i of ``base``)."""
    if better not in ("lower", "higher"):
        raise ValueError(f"better must be 'lower' or 'higher', not {better!r}")
    a = np.asarray(ours, dtype=float)
    b = np.asarray(base, dtype=float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired series must be 1-D and equally long, got {a.shape} and {b.shape}")
    d = a - b
    tie = np.abs(d) <= TIE_ATOL + TIE_RTOL * np.maximum(np.abs(a), np.abs(b))
    ours_better = (d < 0) if better == "lower" else (d > 0)
    wins = int(np.sum(ours_better & ~tie))
    ties = int(np.sum(tie))
    n = int(d.size)
    low, high = bootstrap_mean_ci(d, n_boot=n_boot, seed=seed) if n >= min_pairs else (math.nan, math.nan)
    return PairedStat(
        n=n, wins=wins, losses=n - wins - ties, ties=ties,
        mean_diff=float(np.mean(d)) if n else math.nan, ci_low=low, ci_high=high, better=better,
        verdict=verdict(low, high, better, n, min_pairs),
    )


@dataclass(frozen=True)
class MetricSpec:
    """A metric of a trial result: where it is in ``r["metrics"]`` and which way is better.

    :ivar path: keys (and indices) into the trial's ``metrics`` dict, e.g. ``("paper", "mean_abs_jerk", 0)``.
    """

    key: str  #: a name for tables and JSON
    label: str
    path: tuple[str | int, ...]
    better: Better


def metric_value(r: Mapping[str, Any], path: Sequence[str | int]) -> float | None:
    """The value at ``path`` in a trial's metrics; None when absent or not a finite number."""
    v: Any = r.get("metrics")
    for k in path:
        if v is None:
            return None
        try:
            v = v[k]
        except (KeyError, IndexError, TypeError):
            return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def paired_values(results: Iterable[Mapping[str, Any]], ours: str, base: str, spec: MetricSpec,
                  eligible: Callable[[Mapping[str, Any]], bool]) -> tuple[list[str], list[float], list[float]]:
    """The pairs (trial names, sorted) both methods succeeded on (``eligible``) with a value of the metric."""
    by: dict[str, dict[str, float]] = {ours: {}, base: {}}
    for r in results:
        if r.get("method") in by and eligible(r):
            v = metric_value(r, spec.path)
            if v is not None:
                by[r["method"]][str(r["trial"])] = v
    names = sorted(set(by[ours]) & set(by[base]))
    return names, [by[ours][n] for n in names], [by[base][n] for n in names]


def paired_table(results: Sequence[Mapping[str, Any]], specs: Sequence[MetricSpec], *, ours: str,
                 baselines: Sequence[str], eligible: Callable[[Mapping[str, Any]], bool],
                 n_boot: int = N_BOOT, seed: int = SEED) -> dict[str, dict[str, dict[str, Any]]]:
    """``{baseline: {metric key: PairedStat as JSON}}`` over the methods present in ``results``."""
    present = {r.get("method") for r in results}
    out: dict[str, dict[str, dict[str, Any]]] = {}
    if ours not in present:
        return out
    for base in baselines:
        if base == ours or base not in present:
            continue
        row: dict[str, dict[str, Any]] = {}
        for spec in specs:
            _, a, b = paired_values(results, ours, base, spec, eligible)
            row[spec.key] = compare(a, b, spec.better, n_boot=n_boot, seed=seed).to_json()
        out[base] = row
    return out
