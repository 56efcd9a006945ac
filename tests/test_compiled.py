"""The compiled build (setup.py: mypyc) against its Python source: the same numbers, to the bit.

The source runs in a subprocess under LATERAL_CAN_PURE=1 (lateral_can/_source.py), the
compiled build here; each closed loop's whole trace and metrics must be equal (NaN equal to
NaN).  A different rounding anywhere in the chain or the plant shows within a few ticks.
"""

from __future__ import annotations

import ast
import importlib
import json
import os
import subprocess
import sys
from dataclasses import replace
from importlib.machinery import EXTENSION_SUFFIXES
from pathlib import Path

import numpy as np
import pytest

from lateral_can import config, replay
from lateral_can.can.logs import Log
from lateral_can.chain import SACS, TTCS
from lateral_can.scenarios import load, service_config
from lateral_can.sim import SimConfig, run
from same import same

ROOT = Path(__file__).resolve().parent.parent
PURE = bool(os.environ.get("LATERAL_CAN_PURE"))
FORD = ROOT.parent / "shared" / "data" / "ford_fusion"


def compiled_modules() -> list[str]:
    """setup.py's COMPILED, as module names."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    paths = next(ast.literal_eval(node.value) for node in tree.body
                 if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", None) == "COMPILED")
    return [p.removesuffix(".py").replace("/", ".") for p in paths]


def _is_extension(module: str) -> bool:
    return importlib.import_module(module).__file__.endswith(tuple(EXTENSION_SUFFIXES))


def run_case(name: str, ttc: str, sac: str):
    """sim.run of a scenario with its settings; `ttc`, `sac` ("" : the scenario's) another pair."""
    spec = load(name)
    service = service_config(spec)
    chain = replace(service.chain, ttc=ttc, sac=sac, ttc_params=None, sac_params=None) if ttc else service.chain
    return run(spec, SimConfig(chain=chain, safety=service.safety))


def replay_case(log: str, mode: str) -> tuple[dict[str, np.ndarray], dict]:
    """replay of a Ford Fusion log (the codec, the chain, the safety layer, the replay's loop)."""
    db, smap = replay.load(ROOT / "dbc" / "ford_fusion.map.toml")
    rp = replay.Replay(db, smap, replay.ReplayParams(mode))
    result = rp.run(Log(FORD / log, ids=rp.ids))
    return result.trace, result.summary


def field_types() -> dict[str, str]:
    """Every configuration section's field types, as the configuration sees them."""
    sections = {**config._SHELL_SECTIONS, **config._CHAIN_SECTIONS, **config._SAFETY_SECTIONS,
                **{"ttc." + n: p for n, (_, p) in TTCS.items()}, **{"sac." + n: p for n, (_, p) in SACS.items()}}
    return {f"{name}.{key}": repr(hint) for name, cls in sections.items() for key, hint in config._fields(cls).items()}


# The same functions from source: this file imported in a subprocess under LATERAL_CAN_PURE=1.
FROM_SOURCE = f"""
import json, sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
import numpy as np
from test_compiled import _is_extension, compiled_modules, field_types, replay_case, run_case
assert not any(_is_extension(m) for m in compiled_modules()), "the source is not in use"
if sys.argv[1] == "field_types":
    print(json.dumps(field_types()))
elif sys.argv[1] == "replay":
    log, mode, out = sys.argv[2:]
    trace, summary = replay_case(log, mode)
    np.savez(out, **trace)
    json.dump(summary, open(out + ".json", "w"))
else:
    name, ttc, sac, out = sys.argv[1:]
    result = run_case(name, ttc, sac)
    np.savez(out, **result.trace)
    json.dump(result.metrics, open(out + ".json", "w"))
"""


def assert_same_trace(ours: dict[str, np.ndarray], source: str) -> None:
    """Every column of the trace the source run saved to ``source``.npz, equal to the bit (NaN = NaN)."""
    theirs = np.load(source + ".npz")
    assert sorted(theirs.files) == sorted(ours)
    differ = [k for k in ours if not np.array_equal(ours[k], theirs[k], equal_nan=True)]
    assert differ == [], f"{differ}: first difference at row {np.argmax(ours[differ[0]] != theirs[differ[0]])}"


def from_source(*args: str) -> str:
    proc = subprocess.run([sys.executable, "-c", FROM_SOURCE, *args], env={**os.environ, "LATERAL_CAN_PURE": "1"},
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_the_compiled_build_is_in_use():
    """Every module setup.py compiles is imported as its extension (pip install -e . builds them)."""
    if PURE:
        pytest.skip("LATERAL_CAN_PURE: the source is in use")
    modules = compiled_modules()
    assert len(modules) >= 20 and "lateral_can.chain" in modules and "hil.plant" in modules
    source = [m for m in modules if not _is_extension(m)]
    assert source == [], ("imported from source: the install fell back to plain Python (no C compiler?) or is "
                          "older than setup.py's list; pip install -e . again, or test the source with LATERAL_CAN_PURE=1")
    assert not any(_is_extension(f"lateral_can.safety.{m}") for m in ("torque_gate", "override"))  # mutation-tested source


def test_the_configuration_sees_the_sources_field_types():
    """mypyc erases a compiled dataclass' generic annotations (tuple[float, float], Optional[float]);
    config._fields restores them from the defaults: every field of every section, as from source."""
    if PURE:
        pytest.skip("LATERAL_CAN_PURE: no compiled build to compare")
    compiled, source = field_types(), json.loads(from_source("field_types"))
    assert len(source) > 150 and compiled == source


@pytest.mark.parametrize("name, ttc, sac", [
    ("ttc-ramp-0.003", "", ""),          # ABS TTC + VG SMC, the default
    ("bank-lanes", "", ""),              # 76 s, 38 deg bank, the ABS's scheduled reference
    ("sac-square-18", "", ""),           # angle mode
    ("ttc-sine-0.005", "lqr", "abs"),    # a baseline TTC, the ABS SAC
    ("ttc-sine-0.01", "bs", "fg_smc"),
    ("ttc-ramp-0.001", "stanley", "pid"),
])
def test_compiled_and_source_agree_to_the_bit(tmp_path, name, ttc, sac):
    if PURE:
        pytest.skip("LATERAL_CAN_PURE: no compiled build to compare")
    out = str(tmp_path / "source")
    from_source(name, ttc, sac, out)
    ours = run_case(name, ttc, sac)
    assert_same_trace(ours.trace, out)
    timed = ("tick_work_p99_us", "tick_work_p50_us")                 # wall-clock figures
    source = json.loads(Path(out + ".json").read_text())
    assert same({k: v for k, v in ours.metrics.items() if k not in timed}, {k: v for k, v in source.items() if k not in timed})
    assert len(source) == len(ours.metrics) > len(timed) + 10


@pytest.mark.skipif(not FORD.exists(), reason="no ../shared/data/ford_fusion")
@pytest.mark.parametrize("log, mode", [("car_60km.log", "estimate"), ("amarillo.log", "shadow")])
def test_compiled_and_source_replay_a_log_alike(tmp_path, log, mode):
    """The receive side too: a real car's log through the codec, the chain and the safety layer."""
    if PURE:
        pytest.skip("LATERAL_CAN_PURE: no compiled build to compare")
    out = str(tmp_path / "source")
    from_source("replay", log, mode, out)
    trace, summary = replay_case(log, mode)
    assert len(trace["t"]) > 700
    assert_same_trace(trace, out)
    assert same(json.loads(json.dumps(summary)), json.loads(Path(out + ".json").read_text()))
