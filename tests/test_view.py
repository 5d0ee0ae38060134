"""``caws view``: the Foxglove live view — its geometry core, and the real server against a running stack,
read by a minimal WebSocket client written here (RFC 6455 framing), so the test depends on no client
library. The client offers the subprotocols ``foxglove.websocket.v1`` and ``foxglove.sdk.v1``: the
foxglove-sdk 0.30 server selects ``foxglove.sdk.v1`` and refuses a client offering only the older name
(HTTP 400, measured), with the same JSON control messages and binary Message Data frames."""

from __future__ import annotations

import base64
import json
import math
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from bridge.model.messages import encode
from bridge.model.vehicle import load_vehicle
from bridge.tools.view import PathTrace, footprint_world, planned_path, wheel_outlines
from sim.stack_probe import LaunchedStack, poll
from tests.helpers.net import free_port

pytest.importorskip("foxglove")


# --------------------------------------------------------------------------- the geometry core


def test_footprint_and_wheels_are_placed_at_the_pose() -> None:
    v = load_vehicle("baggage_carrier")
    xs = [p[0] for p in v.footprint]
    ys = [p[1] for p in v.footprint]
    assert max(xs) - min(xs) == pytest.approx(3.62) and max(ys) - min(ys) == pytest.approx(2.20)
    # a quarter turn left maps body (bx, by) to (x − by, y + bx)
    world = footprint_world(v, (10.0, 5.0, math.pi / 2))
    for (bx, by), (wx, wy) in zip(v.footprint, world, strict=True):
        assert (wx, wy) == pytest.approx((10.0 - by, 5.0 + bx))
    # a wheel at zero steer is a rectangle of its diameter along x; at 90° along y
    fl = v.wheels[0]
    straight = wheel_outlines(v, (0.0, 0.0, 0.0), [0.0] * 4)[0]
    turned = wheel_outlines(v, (0.0, 0.0, 0.0), [math.pi / 2] * 4)[0]
    span = lambda pts, i: max(p[i] for p in pts) - min(p[i] for p in pts)  # noqa: E731
    assert span(straight, 0) == pytest.approx(2 * v.wheel_radius)
    assert span(turned, 1) == pytest.approx(2 * v.wheel_radius)
    assert sum(p[0] for p in turned) / 4 == pytest.approx(fl.x) and sum(p[1] for p in turned) / 4 == pytest.approx(fl.y)
    assert len(wheel_outlines(v, (0, 0, 0), None)) == v.n_wheels


def test_path_trace_steps_and_bounds() -> None:
    trace = PathTrace(min_step=0.1, max_points=10)
    assert trace.add(0.0, 0.0) and not trace.add(0.05, 0.0) and trace.add(0.1, 0.0)
    for i in range(1, 100):
        trace.add(0.1 + 0.25 * i, 0.0)
    assert len(trace.points) <= 10 and trace.points[0] == (0.0, 0.0)
    assert trace.points[-1] == pytest.approx((0.1 + 0.25 * 99, 0.0))  # the newest point always stays
    assert planned_path({"ok": False, "error": {"code": "x", "message": "y"}}) == []
    assert planned_path({"ok": True, "knots": [{"x": 1, "y": 2}, {"x": 3, "y": 4}]}) == [(1.0, 2.0), (3.0, 4.0)]


# --------------------------------------------------------------------------- a minimal WebSocket client


