"""CasADi functions as generated C, compiled once into a shared library cached on disk.

Why: CasADi evaluates an SX function in its virtual machine, instruction by instruction; the same
expressions as C run several times faster. The library is named by the digest of its source (with
the flags, compiler, platform and CasADi version: :func:`bridge.shell.c_library.shared_library`), so
a changed model or vehicle never loads a stale library and a new process compiles nothing.
Without a compiler, or if the compile fails, callers keep the VM functions.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import casadi as ca

from bridge.shell import c_library

__all__ = ["compile_functions"]


def compile_functions(fns: list[ca.Function], flags: tuple[str, ...], *, name: str, subdir: str,
                      what: str) -> tuple[list[ca.Function], Path] | None:
    """``fns`` (distinct names) as external functions of one compiled library, in order, and the
    library's path; None without a compiler or if the compile failed (then logged)."""
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for fn in fns:
            gen.add(fn)
        gen.generate(tmp + os.sep)
        src = Path(tmp, f"{name}.c").read_bytes()
    out = c_library.shared_library(name, src, flags, subdir=subdir, salt=str(getattr(ca, "__version__", "")),
                                   what=what)
    if out is None:
        return None
    return [ca.external(fn.name(), str(out)) for fn in fns], out
