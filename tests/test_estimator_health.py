"""Estimator divergence monitor (lateral_can/safety/estimator_health.py): rules, closed-loop faults, no false alarms."""

import collections
import math
import random
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.plant import Emulator
from lateral_can.chain import Chain, Mode
from lateral_can.config import load_config
from lateral_can.estimation.ekf import EkfOutput, EkfParams
from lateral_can.estimation.smo import SmoResult
from lateral_can.inputs import InputReader
from lateral_can.safety import estimator_health as eh
from lateral_can.safety.estimator_health import EstimatorHealth, EstimatorHealthParams, Health
from lateral_can.safety.flags import Fault
from lateral_can.scenarios import Scenario, load
from lateral_can.sim import SimConfig, role_store
from timing import cost_in_loops

DEG = math.pi / 180.0
DT = 0.01
P = EstimatorHealthParams()


def ekf_out(nis_yaw=0.5, nis_lat=0.5, bank_var=300.0 ** 2, beta_var=4e-7, valid=True, diverged=False):
    return EkfOutput(0.0, 0.0, 20.0, 0.0, 0.0, valid, diverged, nis_yaw, nis_lat, bank_var, beta_var)


def smo_out(disturbance=2.0, valid=True):
    return SmoResult(0.0, 0.0, disturbance, valid, 0.0, 0.0, 0.0, 0.0)


GOOD_SMO = smo_out()


# ---- parameters ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [("nis_threshold", 0.0), ("nis_threshold", math.inf), ("max_beta_std", -1.0),
                                          ("max_bank_force_std", math.nan), ("max_disturbance", 0.0),
                                          ("nis_window", 0), ("nis_window", 65), ("nis_count", 0), ("nis_count", 11),
                                          ("disturbance_ticks", 0)])
def test_params_reject_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"estimator_health.{field}"):
        EstimatorHealthParams(**{field: value})


@pytest.mark.parametrize("field, value", [("nis_window", "10.0"), ("disturbance_ticks", "1.5")])
def test_a_fraction_for_a_count_is_refused_naming_the_key(field, value):
    """The configuration names the key; built directly, the compiled dataclass refuses the float
    with a TypeError (mypyc checks the annotation), the source with the ValueError above."""
    with pytest.raises(ValueError, match=f"estimator_health.{field} must be an integer"):
        load_config(overrides=[f"estimator_health.{field}={value}"])
    with pytest.raises((TypeError, ValueError)):
        EstimatorHealthParams(**{field: float(value)})


def test_default_bounds_are_above_the_ekf_start_and_the_chi_square_tail():
    p0 = EkfParams().p0
    assert P.max_beta_std / math.sqrt(p0[0]) == pytest.approx(3.16, abs=0.01)      # P0 passes
    assert P.max_bank_force_std / math.sqrt(p0[3]) == pytest.approx(2.5)
    # P(chi2_1 > 25) = 5.7e-7: erfc(sqrt(25/2)), a 5-sigma innovation
    assert math.erfc(math.sqrt(P.nis_threshold / 2.0)) == pytest.approx(5.73e-7, rel=0.01)
    assert EstimatorHealth().step(ekf_out(bank_var=p0[3], beta_var=p0[0], valid=False), GOOD_SMO).ok


# ---- the rules ------------------------------------------------------------------------------------------

def test_healthy_tick():
    h = EstimatorHealth().step(ekf_out(), GOOD_SMO)
    assert h.ok and h.reason is None and h.fault == 0 and (h.nis_yaw_count, h.nis_lat_count) == (0, 0)
    assert math.isnan(h.value)


def test_ekf_diverged_flag_is_a_fault_at_once():
    h = EstimatorHealth().step(ekf_out(valid=False, diverged=True), GOOD_SMO)
    assert not h.ok and h.reason == eh.DIVERGED and h.fault == Fault.ESTIMATOR and math.isnan(h.value)