class WsClient:
    """RFC 6455 client: handshake with a subprotocol, masked client frames, (fragmented) server frames."""

    def __init__(self, port: int, subprotocol: str = "foxglove.websocket.v1, foxglove.sdk.v1",
                 timeout: float = 30.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {subprotocol}\r\n\r\n"
        ).encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError(f"closed during the handshake: {head!r}")
            head += chunk
        head, self.buf = head.split(b"\r\n\r\n", 1)
        self.response = head.decode("latin-1")

    def _exact(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("server closed the connection")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next complete message (1 text, 2 binary); answers pings."""
        parts: list[bytes] = []
        opcode = 0
        while True:
            b0, b1 = self._exact(2)
            op, fin, n = b0 & 0x0F, b0 & 0x80, b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._exact(8))[0]
            mask = self._exact(4) if b1 & 0x80 else None
            data = self._exact(n)
            if mask:
                data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
            if op == 9:
                self.send(data, opcode=10)
                continue
            if op == 8:
                raise ConnectionError("server sent close")
            if op in (1, 2):
                opcode = op
            parts.append(data)
            if fin:
                return opcode, b"".join(parts)

    def send(self, data: bytes, opcode: int = 1) -> None:
        mask = os.urandom(4)
        n = len(data)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 65536:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    def close(self) -> None:
        try:
            self.send(struct.pack(">H", 1000), opcode=8)  # a closing handshake, not a reset
            self.sock.close()
        except OSError:
            pass


def _trajectory_doc() -> dict[str, Any]:
    wheels = [{"name": n, "steer": 0.0, "speed": 0.0, "direction": 1} for n in ("FL", "FR", "RL", "RR")]
    knots = [{"t": float(i), "x": 12.345 + i, "y": 23.456, "yaw": 0.0, "vx": 0.0, "vy": 0.0, "wz": 0.0,
              "phase": 0, "wheels": wheels} for i in range(3)]
    return {"ok": True, "method": "c-aws", "knots": knots, "stamp": time.time(), "seq": 0,
            "timing": {"search_s": 0.0, "optimize_s": 0.0, "headless_s": 0.0}}


@pytest.mark.integration
def test_view_serves_map_robot_paths_and_json_to_a_foxglove_client(tmp_path: Path) -> None:
    port, robot = free_port(), "view0"
    with LaunchedStack(port, robot, tmp_path / "state", nodes="vcu,sim") as stack:
        stack.wait_ready()
        view = subprocess.Popen(
            [sys.executable, "-m", "bridge.cli", "view", "--port", "0", "--zenoh-port", str(port), "--robot", robot],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=stack.env, start_new_session=True,
        )
        lines: list[str] = []
        threading.Thread(target=lambda: lines.extend(view.stderr), daemon=True).start()  # type: ignore[arg-type]
        client = None
        try:
            found = poll(lambda: next((m for m in (re.search(r"ws://127\.0\.0\.1:(\d+)", ln) for ln in lines) if m),
                                      None) or view.poll() is not None, 60, "caws view prints its URL")
            assert view.poll() is None, "".join(lines)
            ws_port = int(found.group(1))
            client = WsClient(ws_port)
            assert " 101 " in client.response.splitlines()[0], client.response
            assert re.search(r"(?im)^sec-websocket-protocol: foxglove\.(sdk|websocket)\.v1", client.response)
            channels: dict[str, dict[str, Any]] = {}
            server_info = None
            deadline = time.monotonic() + 30
            wanted = {"/map", "/robot", "/paths", "/tf", stack.keys.pose, stack.keys.vcu_status,
                      stack.keys.follower_status}
            while not wanted <= set(channels) and time.monotonic() < deadline:
                op, data = client.recv()
                if op == 1:
                    msg = json.loads(data)
                    if msg["op"] == "serverInfo":
                        server_info = msg
                    elif msg["op"] == "advertise":
                        channels.update({c["topic"]: c for c in msg["channels"]})
            assert server_info is not None and wanted <= set(channels), sorted(channels)
            assert channels["/map"]["schemaName"] == "foxglove.Grid"
            assert channels["/robot"]["schemaName"] == "foxglove.SceneUpdate"
            assert channels[stack.keys.pose]["encoding"] == "json"
            assert json.loads(channels[stack.keys.pose]["schema"])["title"] == "caws.pose/1"
            subs = {i + 1: t for i, t in enumerate(["/map", "/robot", "/paths", stack.keys.pose])}
            client.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": sid, "channelId": channels[t]["id"]} for sid, t in subs.items()]}).encode())
            # drive, and hand the view a trajectory with a coordinate we can find in its output
            stack.twist = (0.3, 0.0, 0.0)
            stack.session.put(stack.keys.trajectory, encode("caws.trajectory/1", _trajectory_doc()))
            got: dict[str, list[bytes]] = {t: [] for t in subs.values()}
            marker = struct.pack("<d", 12.345)
            deadline = time.monotonic() + 60

            def done() -> bool:
                return (all(got.values()) and any(marker in p for p in got["/paths"])
                        and len(got[stack.keys.pose]) >= 5)

            while not done() and time.monotonic() < deadline:
                op, data = client.recv()
                if op == 2 and data[0] == 0x01:  # Message Data: opcode, u32 subscription, u64 time, payload
                    sid, _t = struct.unpack_from("<IQ", data, 1)
                    got[subs[sid]].append(data[13:])
                elif op == 1 and json.loads(data)["op"] == "advertise":
                    pass  # late channels
            assert done(), {t: len(v) for t, v in got.items()}
            assert max(len(p) for p in got["/map"]) >= 80 * 50  # the car park's cells travel in the grid
            poses = [json.loads(p) for p in got[stack.keys.pose]]
            assert all(p["schema"] == "caws.pose/1" for p in poses)
            assert poses[-1]["x"] != poses[0]["x"] or poses[-1]["seq"] > poses[0]["seq"]
            stack.twist = None
        finally:
            if client is not None:
                client.close()
            if view.poll() is None:
                os.kill(view.pid, signal.SIGTERM)
            try:
                view.wait(30)
            except subprocess.TimeoutExpired:
                os.kill(view.pid, signal.SIGKILL)
                view.wait(10)
        assert view.returncode == 0, "".join(lines)


def test_view_bad_input_and_missing_package(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", "view", "--port", "70000"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "--port 70000" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    code = (
        "import sys, importlib.abc\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'foxglove' or name.startswith('foxglove.'):\n"
        "            raise ImportError('blocked for the test')\n"
        "sys.meta_path.insert(0, Block())\n"
        "from bridge.cli import main\n"
        "sys.exit(main(['view']))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'caws-stack[view]'" in lines[0], proc.stderr
