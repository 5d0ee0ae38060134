"""The README's pytest-plugin example, verbatim: users copy it, so it must work."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    text = README.read_text()
    m = re.search(r"```python\n(def test_vcu_drives_straight.*?)```", text, re.S)
    assert m, "README example not found"
    return m.group(1)


@pytest.mark.integration
def test_readme_plugin_example(caws_stack) -> None:  # type: ignore[no-untyped-def]
    ns: dict[str, object] = {}
    exec(compile(_example(), str(README), "exec"), ns)
    ns["test_vcu_drives_straight"](caws_stack)  # type: ignore[operator]
