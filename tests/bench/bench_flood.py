"""The flood of issue #4 in real time: the service and the emulated car on python-can's
virtual bus (lateral_can.demo.run_demo, fast=False), hil/scenarios/fault-flood.toml
(10,000 extra frames/s from 1 s to 5 s: half unrelated IDs, half byte-for-byte copies of
the car's frames) against the same scenario without its faults, interleaved.

    .venv/bin/python tests/bench/bench_flood.py [PAIRS]      # default 5 pairs, ~6.5 s a run

Per run: missed ticks, tick lateness p50/p99/max and work p50/p99 over the whole run (the
demo's metrics, lateral_can.tick_stats) and over the flood window only (from every tick's
own figures), the frames the car sent (the flood's achieved rate is the difference), the
process's CPU time per wall second (car + service + the virtual bus's threads), the 1-minute
load average before the run.  Then the medians per variant, and the torque traces:
each flood run against each clean run, tick by tick over the flood window (max and RMS of
the difference), beside clean against clean (the run-to-run spread of real time).  Last, the
same pair step-locked (fast=True, deterministic): there the traces must be equal.
"""

import asyncio
import contextlib
import math
import os
import statistics
import sys
import time

import numpy as np

import lateral_can.service as service_module
from lateral_can.config import load_config
from lateral_can.demo import run_demo
from lateral_can.scenarios import load
from lateral_can.tick_stats import TickStats

WINDOW = (1.1, 4.9)      # s from the first tick: inside the flood (1-5 s), clear of its edges
PERIOD = 0.01


class _PerTick(TickStats):
    """TickStats that also keeps each tick's (clock, lateness, work, missed)."""

    runs: list[list[tuple[float, float, float, int]]] = []

    def __init__(self) -> None:
        super().__init__()
        self.ticks: list[tuple[float, float, float, int]] = []
        _PerTick.runs.append(self.ticks)

    def record(self, lateness: float, work: float, missed: int = 0) -> None:
        super().record(lateness, work, missed)
        self.ticks.append((time.monotonic(), lateness, work, missed))


@contextlib.contextmanager
def per_tick_stats():
    """The service's TickStats replaced by _PerTick for the duration (the service's own
    figures are unchanged: _PerTick records into them first)."""
    original = service_module.TickStats
    service_module.TickStats = _PerTick
    try:
        yield _PerTick.runs
    finally:
        service_module.TickStats = original


def window_stats(ticks: list[tuple[float, float, float, int]]) -> dict[str, float]:
    t0 = ticks[0][0]
    inside = [(late, work, missed) for t, late, work, missed in ticks if WINDOW[0] <= t - t0 < WINDOW[1]]
    late = np.array([x[0] for x in inside]) * 1e3
    work = np.array([x[1] for x in inside]) * 1e6
    return {"w_ticks": len(inside), "w_missed": sum(x[2] for x in inside),
            "w_late_p50_ms": float(np.percentile(late, 50)), "w_late_p99_ms": float(np.percentile(late, 99)),
            "w_late_max_ms": float(late.max()), "w_work_p50_us": float(np.percentile(work, 50)),
            "w_work_p99_us": float(np.percentile(work, 99))}


def torque_by_tick(result) -> dict[int, float]:
    """Sent torque per tick index (t / period from the first tick), inside the window."""
    t, torque = result.trace["t"], result.trace["torque"]
    return {int(round(ti / PERIOD)): float(qi) for ti, qi in zip(t, torque) if WINDOW[0] <= ti < WINDOW[1]}


def difference(a: dict[int, float], b: dict[int, float]) -> tuple[float, float, int]:
    """max |a - b|, RMS, and the number of ticks both have."""
    common = sorted(a.keys() & b.keys())
    d = np.array([a[k] - b[k] for k in common])
    return float(np.abs(d).max()), float(np.sqrt(np.mean(d * d))), len(common)


