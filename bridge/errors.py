"""One exception tree for the whole stack.

Every error a user can cause (a bad vehicle file, a bad frame, an unreachable goal) is a
:class:`StackError`, so command-line shells can turn it into a one-line message and an exit code
instead of a traceback. Errors carry the offending item as attributes so callers can act on them.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager


class StackError(Exception):
    """Base of every error the C-AWS stack raises on purpose."""


class ConfigError(StackError):
    """A configuration file or value is invalid.

    :param message: what is wrong and how to fix it.
    :param source: the file (or other origin) the value came from, if any.
    :param field: the dotted name of the offending field, if any.
    """

    def __init__(self, message: str, *, source: str | None = None, field: str | None = None) -> None:
        prefix = ""
        if source:
            prefix += f"{source}: "
        if field:
            prefix += f"{field}: "
        super().__init__(prefix + message)
        self.source = source
        self.field = field
        self.reason = message


class BusError(StackError):
    """A CAN bus could not be opened or used."""


class CodecError(StackError):
    """A CAN frame could not be encoded or decoded (base of the codec's typed errors)."""


class MessageError(StackError):
    """A zenoh payload is malformed, of the wrong schema, non-finite or out of range."""


class MapError(StackError):
    """An occupancy map file is missing or invalid."""


class PlannerError(StackError):
    """The planner could not produce a trajectory."""


class SolverError(PlannerError):
    """A numerical solver failed (did not converge, or its result failed verification)."""


@contextmanager
def start_up(prog: str) -> Iterator[None]:
    """Turn a :class:`StackError` raised while a process starts (imports included) into one line.

    Module-level set-up (the DBC named by ``$CAWS_DBC``, say) runs at import, before any shell can
    catch it; ``python -m <node>`` entry points import their node inside this, so a bad set-up ends
    the process with ``<prog>: error: <what is wrong and how to fix it>`` and exit 2, not a traceback.
    """
    try:
        yield
    except StackError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