@pytest.mark.parametrize("kwargs, reason", [({"beta_var": 0.0101}, eh.BETA_VAR), ({"beta_var": math.nan}, eh.BETA_VAR),
                                            ({"beta_var": 0.0}, eh.BETA_VAR), ({"beta_var": math.inf}, eh.BETA_VAR),
                                            ({"bank_var": 2.51e7}, eh.BANK_VAR), ({"bank_var": -1.0}, eh.BANK_VAR),
                                            ({"bank_var": math.nan}, eh.BANK_VAR)])
def test_covariance_out_of_bounds_is_a_fault_at_once(kwargs, reason):
    mon = EstimatorHealth()
    for valid in (True, False):                     # held covariance counts too
        h = mon.step(ekf_out(valid=valid, **kwargs), GOOD_SMO)
        assert not h.ok and h.reason == reason and h.fault == Fault.ESTIMATOR
        assert h.value == next(iter(kwargs.values())) or math.isnan(h.value)
    assert mon.step(ekf_out(beta_var=0.0099, bank_var=2.49e7), GOOD_SMO).ok


def test_injected_covariance_blow_up_detected_when_the_bank_std_passes_5000_n():
    """P[F_b, F_b] growing 1.5x per tick from the converged (300 N)^2: above (5000 N)^2 at the 14th tick;
    the EKF's own reset (sum P_ii/max_std_i^2 >= 1, about 30000 N) would come 9 ticks later."""
    mon = EstimatorHealth()
    var, ticks = 300.0 ** 2, 0
    while True:
        ticks += 1
        var *= 1.5
        h = mon.step(ekf_out(bank_var=var), GOOD_SMO)
        if not h.ok:
            break
    assert ticks == 14 and h.reason == eh.BANK_VAR and h.value == pytest.approx(300.0 ** 2 * 1.5 ** 14)
    assert math.ceil(math.log((30000.0 / 300.0) ** 2, 1.5)) - ticks == 9


def test_nis_needs_5_of_the_last_10_above_25():
    mon = EstimatorHealth()
    seq = [0.1, 1e6, 0.1, 26.0, 0.1, 40.0, 0.1, math.inf, 0.1, 0.1]   # 4 of 10: a single outlier is no fault
    for x in seq:
        h = mon.step(ekf_out(nis_yaw=x), GOOD_SMO)
        assert h.ok
    assert h.nis_yaw_count == 4
    h = mon.step(ekf_out(nis_yaw=math.nan), GOOD_SMO)       # non-finite counts: the 5th
    assert not h.ok and h.reason == eh.NIS_YAW and h.nis_yaw_count == 5 and h.value == 5.0
    h = mon.step(ekf_out(nis_yaw=25.0), GOOD_SMO)           # at the threshold is not above; 1e6 leaves
    assert h.ok and h.nis_yaw_count == 4
    for _ in range(10):
        h = mon.step(ekf_out(), GOOD_SMO)
    assert h.ok and h.nis_yaw_count == 0


def test_lateral_acceleration_nis_and_its_reason():
    mon = EstimatorHealth()
    hs = [mon.step(ekf_out(nis_lat=50.0), GOOD_SMO) for _ in range(5)]
    assert [h.ok for h in hs] == [True] * 4 + [False]
    assert hs[-1].reason == eh.NIS_LAT and hs[-1].nis_lat_count == 5


def test_invalid_ekf_ticks_do_not_move_the_windows():
    mon = EstimatorHealth()
    for _ in range(4):
        mon.step(ekf_out(nis_yaw=100.0), GOOD_SMO)
    for _ in range(20):                              # low-speed hold: NIS 0, no update ran
        h = mon.step(ekf_out(nis_yaw=0.0, valid=False), GOOD_SMO)
        assert h.ok and h.nis_yaw_count == 4
    assert not mon.step(ekf_out(nis_yaw=100.0), GOOD_SMO).ok


def test_smo_disturbance_beyond_100_nm_for_3_ticks():
    mon = EstimatorHealth()
    assert mon.step(ekf_out(), smo_out(150.0)).ok
    assert mon.step(ekf_out(), smo_out(-150.0)).ok
    assert mon.step(ekf_out(), smo_out(100.0)).ok              # at the bound: resets the run
    hs = [mon.step(ekf_out(), smo_out(x, valid=False)) for x in (math.nan, 101.0, -math.inf)]
    assert [h.ok for h in hs] == [True, True, False]
    assert hs[-1].reason == eh.DISTURBANCE and hs[-1].value == -math.inf


