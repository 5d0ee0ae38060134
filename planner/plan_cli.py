"""``caws plan``: plan one trajectory on an occupancy map and print a summary.

Exit codes: 0 with a trajectory; 2 for bad input (unreadable map or vehicle, malformed or non-finite
pose, pose outside the map or in collision, a ``--json`` or ``--plot`` file that could not be
written: checked before planning); 3 when no trajectory was found within the budget; 1 when an
output still fails to write (after the summary is printed). Failures print one line on stderr and,
with ``--json``, write the ``caws.trajectory/1`` error document. On success it prints the summary
and the files it wrote. Poses are ``X,Y,YAW`` in metres and radians (``--start -1,2,0`` and
``--start=-1,2,0`` both work).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

HELP = "plan a trajectory (Hybrid-A* search; the optimizer follows) on an occupancy map"

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_NOT_FOUND = 3


def parse_pose(text: str, role: str = "pose") -> tuple[float, float, float]:
    """``"X,Y,YAW"`` → three finite floats (:func:`bridge.model.poses.parse_pose`, the one parser of
    every command), as the planner's own error so ``--json`` carries the ``invalid_pose`` code.

    :raises planner.errors.InvalidPose: malformed or not finite.
    """
    from bridge.errors import ConfigError
    from bridge.model.poses import parse_pose as parse
    from planner.errors import InvalidPose

    try:
        return parse(text, role)
    except ConfigError as exc:
        raise InvalidPose(str(exc), role=role, pose=None) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bridge.model.methods import DEFAULT_METHOD, NAMES

    parser.add_argument("--map", metavar="MAP.yaml", default=None,
                        help="ROS map_server YAML (default: the shipped car park of the paper)")
    parser.add_argument("--start", metavar="X,Y,YAW", required=True, help="start pose (m, m, rad)")
    parser.add_argument("--goal", metavar="X,Y,YAW", required=True, help="goal pose (m, m, rad)")
    parser.add_argument("--vehicle", metavar="NAME|FILE", default="baggage_carrier",
                        help="vehicle preset or .toml file (default: baggage_carrier)")
    parser.add_argument("--method", choices=NAMES, default=DEFAULT_METHOD,
                        help=f"planning method (default: {DEFAULT_METHOD})")
    parser.add_argument("--heuristic", choices=("obstacle", "paper"), default=None,
                        help="search heuristic (default: obstacle-aware)")
    parser.add_argument("--max-time", type=float, default=None, metavar="S", help="wall-time budget of the search")
    parser.add_argument("--max-iterations", type=int, default=None, metavar="N", help="expansion budget")
    parser.add_argument("--json", metavar="OUT", default=None, help="write the caws.trajectory/1 document here")
    parser.add_argument("--plot", metavar="OUT.png", default=None,
                        help="write a picture of the trajectory here (.png, .svg or .pdf)")


PLOT_SUFFIXES = (".png", ".svg", ".pdf")


def check_output(path: str | None, option: str, suffixes: tuple[str, ...] = ()) -> None:
    """Fail before any work when an output file could not be written later.

    Planning takes seconds; losing its result to a typo'd directory is worse than refusing early.

    :raises bridge.errors.ConfigError: wrong suffix, missing or unwritable directory, or a directory
        where the file should be.
    """
    import os

    from bridge.errors import ConfigError

    if not path:
        return
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"{option} {path}: directory {parent} does not exist (create it first)")
    if out.is_dir():
        raise ConfigError(f"{option} {path}: is a directory; give a file name")
    if suffixes and out.suffix.lower() not in suffixes:
        raise ConfigError(f"{option} {path}: the file name must end in {' or '.join(suffixes)}")
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise ConfigError(f"{option} {path}: not writable")


def _write_json(path: str | None, doc: dict[str, Any]) -> None:
    if path:
        Path(path).write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")


def _fail(args: argparse.Namespace, code: str, message: str, exit_code: int) -> int:
    from bridge.errors import ConfigError
    from bridge.model.trajectory import error_document

    print(f"caws plan: error: {message}", file=sys.stderr)
    try:
        check_output(args.json, "--json")
        _write_json(args.json, error_document(code, message))
    except ConfigError:
        pass  # the --json path is itself unusable: reported when it is the error, else on the next run
    except OSError as exc:
        print(f"caws plan: error: cannot write {args.json}: {exc.strerror}", file=sys.stderr)
    return exit_code


def run(args: argparse.Namespace) -> int:
    from bridge.errors import ConfigError, MapError, SolverError, StackError
    from bridge.model.maps import load_map, parking_lot_map_path
    from bridge.model.vehicle import load_vehicle
    from planner.errors import PoseError, SearchFailed, error_code, is_bad_input
    from planner.methods import plan_detailed
    from planner.search import SearchParams

    # 1. Inputs: every problem here is the user's (exit 2).
    try:
        start = parse_pose(args.start, "start")
        goal = parse_pose(args.goal, "goal")
        grid = load_map(args.map or parking_lot_map_path())
        vehicle = load_vehicle(args.vehicle)
        changes: dict[str, Any] = {}
        if args.heuristic:
            changes["heuristic"] = args.heuristic
        if args.max_time is not None:
            changes["max_time_s"] = args.max_time
        if args.max_iterations is not None:
            changes["max_iterations"] = args.max_iterations
        params = SearchParams(**changes)
        check_output(args.json, "--json")
        check_output(args.plot, "--plot", PLOT_SUFFIXES)
    except (PoseError, MapError, ConfigError) as exc:
        return _fail(args, error_code(exc) if not isinstance(exc, ConfigError) else "bad_request", str(exc),
                     EXIT_BAD_INPUT)
    # 2. Plan: a problem of the request is exit 2, no trajectory within the budget exit 3.
    try:
        result = plan_detailed(grid, start, goal, vehicle, args.method, params)
    except StackError as exc:
        if is_bad_input(exc):
            code = "bad_request" if isinstance(exc, ConfigError) else error_code(exc)
            return _fail(args, code, str(exc), EXIT_BAD_INPUT)
        if isinstance(exc, (SearchFailed, SolverError)):
            return _fail(args, error_code(exc), str(exc), EXIT_NOT_FOUND)
        raise  # anything else is a runtime failure: one line and exit 1 (bridge.cli)
    traj = result.trajectory
    # 3. The summary first: an output that still fails to write (disk full) must not hide it.
    s = result.search
    print(f"{args.method} on {Path(grid.source).name} with {vehicle.name}: trajectory of {traj.duration:.2f} s, "
          f"{traj.n_knots} knots, {int(traj.phase.max()) + 1} phase(s)")
    print(f"search {s.search_time_s * 1e3:.1f} ms, {s.expansions} expansions, {s.generated} nodes generated, "
          f"{s.connection} goal connection")
    if traj.timing.optimize_s > 0:
        print(f"optimize {traj.timing.optimize_s * 1e3:.1f} ms (solver {traj.timing.headless_s * 1e3:.1f} ms), "
              "verified")
    # 4. Outputs.
    wrote: list[str] = []
    try:
        if args.json:
            _write_json(args.json, traj.to_json())
            wrote.append(args.json)
        if args.plot:
            from planner.plot import plot_trajectory

            initial = result.search.trajectory if traj.timing.optimize_s > 0 else None
            plot_trajectory(args.plot, grid, traj, result.vehicle, initial=initial)
            wrote.append(args.plot)
    except OSError as exc:
        print(f"caws plan: error: cannot write output: {exc}", file=sys.stderr)
        return 1
    if wrote:
        print("wrote " + ", ".join(wrote))
    return EXIT_OK
