"""Simulation speed: `lateral-can sim` against real time, and what a sim tick spends where.

    .venv/bin/python tests/bench/bench_sim.py [ROUNDS] [SCENARIO ...]

Default: 7 rounds of bank-lanes and ttc-ramp-0.003.  Each round runs `python -m
lateral_can sim --list` (the start-up: interpreter, imports) and `sim -s NAME` for each
scenario, interleaved, so a shared machine's load falls on all alike; the figure is the
median wall time minus the median start-up, and the scenario's duration over it (x real
time, the issue asks >= 100).  Then, in-process, the median cost per 10 ms tick of the
parts of lateral_can.sim.run's loop (the same calls, timed one by one): Emulator.step,
the samples into the role store, InputReader.read, Chain.step, Recorder.add.
"""

import math
import statistics
import subprocess
import sys
import time

from hil import Emulator
from lateral_can.chain import Chain, Mode
from lateral_can.inputs import InputReader
from lateral_can.scenarios import load
from lateral_can.sim import Recorder, SimConfig, role_store


def wall(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "lateral_can", "sim", *args], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def parts(name: str, config: SimConfig = SimConfig()) -> dict[str, float]:
    """Median us per tick of each part of the sim loop."""
    spec = load(name)
    emu = Emulator(spec, config.emulator, seed=config.seed, roles=config.roles)
    chain, store, rec = Chain(config.chain), role_store(config.signal_map), Recorder()
    reader, index, values, times = InputReader(store), store.index, store.values, store.times
    clock, dt = time.perf_counter, config.dt
    spent: dict[str, list[float]] = {k: [] for k in ("emulator", "store", "reader", "chain", "recorder")}
    torque, active, sent_at = 0.0, False, -math.inf
    for k in range(int(round(spec["duration"] / dt))):
        t = k * dt
        a = clock()
        samples, truth = emu.step(t, torque, active, sent_at)
        b = clock()
        for role, ts, value in samples:
            i = index.get(role)
            if i is not None:
                values[i] = value
                times[i] = ts
        c = clock()
        inp = reader.read(t, torque).chain
        d = clock()
        out = chain.step(dt, inp)
        e = clock()
        active = out.mode != Mode.OFF and out.valid
        torque, sent_at = (out.torque if active else 0.0), t
        rec.add(t, truth, out, e - d)
        f = clock()
        for key, x in zip(spent, (b - a, c - b, d - c, e - d, f - e)):
            spent[key].append(x)
    return {k: statistics.median(v) * 1e6 for k, v in spent.items()}


def main(rounds: int = 7, names: tuple[str, ...] = ("bank-lanes", "ttc-ramp-0.003")) -> None:
    runs: dict[str, list[float]] = {n: [] for n in ("--list", *names)}
    for _ in range(rounds):
        runs["--list"].append(wall(["--list"]))
        for name in names:
            runs[name].append(wall(["-s", name]))
    start = statistics.median(runs["--list"])
    print(f"start-up (sim --list): median {start:.3f} s of {rounds}")
    for name in names:
        duration = load(name)["duration"]
        work = statistics.median(runs[name]) - start
        p = parts(name)
        print(f"{name} ({duration:g} s): {work:.3f} s, {duration / work:.0f}x real time; per tick "
              + ", ".join(f"{k} {v:.1f}" for k, v in p.items()) + f" us (sum {sum(p.values()):.1f})")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7, tuple(sys.argv[2:]) or ("bank-lanes", "ttc-ramp-0.003"))
