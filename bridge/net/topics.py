"""Key expressions of the stack (DESIGN §4, a contract). All live under ``caws/<robot>``."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from bridge.errors import ConfigError

DEFAULT_ROBOT = "robot0"
ROBOT_ENV = "CAWS_ROBOT"
_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")


def check_chunk(value: str, what: str) -> str:
    """Validate one key-expression chunk (robot name, node, channel): no ``/``, ``*``, ``$``, ``?``."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ConfigError(
            f"{what} {value!r} is not a valid key chunk; use letters, digits, '_', '-' or '.'"
        )
    return value


def resolve_robot(robot: str | None = None) -> str:
    """The robot name: the argument, else ``$CAWS_ROBOT``, else ``robot0``."""
    return check_chunk(robot or os.environ.get(ROBOT_ENV) or DEFAULT_ROBOT, "robot name")


@dataclass(frozen=True, slots=True)
class Keys:
    """Every key expression of one robot."""

    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        check_chunk(self.robot, "robot name")

    @property
    def root(self) -> str:
        return f"caws/{self.robot}"

    @property
    def goal(self) -> str:
        return f"{self.root}/goal"

    @property
    def plan(self) -> str:
        return f"{self.root}/planner/plan"

    @property
    def trajectory(self) -> str:
        return f"{self.root}/planner/trajectory"

    @property
    def body_twist(self) -> str:
        return f"{self.root}/cmd/body_twist"

    @property
    def estop(self) -> str:
        return f"{self.root}/cmd/estop"

    @property
    def estop_clear(self) -> str:
        """Where a secured deployment's VCU takes E-stop *clears* from (ACL: operator only)."""
        return f"{self.root}/cmd/estop/clear"

    @property
    def pose(self) -> str:
        return f"{self.root}/state/pose"

    @property
    def sim_reset(self) -> str:
        return f"{self.root}/sim/reset"

    @property
    def vcu_status(self) -> str:
        return f"{self.root}/vcu/status"

    @property
    def follower_status(self) -> str:
        return f"{self.root}/follower/status"

    def can_frames(self, channel: str) -> str:
        return f"{self.root}/can/{check_chunk(channel, 'CAN channel')}/frames"

    def can_signals(self, channel: str, message: str) -> str:
        return f"{self.root}/can/{check_chunk(channel, 'CAN channel')}/signals/{check_chunk(message, 'message')}"

    def acl_denials(self, host: str) -> str:
        """A router's access-control denial counts (published by that host's launcher)."""
        return f"{self.root}/net/acl/{check_chunk(host, 'host name')}"

    @property
    def acl_denials_all(self) -> str:
        return f"{self.root}/net/acl/*"

    def alive(self, node: str) -> str:
        return f"{self.root}/alive/{check_chunk(node, 'node name')}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/*"
