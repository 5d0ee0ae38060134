"""``caws vcu``: run the VCU emulator node (the same as ``python -m vcu``)."""

from __future__ import annotations

import argparse

HELP = "run the VCU emulator: body twist -> limited WHEEL_CMD frames on CAN, watchdog, E-stop"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vcu.node import add_arguments as node_arguments

    node_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from bridge.shell.node import setup_node_logging
    from vcu.node import NODE
    from vcu.node import run as run_node

    setup_node_logging(NODE, args.verbose)
    return run_node(args)