def test_reasons_in_priority_order_and_reset():
    """diverged > beta variance > bank variance > yaw NIS > lateral NIS > disturbance."""
    bad = dict(diverged=True, beta_var=1.0, bank_var=1e12, nis_yaw=99.0, nis_lat=99.0)
    order = (eh.DIVERGED, eh.BETA_VAR, eh.BANK_VAR, eh.NIS_YAW, eh.NIS_LAT, eh.DISTURBANCE)
    good = dict(diverged=False, beta_var=1e-6, bank_var=1e4, nis_yaw=0.0, nis_lat=0.0)
    for level, reason in enumerate(order):
        kwargs = {k: (bad if i >= level else good)[k] for i, k in enumerate(bad)}
        mon = EstimatorHealth()
        for _ in range(5):
            h = mon.step(ekf_out(**kwargs), smo_out(500.0))
        assert h.reason == reason
    mon.reset()
    h = mon.step(ekf_out(nis_yaw=99.0), smo_out(500.0))
    assert h.ok and h.nis_yaw_count == 1


def oracle(seq, p=P):
    """The rules written out with a deque, for the property test."""
    yaw, lat = collections.deque(maxlen=p.nis_window), collections.deque(maxlen=p.nis_window)
    run, out = 0, []
    for e, s in seq:
        if e.valid:
            yaw.append(not e.nis_yaw_rate <= p.nis_threshold)
            lat.append(not e.nis_lat_accel <= p.nis_threshold)
        run = run + 1 if not abs(s.disturbance) <= p.max_disturbance else 0
        bad = (e.diverged or not 0.0 < e.beta_var <= p.max_beta_std ** 2
               or not 0.0 < e.bank_force_var <= p.max_bank_force_std ** 2
               or sum(yaw) >= p.nis_count or sum(lat) >= p.nis_count or run >= p.disturbance_ticks)
        out.append(not bad)
    return out


nis = st.one_of(st.floats(0.0, 12.0), st.sampled_from([1e9, math.nan, math.inf]))
tick = st.builds(lambda ny, na, bv, pv, valid, div, d: (ekf_out(ny, na, bv, pv, valid, div), smo_out(d)),
                 nis, nis, st.sampled_from([9e4, 2.5e7, 2.6e7, math.nan]), st.sampled_from([1e-6, 0.01, 0.02]),
                 st.booleans(), st.sampled_from([False] * 9 + [True]), st.sampled_from([0.0, 99.0, 101.0, math.nan]))


@settings(max_examples=600, deadline=None)
@given(st.lists(tick, min_size=1, max_size=40))
def test_property_matches_the_rules_written_out(seq):
    mon = EstimatorHealth()
    got = [mon.step(e, s) for e, s in seq]
    assert [h.ok for h in got] == oracle(seq)
    assert all((h.fault == Fault.ESTIMATOR) == (not h.ok) and (h.reason is None) == h.ok for h in got)


# ---- the closed loop (emulator + chain, as lateral_can.sim.run) ----------------------------------------------

def closed_loop(name, fault=None, t_fault=math.inf, t_end=None, seed=0):
    """Observer outputs per tick; fault(chain_input, rng) replaces the chain's input from t_fault on."""
    spec = load(name)
    sc, cfg = Scenario.from_spec(spec), SimConfig()
    emu, chain = Emulator(spec, cfg.emulator, seed=seed), Chain(cfg.chain)
    store = role_store(cfg.signal_map)
    reader = InputReader(store)
    rng = random.Random(seed)
    torque, active, sent, rows = 0.0, False, -math.inf, []
    for k in range(int(round((t_end or sc.duration) / DT))):
        t = k * DT
        res = emu.step(t, torque, active, sent)
        for role, ts, value in res.samples:
            i = store.index.get(role)
            if i is not None:
                store.values[i], store.times[i] = value, ts
        inp = reader.read(t, torque).chain
        if t >= t_fault - 1e-9:
            inp = fault(inp, rng)
        out = chain.step(DT, inp)
        active = out.mode != Mode.OFF and out.valid
        torque, sent = (out.torque if active else 0.0), t
        rows.append((out.ekf, out.obs))
    return rows


