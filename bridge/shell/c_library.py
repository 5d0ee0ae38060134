"""C source compiled into a shared library once per machine, cached on disk by the hash of its source.

Why: two parts of the stack run C: the optimizer's stage functions (CasADi generates their code) and
the search's footprint tests (planner/search_kernel.c). Both compile with the machine's C
compiler on first use and load the library with ``ctypes`` or CasADi; a later process finds the
library under the digest of its source, flags and compiler, and compiles nothing. A changed source is
a new name, so a stale library is never loaded. Writes go to a temporary file renamed into place, so
concurrent processes never load half a file.

No compiler, or a compile error: a warning and ``None``. Callers then fall back to slower code that
computes the same (the CasADi VM, the NumPy footprint tests); nothing fails for want of a compiler.
The compiler is ``$CC``, else ``gcc``, else ``cc``.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bridge.shell.disk_cache import cache_dir

log = logging.getLogger(__name__)

#: s, a compile that takes longer is abandoned (and the slower fallback used).
COMPILE_TIMEOUT_S = 300.0


def compiler() -> list[str] | None:
    """The C compiler command to use: ``$CC`` (split like a shell word list, e.g. ``ccache gcc``),
    else ``gcc`` or ``cc`` on the PATH; None if there is none."""
    env = os.environ.get("CC", "").strip()
    if env:
        return shlex.split(env)
    found = shutil.which("gcc") or shutil.which("cc")
    return [found] if found else None


def shared_library(name: str, source: bytes, flags: tuple[str, ...], *, subdir: str, salt: str = "",
                   what: str = "C code") -> Path | None:
    """The path of ``source`` compiled with ``flags`` into ``$CAWS_CACHE_DIR/<subdir>/<name>_<digest>.so``
    (compiled now if no process did before); None when there is no compiler or the compile fails.

    :param salt: anything else the library depends on (e.g. the code generator's version).
    :param what: what the library holds, for the log messages.
    """
    cc = compiler()
    if cc is None:
        log.warning("no C compiler found (set CC or install gcc): %s runs slower", what)
        return None
    # The machine's architecture and OS are in the key: a home directory shared between an x86 and
    # an ARM host holds one library for each, instead of one that the other cannot load.
    ident = f"\0{' '.join(flags)}\0{' '.join(cc)}\0{platform.machine()}\0{sys.platform}\0{salt}"
    digest = hashlib.sha256(source + ident.encode()).hexdigest()[:20]
    where = "the cache directory"
    part: Path | None = None
    try:
        out = cache_dir(subdir) / f"{name}_{digest}.so"
        where = str(out.parent)
        if out.is_file():
            return out
        t0 = time.perf_counter()
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            src, tmp_so = Path(tmp, f"{name}.c"), Path(tmp, f"{name}.so")
            src.write_bytes(source)
            res = subprocess.run([*cc, *flags, "-shared", "-fPIC", "-o", str(tmp_so), str(src), "-lm"],
                                 capture_output=True, text=True, check=False, timeout=COMPILE_TIMEOUT_S)
            if res.returncode != 0:
                log.warning("compiling %s with %s failed (%s): it runs slower", what, " ".join(cc),
                            (res.stderr or res.stdout).strip()[-500:])
                return None
            # A unique temporary name next to the target (threads and processes may compile at once),
            # renamed into place: readers never load a half-written file.
            fd, tmp_name = tempfile.mkstemp(dir=out.parent, prefix=f".{name}_", suffix=".part")
            os.close(fd)
            part = Path(tmp_name)
            shutil.copyfile(tmp_so, part)
            os.replace(part, out)
            part = None
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        log.warning("compiling %s failed (%s): it runs slower; is %s writable? (set CAWS_CACHE_DIR)", what, exc,
                    where)
        return None
    finally:
        if part is not None:
            part.unlink(missing_ok=True)
    log.info("compiled %s in %.2f s -> %s", what, time.perf_counter() - t0, out)
    return out
