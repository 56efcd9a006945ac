"""Every scenario closed loop over python-can's virtual bus, and the in-process sim beside it.

The demo runs the emulated car (hil.bus_car) and the service (lateral_can.service) on one
virtual bus, talking only through CAN frames (DBC, counters, checksums), step-locked on a
ManualClock so the run is deterministic and faster than real time."""

import asyncio
import math

import numpy as np
import pytest

from lateral_can.config import default_config
from lateral_can.demo import run_demo
from lateral_can.scenarios import load, names, service_config
from lateral_can.sim import SimConfig, failed_criteria, run


def demo(name, seed=0):
    spec = load(name)
    return asyncio.run(run_demo(spec, service_config(spec), fast=True, seed=seed))


@pytest.mark.parametrize("name", names())
def test_scenario_meets_its_criteria_over_the_virtual_bus(name):
    result = demo(name)
    assert not failed_criteria(result)
    m = result.metrics
    assert m["ticks"] == round(result.scenario.duration * 100) and m["missed_ticks"] == 0
    assert m["rejected_requests"] == 0                    # every torque request passed the EPS's checks
    assert m["frames_sent_service"] >= m["ticks"]         # a request every tick (plus the status frames)


@pytest.mark.parametrize("name", names(faults=True))
def test_fault_scenario_meets_its_criteria_over_the_virtual_bus(name):
    """Back on the path after the fault and the driver's new engage (the merge path, measured:
    0.003-0.010 m in the last second; the three the fault leaves drifting 3.5-7.2 m off, with the
    wheel where it stopped, merge back in 5-8 s)."""
    result = demo(name)
    assert not failed_criteria(result)


def test_a_garbage_curvature_rate_leaves_the_car_on_the_path():
    """fault-yaw-garbage's fault on the path's curvature rate instead (uniform over the DBC's +-0.032
    1/(m s), valid frames, 2-4 s), engaged throughout at 20 m/s: the path predictor passes no garbage
    frame on to the curvature estimate (ttc.md section 15), so the car stays on the path (from the
    fault on at most 0.010 m off; measured); with the check opened (a tolerance of 1e9 1/m) the
    estimate follows the garbage: 0.19 m off (0.47 and 0.99 m on noise seeds 1 and 2)."""
    spec = load("fault-yaw-garbage")
    spec = {**spec, "faults": [{**spec["faults"][0], "role": "path_curvature_rate"}],
            "command": [[0.0, "off"], [0.1, "cascade"]], "duration": 10.0}

    def worst(sets):
        tr = asyncio.run(run_demo(spec, service_config(spec, None, sets, {}), fast=True, seed=0)).trace
        return np.abs(tr["e_y"][tr["t"] >= 2.0]).max()
    assert worst([]) < 0.02
    assert worst(["path.rate_tolerance=1e9"]) > 0.1


@pytest.mark.parametrize("name", ["sac-square-18", "ttc-ramp-0.003"])
def test_sim_and_demo_agree(name):
    """Same chain, same plant, same sensors: only the transport differs (frames through the DBC,
    the request reaching the EPS up to 1 ms later).  Measured: metrics within 1-3 %, the bank
    error's peak (a transient of the square wave's steps) 0.54 / 0.34 deg, the lateral error traces within 2 mm; the cascade's steering RMS and torque
    TV within 5.7 / 4.8 % (seed 0; the spread over seeds 0-3 of one transport is 0.587-0.632 deg)."""
    a, b = run(load(name), SimConfig()), demo(name)
    for key, rel in (("steer_err_rms_deg", 0.08), ("torque_tv_nm_per_s", 0.08), ("lat_err_max_m", 0.10),
                     ("curvature_est_err_pct", 0.2)):
        x, y = a.metrics[key], b.metrics[key]
        assert (math.isnan(x) and math.isnan(y)) or y == pytest.approx(x, rel=rel), key
    # percentage points: the square wave's overshoot is 0.4 % (sim) and 0.0 % (demo) since angle
    # mode's 20 rad/s reference (docs/paper_results.md); 0.6 was 5 % of the former 12 %
    x, y = a.metrics["overshoot_pct"], b.metrics["overshoot_pct"]
    assert (math.isnan(x) and math.isnan(y)) or y == pytest.approx(x, abs=0.6)
    assert b.metrics["bank_err_max_deg"] == pytest.approx(a.metrics["bank_err_max_deg"], abs=0.25)
    if a.scenario.mode == "cascade":
        assert np.abs(a.trace["e_y"] - b.trace["e_y"]).max() <= 0.005
    else:
        assert b.metrics["rise_time_s"] == pytest.approx(a.metrics["rise_time_s"], abs=0.011)


def test_demo_is_deterministic():
    a, b = demo("sac-step-30", seed=1), demo("sac-step-30", seed=1)
    assert a.trace["torque"].tobytes() == b.trace["torque"].tobytes()


def test_the_car_side_metrics_match_the_demo():
    """`emulate --json` computes the metrics from what the car sees on the bus (its truth, the
    requests, the status frames): they agree with the demo's own."""
    from hil.bus_car import BusCar
    from lateral_can.demo import _virtual_pair
    from lateral_can.scheduler import ManualClock
    from lateral_can.service import Service
    from lateral_can.sim import metrics_from_car_log

    spec = load("ttc-ramp-0.003")
    car_bus, svc_bus = _virtual_pair()
    clock = ManualClock()
    car = BusCar(spec, car_bus)
    service = Service(default_config(), bus=svc_bus, timer=clock, poll=True)

    async def main():
        tasks = [clock.spawn(car.run(clock, spec["duration"], poll=True, log_every=10)),
                 clock.spawn(service.run(spec["duration"]))]
        await clock.advance_to(spec["duration"] + 0.05)
        await asyncio.gather(*tasks)

    asyncio.run(main())
    service.close()
    car_bus.shutdown()
    m = metrics_from_car_log(spec, car.log)
    d = demo("ttc-ramp-0.003").metrics
    assert m["passed"] == 1.0
    assert m["lat_err_max_m"] == pytest.approx(d["lat_err_max_m"], rel=0.02)
    assert m["bank_err_max_deg"] == pytest.approx(d["bank_err_max_deg"], abs=0.15)   # status: 0.05 deg steps
    assert m["curvature_est_err_pct"] == pytest.approx(d["curvature_est_err_pct"], abs=1.0)
