"""The CAN contract of the stack: ``caws.dbc`` and a tiny loader.

The DBC is the single source of truth for frame IDs, layouts, scaling, ranges and cycle times.
"""

from __future__ import annotations

from functools import cache
from importlib.resources import files
from pathlib import Path

import cantools
from cantools.database.can import Database

#: Path of the shipped DBC (inside the installed package, so a wheel works outside the checkout).
DBC_PATH: Path = Path(str(files(__name__).joinpath("caws.dbc")))


@cache
def load_database(path: str | None = None) -> Database:
    """Load the DBC with ``strict=True`` (overlapping or ill-fitting signals are errors).

    Cached: the database is immutable in practice and every process needs it once.
    """
    db = cantools.database.load_file(str(path or DBC_PATH), strict=True)
    assert isinstance(db, Database)
    return db
