"""``python -m bridge``: the CAN ⇄ zenoh mirror node."""

import sys

from bridge.errors import start_up

with start_up("bridge"):
    from bridge.net.mirror import main

sys.exit(main())
