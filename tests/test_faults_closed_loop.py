"""Every fault of issue #4 in the closed loop over python-can's virtual bus.

The emulated car (hil) injects the fault on the bus; the service must detect it, have the
torque at zero within 3 ticks of the detection, and engage again after the fault is gone
and the driver switches off and on.  Step-locked (demo --fast), so the runs are exact.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from hil.scenario import validate
from lateral_can.config import load_config
from lateral_can.demo import run_demo
from lateral_can.safety.engagement import State
from lateral_can.safety.flags import Fault

START, END = 2.0, 3.0          # the fault's window (most cases)
OFF, ON = 4.2, 4.4             # the driver switches off and on again


def spec(faults, name, command=True, duration=6.0, curvature=0.004, off=OFF, on=ON):
    s = dict(name=name, mode="cascade", duration=duration, speed=20.0, curvature=curvature, initial={"e_y": 0.1},
             faults=faults)
    if command:
        s["command"] = [[0.0, "off"], [0.1, "cascade"], [off, "off"], [on, "cascade"]]
    validate(s)
    return s


def run(s, seed=0):
    rows = []
    result = asyncio.run(run_demo(s, load_config(), fast=True, seed=seed,
                                  observe=lambda t, r: rows.append((t, r.safety.state, r.safety.faults,
                                                                    r.safety.torque, r.safety.active))))
    t, state, faults, torque, active = (np.array(c) for c in zip(*rows))
    return result, t, state, faults, torque, active


W = dict(start=START, duration=END - START)
WEAVE = dict(curvature={"kind": "sine", "amplitude": 0.004, "period": 3.0}, duration=7.0, off=5.2, on=5.4)
CASES = {
    # name: (faults, the Fault bit expected, detection bound after the start (s)[, spec() changes])
    "drop-steering": ([dict(kind="drop", message="STEERING", **W)], Fault.STALE, 0.07),
    "drop-path": ([dict(kind="drop", message="PATH_ERRORS", **W)], Fault.STALE, 0.30),
    "late-dynamics": ([dict(kind="late", message="VEHICLE_DYNAMICS", delay=0.08, **W)], Fault.STALE, 0.10),
    "silence": ([dict(kind="silence", **W)], Fault.STALE | Fault.BUS_SILENT, 0.07),
    "counter": ([dict(kind="counter", message="VEHICLE_DYNAMICS", mode="skip", **W)], Fault.BAD_FRAMES, 0.06),
    "checksum": ([dict(kind="checksum", message="STEERING", **W)], Fault.BAD_FRAMES, 0.06),
    "dlc": ([dict(kind="dlc", message="EPS_STATUS", dlc=6, **W)], Fault.BAD_FRAMES, 0.06),
    "extended": ([dict(kind="extended", message="VEHICLE_SPEED", **W)], Fault.BAD_FRAMES | Fault.STALE, 0.12),
    "fd": ([dict(kind="fd", message="STEERING", **W)], Fault.BAD_FRAMES, 0.06),
    # a frozen yaw rate is only wrong (and only detectable) while the yaw rate must change: a weave
    "stuck-yaw": ([dict(kind="stuck", role="yaw_rate", start=START, duration=2.0)], Fault.IMPLAUSIBLE, 1.3, WEAVE),
    "garbage-yaw": ([dict(kind="garbage", role="yaw_rate", **W)], Fault.IMPLAUSIBLE | Fault.ESTIMATOR, 0.3),
    "offset-yaw": ([dict(kind="offset", role="yaw_rate", bias=math.radians(10.0), **W)],
                   Fault.IMPLAUSIBLE | Fault.ESTIMATOR, 0.6),
    "garbage-lat-accel": ([dict(kind="garbage", role="lat_accel", **W)], Fault.IMPLAUSIBLE | Fault.ESTIMATOR, 0.3),
    "eps-fault": ([dict(kind="eps_fault", state=3, **W)], Fault.EPS, 0.03),
    "bus-off": ([dict(kind="error_frames", error_class=0x040, rate=50.0, **W)], Fault.BUS_ERROR, 0.05),
    "error-burst": ([dict(kind="error_frames", rate=200.0, **W)], Fault.BUS_ERROR, 0.08),
    "spoof": ([dict(kind="flood", rate=10000.0, duplicates=0.5, payload="random", **W)], Fault.BAD_FRAMES, 0.05),
}


@pytest.mark.parametrize("name", CASES)
def test_fault_detected_torque_zero_within_3_ticks_and_recovery_after_a_new_engage(name):
    faults, expected, bound, *changes = CASES[name]
    changes = changes[0] if changes else {}
    s = spec(faults, name, **changes)
    off, on = changes.get("off", OFF), changes.get("on", ON)
    end = max(f["start"] + f["duration"] for f in faults)
    _, t, state, bits, torque, active = run(s)
    before = t < START
    assert (state[(t > 0.5) & before] == State.ACTIVE).all() and np.abs(torque[(t > 1.5) & before]).max() > 1.0
    hit = np.flatnonzero(bits != 0)
    assert hit.size, "not detected"
    first = hit[0]
    assert START <= t[first] <= START + bound, (t[first], Fault(int(bits[first])))
    window = (t >= START) & (t < off)
    seen = np.bitwise_or.reduce(bits[window].astype(int))
    assert seen & expected, Fault(int(seen))
    # zero torque from the 3rd tick after the detection, and no active frame after the ramp, until the new engage
    cut = (np.arange(t.size) >= first + 2) & (t < on)
    assert (torque[cut] == 0.0).all() and not active[cut & (np.arange(t.size) >= first + 3)].any()
    assert (state[cut] != State.ACTIVE).all()
    # latched until the driver switches off and on; then active again, without a fault
    assert (state[(t > end + 0.2) & (t < off)] == State.FAULT).all()
    after = t > on + 0.3
    assert (state[after] == State.ACTIVE).all() and (bits[after] == 0).all()
    assert np.abs(torque[after]).max() > 1.0


def test_eps_temporarily_unavailable_holds_zero_torque_and_resumes_after_it():
    """EPS_STATE 4 (it timed out, say) 2-3 s: it takes no torque, so the service sends inactive
    zero torque within 3 ticks, stays engaged without a fault, and steers again once the EPS
    is back (the EPS wants the active flag off for its recovery time, then a new rising edge)."""
    _, t, state, bits, torque, active = run(spec([dict(kind="eps_fault", state=4, **W)], "eps-away", command=False))
    away = (t >= START + 0.03) & (t < END)
    assert (torque[away] == 0.0).all() and not active[away].any()
    assert (state[t > 0.5] == State.ACTIVE).all() and (bits == 0).all()
    assert np.abs(torque[t > END + 0.5]).max() > 1.0 and active[t > END + 0.5].all()


def test_flood_of_unrelated_ids_and_copies_leaves_the_torque_unchanged():
    """10,000 frames/s, half unrelated IDs, half byte-for-byte copies of the car's frames: the
    codec discards them all (unmapped / duplicate), so the torque is the same to the bit."""
    flood = spec([dict(kind="flood", rate=10000.0, duplicates=0.5, start=1.0, duration=3.0)], "flood", duration=5.0)
    clean = spec([], "clean", duration=5.0)
    del clean["faults"]
    a, b = run(flood), run(clean)
    assert (a[2] == State.ACTIVE).sum() > 450 and (a[2] == b[2]).all() and (a[3] == 0).all()
    assert a[4].tobytes() == b[4].tobytes()
    assert a[0].metrics["missed_ticks"] == b[0].metrics["missed_ticks"] == 0
