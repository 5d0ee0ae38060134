"""ruff and mypy over the whole tree, as tests: the README's one test command (and so CI) runs them.

The configuration is in pyproject.toml ([tool.ruff], [tool.mypy], with a strict list for the cores
and the shared model). The versions are pinned in the ``test`` extra so a landed tree stays green.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_ruff_is_clean() -> None:
    out = _run("ruff", "check", "--no-cache", ".", timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_mypy_is_clean() -> None:
    # its own cache under the tree (ignored by git): a cold run takes ~15 s here, a warm one ~2 s
    out = _run("mypy", timeout=600)
    assert out.returncode == 0, out.stdout[-20000:] + out.stderr
