"""``caws vehicle``: list the shipped presets, or check and show a vehicle file."""

from __future__ import annotations

import argparse
import math

from bridge.model.vehicle import load_vehicle, preset_names

HELP = "list vehicle presets, or validate and show a vehicle (preset name or .toml file)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("vehicle", nargs="?", help="preset name or path of a vehicle .toml file")


def run(args: argparse.Namespace) -> int:
    if not args.vehicle:
        for name in preset_names():
            print(f"{name:20s} {load_vehicle(name).description}")
        return 0
    v = load_vehicle(args.vehicle)
    print(f"{v.name}: {v.description}")
    print(f"  source          {v.source}")
    print(f"  steering mode   {v.steering_mode}")
    print(f"  wheel speed     <= {v.max_wheel_speed:g} m/s, accel <= {v.max_wheel_accel:g} m/s^2")
    print(f"  steering rate   <= {math.degrees(v.max_steer_rate):g} deg/s")
    print(f"  yaw rate        <= {math.degrees(v.max_yaw_rate):g} deg/s, "
          f"accel <= {math.degrees(v.max_yaw_accel):g} deg/s^2")
    print(f"  actuator lags   steering {v.steer_time_constant:g} s, drive {v.drive_time_constant:g} s")
    for w in v.wheels:
        print(f"  wheel {w.name:3s} at ({w.x:+.3f}, {w.y:+.3f}) m, steer "
              f"[{math.degrees(w.steer_min):+.3f}, {math.degrees(w.steer_max):+.3f}] deg")
    print("  footprint       " + ", ".join(f"({x:+.2f}, {y:+.2f})" for x, y in v.footprint))
    return 0
