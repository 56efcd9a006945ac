"""Simulation speed: `lateral-can sim` against real time, and what a sim tick spends where.

    .venv/bin/python tests/bench/bench_sim.py [ROUNDS] [SCENARIO ...]

Default: 7 rounds of bank-lanes and ttc-ramp-0.003.  Each round runs `python -m
lateral_can sim --list` (the start-up: interpreter, imports) and `sim -s NAME` for each
scenario, interleaved, so a shared machine's load falls on all alike; the figure is the
median wall time minus the median start-up, and the scenario's duration over it (x real
time, the issue asks >= 100).  Then, in-process, the median cost per 10 ms tick of the
parts of lateral_can.sim.run's loop (the same calls, timed one by one): Emulator.step
(its samples written into the role store), Controller.step (input reader, supervisor,
chain, gate; the reader alone timed beside it, a pure read) and Recorder.add.
"""

import math
import statistics
import subprocess
import sys
import time

from hil import Emulator
from lateral_can.can.signal_map import load_interface
from lateral_can.controller import Controller
from lateral_can.scenarios import load, service_config
from lateral_can.sim import Recorder, SimConfig, role_store


def wall(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "lateral_can", "sim", *args], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def parts(name: str) -> dict[str, float]:
    """Median us per tick of each part of the sim loop (the scenario's settings, as `sim` applies them)."""
    spec = load(name)
    service = service_config(spec)
    config = SimConfig(chain=service.chain, safety=service.safety)
    store = role_store(config.signal_map)
    emu = Emulator(spec, config.emulator, seed=config.seed, roles=config.roles, store=store)
    _, smap = load_interface(config.signal_map)
    controller = Controller(store, config.chain, config.safety, smap)
    rec, read, clock, dt = Recorder(), controller.reader.read, time.perf_counter, config.dt
    spent: dict[str, list[float]] = {k: [] for k in ("emulator", "controller", "(reader)", "recorder")}
    torque, active, sent_at = 0.0, False, -math.inf
    for k in range(int(round(spec["duration"] / dt))):
        t = k * dt
        a = clock()
        truth = emu.step(t, torque, active, sent_at)[1]
        b = clock()
        read(t, controller.sent)
        c = clock()
        _, out, safety = controller.step(t, dt)
        d = clock()
        torque, active, sent_at = safety[0], safety[1], t
        rec.add(t, truth, out, d - c, torque)
        e = clock()
        for key, x in zip(spent, (b - a, d - c, c - b, e - d)):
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
        total = p["emulator"] + p["controller"] + p["recorder"]
        print(f"{name} ({duration:g} s): {work:.3f} s, {duration / work:.0f}x real time; per tick "
              + ", ".join(f"{k} {v:.1f}" for k, v in p.items()) + f" us (sum {total:.1f})")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7, tuple(sys.argv[2:]) or ("bank-lanes", "ttc-ramp-0.003"))
