"""The registry of planning methods: one record per method, the only list of them in the stack.

A method is data every process may read (bridge is the one package all others import): its name
on the wire (``caws.goal/1`` and ``caws.plan_request/1`` ``method``, ``--method``), the vehicle
variant its search and optimizer plan for, its search and optimizer options, how the follower reads
its trajectories, and how tables and figures show it. The planner (:mod:`planner.methods`) turns a
record into search and optimizer parameters; the CLIs, the message schemas, the demo and the
benchmarks take their choices, labels and colours from here.

Adding a method: one :class:`Method` entry in :data:`REGISTRY` (plus a variant function here if
none of the existing ones fits, and the method's own code, e.g. a new search or optimizer option).

Which vehicle follows a method's plan (:func:`followed_vehicle`): the *described* one — the VCU and
the follower get the vehicle file as it is, whatever variant the method planned for, so a plan that
ignores the limits (OMNI) pays for it in slip on the real wheels, which is what the paper's
comparison measures — unless the record says the robot itself is of the method's kind
(``follow_variant``): S-AWS is a robot whose rear wheels mirror its front ones, so its VCU and its
follower are symmetric too (no lateral velocity at the centre), as on the paper's S-AWS platform.
The sim's wheels are the same in every case (the variant changes no wheel position).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Literal

from bridge.errors import ConfigError

if TYPE_CHECKING:  # only annotations: the message schemas import this module, and stay light
    from bridge.model.vehicle import Vehicle

#: How the follower reads a method's trajectory: ``"smooth"`` (the optimizer's: the twist at a
#: knot is the state velocity there) or ``"piecewise"`` (a raw search path: knot k's twist drives
#: the whole interval after it).
FollowerKind = Literal["smooth", "piecewise"]

#: The vehicle a method plans for, derived from the described one.
VehicleVariant = Callable[["Vehicle"], "Vehicle"]


def as_described(vehicle: Vehicle) -> Vehicle:
    """The vehicle with its own steering limits (C-AWS, and the raw search path)."""
    return vehicle


def without_steer_limits(vehicle: Vehicle) -> Vehicle:
    """The same vehicle with unlimited wheels (``with_steer_limits(−π, π)``: the paper's OMNI)."""
    return vehicle.with_steer_limits(-math.pi, math.pi, name=f"{vehicle.name}+omni")


def symmetric_steering(vehicle: Vehicle) -> Vehicle:
    """Front and rear wheels mirrored, vy = 0 at the centre (the paper's S-AWS: a bicycle with half
    the wheelbase).

    :raises ConfigError: the vehicle has not 4 wheels (FL, FR, RL, RR) to mirror.
    """
    if vehicle.symmetric:
        return vehicle
    if vehicle.n_wheels != 4:
        raise ConfigError(f"s-aws needs a 4-wheel vehicle (FL, FR, RL, RR), {vehicle.name} has {vehicle.n_wheels}")
    return dataclasses.replace(vehicle, steering_mode="symmetric", name=f"{vehicle.name}+s-aws")


@dataclass(frozen=True)
class OptimizerOptions:
    """What a method changes in the optimizer (``planner.optimizer.OptimizerParams``).

    :ivar disable: constraint groups switched off in the NLP (``OptimizerParams.disable``).
    :ivar verify_skip: checks the independent verifier skips (``VerifyParams.skip``): switching a
        group off in the NLP without skipping its check makes every plan fail verification.
    """

    disable: tuple[str, ...] = ()
    verify_skip: tuple[str, ...] = ()


#: The paper's Table I row: Δ|d|, Δθ, λ mean, λ std, v (x, y, yaw), a (x, y, yaw), jerk (x, y, yaw).
PaperTableI = tuple[float, float, float, float, tuple[float, float, float], tuple[float, float, float],
                    tuple[float, float, float]]
#: The paper's Table II row: success, then search, optimize, headless (s per 20 steps, mean, std).
PaperTableII = tuple[float, tuple[float, float], tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class Method:
    """One planning method (see the module docstring for who reads which field)."""

    name: str  #: on the wire and on the command line
    label: str  #: in tables and figure legends (the paper's column name)
    variant: VehicleVariant  #: the vehicle the search and the optimizer plan for
    #: the optimizer stage's options; None: no optimizer, the raw search path is the trajectory
    optimizer: OptimizerOptions | None
    #: overrides of ``planner.search.SearchParams`` fields for this method (none of the paper's
    #: methods has any; a request's own parameters are the base they apply to)
    search: Mapping[str, float | int | bool | str] = field(default_factory=lambda: MappingProxyType({}))
    follower: FollowerKind = "smooth"
    #: True: the VCU and the follower drive the planned-for variant (a robot of the method's own
    #: kind, S-AWS); False: the described vehicle (see the module docstring)
    follow_variant: bool = False
    colour: str = "tab:gray"  #: matplotlib colour in every bench figure
    #: line width in the bench figures; wider lines are drawn first, so coinciding paths stay
    #: visible as nested lines
    width: float = 1.0
    paper_table_i: PaperTableI | None = None
    paper_table_ii: PaperTableII | None = None


#: Every method, in the order of the paper's tables (and of the bench's tables and figures).
REGISTRY: tuple[Method, ...] = (
    Method(
        # the paper's mass-point baseline ("the steering constraint is ignored"; in the authors' code
        # ``wheel_constrain=False``): no steering-angle limits, and here the steering-rate rows (and
        # the re-steer time at stops) are off too, in the NLP and in the verifier. Its trajectories
        # then ask for steering the VCU will rate-limit — the effect the comparison is about. (With
        # the rate rows on, 14 of 100 car-park OMNI trajectories failed verification: an unlimited
        # wheel's velocity swinging past zero between samples.)
        "omni", "OMNI", without_steer_limits,
        OptimizerOptions(disable=("rate", "rate_i", "dwell"), verify_skip=("steer_rate",)),
        colour="tab:purple", width=3.2,
        paper_table_i=(0.236, 0.167, 0.069, 0.24, (1.161, 0.838, 0.186), (0.398, 0.352, 0.156),
                       (29.77, 26.14, 11.96)),
        paper_table_ii=(0.99, (2.9537, 9.7958), (0.2467, 0.2083), (0.1137, 0.0571)),
    ),
    Method(
        "s-aws", "S-AWS", symmetric_steering, OptimizerOptions(), follow_variant=True, colour="tab:orange",
        width=2.4,
        paper_table_i=(0.214, 0.140, 0.015, 0.08, (1.463, 0.068, 0.187), (0.305, 0.157, 0.145),
                       (1.261, 1.200, 0.640)),
        paper_table_ii=(1.00, (0.8038, 0.7884), (2.1572, 0.4868), (1.3876, 0.3268)),
    ),
    Method(
        # the raw search path with the vehicle's own limits, handed straight to the follower
        "search", "W/O Smooth", as_described, None, follower="piecewise", colour="tab:brown", width=1.7,
        paper_table_i=(0.650, 0.224, 0.056, 0.18, (1.770, 0.620, 0.180), (0.423, 0.338, 0.186),
                       (2.481, 2.315, 1.045)),
    ),
    Method(
        "c-aws", "C-AWS", as_described, OptimizerOptions(), colour="tab:blue", width=1.0,
        paper_table_i=(0.154, 0.108, 0.008, 0.04, (1.336, 0.561, 0.125), (0.294, 0.214, 0.076),
                       (1.732, 1.298, 0.801)),
        paper_table_ii=(0.98, (0.5994, 1.4477), (1.5680, 1.2595), (0.9678, 1.0592)),
    ),
)

#: Method names, in registry order (argparse choices, schema choices).
NAMES: tuple[str, ...] = tuple(m.name for m in REGISTRY)
#: The paper's own method: what a request or command that names none plans with.
DEFAULT_METHOD = "c-aws"

_BY_NAME: Mapping[str, Method] = MappingProxyType({m.name: m for m in REGISTRY})
assert len(_BY_NAME) == len(REGISTRY), "two methods share a name"
assert DEFAULT_METHOD in _BY_NAME


def get_method(name: str) -> Method:
    """The record of method ``name``.

    :raises ConfigError: no such method (the message lists the known ones).
    """
    found = _BY_NAME.get(name)
    if found is None:
        raise ConfigError(f"unknown method {name!r}; use one of {', '.join(NAMES)}")
    return found


def follower_kind(name: str) -> FollowerKind:
    """How the follower reads a trajectory labelled ``name``; a label no method has (a trajectory
    from elsewhere) is read as smooth."""
    found = _BY_NAME.get(name)
    return found.follower if found is not None else "smooth"


def followed_vehicle(name: str, vehicle: Vehicle) -> Vehicle:
    """The vehicle whose VCU and follower drive method ``name``'s plans (module docstring).

    :raises ConfigError: unknown method, or a variant the vehicle cannot take (S-AWS on 6 wheels).
    """
    record = get_method(name)
    return record.variant(vehicle) if record.follow_variant else vehicle
