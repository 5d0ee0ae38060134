"""``python -m vcu``: the VCU emulator node (the launcher starts it this way)."""

from __future__ import annotations

import argparse
import logging
import sys

from bridge.errors import ConfigError, StackError

log = logging.getLogger("vcu")


def main(argv: list[str] | None = None) -> int:
    """Parse flags, run the node; a :class:`StackError` becomes one log line and an exit code."""
    from bridge.node import setup_node_logging
    from vcu.command import HELP
    from vcu.node import NODE, add_arguments, run

    parser = argparse.ArgumentParser(prog="python -m vcu", description=HELP)
    add_arguments(parser)
    args = parser.parse_args(argv)
    setup_node_logging(NODE, args.verbose)
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    except StackError as exc:
        log.error("%s", exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
