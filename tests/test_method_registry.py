"""The method registry: one record per method, and every reader takes its names, options and labels from it."""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable

import pytest

from bridge.errors import ConfigError
from bridge.model.methods import DEFAULT_METHOD, NAMES, REGISTRY, follower_kind, get_method
from bridge.model.vehicle import load_vehicle
from planner.methods import optimizer_params, search_params, vehicle_for_method
from planner.search import SearchParams

CARRIER = load_vehicle("baggage_carrier")


def _choices(add_arguments: Callable[[argparse.ArgumentParser], None], option: str = "--method") -> tuple[str, ...]:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    action = next(a for a in parser._actions if option in a.option_strings)
    return tuple(action.choices or ())


def test_the_paper_methods_in_table_order() -> None:
    assert NAMES == ("omni", "s-aws", "search", "c-aws")
    assert [m.label for m in REGISTRY] == ["OMNI", "S-AWS", "W/O Smooth", "C-AWS"]
    assert DEFAULT_METHOD == "c-aws"


def test_every_command_offers_the_registry() -> None:
    from planner import plan_cli, service
    from sim import demo

    for module in (plan_cli, service, demo):
        assert _choices(module.add_arguments) == NAMES, module.__name__


def test_variants() -> None:
    omni = vehicle_for_method(CARRIER, "omni")
    assert all(w.unlimited for w in omni.wheels) and not all(w.unlimited for w in CARRIER.wheels)
    assert vehicle_for_method(CARRIER, "s-aws").symmetric and not CARRIER.symmetric
    assert vehicle_for_method(CARRIER, "c-aws") is CARRIER and vehicle_for_method(CARRIER, "search") is CARRIER
    assert math.isclose(float(omni.steer_limits[0, 1]), math.pi)
    with pytest.raises(ConfigError, match="unknown method 'fast'; use one of omni, s-aws, search, c-aws"):
        vehicle_for_method(CARRIER, "fast")


def test_optimizer_options() -> None:
    omni = optimizer_params("omni")
    assert set(omni.disable) == {"rate", "rate_i", "dwell"} and "steer_rate" in omni.verify.skip
    caws = optimizer_params("c-aws")
    assert caws.disable == () and caws.verify.skip == ()
    assert get_method("search").optimizer is None
    with pytest.raises(ConfigError, match="no optimizer stage"):
        optimizer_params("search")


def test_search_overrides_name_real_fields_and_apply() -> None:
    known = {f.name for f in dataclasses.fields(SearchParams)}
    for m in REGISTRY:
        assert set(m.search) <= known, m.name
    base = SearchParams(max_time_s=3.0)
    assert search_params("c-aws", base) is base  # no overrides: the caller's parameters as given
    assert search_params("c-aws") is None


def test_follower_kind() -> None:
    assert follower_kind("search") == "piecewise"
    assert {follower_kind(n) for n in NAMES if n != "search"} == {"smooth"}
    assert follower_kind("someone-elses-planner") == "smooth"


def test_bench_reads_the_registry() -> None:
    from sim import bench_figures, bench_report

    assert bench_report.METHODS == NAMES
    assert {m.name: m.label for m in REGISTRY} == bench_report.LABELS
    assert set(bench_report.PAPER_TABLE_I) == set(NAMES)
    assert set(bench_report.PAPER_TABLE_II) == {"omni", "s-aws", "c-aws"}
    # widest first, so coinciding paths stay visible as nested lines
    widths = [bench_figures.WIDTHS[m] for m in bench_figures.DRAW_ORDER]
    assert widths == sorted(widths, reverse=True) and len(set(bench_figures.COLOURS.values())) == len(NAMES)
