"""A 6-wheel robot for tests: its DBC (the shipped one plus middle wheel modules ML, MR) and vehicle file.

The DBC is made from the shipped text by copying everything that concerns the front-left module
(message blocks, comments, cycle-time attributes, value tables) under new IDs, so the copy differs
from the original only in what a 6-wheel bus needs.
"""

from __future__ import annotations

import re
from pathlib import Path

from dbc import DBC_PATH

#: new module name -> (WHEEL_CMD id, WHEEL_FB id), copied from FL (0x100 / 0x110)
MIDDLE = {"ML": (0x104, 0x114), "MR": (0x105, 0x115)}
SOURCE = ("FL", 0x100, 0x110)


def _block(text: str, frame_id: int) -> str:
    """The ``BO_`` line of ``frame_id`` and its ``SG_`` lines."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"BO_ {frame_id} "))
    end = start + 1
    while end < len(lines) and lines[end].startswith(" SG_"):
        end += 1
    return "\n".join(lines[start:end])


def six_wheel_dbc(text: str | None = None, drop: tuple[str, ...] = ()) -> str:
    """The 6-module DBC text; ``drop``: message names to leave out (to build broken variants)."""
    src = DBC_PATH.read_text() if text is None else text
    name, cmd_id, fb_id = SOURCE
    out = src.replace("BU_: VCU WM_FL", "BU_: VCU WM_FL " + " ".join(f"WM_{w}" for w in MIDDLE), 1)
    extra_blocks: list[str] = []
    extra_lines: list[str] = []
    for wheel, (new_cmd, new_fb) in MIDDLE.items():
        for old_id, new_id in ((cmd_id, new_cmd), (fb_id, new_fb)):
            block = _block(src, old_id)
            new_block = block.replace(f"BO_ {old_id} ", f"BO_ {new_id} ").replace(f"_{name}:", f"_{wheel}:")
            new_block = new_block.replace(f"WM_{name}", f"WM_{wheel}")
            msg = re.match(r"BO_ \d+ (\w+):", new_block)
            if msg and msg.group(1) in drop:
                continue
            extra_blocks.append(new_block)
            for line in src.splitlines():
                if re.match(rf"^(CM_ (BO_|SG_) {old_id} |BA_ \"GenMsgCycleTime\" BO_ {old_id} |VAL_ {old_id} )", line):
                    moved = line.replace(f" {old_id} ", f" {new_id} ", 1)
                    extra_lines.append(moved.replace(f"WM_{name}", f"WM_{wheel}"))
    anchor = _block(src, 0x120)  # insert the new messages before VCU_STATUS
    out = out.replace(anchor, "\n\n".join([*extra_blocks, anchor]), 1)
    return out.rstrip("\n") + "\n" + "\n".join(extra_lines) + "\n"


SIX_WHEEL_TOML = """
name = "six_wheeler"
description = "Six independently steered wheels (test robot): wheelbase 2.4 m, track 1.1 m, +-75 deg."
wheel_radius_m = 0.25

[limits]
wheel_speed_mps = 2.0
wheel_accel_mps2 = 2.0
steer_rate_degps = 60.0
yaw_rate_degps = 45.0
yaw_accel_degps2 = 45.0

[steering]
mode = "independent"

[footprint]
box = { length_m = 3.5, width_m = 2.2, center_x_m = 0.0, center_y_m = 0.0 }
""" + "".join(
    f"""
[[wheels]]
name = "{n}"
x_m = {x}
y_m = {y}
steer_min_deg = -75.0
steer_max_deg = 75.0
"""
    for n, x, y in (("FL", 1.2, 0.55), ("FR", 1.2, -0.55), ("ML", 0.0, 0.55), ("MR", 0.0, -0.55),
                    ("RL", -1.2, 0.55), ("RR", -1.2, -0.55))
)


def write_six_wheeler(folder: Path) -> tuple[Path, Path]:
    """Write ``six.dbc`` and ``six_wheeler.toml`` into ``folder``; their paths."""
    dbc = folder / "six.dbc"
    dbc.write_text(six_wheel_dbc())
    vehicle = folder / "six_wheeler.toml"
    vehicle.write_text(SIX_WHEEL_TOML)
    return dbc, vehicle
