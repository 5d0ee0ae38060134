"""The README's test command is exactly what CI runs."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_test_command() -> None:
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    m = re.search(r'^TEST_CMD="(.+)"$', ci, re.M)
    assert m, "no TEST_CMD in .ci/run"
    assert f"```sh\n{m.group(1)}\n```" in readme


def _ci_script_with(tmp_path: Path, test_cmd: str, vm_rc: int = 0) -> Path:
    """A copy of `.ci/run` in a scratch tree whose TEST_CMD is `test_cmd` (it `cd`s to its own tree),
    beside a stub `.ci/vcan-vm` that exits ``vm_rc`` (the real one boots a VM)."""
    ci = (ROOT / ".ci" / "run").read_text()
    script = re.sub(r'^TEST_CMD=".+"$', f'TEST_CMD="{test_cmd}"', ci, flags=re.M)
    path = tmp_path / ".ci" / "run"
    path.parent.mkdir(parents=True)
    path.write_text(script)
    (path.parent / "vcan-vm").write_text(f"#!/usr/bin/env bash\necho stub VM \"$1\"\nexit {vm_rc}\n")
    return path


def test_ci_exit_status_is_the_test_commands(tmp_path: Path) -> None:
    """A green run exits 0 and a red one keeps its code: the cleanup trap must not replace it.

    (Regression: under `set -e` a `kill` of the already-gone process group inside the EXIT trap
    turned every green CI run into exit 1.)
    """
    import subprocess

    for code in (0, 3):
        script = _ci_script_with(tmp_path / str(code), f"exit {code}")
        done = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=60)
        assert done.returncode == code, done.stdout + done.stderr
        assert f"== exit code {code}" in done.stdout


def test_ci_fails_loudly_when_the_vm_stage_fails(tmp_path: Path) -> None:
    """A green suite with a failed VM stage is a red run: the kernel path is never skipped silently."""
    import subprocess

    script = _ci_script_with(tmp_path, "exit 0", vm_rc=5)
    done = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 5, done.stdout + done.stderr
    assert "VM stage FAILED" in done.stderr and "stub VM" in done.stdout
