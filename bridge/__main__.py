"""``python -m bridge``: the CAN ⇄ zenoh mirror node."""

import sys

from bridge.mirror import main

sys.exit(main())
