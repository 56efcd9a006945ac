"""Replay throughput on a full-bus log, against iterating the same file with can.LogReader alone.

    .venv/bin/python tests/bench/bench_replay.py [ROUNDS] [SECONDS]

The log: the real Ford Fusion drive car_60km.log (candump -L, all 75 IDs of the car's bus,
1974 frames/s) repeated, each copy shifted by its span + 10 ms, to SECONDS of bus time
(default 120 s, about 237,000 frames), written once to a temporary file.  Only the map's
5 messages are decoded (dbc/ford_fusion.map.toml); the chain ticks at 100 Hz.

Per round, interleaved so a shared machine's load falls on all alike: can.LogReader alone
(iterate, count), our reader alone (every frame / the map's IDs only), replay in estimate
mode and in shadow mode (engage angle; the Ford map has no outputs).  Start-up (imports,
the map and DBC, building the replay) is outside the timed part; the reader's file I/O,
parsing, decoding, the ticks and the trace are inside it (not the CSV).  Medians over the
rounds of wall time (and CPU time) give frames/s, x real time and the ratio to LogReader.
"""

import statistics
import sys
import tempfile
import time
from pathlib import Path

import can

from lateral_can.can.logs import Log
from lateral_can.replay import Replay, ReplayParams, load

REPO = Path(__file__).resolve().parents[2]
SOURCE = REPO.parent / "shared" / "data" / "ford_fusion" / "car_60km.log"
FORD_MAP = REPO / "dbc" / "ford_fusion.map.toml"


def make_log(path: Path, seconds: float) -> tuple[int, float]:
    """SOURCE repeated to `seconds`: (frames, span in s)."""
    rows = []
    for line in SOURCE.read_text().splitlines():
        ts, rest = line.split(" ", 1)
        rows.append((float(ts[1:-1]), rest))
    t0, span = rows[0][0], rows[-1][0] - rows[0][0] + 0.01
    n, shift = 0, 0.0
    with path.open("w") as f:
        while shift < seconds:
            f.writelines(f"({t + shift:.6f}) {rest}\n" for t, rest in rows)
            n += len(rows)
            shift += span
    return n, rows[-1][0] + shift - span - t0


def timed(fn) -> tuple[float, float, object]:
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w, time.process_time() - c, out


def main(rounds: int = 5, seconds: float = 120.0) -> None:
    if not SOURCE.exists():
        sys.exit(f"needs {SOURCE}")
    db, smap = load(FORD_MAP)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "full_bus.log"
        frames, span = make_log(path, seconds)
        print(f"log: {frames} frames over {span:.1f} s ({frames / span:.0f} frames/s, "
              f"{path.stat().st_size / 1e6:.1f} MB), map {smap.name}")

        def logreader():
            return sum(1 for _ in can.LogReader(path))

        def ours_all():
            return sum(1 for _ in Log(path))

        def replay(mode):
            def run():
                rp = Replay(db, smap, ReplayParams(mode))
                ids = rp.ids
                return rp.run(Log(path, ids=ids)).summary["ticks"]
            return run

        cases = {"can.LogReader alone": logreader, "our reader, every frame": ours_all,
                 "our reader, the map's IDs": lambda: sum(1 for _ in Log(path, ids=Replay(db, smap).ids)),
                 "replay estimate": replay("estimate"), "replay shadow (angle)": replay("shadow")}
        times = {name: [] for name in cases}
        for r in range(rounds):
            for name, fn in cases.items():
                w, c, out = timed(fn)
                times[name].append((w, c))
            print(f"  round {r + 1}: " + ", ".join(f"{n.split()[0]} {times[n][-1][0]:.2f} s" for n in cases))
        base = statistics.median(w for w, _ in times["can.LogReader alone"])
        print(f"\n{'':28s} {'wall s':>8s} {'CPU s':>8s} {'frames/s':>10s} {'x real time':>12s} {'vs LogReader':>13s}")
        for name in cases:
            w = statistics.median(x for x, _ in times[name])
            c = statistics.median(y for _, y in times[name])
            print(f"{name:28s} {w:8.2f} {c:8.2f} {frames / w:10.0f} {span / w:12.0f} {base / w:12.2f}x")
        rp = Replay(db, smap)
        w, _, _ = timed(lambda: rp.run(Log(path, ids=rp.ids)))
        per_tick = w / rp.ticks * 1e6
        print(f"\nreplay estimate: {rp.ticks} ticks, {per_tick:.1f} us of wall time per 10 ms tick "
              f"(frames, decode and tick together); 200x real time needs <= 50 us")


if __name__ == "__main__":
    main(*(int(a) if i == 0 else float(a) for i, a in enumerate(sys.argv[1:])))
