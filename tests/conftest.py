"""Shared fixtures of the project's own test suite."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from tests.helpers.net import free_port


@pytest.fixture(autouse=True)
def _own_state_dir(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test gets an empty state dir (the VCU's persisted E-stop latch lives there): a latch
    one test engages must not hold the next one's robot, nor touch the user's ~/.local/state."""
    monkeypatch.setenv("CAWS_STATE_DIR", str(tmp_path_factory.mktemp("state")))


@pytest.fixture
def router_port(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """Host a zenoh router on a fresh loopback port in this process; export it as CAWS_ZENOH_PORT.

    Child processes started by the test inherit the variable and so join this router.
    """
    from bridge.net.session import PORT_ENV, host_router

    port = free_port()
    monkeypatch.setenv(PORT_ENV, str(port))
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    with host_router(port):
        yield port
    os.environ.pop(PORT_ENV, None)
