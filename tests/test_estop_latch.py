"""The persisted E-stop latch: fail-safe reading, and a write that is on disk when set() returns."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bridge.errors import ConfigError
from bridge.shell.estop_latch import LatchStore, latch_path, read_latch


def test_missing_is_clear_malformed_or_unreadable_is_latched(tmp_path: Path) -> None:
    path = latch_path("r1", tmp_path)
    assert path == tmp_path / "r1" / "vcu-estop.json"
    assert read_latch(path)[0] is False
    path.parent.mkdir(parents=True)
    for bad in ("", "{", "[]", '{"schema": "caws.vcu_latch/1", "latched": "no"}', '{"latched": false}'):
        path.write_text(bad)
        latched, why = read_latch(path)
        assert latched is True and "treated as latched" in why, bad
    path.unlink()
    path.mkdir()  # a directory where the file should be: cannot be read
    assert read_latch(path)[0] is True


def test_set_is_on_disk_when_it_returns_and_survives_a_new_store(tmp_path: Path) -> None:
    store = LatchStore(latch_path("r1", tmp_path))
    assert store.load() is False
    store.set(True, "test")
    doc = json.loads(store.path.read_text())  # no waiting for the writer thread: kill -9 now loses nothing
    assert doc["latched"] is True and doc["source"] == "test"
    store.close()
    again = LatchStore(store.path)
    assert again.load() is True  # restored: the VCU starts latched
    again.set(False, "clear")
    again.close()
    assert LatchStore(store.path).load() is False
    assert not [p for p in store.path.parent.iterdir() if p.name.endswith(".tmp")]


def test_a_state_dir_that_is_a_file_refuses_to_start(tmp_path: Path) -> None:
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    with pytest.raises(ConfigError, match="--state-dir"):
        LatchStore(latch_path("r1", blocker)).load()
