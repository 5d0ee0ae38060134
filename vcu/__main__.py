"""``python -m vcu``: the VCU emulator node (the launcher starts it this way)."""

import sys

from bridge.errors import start_up

if __name__ == "__main__":
    with start_up("vcu"):
        from bridge.shell.node import node_main
        from vcu.command import HELP
        from vcu.node import add_arguments, run
    sys.exit(node_main("vcu", HELP, add_arguments, run))
