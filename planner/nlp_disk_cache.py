"""Built NLP solvers cached on disk (CasADi serialization), so a new process skips the NLP build.

Why: every new process (a user's ``caws plan --method c-aws``, a planner worker) builds the NLP of
each new horizon: measured (CPU time, this machine) 77 / 206 / 442 ms at H = 56 / 104 / 161 once the
stage functions are loaded. ``casadi.Function.save`` / ``casadi.Function.load`` of the built
``nlpsol`` (fatrop or IPOPT, with its assembled derivative functions and the external compiled
stage library it calls) costs 40 / 73 / 119 ms to load instead, at 4.7 / 8.7 / 13.5 MB per file.

The key (:func:`solver_key`) is everything the built solver depends on: the vehicle, the horizon,
the model and solver options (their reprs), the CasADi version and the source of the modules
that assemble it (any edit makes new keys; a stale solver is never loaded). The entry is the saved
function plus a JSON sidecar with the stage row counts the :class:`planner.ocp.Ocp` layout needs.
A file that cannot be loaded (corrupt, truncated, or whose compiled stage library is gone) is
logged, removed and rebuilt: never a crash.

Not wired in by this module: :func:`planner.ocp.get_ocp` calls :func:`load` before
:func:`planner.ocp.build_ocp` and :func:`store` after it (see the report of issue 12).
Location ``$CAWS_CACHE_DIR/nlp``; bounded by :data:`MAX_ENTRIES` / :data:`MAX_BYTES`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import casadi as ca

from bridge.shell import disk_cache

log = logging.getLogger(__name__)

SUFFIX = ".casadi"
#: 24 horizons × ~9 MB: the buckets one map's plans meet, well under a disk's patience.
MAX_ENTRIES = 24
MAX_BYTES = 256 * disk_cache.MB
_SOURCES = ("ocp.py", "ocp_stage.py", "nlp_io.py")


def _code_digest() -> str:
    here = Path(__file__).resolve().parent
    return disk_cache.content_key("nlp-code", *(disk_cache.source_digest(here / name) for name in _SOURCES
                                                if (here / name).exists()))


def solver_key(vehicle: Any, horizon: int, model: Any, options: Any) -> str:
    """The content key of a built solver (vehicle, horizon, model and solver options, code, CasADi)."""
    return disk_cache.content_key("nlp", repr(vehicle), int(horizon), repr(model), repr(options),
                                  str(getattr(ca, "__version__", "")), _code_digest())


def _paths(key: str, root: Path | None) -> tuple[Path, Path]:
    base = root or disk_cache.cache_dir("nlp")
    fn = disk_cache.entry_path("nlp", key, base, SUFFIX)
    return fn, fn.with_suffix(".json")


def load(key: str, *, root: Path | None = None) -> tuple[ca.Function, dict[str, int]] | None:
    """``(solver, stage row counts)`` stored under ``key``, or None (absent or unusable: then
    logged, removed, and the caller builds it)."""
    if not disk_cache.enabled():
        return None
    fn, meta = _paths(key, root)
    if not (fn.exists() and meta.exists()):  # absent, or still being written (the sidecar comes last)
        return None
    try:
        counts = json.loads(meta.read_text(encoding="utf-8"))["counts"]
        if not (isinstance(counts, dict) and all(isinstance(v, int) for v in counts.values())):
            raise ValueError("malformed stage counts")
        solver = ca.Function.load(str(fn))
    except Exception as exc:  # corrupt, truncated, a missing sidecar or compiled library: rebuild
        disk_cache.discard(fn, f"unloadable: {type(exc).__name__}: {str(exc)[:200]}")
        if meta.exists():
            disk_cache.discard(meta, "its solver was unloadable")
        return None
    disk_cache.touch(fn)
    disk_cache.touch(meta)  # the pair ages together (the sidecars are pruned with their solvers)
    return solver, {str(k): int(v) for k, v in counts.items()}


def store(key: str, solver: ca.Function, counts: dict[str, int], *, root: Path | None = None) -> bool:
    """Save a built solver and its stage row counts under ``key`` (atomic; pruned to the bounds).

    The solvers are pruned to :data:`MAX_ENTRIES` / :data:`MAX_BYTES`; a sidecar goes with its
    solver (:func:`_drop_orphans`). Pruned on their own, by count alone and by their own ages,
    the sidecars of solvers still in use went first, and every such solver was then discarded as
    unloadable and rebuilt (seen as "disk cache: ignoring … .json … FileNotFoundError")."""
    fn, meta = _paths(key, root)
    # The solver first, its sidecar second: a sidecar then always has its solver, and a solver
    # without one (being written by another process, or orphaned) is only "absent" to load().
    ok = disk_cache.write_atomic(fn, lambda tmp: solver.save(tmp), max_entries=MAX_ENTRIES, max_bytes=MAX_BYTES)
    ok = ok and disk_cache.write_atomic(meta, lambda tmp: Path(tmp).write_text(json.dumps({"counts": counts})),
                                        max_entries=4 * MAX_ENTRIES, max_bytes=disk_cache.MB)
    _drop_orphans(fn.parent)
    return ok


def _drop_orphans(directory: Path) -> None:
    """Remove the sidecars whose solver is gone (pruned or discarded)."""
    try:
        sidecars = [p for p in directory.iterdir() if p.suffix == ".json"]
    except OSError:
        return
    for p in sidecars:
        if not p.with_suffix(SUFFIX).exists():
            try:
                p.unlink()
            except OSError:
                pass
