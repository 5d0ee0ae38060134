"""``python -m planner``: the planner service (see :mod:`planner.service`)."""

import sys

from planner.service import main

sys.exit(main())
