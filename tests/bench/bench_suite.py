"""The performance benchmark suite: every figure of issue #5 on the machine it runs on, as JSON,
checked against the recorded figures (not part of the default test run, nor of CI).

    .venv/bin/python tests/bench/bench_suite.py [--seconds S] [--out FILE] [--record] [--no-check] [--confirm N]

Figures (medians; the scripts beside this one do the measuring):

- chain step cost per block (bench_chain.step_calls: EKF, SMO, stiffness, each TTC and SAC, four chains):
  median over 7 repeats of the mean over 2000 calls, µs;
- the service in real time on python-can's virtual bus (bench_service.measure, timerfd where
  available, ttc-sine-0.005) for S seconds idle and S seconds with one CPU-bound process
  beside it: tick work p50/p99 (µs), tick lateness p50/p99/max (ms), missed ticks;
- `sim` speed in-process (lateral_can.sim.run, ABS + VG SMC defaults): scenario time over wall
  time (x real time), median of 3 runs of ttc-ramp-0.003 and bank-lanes;
- replay throughput (bench_replay.make_log: the Ford Fusion log repeated to 60 s of bus time):
  frames/s of Replay in estimate mode, and its ratio to iterating can.LogReader over the same
  file, median of 3 interleaved rounds (skipped without ../shared/data).

The JSON holds the machine (CPU model, cores, Python, platform, load average before and after)
and per figure its value, unit, which way is better and whether the regression check applies.
The check compares every checked figure with tests/bench/recorded.json and exits 1 when one is
30 % worse (lower-is-better: > 1.3x the recorded; higher-is-better: < 0.7x).  The CPU-bound
figures (step costs, sim and replay speed, tick work) are first scaled by the machine's speed
at the time: a fixed pure-Python workload (a 100-iteration loop) timed before each part against
the recorded one, so a shared machine's load (which slowed everything 1.6x in
one run, can.LogReader included) does not read as a regression; lateness is not scaled.
Maximum lateness, missed ticks and the loaded run are recorded but not checked: they measure
the machine's other load as much as this code.  A figure found worse is measured again, its
part run anew up to `--confirm` times (default 2) with the machine's speed taken again before
each: another process's load only ever slows a run, so the figure is a regression only when
every measurement is 30 % worse.  Tick work and lateness can stay worse on an unchanged build:
they follow the machine's state where the reference loop does not (here tick work 1.6x its
recorded value while the loop ran at 0.62x its recorded time, docs/performance.md), and
tests/bench/ab_service.py then measures them beside the recorded commit (the JSON's "commit").
`--record` writes the run as the new recorded.json.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
from collections.abc import Callable
from pathlib import Path

import can

import bench_chain
import bench_replay
import bench_service
from lateral_can.can.logs import Log
from lateral_can.replay import Replay, ReplayParams
from lateral_can.replay import load as load_map
from lateral_can.scenarios import load, service_config
from lateral_can.sim import SimConfig, run

RECORDED = Path(__file__).with_name("recorded.json")
REGRESSION = 0.30
SIM_SCENARIOS = ("ttc-ramp-0.003", "bank-lanes")


def commit() -> str:
    """The checkout's commit, "-dirty" when tracked files differ from it ("unknown" outside git)."""
    root = Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], check=True, capture_output=True,
                             text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               check=True, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("-dirty" if dirty else "")


def machine() -> dict[str, object]:
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "python": f"{platform.python_implementation()} "
            f"{platform.python_version()}", "platform": platform.platform(),
            "date": datetime.datetime.now().isoformat(timespec="seconds"), "commit": commit(),
            "load_average_before": list(os.getloadavg())}


def _figure(value: float, unit: str, better: str, checked: bool = True, cpu: bool = True) -> dict[str, object]:
    """`cpu`: the figure scales with the machine's speed (the check takes the reference loop's ratio out)."""
    return {"value": value, "unit": unit, "better": better, "checked": checked, "cpu": cpu}


