"""What each process core offers, as ``typing.Protocol``s: the contract behind the ``caws.cores`` entry points.

Why here: :mod:`sim` runs the VCU core, the follower core and the planner in one process (the
lockstep runner, the benchmark, the demo) but must not import :mod:`vcu` or :mod:`planner`
(DESIGN §2). It finds them through the ``caws.cores`` entry points (``vcu`` → ``vcu.core``,
``follower`` → ``planner.follower``, ``planner`` → ``planner.methods``); these Protocols say which
names those modules must keep offering and with which signatures, so mypy checks both sides and a
refactor of a core cannot silently break the runner. Nothing here runs: :mod:`bridge` still
imports none of the cores.

A core module's own input and output classes (``TwistCommand``, ``CommandInput``, ``PoseSample``,
...) are type parameters of its module Protocol: the runner builds them with the module's
constructors and hands them back to the same module's core, without knowing their class. The
outputs it reads (step outputs, follower decisions) are Protocols of the attributes it reads.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import Field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, TypeVar, runtime_checkable

if TYPE_CHECKING:
    import can

    from bridge.can.codec import CanCodec
    from bridge.model.maps import OccupancyMap
    from bridge.model.trajectory import Trajectory
    from bridge.model.vehicle import Vehicle

__all__ = [
    "FollowerCoreLike",
    "FollowerModule",
    "FollowerOutputLike",
    "FollowerParamsLike",
    "MpcParamsLike",
    "PlanResultLike",
    "PlannerModule",
    "VcuCoreLike",
    "VcuModule",
    "VcuStepLike",
]

TwistT = TypeVar("TwistT")  #: the VCU core's twist-command class
RxT = TypeVar("RxT")  #: the VCU core's received-frame class
CmdT = TypeVar("CmdT")  #: the VCU core's per-step command input
FbT = TypeVar("FbT")  #: the VCU core's per-step feedback input
CmdT_contra = TypeVar("CmdT_contra", contravariant=True)
FbT_contra = TypeVar("FbT_contra", contravariant=True)
PoseT = TypeVar("PoseT")  #: the follower's pose-sample class
PoseT_contra = TypeVar("PoseT_contra", contravariant=True)
ParamsT = TypeVar("ParamsT", bound="FollowerParamsLike")


# --------------------------------------------------------------------------------------------------
# VCU core (entry point ``vcu``)
# --------------------------------------------------------------------------------------------------


class VcuStepLike(Protocol):
    """What one VCU cycle returns that the runner reads: the CAN frames to put on the bus."""

    @property
    def frames(self) -> tuple[can.Message, ...]: ...


class VcuCoreLike(Protocol[CmdT_contra, FbT_contra]):
    """A VCU core instance: one deterministic cycle per call, time passed in."""

    def step(self, command: CmdT_contra | None, feedback: FbT_contra | None, t: float) -> VcuStepLike: ...


@runtime_checkable
class VcuModule(Protocol[TwistT, RxT, CmdT, FbT]):
    """The module registered as core ``vcu``: the core and the constructors of its inputs."""

    def TwistCommand(self, vx: float, vy: float, wz: float, t: float, align: bool = ...) -> TwistT:
        """A body twist (m/s, m/s, rad/s) received at ``t``; ``align``: steer only."""
        ...

    def RxFrame(self, msg: can.Message, t: float) -> RxT:
        """A CAN frame received at ``t``."""
        ...

    def CommandInput(self, twists: tuple[TwistT, ...] = ...) -> CmdT:
        """The twists received since the previous cycle, oldest first."""
        ...

    def FeedbackInput(self, frames: tuple[RxT, ...] = ...) -> FbT:
        """The frames received since the previous cycle, oldest first."""
        ...

    def VcuCore(self, vehicle: Vehicle, config: None = ..., codec: CanCodec | None = ...) -> VcuCoreLike[CmdT, FbT]:
        """A VCU core for ``vehicle`` with its default configuration."""
        ...


# --------------------------------------------------------------------------------------------------
# Follower core (entry point ``follower``)
# --------------------------------------------------------------------------------------------------


class MpcParamsLike(Protocol):
    """The follower's MPC tunables as far as the runner changes them (a frozen dataclass)."""

    __dataclass_fields__: ClassVar[dict[str, Field[Any]]]

    @property
    def max_wall_s(self) -> float: ...