def run(spec, config, fast: bool, runs_list) -> dict:
    load_1 = os.getloadavg()[0]
    n = len(runs_list)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    result = asyncio.run(run_demo(spec, config, fast=fast))
    m = dict(result.metrics)
    m["cpu_pct"] = 100.0 * (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    if not fast:
        m.update(window_stats(runs_list[n]))
    m["load_1min"] = load_1
    return {"metrics": m, "torque": torque_by_tick(result), "trace": result.trace["torque"]}


def main(pairs: int = 5) -> None:
    flood = load("fault-flood")
    clean = {**flood, "faults": [], "criteria": {}}
    flood = {**flood, "criteria": {}}
    config = load_config()
    out: dict[str, list[dict]] = {"clean": [], "flood": []}
    columns = ("missed_ticks", "tick_late_p50_ms", "tick_late_p99_ms", "tick_late_max_ms", "tick_work_p50_us",
               "tick_work_p99_us", "w_missed", "w_late_p50_ms", "w_late_p99_ms", "w_late_max_ms", "w_work_p50_us",
               "w_work_p99_us", "frames_sent_car", "rejected_requests", "lat_err_max_m", "cpu_pct", "load_1min")
    print("run          " + " ".join(f"{c:>16}" for c in columns))
    with per_tick_stats() as per_tick:
        for i in range(pairs):
            order = ("clean", "flood") if i % 2 == 0 else ("flood", "clean")
            for name in order:
                r = run(clean if name == "clean" else flood, config, False, per_tick)
                out[name].append(r)
                print(f"{name} {i:<7} " + " ".join(f"{r['metrics'].get(c, math.nan):16.2f}" for c in columns),
                      flush=True)
    print("\nmedians (real time, %d runs each)" % pairs)
    for name in ("clean", "flood"):
        med = {c: statistics.median(r["metrics"].get(c, math.nan) for r in out[name]) for c in columns}
        print(f"{name:<12} " + " ".join(f"{med[c]:16.2f}" for c in columns))
    sent = [statistics.median(r["metrics"]["frames_sent_car"] for r in out[name]) for name in ("clean", "flood")]
    print(f"flood achieved: {(sent[1] - sent[0]) / 4.0:.0f} extra frames/s over its 4 s (median car frames "
          f"{sent[0]:.0f} clean, {sent[1]:.0f} flood)")

    for name in ("clean", "flood"):
        rms = [float(np.sqrt(np.mean(np.square(list(r["torque"].values()))))) for r in out[name]]
        peak = [max(map(abs, r["torque"].values())) for r in out[name]]
        print(f"torque sent, {name}, {WINDOW[0]}-{WINDOW[1]} s: RMS median {statistics.median(rms):.3f} N m, "
              f"max |T| median {statistics.median(peak):.3f} N m")

    def pairs_of(a, b, same=False):
        return [difference(x["torque"], y["torque"]) for i, x in enumerate(out[a]) for j, y in enumerate(out[b])
                if not same or i < j]

    for label, diffs in (("flood vs clean", pairs_of("flood", "clean")),
                         ("clean vs clean", pairs_of("clean", "clean", same=True))):
        if not diffs:
            continue
        print(f"torque, {label} ({len(diffs)} pairs, {diffs[0][2]} ticks each in {WINDOW[0]}-{WINDOW[1]} s): "
              f"max |dT| median {statistics.median(d[0] for d in diffs):.4f} N m (range "
              f"{min(d[0] for d in diffs):.4f}-{max(d[0] for d in diffs):.4f}), RMS median "
              f"{statistics.median(d[1] for d in diffs):.4f} N m")
    a = run(clean, config, True, per_tick)
    b = run(flood, config, True, per_tick)
    d = difference(a["torque"], b["torque"])
    print(f"step-locked (fast=True): flood vs clean max |dT| {d[0]:.6f} N m over {d[2]} ticks; "
          f"whole traces ({len(a['trace'])} ticks) equal: {np.array_equal(a['trace'], b['trace'])}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
