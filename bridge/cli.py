"""The ``caws`` command: a thin dispatcher over subcommands registered as entry points.

Each subcommand is a module listed in the ``caws.commands`` entry-point group. The module exposes
``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int`` (the exit code). Modules
import their heavy dependencies inside ``run`` so ``caws --help`` stays fast.

Exit codes: 0 success, 1 runtime failure, 2 bad input (usage, files, values), 3 no result found
(planning), 130 interrupted. A :class:`~bridge.errors.StackError` becomes one line on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import re
import sys
from importlib.metadata import entry_points
from types import ModuleType

from bridge.errors import ConfigError, StackError

log = logging.getLogger("caws")

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
EXIT_NOT_FOUND = 3
EXIT_INTERRUPTED = 130


def _commands() -> dict[str, str]:
    eps = entry_points(group="caws.commands")
    return {ep.name: ep.value for ep in sorted(eps, key=lambda e: e.name)}


def _load(module_name: str) -> ModuleType:
    return importlib.import_module(module_name)


def setup_logging(verbosity: int) -> None:
    """Human-readable logs on stderr; ``-v`` for info, ``-vv`` for debug."""
    level = logging.WARNING - 10 * verbosity
    logging.basicConfig(
        level=max(level, logging.DEBUG),
        format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only``, just that subcommand's module is imported."""
    parser = argparse.ArgumentParser(
        prog="caws",
        description="C-AWS vehicle stack: planner, follower, emulated VCU on CAN, simulator.",
    )
    # its own dest: a subcommand's -v (every node has one) must not reset this one to its default
    parser.add_argument("-v", "--verbose", dest="top_verbose", action="count", default=0,
                        help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in _commands().items():
        if only is not None and name != only:
            sub.add_parser(name, add_help=False)
            continue
        try:
            module = _load(module_name)
        except (ImportError, StackError) as exc:
            # A broken or partial install, or a bad set-up found at import (e.g. $CAWS_DBC), must not
            # take the whole CLI down with a traceback.
            sub.add_parser(name, help=f"(unavailable: {exc})")
            if only is not None:
                parser.error(f"command {name!r} is unavailable ({exc}); reinstall the package")
            continue
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


_NEGATIVE_VALUES = re.compile(r"^-(\d|\.\d)[\d.,eE+-]*$")


def join_negative_values(argv: list[str]) -> list[str]:
    """``--start -5,2,0`` → ``--start=-5,2,0``.

    argparse takes a value that starts with ``-`` and is not a plain number for an option, so
    a pose with a negative first coordinate would need the ``=`` form; this accepts both.
    """
    out: list[str] = []
    for arg in argv:
        prev = out[-1] if out else ""
        if _NEGATIVE_VALUES.match(arg) and prev.startswith("--") and "=" not in prev:
            out[-1] = f"{prev}={arg}"
        else:
            out.append(arg)
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``caws`` console script."""
    argv = join_negative_values(list(sys.argv[1:] if argv is None else argv))
    commands = _commands()
    first = next((a for a in argv if not a.startswith("-")), None)
    try:
        parser = build_parser(first if first in commands else None)
    except StackError as exc:  # a command's set-up failed while loading (e.g. a bad $CAWS_DBC)
        print(f"caws: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    args = parser.parse_args(argv)
    # `caws -v vcu` and `caws vcu -v` mean the same
    args.verbose = getattr(args, "verbose", 0) + args.top_verbose
    setup_logging(args.verbose)
    module = getattr(args, "_module", None)
    if module is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except ConfigError as exc:
        print(f"caws {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except StackError as exc:
        print(f"caws {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
