"""``caws plan`` as a user runs it: exit codes, the one-line reasons, the JSON documents, the plot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bridge.model.messages import validate

CAWS = str(Path(sys.executable).with_name("caws"))
START = "12.407198,5.285072,-0.010012"  # the paper's start 0 and end 4
GOAL = "67.362503,4.937557,-0.151903"


def caws_plan(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([CAWS, "plan", *args], capture_output=True, text=True, timeout=120, cwd=cwd)


def test_plans_on_the_shipped_car_park(tmp_path: Path) -> None:
    out, png = tmp_path / "t.json", tmp_path / "t.png"
    r = caws_plan("--start", START, "--goal", GOAL, "--json", str(out), "--plot", str(png), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "trajectory of" in r.stdout and "expansions" in r.stdout and "knots" in r.stdout
    doc = validate("caws.trajectory/1", json.loads(out.read_text()))
    assert doc["ok"] is True and doc["method"] == "c-aws" and doc["vehicle"] == "baggage_carrier"
    first, last = doc["knots"][0], doc["knots"][-1]
    assert (first["x"], first["y"]) == (12.407198, 5.285072)
    assert (last["x"], last["y"]) == (67.362503, 4.937557) and last["yaw"] == pytest.approx(-0.151903)
    assert last["vx"] == last["vy"] == last["wz"] == 0.0
    assert doc["timing"]["search_s"] > 0.0
    with Image.open(png) as img:
        assert img.size[0] > 500
    assert r.stdout.strip().splitlines()[-1] == f"wrote {out}, {png}"  # it says what it wrote


@pytest.mark.parametrize(("option", "path", "needle"), [
    ("--plot", "/nonexistent-dir/x.png", "directory /nonexistent-dir does not exist"),
    ("--plot", "{tmp}/x.txt", "must end in .png or .svg or .pdf"),
    ("--plot", "{tmp}", "is a directory"),
    ("--json", "/nonexistent-dir/t.json", "directory /nonexistent-dir does not exist"),
])
def test_unwritable_output_fails_before_planning(tmp_path: Path, option: str, path: str, needle: str) -> None:
    # a budget of 2 expansions would fail the search (exit 3): exit 2 shows the check came first
    r = caws_plan("--start", START, "--goal", GOAL, "--max-iterations", "2", option, path.format(tmp=tmp_path),
                  cwd=tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"caws plan: error: {option}") and needle in lines[0], lines
    assert r.stdout == ""


@pytest.mark.parametrize(("args", "needle"), [
    (["--start", "1,2", "--goal", GOAL], "X,Y,YAW"),
    (["--start", "a,b,c", "--goal", GOAL], "three numbers"),
    (["--start", "nan,5,0", "--goal", GOAL], "not finite"),
    (["--start", START, "--goal", "inf,1,0"], "not finite"),
    (["--start=-5,5,0", "--goal", GOAL], "outside the map"),  # "=": argparse reads -5 as an option
    (["--start", "24.5,44,0", "--goal", GOAL], "start pose (24.500, 44.000, 0.0000) is in collision"),
    (["--start", START, "--goal", "24.5,44,0"], "goal pose"),
    (["--start", START, "--goal", GOAL, "--map", "nowhere.yaml"], "map file does not exist"),
    (["--start", START, "--goal", GOAL, "--vehicle", "no_such_preset"], "unknown vehicle preset"),
])
def test_bad_input_exits_2_with_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    out = tmp_path / "err.json"
    r = caws_plan(*args, "--json", str(out), cwd=tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("caws plan: error:") and needle in lines[0]
    doc = validate("caws.trajectory/1", json.loads(out.read_text()))
    assert doc["ok"] is False and needle in doc["error"]["message"]


def test_unreadable_map_image_exits_2(tmp_path: Path) -> None:
    (tmp_path / "m.yaml").write_text("image: m.png\nresolution: 1\norigin: [0, 0, 0]\n")
    (tmp_path / "m.png").write_bytes(b"not an image")
    r = caws_plan("--map", "m.yaml", "--start", "1,1,0", "--goal", "2,2,0", cwd=tmp_path)
    assert r.returncode == 2 and "cannot read image" in r.stderr


def test_no_path_exits_3_with_the_error_document(tmp_path: Path) -> None:
    px = np.full((24, 40), 255, np.uint8)  # 20 m × 12 m at 0.5 m; a closed pen on the left
    px[2:22, 2] = px[2:22, 19] = 0
    px[2, 2:20] = px[21, 2:20] = 0
    Image.fromarray(px).save(tmp_path / "pen.png")
    (tmp_path / "pen.yaml").write_text("image: pen.png\nresolution: 0.5\norigin: [0.0, 0.0, 0.0]\n")
    out = tmp_path / "err.json"
    r = caws_plan("--map", "pen.yaml", "--start", "5.5,6,0", "--goal", "15,6,0", "--json", str(out), cwd=tmp_path)
    assert r.returncode == 3, r.stderr
    assert "no path" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    doc = json.loads(out.read_text())
    assert doc["schema"] == "caws.trajectory/1" and doc["ok"] is False and set(doc) == {"schema", "ok", "error"}
    assert doc["error"]["code"] == "no_path" and "no path" in doc["error"]["message"]


def test_budget_exhausted_exits_3(tmp_path: Path) -> None:
    r = caws_plan("--start", START, "--goal", GOAL, "--max-iterations", "2", cwd=tmp_path)
    assert r.returncode == 3 and "2 expansions" in r.stderr


@pytest.mark.parametrize(("argv", "expected"), [
    (["plan", "--start", "-5,2,0", "--goal", "1,-2,0.5"], ["plan", "--start=-5,2,0", "--goal", "1,-2,0.5"]),
    (["plan", "--start=-5,2,0"], ["plan", "--start=-5,2,0"]),
    (["twist", "--wz", "-0.3", "--vx", "1"], ["twist", "--wz=-0.3", "--vx", "1"]),
    (["plan", "--start", "-.5,1e-3,-1"], ["plan", "--start=-.5,1e-3,-1"]),
    (["bench", "-v", "--jobs", "2"], ["bench", "-v", "--jobs", "2"]),  # a short flag is left alone
])
def test_negative_pose_values_need_no_equals_sign(argv: list[str], expected: list[str]) -> None:
    from bridge.cli import join_negative_values

    assert join_negative_values(argv) == expected


PROBE = r"""
import json, sys
import planner.methods as m
seen = {}
search = m.search
def probe(*args, **kwargs):
    seen["csgraph_before_search"] = "scipy.sparse.csgraph" in sys.modules
    return search(*args, **kwargs)
