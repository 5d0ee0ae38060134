"""``caws dump``: a candump-like live view of any CAN bus spec (socketcan, zenoh, virtual).

Lines are in candump's log format (``candump -L``), ``(1700000000.123456) vcan0 123#DEADBEEF``,
so the output pipes into ``python -m cantools decode dbc/caws.dbc`` and a ``--log`` file replays
with ``python -m can.player``. ``--decode`` adds the DBC's signals after each line (indented, so
cantools and can.player skip them); the log file always gets the raw lines only.

This is a command, so it prints to stdout; diagnostics go to logging (stderr).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, TextIO

from bridge.can.candump import CandumpWriter
from bridge.errors import ConfigError

if TYPE_CHECKING:
    import can
    from cantools.database.can import Database

log = logging.getLogger(__name__)

HELP = "candump-like live view of a CAN bus (socketcan, zenoh or virtual), optionally DBC-decoded"

#: How often output (stdout and --log) is flushed at the latest while frames keep arriving.
FLUSH_INTERVAL = 0.2

EXIT_OK = 0
EXIT_INCOMPLETE = 1
EXIT_INTERRUPTED = 130


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--can", metavar="SPEC", default=None,
        help="bus to watch: socketcan:vcan0 (default), zenoh:<channel> or virtual:<channel>; "
             "without it python-can's own config (CAN_INTERFACE, ~/.canrc) is honoured",
    )
    parser.add_argument("--decode", action="store_true",
                        help="print the DBC's decoded signals after each frame")
    parser.add_argument("--dbc", metavar="FILE", default=None,
                        help="DBC for --decode (default: the stack's caws.dbc)")
    parser.add_argument("--log", metavar="FILE", default=None,
                        help="also write the lines to FILE (candump -L format, replayable with can.player)")
    parser.add_argument("-n", "--count", type=int, default=None, metavar="COUNT",
                        help="exit after COUNT frames")
    parser.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                        help="exit after SECONDS in total (exit status 1 if -n COUNT frames "
                             "had not arrived by then)")
    parser.epilog = ("Exit status: 0 done (COUNT frames, or --timeout without -n), 1 --timeout before "
                     "COUNT frames, 2 bad spec or no such bus, 130 interrupted (Ctrl-C, SIGTERM).")


def decode_lines(db: Database, msg: can.Message) -> list[str]:
    """The decoded signals of ``msg`` as indented lines; [] for an ID the DBC does not define."""
    if msg.is_error_frame or msg.is_remote_frame:
        return []
    try:
        message = db.get_message_by_frame_id(msg.arbitration_id)
    except KeyError:
        return []
    try:
        values = message.decode(bytes(msg.data), decode_choices=True, scaling=True)
    except Exception as exc:  # cantools raises several types for a frame that does not fit
        return [f"    {message.name}: cannot decode: {exc}"]
    lines = [f"    {message.name}:"]
    for name, value in values.items():  # type: ignore[union-attr]
        signal_ = message.get_signal_by_name(name)
        unit = f" {signal_.unit}" if signal_.unit else ""
        lines.append(f"        {name}: {value}{unit}")
    return lines


def _load_dbc(path: str | None) -> Database:
    from dbc import DBC_PATH, load_database

    where = path or str(DBC_PATH)
    if not Path(where).is_file():
        raise ConfigError("DBC file not found (give one with --dbc)", source=where)
    try:
        return load_database(path)
    except Exception as exc:
        raise ConfigError(f"cannot load the DBC: {exc}", source=where) from None


class _Terminated(Exception):
    """SIGTERM arrived: leave the receive loop like Ctrl-C, closing the bus on the way out."""


@contextlib.contextmanager
def _sigterm_as_exception() -> Iterator[None]:
    """Turn SIGTERM into an exception so ``kill`` closes the zenoh session (else the exit may hang)."""
    def handler(signum: int, frame: FrameType | None) -> None:
        raise _Terminated()

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (e.g. called from a test thread): nothing to install
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _channel_name(bus: can.BusABC, spec: str | None) -> str:
    """The channel to print: the spec's, else what the bus calls itself (python-can config path)."""
    if spec is not None:
        from bridge.can.bus import parse_bus_spec

        return parse_bus_spec(spec).channel
    for attr in ("channel_id", "channel"):  # VirtualBus keeps its name in channel_id
        value = getattr(bus, attr, None)
        if isinstance(value, (str, int)):
            return str(value)
    return "can0"


def _dump(bus: can.BusABC, channel: str, out: TextIO, logfile: TextIO | None, db: Database | None,
          count: int | None, timeout: float | None) -> int:
    deadline = None if timeout is None else time.monotonic() + timeout
    writer = CandumpWriter(None, channel)
    seen = 0
    last_flush = time.monotonic()
    while count is None or seen < count:
        wait = FLUSH_INTERVAL
        if deadline is not None:
            wait = min(wait, deadline - time.monotonic())
            if wait <= 0:
                break
        msg = bus.recv(timeout=wait)
        now = time.monotonic()
        if msg is not None:
            seen += 1
            line = writer.line(msg)  # stamped by this observer's receive clock, like candump
            out.write(line + "\n")
            if db is not None:
                for extra in decode_lines(db, msg):
                    out.write(extra + "\n")
            if logfile is not None:
                logfile.write(line + "\n")
        if msg is None or now - last_flush >= FLUSH_INTERVAL:
            out.flush()
            if logfile is not None:
                logfile.flush()
            last_flush = now
    out.flush()
    if count is not None and seen < count:
        print(f"caws dump: timeout after {timeout:g} s with {seen} of {count} frames", file=sys.stderr)
        return EXIT_INCOMPLETE
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    from bridge.can.bus import open_bus

    if args.count is not None and args.count < 1:
        raise ConfigError(f"-n/--count must be at least 1, not {args.count}")
    if args.timeout is not None and not args.timeout > 0:
        raise ConfigError(f"--timeout must be a positive number of seconds, not {args.timeout}")
    db = _load_dbc(args.dbc) if args.decode else None
    logfile: TextIO | None = None
    if args.log:
        try:
            logfile = open(args.log, "a", encoding="ascii")  # noqa: SIM115 - closed in finally
        except OSError as exc:
            raise ConfigError(f"cannot open the log file: {exc.strerror}", source=args.log) from None
    try:
        with _sigterm_as_exception():
            bus = open_bus(args.can)
            try:
                log.info("dumping %s", bus.channel_info)
                channel = _channel_name(bus, args.can)
                return _dump(bus, channel, sys.stdout, logfile, db, args.count, args.timeout)
            except (KeyboardInterrupt, _Terminated):
                return EXIT_INTERRUPTED
            except BrokenPipeError:
                # `caws dump | head`: the reader left. Point stdout at devnull so the interpreter's
                # final flush does not raise again.
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, sys.stdout.fileno())
                return EXIT_OK
            finally:
                bus.shutdown()
    except (KeyboardInterrupt, _Terminated):  # interrupted while opening the bus
        return EXIT_INTERRUPTED
    finally:
        if logfile is not None:
            logfile.close()


def main(argv: list[str] | None = None) -> Any:  # pragma: no cover - `python -m bridge.tools.dump`
    from bridge.cli import main as cli_main

    return cli_main(["dump", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
