"""The E-stop latch on disk: it survives a crash and restart of the VCU (and of the whole launch).

A latched E-stop is a promise to the person who pressed it: the robot does not move again until
somebody clears it on purpose. A VCU that forgot the latch when the launcher restarted it after a
crash drove off again 1.3 s later. So the VCU shell writes the latch to a small JSON file whenever
it changes and reads it back at start.

Where: ``<state dir>/<robot>/vcu-estop.json``, the state dir being ``--state-dir``, else
``$CAWS_STATE_DIR``, else ``$XDG_STATE_HOME/caws``, else ``~/.local/state/caws`` (the XDG base
directory convention for state that should survive a restart).

Fail safe: a file that exists but cannot be read or parsed counts as *latched* (and says so, with
the fix). Writes are atomic (a temporary file, then a rename) and happen in the cycle that changed
the latch, *before* that cycle's status goes out: once the VCU reports ESTOP, a ``kill -9`` cannot
lose it (the page cache survives the process; measured ~0.1 ms per write). The fsync that makes it
survive a power loss too runs on a thread of its own, so a slow disk never stalls the 50 Hz cycle.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path

from bridge.errors import ConfigError

log = logging.getLogger(__name__)

STATE_DIR_ENV = "CAWS_STATE_DIR"
FILE_NAME = "vcu-estop.json"
SCHEMA = "caws.vcu_latch/1"


def default_state_dir() -> Path:
    """``$CAWS_STATE_DIR``, else ``$XDG_STATE_HOME/caws``, else ``~/.local/state/caws``."""
    env = os.environ.get(STATE_DIR_ENV)
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_STATE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".local" / "state"
    return base / "caws"


def latch_path(robot: str, state_dir: str | Path | None = None) -> Path:
    """The latch file of ``robot``."""
    root = Path(state_dir).expanduser() if state_dir else default_state_dir()
    return root / robot / FILE_NAME


def read_latch(path: Path) -> tuple[bool, str]:
    """(latched, why) from ``path``. Missing → not latched; unreadable or malformed → latched."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return False, "no latch file"
    except OSError as exc:
        return True, f"cannot read {path} ({exc.strerror or exc}): treated as latched"
    try:
        doc = json.loads(text)
        latched = doc["latched"]
        if doc.get("schema") != SCHEMA or not isinstance(latched, bool):
            raise ValueError("not a latch document")
    except (ValueError, KeyError, TypeError) as exc:
        return True, f"{path} is malformed ({exc}): treated as latched"
    state = "latched" if latched else "clear"
    return latched, f"{path}: {state} since {doc.get('since', '?')} ({doc.get('source', '?')})"


def write_latch(path: Path, latched: bool, source: str = "", *, fsync: bool = True) -> None:
    """Write the latch atomically (temporary file, optionally fsync, rename).

    :raises OSError: the state directory cannot be written.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"schema": SCHEMA, "latched": latched, "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "source": source}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(doc, f)
        f.flush()
        if fsync:
            os.fsync(f.fileno())
    os.replace(tmp, path)


def sync_latch(path: Path) -> None:
    """fsync the latch file and its directory (the rename), for power-loss durability."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


class LatchStore:
    """The VCU's persisted E-stop latch: :meth:`load` once at start, :meth:`set` on every change.

    :param path: the latch file (:func:`latch_path`).
    :raises ConfigError: (from :meth:`load`) the state directory cannot be written — better to
        refuse to start than to run with a latch that would be forgotten.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._wanted: tuple[bool, str] | None = None
        self._written: bool | None = None
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None
        self.write_errors = 0

    def load(self) -> bool:
        """Read the latch (fail safe), check the directory is writable, start the writer."""
        latched, why = read_latch(self.path)
        if latched:
            log.warning("E-stop latched from before this start (%s); clear it with `caws estop --clear`", why)
        else:
            log.info("E-stop latch: %s", why)
        try:
            write_latch(self.path, latched, "restored at start" if latched else "start")
        except OSError as exc:
            raise ConfigError(
                f"cannot write the E-stop latch file {self.path} ({exc.strerror or exc}); "
                f"choose a writable directory with --state-dir or ${STATE_DIR_ENV}"
            ) from exc
        self._written = latched
        self._thread = threading.Thread(target=self._run, name="vcu-latch", daemon=True)
        self._thread.start()
        return latched

    def set(self, latched: bool, source: str = "") -> None:
        """Persist a new latch state now (write + rename, no fsync: ~0.1 ms); the writer thread
        then fsyncs it. Never raises: a failed write is counted, logged and retried by the thread."""
        try:
            write_latch(self.path, latched, source, fsync=False)
            self._written = latched
        except OSError as exc:
            self.write_errors += 1
            log.error("cannot write the E-stop latch file %s: %s (retrying)", self.path, exc)
        with self._cond:
            self._wanted = (latched, source)
            self._cond.notify()

    def close(self, timeout: float = 2.0) -> None:
        """Write what is pending, then stop the writer."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._wanted is None and not self._closed:
                    self._cond.wait()
                wanted, self._wanted = self._wanted, None
                closed = self._closed
            if wanted is not None:
                try:
                    if wanted[0] != self._written:  # the write in set() failed: try again
                        write_latch(self.path, *wanted)
                        self._written = wanted[0]
                    else:
                        sync_latch(self.path)
                    log.info("E-stop latch %s written to %s", "set" if wanted[0] else "cleared", self.path)
                except OSError as exc:
                    self.write_errors += 1
                    log.error("cannot write the E-stop latch file %s: %s", self.path, exc)
            if closed:
                return