NOMINAL = ("bank-lanes", "bank-13-19", "ttc-sine-0.01", "sac-ramp-150", "sac-square-18-fast", "sac-step-200")


@pytest.fixture(scope="module")
def nominal_runs():
    return {name: closed_loop(name) for name in NOMINAL}


@pytest.mark.parametrize("name", NOMINAL)
def test_no_false_alarm_over_whole_nominal_scenarios(nominal_runs, name):
    rows = nominal_runs[name]
    mon = EstimatorHealth()
    hs = [mon.step(e, s) for e, s in rows]
    assert all(h.ok for h in hs)
    # margins: not one NIS sample above 25 (measured max 1.7), |disturbance| <= 12 N m (bound 100),
    # bank std <= 2001 N (the EKF's start; 5000 bound), beta std <= 0.032 rad (0.1 bound)
    assert max(h.nis_yaw_count + h.nis_lat_count for h in hs) == 0
    valid = [e for e, _ in rows if e.valid]
    assert len(valid) >= 0.99 * len(rows)
    assert max(max(e.nis_yaw_rate, e.nis_lat_accel) for e in valid) < 2.0
    assert max(abs(s.disturbance) for _, s in rows) < 12.5
    assert max(e.bank_force_var for e, _ in rows) < 2001.0 ** 2 and max(e.beta_var for e, _ in rows) < 0.0317 ** 2


def detection_ticks(rows, t_fault):
    """Ticks from the first faulty input to the first unhealthy tick (1 = the faulty tick itself)."""
    mon = EstimatorHealth()
    k0 = int(round(t_fault / DT))
    for k, (e, s) in enumerate(rows):
        h = mon.step(e, s)
        if not h.ok:
            assert k >= k0, "false alarm before the fault"
            return k - k0 + 1, h
    return None, None


FAULTS = {
    "yaw rate bias +10 deg/s": (lambda i, r: i._replace(yaw_rate=i.yaw_rate + 10.0 * DEG), eh.NIS_YAW),
    "lat accel stuck at 15 m/s^2": (lambda i, r: i._replace(lat_accel=15.0), eh.NIS_LAT),
    "lat accel garbage +-30 m/s^2": (lambda i, r: i._replace(lat_accel=r.uniform(-30.0, 30.0)), eh.NIS_LAT),
}


@pytest.mark.parametrize("scenario", ["ttc-sine-0.01", "bank-13-19"])
@pytest.mark.parametrize("fault", list(FAULTS))
def test_closed_loop_sensor_faults_detected_within_6_ticks(scenario, fault):
    """Faults from t = 10 s (ttc-sine-0.01 at 15 m/s in the curve; bank-13-19 on the 13 deg bank): the
    innovations after the fault are above 25 (yaw NIS about 150 on average, 0.1 before), so the 5th faulty
    tick trips; 6th for the random garbage when one draw lands near the true value (2 of 3 seeds on bank-13-19)."""
    fn, reason = FAULTS[fault]
    rows = closed_loop(scenario, fn, 10.0, 11.0)
    ticks, h = detection_ticks(rows, 10.0)
    assert ticks <= 6 and h.reason == reason


def test_step_cost():
    """About 1.5 us against 3.9 us for the plain 100-iteration loop (docs/performance.md): bound 0.7 loops.
    The machine is shared: timed in alternation with the loop, both grow alike under load."""
    if sys.gettrace() is not None:
        pytest.skip("timing under a tracer (coverage)")
    mon = EstimatorHealth()
    e, s = ekf_out(), GOOD_SMO
    step = mon.step
    assert cost_in_loops(lambda: step(e, s), number=1000, rounds=15) < 0.7


def test_health_is_a_namedtuple_with_the_documented_fields():
    assert Health._fields == ("ok", "reason", "fault", "nis_yaw_count", "nis_lat_count", "value")
    assert np.isnan(EstimatorHealth().step(ekf_out(), GOOD_SMO).value)
