"""``caws sim``: run the simulated plant in the foreground (the same node as ``python -m sim``).

The flags live here, not in :mod:`sim.node`, so that building the ``caws`` parser (``caws --help``)
does not import numpy, cantools and python-can; :func:`run` imports the node.
"""

from __future__ import annotations

import argparse

from bridge.shell.node import add_common_arguments

HELP = "run the simulated wheel modules and rigid body on a CAN bus (WHEEL_CMD in, WHEEL_FB and pose out)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``caws sim`` and ``python -m sim``: the common node flags plus the sim's own.

    The tuning flags default to ``None`` = the :class:`sim.params.SimParams` default (quoted in the
    help; ``tests/test_sim_core.py`` checks that the quotes stay true).
    """
    add_common_arguments(parser)
    parser.add_argument("--map", default=None, metavar="MAP.yaml",
                        help="ROS map_server YAML: report footprint collisions against its blocked cells")
    parser.add_argument("--x", type=float, default=0.0, help="initial x (m, world; default 0)")
    parser.add_argument("--y", type=float, default=0.0, help="initial y (m, world; default 0)")
    parser.add_argument("--yaw", type=float, default=0.0, help="initial yaw (rad, CCW +; default 0)")
    parser.add_argument("--steer-tau", type=float, default=None, metavar="S",
                        help="steering servo time constant below the rate limit (default: the vehicle "
                             "file's [actuators] value, 0.05 s for the presets)")
    parser.add_argument("--drive-tau", type=float, default=None, metavar="S",
                        help="drive speed-loop time constant below the acceleration limit (default: "
                             "the vehicle file's, 0.1 s for the presets)")
    parser.add_argument("--plant", choices=("kinematic", "dynamic"), default=None,
                        help="physics: kinematic (the wheels' least-squares twist, no mass) or dynamic (a "
                             "MuJoCo rigid body with the vehicle file's [dynamics] mass, inertia and tyre "
                             "friction; needs the mujoco package; docs/plant.md) (default: kinematic)")
    parser.add_argument("--watchdog", type=float, default=None, metavar="S",
                        help="wheel-module command timeout: hold steering, brake, report CMD_TIMEOUT "
                             "(default 0.2 s = 10 WHEEL_CMD cycles)")


def run(args: argparse.Namespace) -> int:
    """Run the node until SIGINT/SIGTERM; errors propagate to the ``caws`` dispatcher."""
    from sim.node import config_from_args
    from sim.node import run as run_node

    return run_node(config_from_args(args))
