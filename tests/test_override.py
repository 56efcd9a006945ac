"""Driver override detection: threshold, minimum duration, hysteresis, bad input."""

from __future__ import annotations

import math
import os

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from lateral_can.safety.override import DriverOverride, OverrideOutput, OverrideParams

NAN, INF = math.nan, math.inf
DT = 0.01
_MUTMUT = "MUTANT_UNDER_TEST" in os.environ
PROPS = settings(max_examples=200 if _MUTMUT else 1000, deadline=None, derandomize=_MUTMUT,
                 database=None if _MUTMUT else settings.default.database,
                 phases=[Phase.explicit, Phase.generate] if _MUTMUT else tuple(Phase),
                 suppress_health_check=[HealthCheck.too_slow])


def run(det, torques, dt=DT):
    return [det.step(dt, t) for t in torques]


def flags(outs):
    return [o.override for o in outs]


def test_defaults():
    p = OverrideParams()
    assert (p.threshold, p.min_duration, p.release, p.release_duration) == (2.0, 0.06, 1.0, 0.2)
    assert DriverOverride(p).params is p


def test_a_tick_of_exactly_the_duration_counts():
    det = DriverOverride()
    assert det.step(0.06 - 1e-9, 3.0).onset
    assert det.step(0.2 - 1e-9, 0.0).released


@pytest.mark.parametrize("name, value, message", [
    ("threshold", 0.0, "override.threshold must be > 0"), ("threshold", NAN, "override.threshold must be > 0"),
    ("threshold", INF, "override.threshold must be > 0"), ("release", 0.0, "override.release must be > 0"),
    ("release", -1.0, "override.release must be > 0"), ("release", "1", "override.release must be > 0"),
    ("min_duration", -0.01, "override.min_duration must be >= 0"),
    ("min_duration", INF, "override.min_duration must be >= 0"),
    ("release_duration", NAN, "override.release_duration must be >= 0"),
    ("release_duration", None, "override.release_duration must be >= 0"),
    ("release", 2.0, "override.release must be < override.threshold"),
])
def test_params_validated(name, value, message):
    with pytest.raises(ValueError, match=message):
        OverrideParams(**{name: value})


def test_zero_durations_accepted():
    det = DriverOverride(OverrideParams(min_duration=0.0, release_duration=0.0, release=1.99))
    assert flags(run(det, [2.01, 1.995, 1.98, 2.5])) == [True, True, False, True]


def test_onset_after_six_ticks_above():
    det = DriverOverride()
    outs = run(det, [2.5] * 5 + [-2.5, 3.0])
    assert flags(outs) == [False] * 5 + [True, True]
    assert [o.onset for o in outs] == [False] * 5 + [True, False]
    assert all(o.valid and not o.released for o in outs)
    assert isinstance(outs[0], OverrideOutput)


def test_threshold_is_strict_and_a_dip_restarts_the_count():
    det = DriverOverride()
    assert not any(flags(run(det, [2.0] * 20)))
    assert not any(flags(run(det, [2.1] * 5 + [1.9] + [2.1] * 5)))
    assert flags(run(det, [2.1]))[-1]


def test_duration_counts_time():
    det = DriverOverride()
    assert flags(run(det, [3.0] * 12, dt=0.005)) == [False] * 11 + [True]
    det.reset()
    assert flags(run(det, [3.0] * 2, dt=0.03)) == [False, True]
    det.reset()
    assert flags(run(det, [3.0], dt=0.1)) == [True]


def test_release_with_hysteresis():
    det = DriverOverride()
    run(det, [3.0] * 6)
    outs = run(det, [1.5] * 50)                 # between release and threshold: held
    assert all(flags(outs)) and not any(o.released for o in outs)
    outs = run(det, [0.9] * 19 + [1.2] + [-0.5] * 20)
    assert all(flags(outs)[:39]) and not flags(outs)[39]
    assert [o.released for o in outs].index(True) == 39 and sum(o.released for o in outs) == 1
    assert not any(flags(run(det, [1.9] * 30)))   # below the threshold: no new override


def test_release_level_strict():
    det = DriverOverride()
    run(det, [3.0] * 6)
    assert all(flags(run(det, [1.0] * 40)))
    assert flags(run(det, [0.99] * 20)) == [True] * 19 + [False]


@pytest.mark.parametrize("bad", [NAN, INF, -INF])
def test_nonfinite_torque_is_an_override(bad):
    det = DriverOverride()
    o = det.step(DT, bad)
    assert o == (True, True, False, False)
    assert det.step(DT, bad) == (True, False, False, False)
    assert det.step(-1.0, bad) == (True, False, False, False)
    outs = run(det, [0.0] * 19 + [bad] + [0.0] * 20)
    assert all(flags(outs)[:39]) and not flags(outs)[39]


@pytest.mark.parametrize("dt", [0.0, -DT, NAN, INF])
def test_bad_dt_changes_nothing(dt):
    det = DriverOverride()
    outs = []
    for t in [3.0] * 6:
        assert det.step(dt, 3.0) == (False, False, False, False)
        outs.append(det.step(DT, t))
    assert flags(outs) == [False] * 5 + [True]
    assert det.step(dt, 0.0) == (True, False, False, False)
    for _ in range(19):
        det.step(DT, 0.0)
        det.step(dt, 0.0)
    assert det.step(DT, 0.0) == (False, False, True, True)


def test_reset():
    det = DriverOverride()
    run(det, [3.0] * 5)
    det.reset()
    assert not det.step(DT, 3.0).override
    run(det, [3.0] * 6)
    det.reset()
    assert det.step(DT, 0.0) == (False, False, False, True)
    assert flags(run(det, [3.0] * 6)) == [False] * 5 + [True]



values = st.one_of(st.floats(-10.0, 10.0), st.sampled_from([0.0, 2.0, -2.0, 1.0, NAN, INF, -INF]))
dts = st.one_of(st.just(DT), st.floats(1e-4, 0.05), st.sampled_from([0.0, -DT, NAN, INF]))
params_st = st.builds(OverrideParams, threshold=st.floats(0.5, 5.0), min_duration=st.floats(0.0, 0.2),
                      release=st.floats(0.1, 0.49), release_duration=st.floats(0.0, 0.3))


@PROPS
@given(params_st, st.lists(st.tuples(dts, values), min_size=1, max_size=50))
def test_property_against_a_reference(params, seq):
    """An override starts only after min_duration of time strictly above the threshold (or a
    non-finite torque), ends only after release_duration strictly below the release level;
    edges are reported exactly once; the output depends only on the valid ticks."""
    det = DriverOverride(params)
    state, timer = False, 0.0
    for dt, torque in seq:
        out = det.step(dt, torque)
        good_dt = math.isfinite(dt) and dt > 0.0
        assert out.valid == (good_dt and math.isfinite(torque))
        before = state
        if not math.isfinite(torque):
            state, timer = True, 0.0
        elif good_dt:
            if not state and abs(torque) > params.threshold:
                timer += dt
                if timer >= params.min_duration - 1e-9:
                    state, timer = True, 0.0
            elif state and abs(torque) < params.release:
                timer += dt
                if timer >= params.release_duration - 1e-9:
                    state, timer = False, 0.0
            else:
                timer = 0.0
        assert out.override == state
        assert out.onset == (state and not before)
        assert out.released == (before and not state)
