"""The one burst-limited logger (bridge.burst_log): first record at once, then at most one per
interval per key, with the suppressed count on the next record."""

from __future__ import annotations

import logging

import pytest

from bridge.burst_log import BurstLog

LOGGER = "test.burst_log"


def messages(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER]


def test_first_logged_then_suppressed_then_counted(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger=LOGGER)
    burst = BurstLog(logging.getLogger(LOGGER), 5.0)
    assert burst.warning("rx", "bad frame %d", 1, now=0.0)
    assert not burst.warning("rx", "bad frame %d", 2, now=1.0)
    assert not burst.warning("rx", "bad frame %d", 3, now=4.99)
    assert burst.suppressed("rx") == 2
    assert burst.warning("rx", "bad frame %d", 4, now=5.0)  # interval measured from the last record
    assert not burst.warning("rx", "bad frame %d", 5, now=9.0)
    assert burst.warning("rx", "bad frame %d", 6, now=20.0)
    assert messages(caplog) == [
        "bad frame 1",
        "bad frame 4 (2 similar not logged)",
        "bad frame 6 (1 similar not logged)",
    ]
    assert burst.suppressed("rx") == 0


def test_keys_are_independent(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger=LOGGER)
    burst = BurstLog(logging.getLogger(LOGGER), 5.0)
    burst.warning("rx", "rx error", now=0.0)
    burst.warning("tx", "tx error", now=0.1)  # another key: not hidden by the rx flood
    burst.warning("rx", "rx error", now=0.2)
    assert messages(caplog) == ["rx error", "tx error"]


def test_clock_is_used_without_now_and_level_is_kept(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    now = [100.0]
    burst = BurstLog(logging.getLogger(LOGGER), 2.0, clock=lambda: now[0])
    burst.log(logging.ERROR, "k", "one")
    now[0] = 101.0
    burst.log(logging.ERROR, "k", "two")
    now[0] = 102.5
    burst.log(logging.ERROR, "k", "three")
    recs = [r for r in caplog.records if r.name == LOGGER]
    assert [(r.levelno, r.getMessage()) for r in recs] == [
        (logging.ERROR, "one"), (logging.ERROR, "three (1 similar not logged)"),
    ]


def test_zero_interval_logs_everything(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger=LOGGER)
    burst = BurstLog(logging.getLogger(LOGGER), 0.0)
    for i in range(3):
        burst.warning("k", "e%d", i, now=1.0)
    assert messages(caplog) == ["e0", "e1", "e2"]


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_bad_interval_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="interval"):
        BurstLog(logging.getLogger(LOGGER), bad)
