"""The service in real time against the emulated car on python-can's virtual bus.

    .venv/bin/python tests/bench/bench_service.py [seconds] [timer] [hogs]

Prints tick lateness p50/p99/max, missed ticks and tick work p50/p99/max (the work
is the tick itself: inputs, chain, encode, send; decoding happens in the Notifier's
callbacks as frames arrive).  `hogs` CPU-bound processes run beside it.
"""

import asyncio
import multiprocessing
import sys
import time

from lateral_can.config import load_config
from lateral_can.demo import run_demo
from lateral_can.scenarios import load


def _hog(stop_at: float) -> None:
    while time.time() < stop_at:
        pass


def measure(seconds: float = 30.0, timer: str = "auto", hogs: int = 0) -> dict[str, float]:
    """The demo's metrics (tick lateness, missed ticks, tick work) over `seconds` of real time."""
    spec = {**load("ttc-sine-0.005"), "duration": seconds, "criteria": {}}
    config = load_config(overrides=[f"controller.timer={timer}"])
    procs = [multiprocessing.Process(target=_hog, args=(time.time() + seconds + 2.0,)) for _ in range(hogs)]
    for p in procs:
        p.start()
    try:
        r = asyncio.run(run_demo(spec, config))
    finally:
        for p in procs:
            p.terminate()
    return r.metrics


def main(seconds: float = 30.0, timer: str = "auto", hogs: int = 0) -> None:
    m = measure(seconds, timer, hogs)
    print(f"{seconds:g} s, timer {timer}, {hogs} hogs: ticks {m['ticks']:.0f} missed {m['missed_ticks']:.0f} "
          f"late p50 {m['tick_late_p50_ms']:.2f} p99 {m['tick_late_p99_ms']:.2f} max {m['tick_late_max_ms']:.2f} ms, "
          f"work p50 {m['tick_work_p50_us']:.0f} p99 {m['tick_work_p99_us']:.0f} max {m['tick_work_max_us']:.0f} us")


if __name__ == "__main__":
    args = sys.argv[1:]
    main(float(args[0]) if args else 30.0, args[1] if len(args) > 1 else "auto", int(args[2]) if len(args) > 2 else 0)
