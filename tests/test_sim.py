"""The in-process closed loop: the roles it produces, determinism by seed, the recorder."""

import math

import numpy as np
import pytest

from same import same
from lateral_can.chain import Mode
from lateral_can.inputs import InputReader
from lateral_can.scenarios import load, service_config
from lateral_can.sim import READ_ROLES, Recorder, SimConfig, failed_criteria, role_store, run


def test_the_reader_reads_only_the_roles_the_sim_produces():
    """The roles outside READ_ROLES change nothing the reader hands on (fresh 0.5 or NaN long stale), in
    angle and cascade mode (leaving any role but the command out of READ_ROLES fails this)."""
    for mode in (Mode.ANGLE, Mode.CASCADE):
        results = []
        for other, when in ((0.5, 1.0), (math.nan, -1e9)):
            store = role_store()
            for role in store.index:
                read = role in READ_ROLES
                store.set(role, (float(mode) if role == "command_mode" else 0.01) if read else other, 1.0 if read else when)
            results.append(InputReader(store).read(1.01, 0.0))
        assert same(results[0], results[1]), mode
    assert len(READ_ROLES) < len(role_store().index)


def short(name, seconds):
    return {**load(name), "duration": seconds}


@pytest.mark.parametrize("name, seconds", [("ttc-ramp-0.003", 6.0), ("sac-square-18", 3.0)])
def test_producing_only_the_read_roles_changes_nothing(name, seconds):
    """The sim's car produces only READ_ROLES: the trace is the one with every role, to the bit."""
    spec = short(name, seconds)
    a, b = run(spec, SimConfig(seed=2)), run(spec, SimConfig(seed=2, roles=None))
    assert a.trace.keys() == b.trace.keys()
    for key in a.trace:
        assert a.trace[key].tobytes() == b.trace[key].tobytes(), key
    assert np.isfinite(a.trace["torque"]).all() and np.abs(a.trace["torque"]).max() > 0.5


def test_same_seed_same_run_other_seed_other_noise():
    spec = short("ttc-ramp-0.003", 3.0)
    a, b, c = (run(spec, SimConfig(seed=s)) for s in (5, 5, 6))
    assert a.trace["torque"].tobytes() == b.trace["torque"].tobytes()
    assert a.trace["beta_est"].tobytes() == b.trace["beta_est"].tobytes()
    assert not np.array_equal(a.trace["torque"], c.trace["torque"])


def test_recorder_columns():
    """Each trace column is its field of the truth or of the chain's output (or their sum:
    the true load), row by row, to the bit."""
    from hil import Emulator
    from lateral_can.chain import Chain, ChainInput, ChainParams, Mode
    from lateral_can.sim import _TRACE

    spec = short("ttc-ramp-0.003", 1.0)
    emu, chain, rec = Emulator(spec), Chain(ChainParams()), Recorder()
    want = []
    for k in range(20):
        t = 0.01 * k
        x = emu.step(t, 1.0, True, t - 0.01).truth
        mode = Mode.CASCADE if k % 7 else Mode.OFF
        out = chain.step(0.01, ChainInput(0.01 * k, 0.5, 20.0, 0.02, 1.0, 0.01, 0.001, 0.002, 0.0, mode, 0.0, 0.0))
        rec.add(t, x, out, 1e-5)
        want.append((t, x.v, x.kappa, x.bank, x.e_y, x.e_psi, x.beta, x.yaw_rate, x.theta, out.theta_des,
                     out.torque, x.torque, out.beta, out.bank_angle, out.kappa_est, out.disturbance,
                     x.aligning + x.driver_torque, float(out.valid), float(out.mode)))
    tr = rec.trace()
    assert list(tr) == list(_TRACE)
    for key, column in zip(_TRACE, np.asarray(want, dtype=float).T):
        assert tr[key].tobytes() == column.tobytes(), key
    assert set(tr["mode"]) == {0.0, 2.0} and np.isnan(tr["theta_des"]).any() and np.isfinite(tr["theta_des"]).any()


def test_a_nominal_scenario_fails_when_the_controller_stops_steering():
    """bank-lanes on the public-road plausibility allowance (1.5 m/s^2, about 9 deg): at 38 deg and
    40 m/s the accelerometer reads about 0 in the curve while v * yaw rate is 6 m/s^2, the 2-of-3
    vote flags it, the supervisor hands over and the car leaves its lane (3.4 m off the path: more than
    half a 3.5 m lane).  Its criteria
    used to be the estimates' only, so it passed; the implicit disengaged_s <= 0 of a nominal
    scenario and its lat_err_max_m catch it.  With the scenario's settings (a test track's
    bank_accel = 6.3 m/s^2) it steers throughout: measured 0.120 m off at most (the 40 m/s lane, ttc.md
    section 9; 0.088-0.140 m on noise seeds 1-5, tests/test_robustness.py)."""
    spec = load("bank-lanes")
    assert spec["settings"] == {"plausibility": {"bank_accel": 6.3}}
    road = run(spec, SimConfig())
    assert road.metrics["disengaged_s"] >= 60.0 and road.metrics["lat_err_max_m"] > 2.0
    assert {f.split(" ")[0] for f in failed_criteria(road)} == {"disengaged_s", "lat_err_max_m"}
    config = service_config(spec)
    track = run(spec, SimConfig(chain=config.chain, safety=config.safety))
    assert config.safety.plausibility.bank_accel == 6.3
    assert track.metrics["disengaged_s"] == 0.0 and track.metrics["lat_err_max_m"] <= 0.25
    assert not failed_criteria(track)


def test_bank_13_19_at_10_m_s_needs_its_test_track_allowance():
    """At a constant 10 m/s (as lateral-can compare sweeps it) the 13 and 19 deg banks exceed the
    public-road allowance (1.5 m/s^2): the vote flagged the accelerometer and the car ended 70 m off.
    With the scenario's settings (g sin 20 deg = 3.4 m/s^2): measured 0.016 m, steering throughout."""
    spec = {**load("bank-13-19"), "speed": 10.0}
    road = run(spec, SimConfig())
    assert road.metrics["disengaged_s"] > 5.0 and road.metrics["lat_err_max_m"] > 10.0
    config = service_config(spec)
    track = run(spec, SimConfig(chain=config.chain, safety=config.safety))
    assert track.metrics["disengaged_s"] == 0.0 and track.metrics["lat_err_max_m"] <= 0.05
