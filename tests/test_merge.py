"""The merge path (lateral_can/control/merge.py): the quintic's boundary conditions and its
bounds, bad input, and in the closed loop the re-engagement it exists for."""

import asyncio
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lateral_can.control.merge import A2, A3, B2, B3, C3, MergeParams, MergePath, merge_length
from lateral_can.demo import run_demo
from lateral_can.scenarios import load, service_config
from lateral_can.sim import SimConfig, run

DT = 0.01


def test_the_basis_extremes_bound_the_derivatives_tightly():
    s = np.linspace(0.0, 1.0, 100001)
    extremes = {
        "A2": np.abs(-60 * s + 180 * s**2 - 120 * s**3).max(), "B2": np.abs(-36 * s + 96 * s**2 - 60 * s**3).max(),
        "A3": np.abs(-60 + 360 * s - 360 * s**2).max(), "B3": np.abs(-36 + 192 * s - 180 * s**2).max(),
        "C3": np.abs(0.5 * (-18 + 72 * s - 60 * s**2)).max(),
    }
    for name, bound in (("A2", A2), ("B2", B2), ("A3", A3), ("B3", B3), ("C3", C3)):
        assert extremes[name] <= bound <= extremes[name] * 1.0001, name


def offsets(e0, p0, k0, v, params=MergeParams()):
    """The offsets along a whole merge at constant speed, one per tick, from the start on."""
    merge = MergePath(params)
    rows = [merge.start(e0, p0, k0, v)]
    while merge.length:
        rows.append(merge.step(DT, v))
    return np.array(rows), merge_length(e0, p0, k0, v, params)


def test_the_merge_starts_at_the_cars_errors_and_ends_on_the_path_smoothly():
    rows, length = offsets(1.2, -0.04, 0.002, 20.0)
    assert tuple(rows[0][:3]) == (1.2, -0.04, 0.002)
    assert tuple(rows[-1]) == (0.0, 0.0, 0.0, 0.0)         # done: the TTC sees the real path
    assert len(rows) - 1 == math.ceil(length / (20.0 * DT))
    m, m1, m2, m3 = rows[:-1].T
    dx = 20.0 * DT
    # each column the derivative of the one before (central differences, O(dx^2))
    for f, df, tol in ((m, m1, 1e-4), (m1, m2, 1e-6), (m2, m3, 1e-8)):
        assert np.abs(np.gradient(f, dx)[2:-2] - df[2:-2]).max() < tol
    assert abs(m[-1]) < 1e-6 and abs(m1[-1]) < 1e-5 and abs(m2[-1]) < 1e-5     # it joins the path C2


@settings(max_examples=300, deadline=None)
@given(st.floats(-5.0, 5.0), st.floats(-0.2, 0.2), st.floats(-0.01, 0.01), st.floats(3.0, 45.0))
def test_the_merge_needs_no_more_than_its_bounds_unless_it_hit_max_time(e0, p0, k0, v):
    params = MergeParams()
    rows, length = offsets(e0, p0, 0.0, v)
    accel = v * v * np.abs(rows[:, 2]).max()
    jerk_rows, _ = offsets(e0, p0, k0, v)
    jerk = v ** 3 * np.abs(jerk_rows[:, 3]).max()
    length_k = merge_length(e0, p0, k0, v, params)
    assert length >= v * params.min_time * (1 - 1e-12)
    if length < v * params.max_time:
        assert accel <= params.max_accel * (1 + 1e-9)
    if length_k < v * params.max_time:
        assert jerk <= params.max_jerk * (1 + 1e-9)


def test_a_bigger_error_takes_a_longer_merge():
    lengths = [merge_length(e, 0.0, 0.0, 20.0, MergeParams()) for e in (0.01, 0.1, 1.0, 3.0)]
    assert lengths[0] == pytest.approx(20.0) and lengths == sorted(lengths) and lengths[-1] > 80.0


@pytest.mark.parametrize("args", [(math.nan, 0.0, 0.0, 20.0), (1.0, math.inf, 0.0, 20.0), (1.0, 0.0, 0.0, 0.0),
                                  (1.0, 0.0, 0.0, -3.0), (1.0, 0.0, 0.0, 1e-300), (1.0, 0.0, 0.0, 0.99)])
def test_no_merge_from_bad_input(args):
    merge = MergePath()
    assert tuple(merge.start(*args)) == (0.0, 0.0, 0.0, 0.0) and merge.length == 0.0
    assert tuple(merge.step(DT, 20.0)) == (0.0, 0.0, 0.0, 0.0)


def test_a_bad_speed_or_period_makes_no_progress():
    merge = MergePath()
    first = merge.start(1.0, 0.0, 0.0, 20.0)
    for dt, v in ((math.nan, 20.0), (DT, math.nan), (DT, -5.0), (-DT, 20.0), (DT, 0.0)):
        assert merge.step(dt, v)[0] == first[0]
    assert merge.step(DT, 20.0)[0] < first[0]


@pytest.mark.parametrize("key, value", [("max_accel", 0.0), ("max_jerk", math.nan), ("min_time", -1.0),
                                        ("max_time", 0.5), ("min_speed", 0.0)])
def test_params_are_checked(key, value):
    with pytest.raises(ValueError, match=f"merge.{key}"):
        MergeParams(**{key: value})


def test_re_engaging_off_the_path_merges():
    """fault-bus-silent: the bus silent 2-3 s, the driver switches off and on at 4.5/4.7 s with the
    car 0.8 m off (at most) and drifting.  Merging (defaults) it is back on the path: 0.004 m in the
    last second (measured)."""
    spec = load("fault-bus-silent")
    merged = asyncio.run(run_demo(spec, service_config(spec), fast=True)).metrics
    assert merged["lat_err_max_m"] >= 0.5 and merged["lat_err_final_m"] <= 0.05


@pytest.mark.parametrize("e_psi", [-0.045, 0.045])
def test_engaging_off_the_path_without_a_merge_limit_cycles(e_psi):
    """Engaging 1.1 m off at 20 m/s, drifting at 0.9 m/s towards the path or away from it.  Without a
    merge (a 0.01 s one: the TTC sees the step) the ISO jerk and acceleration limits cut its commands
    and the loop limit-cycles: 1.6 / 4.0 m off at the end (measured), as before the merge path; with
    the merge 0.004 m."""
    spec = {"name": "engage-far", "mode": "cascade", "duration": 10.0, "speed": 20.0,
            "initial": {"e_y": 1.1, "e_psi": e_psi}}
    config = SimConfig()
    step = dataclasses.replace(config, chain=dataclasses.replace(config.chain,
                                                                 merge=MergeParams(min_time=0.01, max_time=0.01)))
    merged, stepped = (run(spec, c).metrics for c in (config, step))
    assert merged["lat_err_final_m"] <= 0.01
    assert stepped["lat_err_final_m"] >= 1.0