class FollowerParamsLike(Protocol):
    """The follower's tunables as far as the runner changes them (a frozen dataclass)."""

    __dataclass_fields__: ClassVar[dict[str, Field[Any]]]

    @property
    def wall_clock_deadline(self) -> bool: ...

    @property
    def mpc(self) -> MpcParamsLike: ...


class FollowerOutputLike(Protocol):
    """What one follower step decided, as far as the runner reads it."""

    @property
    def twist(self) -> tuple[float, float, float] | None: ...

    @property
    def state(self) -> str: ...

    @property
    def reason(self) -> str: ...

    @property
    def align(self) -> bool: ...


class FollowerCoreLike(Protocol[PoseT_contra]):
    """A follower core instance: ``start(trajectory, now)``, then ``step(now, pose)`` every period."""

    @property
    def t_start(self) -> float: ...

    @property
    def solve_times(self) -> Sequence[float]: ...

    @property
    def late_steps(self) -> int: ...

    def start(self, trajectory: Trajectory, now: float) -> None: ...

    def step(self, now: float, pose: PoseT_contra | None) -> FollowerOutputLike: ...


@runtime_checkable
class FollowerModule(Protocol[ParamsT, PoseT]):
    """The module registered as core ``follower``: the core, its parameters and its pose input."""

    def FollowerParams(self) -> ParamsT:
        """The default tunables."""
        ...

    def PoseSample(
        self, x: float, y: float, yaw: float, vx: float, vy: float, wz: float, t: float
    ) -> PoseT:
        """A measured pose (world) and body twist, received at ``t``."""
        ...

    def FollowerCore(self, vehicle: Vehicle, params: ParamsT | None = ...) -> FollowerCoreLike[PoseT]:
        """A follower core for ``vehicle``."""
        ...


# --------------------------------------------------------------------------------------------------
# Planner (entry point ``planner``)
# --------------------------------------------------------------------------------------------------


class PlanResultLike(Protocol):
    """A plan with the vehicle variant it was planned for."""

    @property
    def trajectory(self) -> Trajectory: ...

    @property
    def method(self) -> str: ...

    @property
    def vehicle(self) -> Vehicle: ...

    @property
    def search_knots(self) -> int:
        """Knots of the search path before optimization (the paper's node count N)."""
        ...


@runtime_checkable
class PlannerModule(Protocol):
    """The module registered as core ``planner``: search + optimizer for a named method."""

    def prepare(self, grid: OccupancyMap, vehicle: Vehicle, params: Any = ..., *, repeated: bool = ...) -> None:
        """Per-map set-up before a search's clock starts; ``repeated``: the process plans many times."""
        ...

    def plan(
        self,
        grid: OccupancyMap,
        start: Sequence[float],
        goal: Sequence[float],
        vehicle: Vehicle,
        method: str = ...,
        *,
        should_cancel: Callable[[], bool] | None = ...,
        start_state: Sequence[float] | None = ...,
        optimize: bool = ...,
        settings: str = ...,
        work_budget: bool = ...,
    ) -> Trajectory:
        """A trajectory from ``start`` to ``goal`` (x m, y m, yaw rad) by ``method``."""
        ...

    def plan_detailed(
        self,
        grid: OccupancyMap,
        start: Sequence[float],
        goal: Sequence[float],
        vehicle: Vehicle,
        method: str = ...,
        *,
        should_cancel: Callable[[], bool] | None = ...,
        start_state: Sequence[float] | None = ...,
        optimize: bool = ...,
        settings: str = ...,
        work_budget: bool = ...,
    ) -> PlanResultLike:
        """:meth:`plan` with the search statistics."""
        ...

    def is_bad_input(self, exc: BaseException) -> bool:
        """True when a planning error blames the request (map, vehicle, poses), not the search budget."""
        ...
