"""Step cost of each numeric block and of the whole chain (not part of the default run).

    .venv/bin/python -m pytest tests/bench/bench_chain.py --benchmark-enable -q

The issue's budget: the whole chain step (EKF + SMO + one TTC + one SAC) <= 25 us median.
"""

import math

import pytest

from lateral_can.chain import SACS, TTCS, Chain, ChainInput, ChainParams, Mode
from lateral_can.control.interfaces import SACInput, SteeringObservation, TTCInput
from lateral_can.estimation.ekf import LateralEkf
from lateral_can.estimation.smo import SlidingModeObserver
from lateral_can.estimation.stiffness import StiffnessEstimator

DT = 0.01


def _inputs(n=1000):
    """A drive on a gentle sine curve: inputs vary every call, as on the road."""
    out = []
    for k in range(n):
        t = k * DT
        s = math.sin(0.6 * t)
        out.append(ChainInput(yaw_rate=0.05 * s, lat_accel=1.0 * s, speed=20.0 + 0.1 * s, steer_angle=0.15 * s,
                              torque_applied=2.0 * s, e_y=0.01 * s, e_psi=0.002 * s, kappa=0.0025 * s,
                              kappa_rate=0.0015 * math.cos(0.6 * t), mode=Mode.CASCADE))
    return out


def _cycle(fn, items):
    it = iter(())

    def call():
        nonlocal it
        try:
            x = next(it)
        except StopIteration:
            it = iter(items)
            x = next(it)
        return fn(x)

    return call


CHAINS = (("abs", "vg_smc"), ("bs", "vg_smc"), ("abs", "abs"), ("lqr", "pid"))


def step_calls() -> dict[str, object]:
    """Block name -> a call of no arguments stepping it once on the next of _inputs() (cycled):
    `chain <ttc>+<sac>` for CHAINS, `ekf`, `smo`, `stiffness`, `ttc <name>`, `sac <name>`."""
    inputs = _inputs()
    calls = {}
    for ttc, sac in CHAINS:
        chain = Chain(ChainParams(ttc=ttc, sac=sac))
        calls[f"chain {ttc}+{sac}"] = _cycle(lambda x, c=chain: c.step(DT, x), inputs)
    ekf, smo = LateralEkf(), SlidingModeObserver()
    calls["ekf"] = _cycle(lambda x: ekf.step(DT, x.yaw_rate, x.lat_accel, x.speed, x.steer_angle / 15.0), inputs)
    calls["smo"] = _cycle(lambda x: smo.step(DT, x.steer_angle, x.torque_applied), inputs)
    stiffness = StiffnessEstimator()
    calls["stiffness"] = _cycle(lambda x: stiffness.step(DT, x.yaw_rate, x.lat_accel, x.steer_angle / 15.0, x.speed),
                                inputs)
    ttc_items = [TTCInput(x.e_y, x.e_psi, x.kappa, x.kappa_rate, x.speed, x.yaw_rate, 0.001, x.steer_angle / 15.0)
                 for x in inputs]
    for name in sorted(TTCS):
        cls, params = TTCS[name]
        ttc = cls(params())
        calls[f"ttc {name}"] = _cycle(lambda i, b=ttc: b.step(DT, i), ttc_items)
    sac_items = [SACInput(x.steer_angle + 0.01, 0.01, 0.0, x.steer_angle,
                          SteeringObservation(x.steer_angle, 0.1, 1.0, True)) for x in inputs]
    for name in sorted(SACS):
        cls, params = SACS[name]
        sac = cls(params())
        calls[f"sac {name}"] = _cycle(lambda i, b=sac: b.step(DT, i), sac_items)
    return calls


@pytest.fixture(scope="module")
def calls():
    return step_calls()


@pytest.mark.parametrize("ttc, sac", CHAINS)
def test_chain_step(benchmark, calls, ttc, sac):
    benchmark(calls[f"chain {ttc}+{sac}"])


def test_ekf_step(benchmark, calls):
    benchmark(calls["ekf"])


def test_smo_step(benchmark, calls):
    benchmark(calls["smo"])


def test_stiffness_step(benchmark, calls):
    benchmark(calls["stiffness"])


@pytest.mark.parametrize("name", sorted(TTCS))
def test_ttc_step(benchmark, calls, name):
    benchmark(calls[f"ttc {name}"])


@pytest.mark.parametrize("name", sorted(SACS))
def test_sac_step(benchmark, calls, name):
    benchmark(calls[f"sac {name}"])
