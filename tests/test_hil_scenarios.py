"""Scenario files and hil's independence from the controller.  The scenarios closed loop
are tests/test_scenarios.py (over the virtual bus, and in-process)."""

import ast
import pathlib
import subprocess
import sys

import pytest

from hil import Emulator, scenario
from lateral_can.scenarios import Scenario

HIL = pathlib.Path(scenario.__file__).parent
FORBIDDEN = ("lateral_can.control", "lateral_can.estimation", "lateral_can.chain", "lateral_can.sim")
REQUIRED = ("sac-step-30", "sac-step-200", "sac-square-18", "sac-square-18-fast", "sac-sine-40", "sac-sine-9",
            "sac-ramp-150", "ttc-ramp-0.003", "ttc-sine-0.005", "ttc-sine-0.01", "ttc-ramp-0.001", "bank-13-19",
            "bank-lanes")


def imported_modules(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:                       # relative: inside hil, or up into lateral_can? never
                assert node.level == 1, f"{path}: relative import beyond hil"
                yield f"hil.{node.module or ''}"
            else:
                yield node.module
                yield from (f"{node.module}.{a.name}" for a in node.names)


def test_hil_never_imports_the_controller():
    files = sorted(HIL.rglob("*.py"))
    assert len(files) >= 7
    for path in files:
        for name in imported_modules(path):
            assert not name.startswith(FORBIDDEN), f"{path.name} imports {name}"
            if name.startswith("lateral_can") and name != "lateral_can":
                # physics, profiles, the numeric helpers, and the vehicle interface's codec (what a car's ECUs speak)
                assert name.startswith(("lateral_can.models", "lateral_can.profiles", "lateral_can.numeric",
                                        "lateral_can.can")), \
                    f"{path.name}: {name}"
    # and at run time: importing and running hil loads none of them
    code = ("import sys, hil, hil.scenario; from hil import Emulator; "
            "Emulator(hil.scenario.load('ttc-ramp-0.003')).step(0.1); "
            f"bad = [m for m in sys.modules if m.startswith({FORBIDDEN!r})]; print(bad); sys.exit(bool(bad))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=HIL.parent)
    assert done.returncode == 0, done.stdout + done.stderr


def test_every_required_scenario_ships():
    assert set(REQUIRED) <= set(scenario.names())


@pytest.mark.parametrize("name", scenario.names())
def test_every_file_loads_through_scenario_from_spec_and_has_criteria(name):
    spec = scenario.load(name)
    assert spec["name"] == name and spec["description"]
    sc = Scenario.from_spec(spec)
    assert sc.criteria and set(sc.criteria) <= scenario.METRICS
    assert sc.duration > 0 and sc.mode in ("angle", "cascade")
    Emulator(spec).step(0.05)


def test_load_by_path_and_errors(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('mode = "angle"\nduration = 2.0\nangle_deg = 10.0\n[criteria]\nsteer_err_final_deg = 1.0\n')
    assert scenario.load(p)["name"] == "mine"
    with pytest.raises(ValueError, match="unknown scenario"):
        scenario.load("no-such-scenario")
    for text, match in (('duration = 2.0\nspeeds = 3.0\n', "unknown key"),
                        ('mode = "angle"\nduration = 2.0\n', "needs an angle_deg"),
                        ('duration = 2.0\n[criteria]\nlat_err_maxx_m = 1.0\n', "unknown criterion"),
                        ('duration = 2.0\ncurvature = { kind = "ramp", start = 2.0, end = 1.0, from = 0.0, to = 1.0 }\n',
                         "curvature")):
        p.write_text(text)
        with pytest.raises(ValueError, match=match):
            scenario.load(p)