def reference_loop_us(repeats: int = 15, number: int = 2000) -> float:
    """The machine's speed now: a 100-iteration pure-Python loop, median of `repeats`, us."""
    times = timeit.repeat("s = 0\nfor i in range(100): s += i", number=number, repeat=repeats)
    return statistics.median(times) / number * 1e6


def chain_figures(repeats: int = 7, calls: int = 2000) -> dict[str, dict]:
    out = {}
    for name, call in bench_chain.step_calls().items():
        per_call = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(calls):
                call()
            per_call.append((time.perf_counter() - t0) / calls)
        out[f"step {name}"] = _figure(statistics.median(per_call) * 1e6, "us", "lower")
    return out


def service_figures(seconds: float) -> dict[str, dict]:
    out = {}
    for label, hogs in (("idle", 0), ("1 CPU hog", 1)):
        m = bench_service.measure(seconds, "auto", hogs)
        idle = hogs == 0
        out[f"tick work p50, {label}"] = _figure(m["tick_work_p50_us"], "us", "lower", idle)
        out[f"tick work p99, {label}"] = _figure(m["tick_work_p99_us"], "us", "lower", idle)
        out[f"lateness p50, {label}"] = _figure(m["tick_late_p50_ms"], "ms", "lower", idle, cpu=False)
        out[f"lateness p99, {label}"] = _figure(m["tick_late_p99_ms"], "ms", "lower", idle, cpu=False)
        out[f"lateness max, {label}"] = _figure(m["tick_late_max_ms"], "ms", "lower", False, cpu=False)
        out[f"missed ticks, {label}"] = _figure(m["missed_ticks"], f"of {m['ticks']:.0f}", "lower", False, cpu=False)
    return out


def sim_figures(rounds: int = 3) -> dict[str, dict]:
    out = {}
    for name in SIM_SCENARIOS:
        spec = load(name)
        config = service_config(spec)          # with the scenario's settings, as `lateral-can sim` runs it
        walls = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            run(spec, SimConfig(chain=config.chain, safety=config.safety))
            walls.append(time.perf_counter() - t0)
        out[f"sim {name}"] = _figure(spec["duration"] / statistics.median(walls), "x real time", "higher")
    return out


def replay_figures(rounds: int = 3, seconds: float = 60.0) -> dict[str, dict]:
    if not bench_replay.SOURCE.exists():
        print(f"replay: skipped, needs {bench_replay.SOURCE}", file=sys.stderr)
        return {}
    db, smap = load_map(bench_replay.FORD_MAP)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "full_bus.log"
        frames, _ = bench_replay.make_log(path, seconds)

        def logreader():
            return sum(1 for _ in can.LogReader(path))

        def replay():
            rp = Replay(db, smap, ReplayParams("estimate"))
            return rp.run(Log(path, ids=rp.ids))

        base, ours = [], []
        for _ in range(rounds):
            base.append(bench_replay.timed(logreader)[0])
            ours.append(bench_replay.timed(replay)[0])
    b, w = statistics.median(base), statistics.median(ours)
    return {"replay frames/s": _figure(frames / w, "frames/s", "higher"),
            "replay vs can.LogReader": _figure(b / w, "x LogReader's speed", "higher", cpu=False),
            "can.LogReader frames/s": _figure(frames / b, "frames/s", "higher", False)}


def regressions(figures: dict[str, dict], recorded: dict[str, dict], tolerance: float = REGRESSION,
                speed: float = 1.0) -> dict[str, str]:
    """The checked figures more than `tolerance` worse than their recorded value, by name, with a
    line saying so; `speed`: the reference loop's time now over its recorded time (> 1: the
    machine is slower), by which the CPU-bound figures are scaled back first."""
    out = {}
    for name, rec in recorded.items():
        new = figures.get(name)
        if new is None or not rec.get("checked", True):
            continue
        old, value = rec["value"], new["value"]
        if new.get("cpu", False):
            value = value / speed if rec["better"] == "lower" else value * speed
        worse = value > old * (1.0 + tolerance) if rec["better"] == "lower" else value < old * (1.0 - tolerance)
        if worse:
            out[name] = f"{name}: {value:.4g} {new['unit']} (at the recorded machine speed) against {old:.4g} recorded"
    return out


