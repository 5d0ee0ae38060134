"""The rigid-body plant's MuJoCo model (MJCF text) built from a :class:`~bridge.model.vehicle.Vehicle`. Pure.

Kept apart from the stepping (:mod:`sim.dynamics`) so the model can be read, printed and tested on
its own (``python -c "from sim.dyn_model import build_mjcf; ..."`` gives the XML), and because it is
the one place where the vehicle file's ``[dynamics]`` numbers become masses, inertias and gains.

The model, in the body frame of the vehicle (x forward, y left, z up; origin at the control centre,
at wheel-centre height):

- ``chassis``: a **free joint** (6 DoF) with the vehicle's mass minus the wheel modules', at the
  centre of mass ``(cg_x, cg_y, cg_height − r)``; its yaw inertia is what is left of the whole
  vehicle's once the wheel modules' own and parallel-axis shares are taken out, so the *assembled*
  vehicle has the file's ``yaw_inertia_kgm2`` about its centre of mass. Roll and pitch inertias are
  those of a uniform box of the footprint's length and width and twice the CG height (the file does
  not give them; they only shape how the load moves between wheels). The chassis has no collision
  geometry: only the wheels touch the ground.
- per wheel module ``i``: ``steer_i``, a **hinge about z** at the wheel's (x, y) carrying the fork
  (20 % of the module's mass), with a **position servo** (``steer_kp``, ``steer_kd``); in it
  ``wheel_i``, a **hinge about the fork's y** (the axle) carrying the wheel (80 %: a disc of the
  wheel radius, spin inertia m r²/2) with a **velocity servo** (``drive_kv``) whose torque is
  limited to ``drive_torque_max``. The wheel's collision shape is a sphere of the wheel radius: one
  contact point straight below the axle, a rolling radius that does not depend on the tilt, and
  the cheapest MuJoCo collider against a plane.
- a ground **plane** (z = 0) under gravity 9.81 m/s²; wheel–ground contacts are the only contacts,
  with ``condim = 3`` (normal + two-axis sliding friction, no torsional or rolling friction) on an
  **elliptic** friction cone (Coulomb's law, the same limit in every direction) with the file's
  ``friction_coeff``.
- the integrator is ``implicitfast`` (the servos' damping and the contacts are stiff next to the
  1–2 ms step; explicit Euler would need a far smaller one).

MuJoCo's contacts are soft: below the friction limit a tyre still creeps by a small velocity
(the solver's regularisation), which stands in for a tyre's compliance; above it, it slides at the
Coulomb limit. The contacts' time constant is two MuJoCo steps (``solref``; 4 ms at the default
2 ms step), the stiffest MuJoCo allows: with its default 0.02 s a wheel held by its stiff speed
servo creeps ~0.09 m/s along the ground while accelerating the 1.2 t body at 2.5 m/s² (measured);
at 4 ms ~0.02 m/s, the order of a real tyre's 1–2 % longitudinal slip at that acceleration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.errors import ConfigError
from bridge.model.vehicle import Vehicle

__all__ = ["CONTACT_STEPS", "FORK_SHARE", "GRAVITY", "ModelFigures", "build_mjcf", "model_figures"]

GRAVITY = 9.81  #: m/s²
FORK_SHARE = 0.2  #: share of a wheel module's mass in its steering fork (the rest: the wheel)
_WHEEL_WIDTH = 0.2  #: m, for the wheel disc's inertia only (the collision shape is a sphere)
CONTACT_STEPS = 2  #: the contacts' time constant (``solref``) in MuJoCo steps: the stiffest it allows


@dataclass(frozen=True, slots=True)
class ModelFigures:
    """The masses and inertias the model is built with (all SI), derived from ``[dynamics]``."""

    chassis_mass: float  #: kg
    chassis_inertia: tuple[float, float, float]  #: kg m², about the chassis CG: roll, pitch, yaw
    cg: tuple[float, float, float]  #: m, chassis CG in the body frame (z from wheel-centre height)
    fork_mass: float  #: kg
    fork_inertia: float  #: kg m², each principal axis
    wheel_mass: float  #: kg
    wheel_inertia: tuple[float, float, float]  #: kg m²: about x, the axle (y), z
    torque_max: float  #: N m, drive torque limit
    steer_kp: float  #: N m / rad
    steer_kd: float  #: N m s / rad
    drive_kv: float  #: N m s / rad


def model_figures(vehicle: Vehicle) -> ModelFigures:
    """Masses, inertias and gains of the model; the chassis gets what the wheel modules leave.

    :raises ConfigError: the wheel modules alone would exceed the vehicle's yaw inertia.
    """
    d = vehicle.dynamics
    r = vehicle.wheel_radius
    n = vehicle.n_wheels
    cgx, cgy = d.cg(vehicle)
    m_fork = FORK_SHARE * d.wheel_mass_kg
    m_wheel = d.wheel_mass_kg - m_fork
    i_fork = m_fork * 0.2**2 / 6.0  # a 0.2 m cube
    i_spin = 0.5 * m_wheel * r * r
    i_diam = m_wheel * (3.0 * r * r + _WHEEL_WIDTH**2) / 12.0
    # The yaw inertia the modules take (their own about their steering axes and their parallel-axis share).
    module_yaw = sum(
        (i_fork + i_diam) + d.wheel_mass_kg * ((w.x - cgx) ** 2 + (w.y - cgy) ** 2) for w in vehicle.wheels
    )
    chassis_yaw = d.yaw_inertia_kgm2 - module_yaw
    if chassis_yaw <= 0.0:
        raise ConfigError(
            f"{d.yaw_inertia_kgm2:g} kg m² is less than the wheel modules alone give ({module_yaw:.0f} kg m² "
            "about the centre of mass); give the whole vehicle's yaw inertia",
            source=vehicle.source or None, field="dynamics.yaw_inertia_kgm2",
        )
    m_chassis = d.mass_kg - n * d.wheel_mass_kg
    fp = np.array(vehicle.footprint, dtype=float)
    length, width = (float(v) for v in fp.max(axis=0) - fp.min(axis=0))
    height = 2.0 * d.cg_height_m
    roll = m_chassis * (width**2 + height**2) / 12.0
    pitch = m_chassis * (length**2 + height**2) / 12.0
    return ModelFigures(
        chassis_mass=m_chassis,
        chassis_inertia=(roll, pitch, chassis_yaw),
        cg=(cgx, cgy, d.cg_height_m - r),
        fork_mass=m_fork,
        fork_inertia=i_fork,
        wheel_mass=m_wheel,
        wheel_inertia=(i_diam, i_spin, i_diam),
        torque_max=d.drive_torque_limit(vehicle),
        steer_kp=d.steer_kp_nm_per_rad,
        steer_kd=d.steer_kd_nms_per_rad,
        drive_kv=d.drive_kv_nms_per_rad,
    )


def _g(v: float) -> str:
    """A float in MJCF text: repr, so the model carries the exact binary value."""
    return repr(float(v))


def build_mjcf(vehicle: Vehicle, timestep: float) -> str:
    """The MJCF document of the vehicle on a ground plane.

    Names: joints and actuators ``steer_<wheel>`` and ``drive_<wheel>``, bodies ``chassis``,
    ``fork_<wheel>``, ``wheel_<wheel>``; the free joint is ``chassis``.

    :param timestep: s, MuJoCo's fixed integration step.
    """
    f = model_figures(vehicle)
    mu = vehicle.dynamics.friction_coeff
    r = vehicle.wheel_radius
    if not (math.isfinite(timestep) and timestep > 0.0):
        raise ConfigError(f"must be a positive number of seconds, got {timestep!r}",
                          field="SimParams.dynamic_timestep_s")
    roll, pitch, yaw = f.chassis_inertia
    cx, cy, cz = f.cg
    wx, wy, wz = f.wheel_inertia
    fi = _g(f.fork_inertia)
    # contact time constant: MuJoCo's floor of two steps (default 0.02 s lets a servo-stiff, light
    # wheel creep along the ground by ~0.09 m/s while it accelerates a 1.2 t body; 2 steps: ~0.02 m/s)
    solref = f'solref="{_g(CONTACT_STEPS * timestep)} 1"'
    modules = []
    actuators = []
    for w in vehicle.wheels:
        modules.append(
            f'      <body name="fork_{w.name}" pos="{_g(w.x)} {_g(w.y)} 0">\n'
            f'        <joint name="steer_{w.name}" type="hinge" axis="0 0 1"/>\n'
            f'        <inertial pos="0 0 0" mass="{_g(f.fork_mass)}" diaginertia="{fi} {fi} {fi}"/>\n'
            f'        <body name="wheel_{w.name}">\n'
            f'          <joint name="drive_{w.name}" type="hinge" axis="0 1 0"/>\n'
            f'          <inertial pos="0 0 0" mass="{_g(f.wheel_mass)}" diaginertia="{_g(wx)} {_g(wy)} {_g(wz)}"/>\n'
            f'          <geom name="tyre_{w.name}" type="sphere" size="{_g(r)}" contype="1" conaffinity="0"'
            f' condim="3" friction="{_g(mu)} 0 0" {solref}/>\n'
            f'        </body>\n'
            f'      </body>\n'
        )
        actuators.append(
            f'    <general name="steer_{w.name}" joint="steer_{w.name}" gaintype="fixed" gainprm="{_g(f.steer_kp)}"'
            f' biastype="affine" biasprm="0 {_g(-f.steer_kp)} {_g(-f.steer_kd)}"/>\n'
            f'    <general name="drive_{w.name}" joint="drive_{w.name}" gaintype="fixed" gainprm="{_g(f.drive_kv)}"'
            f' biastype="affine" biasprm="0 0 {_g(-f.drive_kv)}" forcelimited="true"'
            f' forcerange="{_g(-f.torque_max)} {_g(f.torque_max)}"/>\n'
        )
    return (
        f'<mujoco model="caws_{vehicle.name}">\n'
        f'  <compiler angle="radian"/>\n'
        f'  <option timestep="{_g(timestep)}" gravity="0 0 {_g(-GRAVITY)}" integrator="implicitfast"'
        f' cone="elliptic"/>\n'
        f'  <worldbody>\n'
        f'    <geom name="ground" type="plane" size="0 0 1" contype="0" conaffinity="1" condim="3"'
        f' friction="{_g(mu)} 0 0" {solref}/>\n'
        f'    <body name="chassis" pos="0 0 {_g(r)}">\n'
        f'      <freejoint name="chassis"/>\n'
        f'      <inertial pos="{_g(cx)} {_g(cy)} {_g(cz)}" mass="{_g(f.chassis_mass)}"'
        f' diaginertia="{_g(roll)} {_g(pitch)} {_g(yaw)}"/>\n'
        + "".join(modules)
        + '    </body>\n'
        '  </worldbody>\n'
        '  <actuator>\n'
        + "".join(actuators)
        + '  </actuator>\n'
        '</mujoco>\n'
    )
