"""pytest fixtures for testing your own code against the emulated VCU (and the sim).

Installed with the package as the ``caws`` pytest plugin (entry point ``pytest11``), so any test
suite in the same environment can use them::

    def test_my_controller(caws_stack):
        stack = caws_stack(nodes=("vcu", "sim"))          # real processes, ready when this returns
        bus = stack.bus()                                  # python-can bus on the same CAN channel
        with stack.stream(stack.keys.body_twist, "caws.body_twist/1", vx=0.5, vy=0.0, wz=0.0):
            frame = stack.wait_frame("WHEEL_CMD_FL", lambda s: s["WHEEL_SPEED"] > 0.45, timeout=20)

Everything started by a fixture is torn down when the test ends, pass or fail. The bus is chosen
with ``--caws-can SPEC`` (default ``zenoh:vcan0``, which needs no kernel support; use
``socketcan:vcan0`` where it exists) or per call. Each stack gets its own router port, so tests
never see each other's traffic.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("caws", "C-AWS vehicle stack fixtures")
    group.addoption(
        "--caws-can", default="zenoh:vcan0", metavar="SPEC",
        help="CAN bus for caws_stack: zenoh:vcan0 (default) or socketcan:vcan0",
    )
    group.addoption("--caws-vehicle", default=None, help="vehicle preset or file for caws_stack")


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Stack:
    """A running process set for one test: router (in this process), nodes, helpers."""

    def __init__(self, launcher: Any, can: str) -> None:
        self.launcher = launcher
        self.can = can
        self.keys = launcher.keys
        self.port: int = launcher.port
        self._buses: list[Any] = []
        self._outboxes: dict[str, Any] = {}
        self._codec: Any = None

    @property
    def session(self) -> Any:
        """A zenoh session connected to the stack (the router's own session)."""
        return self.launcher.session

    def bus(self, **kwargs: Any) -> Any:
        """Open a python-can bus on the stack's CAN channel (closed at teardown)."""
        from bridge.can.bus import open_bus

        if self.can.startswith("zenoh:"):
            kwargs.setdefault("zenoh_port", self.port)
            kwargs.setdefault("robot", self.keys.robot)
        bus = open_bus(self.can, **kwargs)
        self._buses.append(bus)
        return bus

    @property
    def codec(self) -> Any:
        if self._codec is None:
            from bridge.can.codec import CanCodec

            self._codec = CanCodec()
        return self._codec

    def publish(self, key: str, schema: str, **fields: Any) -> None:
        """Publish one JSON message (seq and stamp filled in)."""
        from bridge.model.messages import Outbox

        box = self._outboxes.setdefault(key, Outbox(schema))
        self.session.put(key, box.make(**fields))

    @contextlib.contextmanager
    def stream(self, key: str, schema: str, rate_hz: float = 10.0, **fields: Any) -> Iterator[None]:
        """Publish one message repeatedly (like a follower at 10 Hz) while the block runs."""
        stop = threading.Event()

        def pump() -> None:
            while not stop.is_set():
                self.publish(key, schema, **fields)
                stop.wait(1.0 / rate_hz)

        thread = threading.Thread(target=pump, daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join(timeout=2.0)

    def wait_frame(
        self,
        name: str,
        predicate: Callable[[Mapping[str, Any]], bool] | None = None,
        *,
        timeout: float = 20.0,
        bus: Any = None,
    ) -> Mapping[str, Any]:
        """Receive until a frame ``name`` whose decoded signals satisfy ``predicate`` arrives.

        :raises AssertionError: none within ``timeout`` seconds (with the last one seen).
        """
        bus = bus or (self._buses[0] if self._buses else self.bus())
        want = self.codec.message_id(name)
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            msg = bus.recv(timeout=0.2)
            if msg is None or msg.arbitration_id != want:
                continue
            try:
                signals = dict(self.codec.decode(msg).signals)
            except Exception:
                continue
            last = signals
            if predicate is None or predicate(signals):
                return signals
        raise AssertionError(f"no {name} frame matching the condition within {timeout} s (last: {last})")

    def close(self) -> None:
        for bus in self._buses:
            with contextlib.suppress(Exception):
                bus.shutdown()
        self._buses.clear()
        self.launcher.stop()


@pytest.fixture
def caws_router(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """Host a zenoh router for this test on a free loopback port; yields the port.

    ``CAWS_ZENOH_PORT`` is set for the test, so processes it starts join this router.
    """
    from bridge.net.session import PORT_ENV, host_router

    port = free_loopback_port()
    monkeypatch.setenv(PORT_ENV, str(port))
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    with host_router(port):
        yield port


@pytest.fixture
def caws_stack(
    request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Callable[..., Stack]]:
    """Factory: ``caws_stack(nodes=("vcu",), can=None, vehicle=None, node_args=None)`` → Stack.

    Starts a router and the nodes as real OS processes on the chosen bus and waits until every
    node has declared its liveliness token. Teardown stops all of them, even on failure.
    """
    from bridge.net.session import PORT_ENV
    from bridge.shell.estop_latch import STATE_DIR_ENV
    from bridge.shell.launch import NODES, LaunchConfig, Launcher

    stacks: list[Stack] = []

    def start(
        nodes: Sequence[str] = ("vcu",),
        *,
        can: str | None = None,
        vehicle: str | None = None,
        node_args: Mapping[str, Sequence[str]] | None = None,
        robot: str = "robot0",
        ready_timeout: float = 90.0,
        map: str | None = None,
    ) -> Stack:
        can = can or request.config.getoption("--caws-can")
        vehicle = vehicle or request.config.getoption("--caws-vehicle")
        if can.startswith("socketcan:"):
            from bridge.can.bus import socketcan_available

            ok, reason = socketcan_available(can.split(":", 1)[1])
            if not ok:
                pytest.skip(f"SocketCAN bus {can} not available: {reason}")
        port = free_loopback_port()
        monkeypatch.setenv(PORT_ENV, str(port))
        monkeypatch.delenv("ZENOH_CONFIG", raising=False)
        # a state dir of its own: the VCU persists its E-stop latch there (a latch engaged by one
        # test must not hold the next test's robot, nor touch the user's ~/.local/state)
        monkeypatch.setenv(STATE_DIR_ENV, str(tmp_path_factory.mktemp("caws-state")))
        cfg = LaunchConfig(
            nodes=[NODES[n] for n in nodes], can=can, vehicle=vehicle, robot=robot, zenoh_port=port,
            node_args={k: list(v) for k, v in (node_args or {}).items()}, map=map,
        )
        launcher = Launcher(cfg)
        stack = Stack(launcher, can)
        stacks.append(stack)
        launcher.start_router()
        launcher.start_all()
        launcher.wait_ready(ready_timeout)
        return stack

    try:
        yield start
    finally:
        for stack in reversed(stacks):
            stack.close()
