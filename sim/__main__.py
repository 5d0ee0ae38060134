"""``python -m sim``: the simulated wheel modules and rigid body (see :mod:`sim.node`)."""

from __future__ import annotations

import argparse
import logging
import sys

from bridge.errors import ConfigError, StackError
from bridge.node import setup_node_logging
from sim.command import add_arguments
from sim.node import NODE, config_from_args, run

log = logging.getLogger("sim")


def main(argv: list[str] | None = None) -> int:
    """Parse flags, run the node; a :class:`StackError` becomes one log line and an exit code."""
    parser = argparse.ArgumentParser(
        prog="python -m sim",
        description="Simulated C-AWS plant: reads WHEEL_CMD_*, sends WHEEL_FB_*, publishes the pose.",
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    setup_node_logging(NODE, args.verbose)
    try:
        return run(config_from_args(args))
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    except StackError as exc:
        log.error("%s", exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
