"""The CAN contract of the stack: ``caws.dbc`` and a tiny loader.

The DBC is the single source of truth for frame IDs, layouts, scaling, ranges, cycle times and the
set of wheel modules on the bus. A robot whose bus differs (another wheel count, other IDs) sets
``CAWS_DBC`` to its own DBC file: every process of the stack then reads that one instead of the
shipped ``caws.dbc`` (the launcher's children inherit the variable).
"""

from __future__ import annotations

import os
from functools import cache
from importlib.resources import files
from pathlib import Path

import cantools
from cantools.database.can import Database

#: Path of the shipped DBC (inside the installed package, so a wheel works outside the checkout).
DBC_PATH: Path = Path(str(files(__name__).joinpath("caws.dbc")))
#: Environment variable naming the DBC file of this robot's bus (default: the shipped one).
DBC_ENV = "CAWS_DBC"


def active_path() -> Path:
    """The DBC the stack uses: ``$CAWS_DBC`` if set, else the shipped :data:`DBC_PATH`.

    :raises FileNotFoundError: ``$CAWS_DBC`` names no readable file (the message says how to fix it).
    """
    chosen = os.environ.get(DBC_ENV, "").strip()
    if not chosen:
        return DBC_PATH
    path = Path(chosen).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"{DBC_ENV}={chosen}: no such DBC file; give the path of your bus's DBC "
                                f"or unset {DBC_ENV} to use the shipped {DBC_PATH.name}")
    return path


@cache
def load_database(path: str | None = None) -> Database:
    """Load the DBC with ``strict=True`` (overlapping or ill-fitting signals are errors).

    :param path: a DBC file; None: :func:`active_path` (``$CAWS_DBC`` or the shipped one).

    Cached: the database is immutable in practice and every process needs it once.
    """
    db = cantools.database.load_file(str(path or active_path()), strict=True)
    assert isinstance(db, Database)
    return db