m.search = probe
from bridge.cli import main
rc = main(sys.argv[1:])
seen["ndimage"] = "scipy.ndimage" in sys.modules
seen["csgraph"] = "scipy.sparse.csgraph" in sys.modules
print("PROBE " + json.dumps(seen))
sys.exit(rc)
"""


def _probe_plan(tmp_path: Path, cache: Path) -> tuple[dict[str, bool], dict[str, float]]:
    import os

    out = tmp_path / "p.json"
    env = {**os.environ, "CAWS_CACHE_DIR": str(cache)}
    env.pop("CAWS_DISK_CACHE", None)
    r = subprocess.run([sys.executable, "-c", PROBE, "plan", "--method", "search", "--start", START, "--goal", GOAL,
                        "--json", str(out)], capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if x.startswith("PROBE "))
    return json.loads(line[len("PROBE "):]), json.loads(out.read_text())["timing"]


def test_a_second_process_reads_the_distance_field_from_disk_and_times_no_imports(tmp_path: Path) -> None:
    """Fresh processes: a one-shot plan never imports scipy.sparse.csgraph (~170 ms; the heuristic
    uses the NumPy Dijkstra); the first process computes the distance field (importing
    scipy.ndimage) and stores it, the second reads it and never imports scipy.ndimage."""
    cache = tmp_path / "cache"
    first, timing = _probe_plan(tmp_path, cache)
    assert first == {"csgraph_before_search": False, "ndimage": True, "csgraph": False}
    assert timing["setup_s"] > 0.0 and timing["search_s"] > 0.0
    assert len(list((cache / "maps").glob("field-*.npz"))) == 1
    second, timing = _probe_plan(tmp_path, cache)
    assert second == {"csgraph_before_search": False, "ndimage": False, "csgraph": False}
    assert set(timing) >= {"search_s", "optimize_s", "headless_s", "setup_s"}
