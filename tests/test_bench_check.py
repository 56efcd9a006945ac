"""The benchmark suite's regression check (tests/bench/bench_suite.py): the comparison with the
recorded figures and the re-measurement a flag needs before it counts.  No timing here: the
parts are stand-ins returning given figures."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).with_name("bench")))
from bench_suite import _figure, confirmed, regressions  # noqa: E402

RECORDED = {"step": _figure(10.0, "us", "lower"), "tick": _figure(100.0, "us", "lower"),
            "sim": _figure(200.0, "x real time", "higher"), "late": _figure(0.05, "ms", "lower", cpu=False),
            "max": _figure(1.0, "ms", "lower", checked=False, cpu=False)}


def test_regressions_scale_the_cpu_figures_and_read_each_direction():
    now = {"step": _figure(12.9, "us", "lower"), "tick": _figure(131.0, "us", "lower"),
           "sim": _figure(139.0, "x real time", "higher"), "late": _figure(0.066, "ms", "lower", cpu=False),
           "max": _figure(9.0, "ms", "lower", checked=False, cpu=False)}
    assert set(regressions(now, RECORDED)) == {"tick", "sim", "late"}
    # a machine 1.1x slower: 131 us is 119 at the recorded speed, 139x is 153x; lateness is not scaled
    assert set(regressions(now, RECORDED, speed=1.1)) == {"late"}
    # a faster one (0.9x): 12.9 us is 14.3 at the recorded speed
    assert regressions(now, RECORDED, speed=0.9)["step"].startswith("step: 14.33 us (at the recorded machine speed)")


def test_a_flag_counts_only_when_every_measurement_is_worse():
    runs = {"chain": 0, "service": 0}
    first = {"step": _figure(20.0, "us", "lower"), "tick": _figure(200.0, "us", "lower")}

    def chain():                    # noisy: within the tolerance when measured again
        runs["chain"] += 1
        return {"step": _figure(11.0, "us", "lower")}

    def service():                  # worse every time
        runs["service"] += 1
        return {"tick": _figure(180.0, "us", "lower")}

    owner = {"step": "chain", "tick": "service"}
    bad = regressions(first, RECORDED)
    assert set(bad) == {"step", "tick"}
    left = confirmed(bad, owner, {"chain": chain, "service": service}, RECORDED, lambda loop: loop, 2,
                     loop=lambda: 1.0)
    assert set(left) == {"tick"} and "180" in left["tick"]
    assert runs == {"chain": 1, "service": 2}        # a cleared part is not run again
    assert set(bad) == {"step", "tick"}              # the caller's flags are left as they were
    # measured again on a machine found 2x slower, the service's 180 us is 90 at the recorded speed
    assert confirmed(bad, owner, {"chain": chain, "service": service}, RECORDED, lambda loop: loop, 1,
                     loop=lambda: 2.0) == {}
    assert confirmed(bad, owner, {}, RECORDED, lambda loop: loop, 0) == bad
