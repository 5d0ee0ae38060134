"""``caws launch``: host the router and run the process set until Ctrl-C.

Everything a user typed is checked before anything starts (one line, exit 2): the bus spec, the
node names, the vehicle, the map and the start pose (``--start X,Y,YAW``: inside the map, the
footprint free; default: a free pose of the map, for the shipped car park its first start pose),
which is handed to the sim.
"""

from __future__ import annotations

import argparse
import logging
import sys

from bridge.errors import ConfigError

HELP = "host the zenoh router and start the nodes (sim, vcu, planner, follower) as processes"
log = logging.getLogger("caws.launch")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--can", default="socketcan:vcan0", metavar="SPEC",
                        help="CAN bus: socketcan:vcan0 (default), zenoh:<channel>, virtual is refused")
    parser.add_argument("--vehicle", default=None, help="vehicle preset or .toml file")
    parser.add_argument("--map", default=None, help="map YAML for the sim and the planner (default: car park)")
    parser.add_argument("--start", default=None, metavar="X,Y,YAW",
                        help="the sim's initial pose (m, m, rad; --start=-5,2,0 form for a negative x); "
                             "default: a free pose of the map (the car park: its first start pose)")
    parser.add_argument("--robot", default="robot0", help="robot name in the zenoh keys")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port on 127.0.0.1 (default 7447)")
    parser.add_argument("--only", default="", help="comma-separated nodes to start (default: all)")
    parser.add_argument("--without", default="", help="comma-separated nodes not to start")
    parser.add_argument("--restart", choices=("never", "on-failure"), default="never",
                        help="what to do when a node dies (default: stop everything, exit 1)")
    parser.add_argument("--ready-timeout", type=float, default=60.0, help="seconds to wait for every node")


def check_can_spec(spec: str) -> bool:
    """Validate a bus spec for a multi-process stack; True when it is SocketCAN.

    :raises ConfigError: malformed spec, in-process-only bus, or SocketCAN missing (with the fix).
    """
    from bridge.can.bus import parse_bus_spec, socketcan_available

    parsed = parse_bus_spec(spec)
    if parsed.interface == "virtual":
        raise ConfigError(
            f"--can {spec}: python-can's virtual bus does not cross processes; use --can zenoh:vcan0"
        )
    if parsed.interface == "socketcan":
        ok, reason = socketcan_available(parsed.channel)
        if not ok:
            raise ConfigError(
                f"--can {spec}: SocketCAN is not usable here ({reason}). Create it with "
                f"`sudo modprobe vcan; sudo ip link add dev {parsed.channel} type vcan; "
                f"sudo ip link set up {parsed.channel}`, or run on the zenoh virtual bus: "
                f"--can zenoh:{parsed.channel}"
            )
        return True
    return False


def resolve_start(start: str | None, map_path: str | None, vehicle: str | None) -> tuple[float, float, float]:
    """The start pose to give the sim: ``start`` parsed and checked, or the map's default.

    :raises ConfigError: malformed pose, unreadable map or vehicle, footprint outside the map or on
        an occupied cell (one line saying which and how to fix it).
    """
    from bridge.errors import MapError
    from bridge.model.maps import load_map, parking_lot_map_path
    from bridge.model.poses import check_pose, default_start, parse_pose
    from bridge.model.vehicle import load_vehicle

    pose = parse_pose(start, "--start") if start is not None else None
    path = map_path or str(parking_lot_map_path())
    try:
        grid = load_map(path)
    except MapError as exc:
        raise ConfigError(f"--map: {exc}") from None
    veh = load_vehicle(vehicle)
    if pose is None:
        pose = default_start(grid, veh, path)
        log.info("start pose %s (the map's default)", pose)
    check_pose(grid, veh, pose, "--start")
    return pose


def run(args: argparse.Namespace) -> int:
    from bridge.model.poses import format_pose
    from bridge.net.topics import check_chunk
    from bridge.shell.launch import LaunchConfig, Launcher, select_nodes
    from bridge.shell.node import stop_event

    check_chunk(args.robot, "robot name")
    socketcan = check_can_spec(args.can)
    nodes = select_nodes(args.only.split(","), args.without.split(","), socketcan=socketcan)
    if not nodes:
        raise ConfigError("no node to start (check --only/--without)")
    start = None
    if any(n.takes_start for n in nodes):
        start = resolve_start(args.start, args.map, args.vehicle)
    elif args.start is not None:
        raise ConfigError("--start sets the sim's pose, but the sim is not started (check --only/--without)")
    stop = stop_event()
    cfg = LaunchConfig(
        nodes=nodes, can=args.can, vehicle=args.vehicle, map=args.map, start=start, robot=args.robot,
        zenoh_port=args.zenoh_port, restart=args.restart,
    )
    with Launcher(cfg) as launcher:
        where = ", ".join(launcher.endpoints) or f"port {launcher.port}"
        at = f", start {format_pose(start)}" if start is not None else ""
        print(f"caws launch: router on {where}, bus {args.can}, "
              f"nodes {', '.join(n.name for n in nodes)}{at}", file=sys.stderr, flush=True)
        launcher.start_all()
        try:
            launcher.wait_ready(args.ready_timeout)
        except Exception as exc:
            print(f"caws launch: error: {exc}", file=sys.stderr)
            return 1
        print("caws launch: ready (Ctrl-C stops everything)", file=sys.stderr, flush=True)
        rc = launcher.run(stop)
        if rc:
            for msg in launcher.failures:
                print(f"caws launch: {msg}", file=sys.stderr)
        print("caws launch: stopping", file=sys.stderr, flush=True)
    return rc
