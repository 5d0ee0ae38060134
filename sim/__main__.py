"""``python -m sim``: the simulated wheel modules and rigid body (see :mod:`sim.node`)."""

import sys

from bridge.errors import start_up

if __name__ == "__main__":
    with start_up("sim"):
        from bridge.shell.node import node_main
        from sim.command import add_arguments
        from sim.node import config_from_args
        from sim.node import run as run_sim
    sys.exit(node_main(
        "sim", "Simulated C-AWS plant: reads WHEEL_CMD_*, sends WHEEL_FB_*, publishes the pose.",
        add_arguments, lambda args: run_sim(config_from_args(args)),
    ))
