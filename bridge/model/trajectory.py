"""The planner's output type, shared by the search, the optimizer, the follower and the CLI.

A :class:`Trajectory` is a sequence of K knots. Knot k holds the pose at time ``t[k]`` and the body
twist *at* that time. For a raw search path the twist is piecewise constant: knot k carries the
twist of the manoeuvre driven from knot k to knot k+1 (right-continuous), and the last knot is the
goal at rest. For an optimized trajectory the twist is the continuous state velocity.

Its JSON form ``caws.trajectory/1`` is a contract (README "Trajectory JSON"):
``{"schema", "ok": true, "method", "vehicle", "timing": {"search_s", "optimize_s", "headless_s", "setup_s"},
"knots": [{"t", "x", "y", "yaw", "vx", "vy", "wz", "phase", "wheels": [{"name", "steer", "speed"}]}]}``
with vx, vy, wz in the body frame, steer in the body frame (rad), speed signed (m/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

SCHEMA = "caws.trajectory/1"


@dataclass(frozen=True)
class Timing:
    """Wall-clock seconds spent producing a trajectory."""

    search_s: float = 0.0  #: Hybrid-A* search (on prepared per-map data: no imports, no map set-up)
    optimize_s: float = 0.0  #: whole optimizer call (build + solve + verify)
    headless_s: float = 0.0  #: the numerical solve alone (the paper's "headless" time)
    #: before the search: module imports and per-map set-up (distance field, primitive tables), ~0
    #: when memoised (a warm process) — kept apart so the fields above measure the work
    setup_s: float = 0.0

    def to_json(self) -> dict[str, float]:
        return {"search_s": self.search_s, "optimize_s": self.optimize_s, "headless_s": self.headless_s,
                "setup_s": self.setup_s}


@dataclass(frozen=True)
class Trajectory:
    """K knots of a planned motion. Arrays are read-only; units SI."""

    t: np.ndarray  #: (K,) s since the start, t[0] = 0, strictly increasing
    pose: np.ndarray  #: (K, 3) world x (m), y (m), yaw (rad, continuous: not wrapped between knots)
    twist: np.ndarray  #: (K, 3) body-frame vx (m/s), vy (m/s), wz (rad/s)
    steer: np.ndarray  #: (K, N) rad, per-wheel steering angle (body frame)
    speed: np.ndarray  #: (K, N) m/s, per-wheel signed contact speed
    direction: np.ndarray  #: (K, N) ±1, the paper's wheel direction flags D_w
    phase: np.ndarray  #: (K,) int ≥ 0, manoeuvre phase index M (boundaries are zero-speed knots)
    wheel_names: tuple[str, ...]
    method: str = "search"
    vehicle: str = ""
    timing: Timing = field(default_factory=Timing)

    def __post_init__(self) -> None:
        for name in ("t", "pose", "twist", "steer", "speed", "direction", "phase"):
            arr = np.array(getattr(self, name), dtype=int if name == "phase" else float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        k = self.t.shape[0]
        n = len(self.wheel_names)
        shapes = {
            "pose": (k, 3), "twist": (k, 3), "steer": (k, n), "speed": (k, n),
            "direction": (k, n), "phase": (k,),
        }
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"Trajectory.{name} has shape {getattr(self, name).shape}, expected {shape}")
        if k < 2:
            raise ValueError("a trajectory needs at least 2 knots")
        if not np.all(np.diff(self.t) > 0.0):
            raise ValueError("Trajectory.t must be strictly increasing")

    @property
    def n_knots(self) -> int:
        return int(self.t.shape[0])

    @property
    def duration(self) -> float:
        """s, time from the first to the last knot."""
        return float(self.t[-1] - self.t[0])

    @property
    def dt(self) -> np.ndarray:
        """(K−1,) s, knot spacing."""
        return np.diff(self.t)

    def to_json(self) -> dict[str, Any]:
        """The ``caws.trajectory/1`` document (yaw of each knot wrapped to [−π, π))."""
        knots = []
        for k in range(self.n_knots):
            x, y, yaw = (float(v) for v in self.pose[k])
            knots.append(
                {
                    "t": float(self.t[k]),
                    "x": x,
                    "y": y,
                    "yaw": (yaw + math.pi) % (2.0 * math.pi) - math.pi,
                    "vx": float(self.twist[k, 0]),
                    "vy": float(self.twist[k, 1]),
                    "wz": float(self.twist[k, 2]),
                    "phase": int(self.phase[k]),
                    "wheels": [
                        {
                            "name": name,
                            "steer": float(self.steer[k, i]),
                            "speed": float(self.speed[k, i]),
                            "direction": int(self.direction[k, i]),
                        }
                        for i, name in enumerate(self.wheel_names)
                    ],
                }
            )
        return {
            "schema": SCHEMA,
            "ok": True,
            "method": self.method,
            "vehicle": self.vehicle,
            "timing": self.timing.to_json(),
            "knots": knots,
        }

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> Trajectory:
        """Inverse of :meth:`to_json` (yaw unwrapped again so it is continuous along the path).

        The document should have been validated (``bridge.model.messages``) first.
        """
        knots = doc["knots"]
        names = tuple(w["name"] for w in knots[0]["wheels"])
        yaw = np.unwrap([float(k["yaw"]) for k in knots])
        timing = doc.get("timing") or {}
        return cls(
            t=np.array([k["t"] for k in knots]),
            pose=np.column_stack([[k["x"] for k in knots], [k["y"] for k in knots], yaw]),
            twist=np.array([[k["vx"], k["vy"], k["wz"]] for k in knots]),
            steer=np.array([[w["steer"] for w in k["wheels"]] for k in knots]),
            speed=np.array([[w["speed"] for w in k["wheels"]] for k in knots]),
            direction=np.array([[w.get("direction", 1) for w in k["wheels"]] for k in knots]),
            phase=np.array([k["phase"] for k in knots]),
            wheel_names=names,
            method=str(doc.get("method", "")),
            vehicle=str(doc.get("vehicle", "")),
            timing=Timing(
                float(timing.get("search_s", 0.0)),
                float(timing.get("optimize_s", 0.0)),
                float(timing.get("headless_s", 0.0)),
                float(timing.get("setup_s", 0.0)),
            ),
        )


def error_document(code: str, message: str) -> dict[str, Any]:
    """The ``caws.trajectory/1`` failure document: ``{"schema", "ok": false, "error": {...}}``."""
    return {"schema": SCHEMA, "ok": False, "error": {"code": code, "message": message}}
