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


def test_s_aws_is_followed_by_a_symmetric_robot_the_others_by_the_described_one() -> None:
    from bridge.model.methods import followed_vehicle

    for name in NAMES:
        driven = followed_vehicle(name, CARRIER)
        if name == "s-aws":
            assert driven.symmetric and driven.wheels == CARRIER.wheels  # same wheels, mirrored steering
        else:
            assert driven is CARRIER
    six = dataclasses.replace(CARRIER, wheels=CARRIER.wheels + CARRIER.wheels[:2])
    with pytest.raises(ConfigError, match="4-wheel"):
        followed_vehicle("s-aws", six)


def test_named_search_settings_and_work_budgets() -> None:
    from planner.methods import named_search_params

    assert named_search_params() is None  # the search's own defaults, untouched
    authors = named_search_params("authors")
    assert authors is not None and authors == SearchParams.authors()
    assert authors.heuristic == "paper" and authors.max_iterations == 15_000
    for settings in ("default", "authors"):
        counted = named_search_params(settings, work_budget=True)
        assert counted is not None and counted.max_time_s >= 1e9  # only the expansion limit ends it
        assert counted.max_iterations == (authors if settings == "authors" else SearchParams()).max_iterations
    with pytest.raises(ConfigError, match="default, authors"):
        named_search_params("fastest")
    assert optimizer_params("c-aws", work_budget=True).solver.max_wall_time >= 1e9
    assert optimizer_params("c-aws").solver.max_wall_time < 100  # a live planner keeps its limit


def test_a_work_budget_ignores_the_wall_clock() -> None:
    """A wall-time budget no machine can meet times the search out; counting work it finishes."""
    from bridge.model.maps import load_map, parking_lot_map_path, parking_lot_pairs
    from planner.errors import PlannerTimedOut
    from planner.methods import plan

    grid = load_map(parking_lot_map_path())
    _, _, start, goal = next(iter(parking_lot_pairs()))
    hopeless = SearchParams(max_time_s=1e-9, check_every=1)
    with pytest.raises(PlannerTimedOut) as caught:
        plan(grid, start, goal, CARRIER, "search", hopeless)
    assert caught.value.budget == "time"
    traj = plan(grid, start, goal, CARRIER, "search", hopeless, work_budget=True)
    assert math.hypot(traj.pose[-1][0] - goal[0], traj.pose[-1][1] - goal[1]) < 0.5