def confirmed(bad: dict[str, str], owner: dict[str, str], parts: dict[str, Callable[[], dict[str, dict]]],
              recorded: dict[str, dict], speed: Callable[[float], float], attempts: int,
              loop: Callable[[], float] = reference_loop_us) -> dict[str, str]:
    """The flagged figures (`regressions()`) still worse after their parts ran `attempts` times
    more, the machine's speed (`speed` of the reference `loop`) taken again before each run; each
    with the line of its last measurement."""
    bad = dict(bad)
    for attempt in range(1, attempts + 1):
        for part in sorted({owner[name] for name in bad}):
            names = [name for name in bad if owner[name] == part]
            print(f"{part} again ({attempt} of {attempts}): {', '.join(names)}", file=sys.stderr, flush=True)
            factor = speed(loop())
            again = parts[part]()
            still = regressions({name: again[name] for name in names if name in again}, recorded, speed=factor)
            for name in names:
                if name in still:
                    bad[name] = still[name]
                elif name in again:
                    print(f"  cleared on measuring again: {name} {again[name]['value']:.4g} {again[name]['unit']}")
                    del bad[name]
    return bad


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="real-time service run, idle and loaded (s)")
    ap.add_argument("--out", type=Path, default=Path("bench-results.json"), help="this run's figures (JSON)")
    ap.add_argument("--record", action="store_true", help=f"also write this run as {RECORDED.name}")
    ap.add_argument("--no-check", action="store_true", help="do not compare with the recorded figures")
    ap.add_argument("--confirm", type=int, default=2, help="re-measurements of a figure found worse (default 2)")
    args = ap.parse_args(argv)
    result = {"machine": machine(), "figures": {}}
    parts = {"chain": chain_figures, "sim": sim_figures, "replay": replay_figures,
             "service": lambda: service_figures(args.seconds)}
    owner, loops = {}, {}
    for part, fn in parts.items():
        print(f"{part} ...", file=sys.stderr, flush=True)
        loops[part] = reference_loop_us()
        figures = fn()
        owner.update(dict.fromkeys(figures, part))
        result["figures"].update(figures)
    result["figures"]["reference loop"] = _figure(statistics.median(loops.values()), "us", "lower", False, cpu=False)
    result["machine"]["reference_loop_us"] = loops
    result["machine"]["load_average_after"] = list(os.getloadavg())
    for name, f in result["figures"].items():
        print(f"{name:36s} {f['value']:12.4g} {f['unit']}{'' if f['checked'] else '  (not checked)'}")
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    if args.record:
        RECORDED.write_text(json.dumps(result, indent=2) + "\n")
        print(f"recorded: {RECORDED}")
    if args.no_check or not RECORDED.exists():
        return 0
    recorded = json.loads(RECORDED.read_text())
    reference = recorded["figures"].get("reference loop")

    def speed(loop: float) -> float:
        return loop / reference["value"] if reference else 1.0

    print("machine speed: the reference loop takes "
          + ", ".join(f"{speed(loop):.2f}x ({part})" for part, loop in loops.items()) + " its recorded time")
    bad = {}
    for part in parts:
        bad.update(regressions({n: f for n, f in result["figures"].items() if owner.get(n) == part},
                               recorded["figures"], speed=speed(loops[part])))
    bad = confirmed(bad, owner, parts, recorded["figures"], speed, args.confirm)
    print(f"against {RECORDED.name} ({recorded['machine']['cpu']}, {recorded['machine']['date']}): "
          + ("no regression" if not bad else f"{len(bad)} figure(s) {REGRESSION:.0%} worse"
             + (f" on all {args.confirm + 1} measurements" if args.confirm else "")))
    for line in bad.values():
        print(f"  REGRESSION {line}")
    if any(owner[name] == "service" for name in bad):
        base = recorded["machine"].get("commit", "unknown").removesuffix("-dirty")
        print("  the service's figures follow the machine's state: measure them beside the recorded build, "
              f"tests/bench/ab_service.py {base[:12] if base != 'unknown' else 'REV'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
