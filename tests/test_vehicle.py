"""The vehicle loader: presets carry the paper's numbers; every kind of bad file names its field."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from bridge.errors import ConfigError
from bridge.model.vehicle import PRESET_DIR, load_vehicle, preset_names

BASE = (PRESET_DIR / "baggage_carrier.toml").read_text()


def test_presets_exist_and_load() -> None:
    assert set(preset_names()) >= {"baggage_carrier", "baggage_carrier_90", "omni", "s_aws", "bicycle"}
    for name in preset_names():
        v = load_vehicle(name)
        assert v.n_wheels == 4
        assert v.wheel_names == ("FL", "FR", "RL", "RR")


def test_baggage_carrier_has_the_papers_numbers() -> None:
    v = load_vehicle("baggage_carrier")
    xs = sorted({w.x for w in v.wheels})
    ys = sorted({w.y for w in v.wheels})
    assert xs[1] - xs[0] == pytest.approx(2.52)  # wheelbase
    assert ys[1] - ys[0] == pytest.approx(1.10)  # track
    assert sum(xs) == pytest.approx(0.0)  # control centre at the geometric centre
    assert v.wheel_radius == 0.25
    for w in v.wheels:
        assert w.steer_min == pytest.approx(-math.radians(75))
        assert w.steer_max == pytest.approx(math.radians(75))
    assert v.max_wheel_speed == 2.5
    assert v.max_wheel_accel == 2.5
    assert v.max_steer_rate == pytest.approx(math.pi / 3)
    assert v.max_yaw_accel == pytest.approx(math.pi / 4)
    fx = [p[0] for p in v.footprint]
    fy = [p[1] for p in v.footprint]
    assert max(fx) - min(fx) == pytest.approx(3.62)
    assert max(fy) - min(fy) == pytest.approx(2.20)


def test_variants() -> None:
    assert load_vehicle("baggage_carrier_90").wheels[0].steer_max == pytest.approx(math.pi / 2)
    assert all(w.unlimited for w in load_vehicle("omni").wheels)
    assert load_vehicle("s_aws").symmetric
    bike = load_vehicle("bicycle")
    rear = [w for w in bike.wheels if w.name.startswith("R")]
    assert all(w.x == 0.0 for w in rear)  # control centre on the rear axle
    assert all(w.steer_max == pytest.approx(math.radians(0.001)) for w in rear)
    # the footprint moves with the body, not with the control centre (authors' bug 10)
    fx = [p[0] for p in bike.footprint]
    assert (max(fx) + min(fx)) / 2 == pytest.approx(1.26)


def test_load_by_path_and_immutability(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text(BASE.replace('name = "baggage_carrier"', 'name = "mine"'))
    v = load_vehicle(f)
    assert v.name == "mine" and v.source == str(f)
    with pytest.raises(AttributeError):
        v.max_wheel_speed = 3.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        v.positions[0, 0] = 0.0


def _bad(tmp_path: Path, text: str) -> str:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_vehicle(f)
    msg = str(info.value)
    assert str(f) in msg, msg
    return msg


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("wheel_speed_mps = 2.5", "wheel_speed_mps = -2.5", "limits.wheel_speed_mps"),
        ("wheel_speed_mps = 2.5", "wheel_speed_mps = nan", "limits.wheel_speed_mps"),
        ("wheel_speed_mps = 2.5", "wheel_speed_mps = inf", "limits.wheel_speed_mps"),
        ("wheel_speed_mps = 2.5", 'wheel_speed_mps = "fast"', "limits.wheel_speed_mps"),
        ("wheel_speed_mps = 2.5", "wheel_speed_mps = 2500.0", "limits.wheel_speed_mps"),
        ("wheel_speed_mps = 2.5", "", "limits.wheel_speed_mps"),
        ("wheel_accel_mps2 = 2.5", "wheel_accel_mps2 = 0", "limits.wheel_accel_mps2"),
        ("steer_rate_degps = 60.0", "steer_rate_degps = 60.0\nsteer_rate_radps = 1.0", "limits.steer_rate"),
        ("steer_rate_degps = 60.0", "", "limits.steer_rate"),
        ("wheel_radius_m = 0.25", "wheel_radius_m = true", "wheel_radius_m"),
        ('mode = "independent"', 'mode = "crabwise"', "steering.mode"),
        ("steer_min_deg = -75.0", "steer_min_deg = 80.0", "wheels[0].steer_min"),
        ("steer_min_deg = -75.0", "steer_min_deg = -200.0", "wheels[0].steer_min"),
        ('name = "FR"', 'name = "FL"', "wheels[1].name"),
        ("length_m = 3.62", "length_m = 0.0", "footprint.box.length_m"),
        ("steer_time_constant_s = 0.05", "steer_time_constant_s = -0.05", "actuators.steer_time_constant_s"),
        ("drive_time_constant_s = 0.10", "drive_time_constant_s = 50.0", "actuators.drive_time_constant_s"),
        ("drive_time_constant_s = 0.10", 'drive_time_constant_s = "slow"', "actuators.drive_time_constant_s"),
        ("drive_time_constant_s = 0.10", "drive_tau = 0.1", "actuators.drive_tau"),
        ("mass_kg = 1200.0", "mass_kg = 0.0", "dynamics.mass_kg"),
        ("mass_kg = 1200.0", "mass_kg = 100.0", "dynamics.mass_kg"),  # less than the 4 wheel modules
        ("mass_kg = 1200.0", "mass_kg = 1.2e9", "dynamics.mass_kg"),
        ("friction_coeff = 0.8", 'friction_coeff = "dry"', "dynamics.friction_coeff"),
        ("friction_coeff = 0.8", "friction_coeff = -0.8", "dynamics.friction_coeff"),
        ("cg_height_m = 0.6", "cg_height_m = nan", "dynamics.cg_height_m"),
        ("cg_height_m = 0.6", "cg_x_m = 500.0", "dynamics.cg_x_m"),
        ("friction_coeff = 0.8", "mu = 0.8", "dynamics.mu"),
    ],
)
def test_bad_field_is_named(tmp_path: Path, old: str, new: str, field: str) -> None:
    assert old in BASE
    msg = _bad(tmp_path, BASE.replace(old, new, 1))
    assert field in msg, msg


def test_actuator_lags_are_optional_and_read_from_the_file(tmp_path: Path) -> None:
    v = load_vehicle("baggage_carrier")
    assert (v.steer_time_constant, v.drive_time_constant) == (0.05, 0.10)
    f = tmp_path / "plain.toml"
    f.write_text(BASE.split("[actuators]")[0])  # a file of the contract's fields only
    assert (load_vehicle(f).steer_time_constant, load_vehicle(f).drive_time_constant) == (0.05, 0.10)
    f.write_text(BASE.replace("drive_time_constant_s = 0.10", "drive_time_constant_s = 0.25"))
    assert load_vehicle(f).drive_time_constant == 0.25
    assert load_vehicle(f).with_steer_limits(-1.0, 1.0).drive_time_constant == 0.25  # variants keep it


def test_dynamics_are_optional_defaulted_and_kept_by_variants(tmp_path: Path) -> None:
    from bridge.model.methods import symmetric_steering
    from bridge.model.vehicle import Dynamics

    v = load_vehicle("baggage_carrier")
    assert v.dynamics == Dynamics()  # the presets write the defaults out
    assert v.dynamics.cg(v) == (0.0, 0.0)
    assert load_vehicle("bicycle").dynamics.cg(load_vehicle("bicycle")) == (1.26, 0.0)  # centre of the wheels
    # derived drive torque: 1.5 x 1200 kg x 2.5 m/s² x 0.25 m / 4 wheels
    assert v.dynamics.drive_torque_limit(v) == pytest.approx(281.25)
    f = tmp_path / "plain.toml"
    f.write_text(BASE.split("[dynamics]")[0])
    assert load_vehicle(f).dynamics == Dynamics()
    f.write_text(BASE.replace("friction_coeff = 0.8", "friction_coeff = 0.3\ndrive_torque_max_nm = 150.0"))
    mine = load_vehicle(f)
    assert (mine.dynamics.friction_coeff, mine.dynamics.drive_torque_limit(mine)) == (0.3, 150.0)
    assert mine.with_steer_limits(-1.0, 1.0).dynamics == mine.dynamics
    assert symmetric_steering(mine).dynamics == mine.dynamics


def test_dynamics_yaw_inertia_below_the_wheel_modules_is_refused(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    from sim.dynamics import DynamicPlant

    f = tmp_path / "light.toml"
    f.write_text(BASE.replace("yaw_inertia_kgm2 = 1800.0", "yaw_inertia_kgm2 = 50.0"))
    with pytest.raises(ConfigError, match=r"yaw_inertia_kgm2.*wheel modules alone"):
        DynamicPlant(load_vehicle(f))


def test_too_few_wheels(tmp_path: Path) -> None:
    head, *wheels = BASE.split("[[wheels]]")
    text = head + "[[wheels]]" + wheels[0] + "[[wheels]]" + wheels[1].split("[footprint]")[0]
    text += "[footprint]" + BASE.split("[footprint]")[1]
    assert "at least 3 wheels" in _bad(tmp_path, text)


def test_self_intersecting_polygon(tmp_path: Path) -> None:
    text = BASE.split("[footprint]")[0] + "[footprint]\npolygon_m = [[0, 0], [1, 1], [1, 0], [0, 1]]\n"
    msg = _bad(tmp_path, text)
    assert "footprint" in msg and "valid" in msg


def test_polygon_orientation_is_normalised(tmp_path: Path) -> None:
    cw = "[footprint]\npolygon_m = [[-1, -1], [-1, 1], [1, 1], [1, -1]]\n"
    f = tmp_path / "cw.toml"
    f.write_text(BASE.split("[footprint]")[0] + cw)
    pts = load_vehicle(f).footprint
    area2 = sum(pts[i][0] * pts[(i + 1) % 4][1] - pts[(i + 1) % 4][0] * pts[i][1] for i in range(4))
    assert area2 > 0  # counter-clockwise


def test_toml_syntax_error_and_missing_file(tmp_path: Path) -> None:
    assert "TOML syntax error" in _bad(tmp_path, "name = \n")
    with pytest.raises(ConfigError, match="cannot read"):
        load_vehicle(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="unknown vehicle preset"):
        load_vehicle("hovercraft")


@pytest.mark.parametrize(
    ("old", "new", "field", "hint"),
    [
        ('wheel_radius_m = 0.25', 'wheel_radius_m = 0.25\nwheelbase_m = -2.52', "wheelbase_m", None),
        ("wheel_speed_mps = 2.5", "wheel_speed_mps = 2.5\nwheel_speed_max_mps = 1.0", "limits.wheel_speed_max_mps",
         "wheel_speed_mps"),
        ("wheel_speed_mps = 2.5", "wheel_sped_mps = 2.5", "limits.wheel_sped_mps", "wheel_speed_mps"),
        ('mode = "independent"', 'mode = "independent"\nmodee = "x"', "steering.modee", "mode"),
        ("x_m = 1.26", "x_m = 1.26\nz_m = 0.3", "wheels[0].z_m", None),
        ("length_m = 3.62", "lenght_m = 3.62", "footprint.box.lenght_m", "length_m"),
        ("drive_time_constant_s = 0.10", "drive_tau = 0.1", "actuators.drive_tau", None),
    ],
)
def test_unknown_keys_are_errors_naming_the_key_and_the_closest_valid_one(
    tmp_path: Path, old: str, new: str, field: str, hint: str | None
) -> None:
    assert old in BASE
    msg = _bad(tmp_path, BASE.replace(old, new, 1))
    assert field in msg and "unknown key" in msg, msg
    if hint is not None:
        assert f"did you mean {hint!r}" in msg, msg


def test_front_and_rear_wheels_swapped_are_refused(tmp_path: Path) -> None:
    def swap(text: str, a: str, b: str) -> str:
        return text.replace(a, "TMP").replace(b, a).replace("TMP", b)

    swapped = swap(BASE, "x_m = 1.26", "x_m = -1.26")
    msg = _bad(tmp_path, swapped)
    assert "wheels.FL.x_m" in msg and "ahead of RL" in msg, msg
    left_right = swap(BASE, "y_m = 0.55", "y_m = -0.55")
    assert "left of FR" in _bad(tmp_path, left_right)
