"""``python -m bridge``: the CAN ⇄ zenoh mirror node."""

import sys

from bridge.net.mirror import main

sys.exit(main())
