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
    parser.add_argument("--plant", choices=("kinematic", "dynamic"), default=None,
                        help="the sim's physics (its --plant; default: the sim's, kinematic)")
    parser.add_argument("--robot", default="robot0", help="robot name in the zenoh keys")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port on 127.0.0.1 (default 7447)")
    parser.add_argument("--only", default="", help="comma-separated nodes to start (default: all)")
    parser.add_argument("--without", default="", help="comma-separated nodes not to start")
    parser.add_argument("--restart", choices=("never", "on-failure"), default="never",
                        help="what to do when a node dies (default: stop everything, exit 1)")
    parser.add_argument("--ready-timeout", type=float, default=60.0, help="seconds to wait for every node")
    hosts = parser.add_argument_group("across hosts (README: Across hosts)")
    hosts.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                       help="also listen for other hosts' routers on ENDPOINT (tls/10.0.0.1:7448; tcp/... only "
                            "without --tls); repeatable")
    hosts.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="connect this host's router to another host's router (tls/10.0.0.1:7448); repeatable")
    hosts.add_argument("--tls", default=None, metavar="DIR",
                       help="certificate directory from `caws certs`: mutual TLS on every link, nodes use "
                            "their role certificates, and the role access control is enforced")
    hosts.add_argument("--host", default=None, metavar="NAME",
                       help="this host's name in the --tls directory (its router certificate)")
    hosts.add_argument("--no-acl", action="store_true", help="with --tls: authenticate only, no access control")
    hosts.add_argument("--router-only", action="store_true",
                       help="host this host's router and start no node (an operator's host)")
    hosts.add_argument("--zenoh-config", default=None, metavar="FILE",
                       help="a zenoh config file for this host's router, merged over what the flags set "
                            "(deploy/*.json5 are examples)")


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


def router_options(args: argparse.Namespace) -> tuple[object, str | None, str]:
    """The router's :class:`~bridge.net.session.RouterOptions`, the TLS directory and this host's name.

    :raises ConfigError: a bad endpoint, a --tls without --host (or the reverse), missing files.
    """
    from pathlib import Path

    from bridge.net.acl import acl_from_manifest
    from bridge.net.session import Identity, RouterOptions, _user_settings
    from bridge.net.topics import check_chunk
    from bridge.tools.certs import load_manifest

    if bool(args.tls) != bool(args.host):
        raise ConfigError("--tls DIR and --host NAME go together (the host's certificate is DIR/hosts/NAME.crt)")
    identity = acl = None
    tls_dir = None
    if args.tls:
        tls_dir = str(Path(args.tls).resolve())
        check_chunk(args.host, "--host")
        identity = Identity.from_dir(tls_dir, "hosts", args.host)
        manifest = load_manifest(Path(tls_dir))
        if not args.no_acl:
            acl = acl_from_manifest(manifest or {})
    elif args.no_acl:
        raise ConfigError("--no-acl only makes sense with --tls")
    extra = dict(_user_settings(args.zenoh_config)) if args.zenoh_config else {}
    extra.pop("mode", None)  # hosting the router means router mode
    opts = RouterOptions(listen=tuple(args.listen), connect=tuple(args.connect), identity=identity, acl=acl,
                         log_denials=acl is not None, extra=extra)
    if (args.listen or args.connect) and identity is None:
        log.warning("links to other hosts without --tls are neither encrypted nor authenticated")
    return opts, tls_dir, args.host or "local"


def run(args: argparse.Namespace) -> int:
    from bridge.model.poses import format_pose
    from bridge.net.topics import check_chunk
    from bridge.shell.launch import LaunchConfig, Launcher, select_nodes
    from bridge.shell.node import stop_event

    check_chunk(args.robot, "robot name")
    socketcan = False if args.router_only else check_can_spec(args.can)
    nodes = [] if args.router_only else select_nodes(args.only.split(","), args.without.split(","),
                                                     socketcan=socketcan)
    if not nodes and not args.router_only:
        raise ConfigError("no node to start (check --only/--without)")
    start = None
    if any(n.takes_start for n in nodes):
        start = resolve_start(args.start, args.map, args.vehicle)
    elif args.start is not None:
        raise ConfigError("--start sets the sim's pose, but the sim is not started (check --only/--without)")
    opts, tls_dir, host = router_options(args)
    stop = stop_event()
    cfg = LaunchConfig(
        nodes=nodes, can=args.can, vehicle=args.vehicle, map=args.map, start=start, robot=args.robot,
        zenoh_port=args.zenoh_port, restart=args.restart, router=opts,  # type: ignore[arg-type]
        tls_dir=tls_dir, host_name=host,
        node_args={"sim": ["--plant", args.plant]} if getattr(args, "plant", None) else {},
    )
    with Launcher(cfg) as launcher:
        where = ", ".join(launcher.endpoints) or f"port {launcher.port}"
        at = f", start {format_pose(start)}" if start is not None else ""
        links = f", connecting to {', '.join(args.connect)}" if args.connect else ""
        sec = (f", TLS as host {host}" + ("" if args.no_acl else ", access control on")) if tls_dir else ""
        print(f"caws launch: router on {where}{links}{sec}, bus {args.can}, "
              f"nodes {', '.join(n.name for n in nodes) or '(none: router only)'}{at}", file=sys.stderr, flush=True)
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
