"""The service's tick work and lateness, this checkout against another commit, in turns on the
same machine in the same minutes: what tells a change of the code from the machine's other load.

    .venv/bin/python tests/bench/ab_service.py REV [--rounds 5] [--seconds 20]

REV (a commit, e.g. the one tests/bench/recorded.json was recorded on) is checked out in a git
worktree under the temporary directory and installed in a venv of its own, the compiled build as
setup.py makes it (about 3 min the first time; the worktree and its venv are kept for the next
call: `git worktree remove --force DIR` drops them).  Then each round runs `bench_service.py
SECONDS auto 0` once with REV's build and once with this one, alternating which goes first.
Prints every run and the medians, and exits 1 when this checkout's median tick work p50 or p99
is 30 % above REV's.

Tick work and lateness move with the machine's state (1.6x on an unchanged build within half an
hour here, docs/performance.md) in a way the suite's CPU-bound reference loop does not follow;
measured in turns, both builds see the same machine.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bench_suite import REGRESSION

REPO = Path(__file__).resolve().parents[2]
_LINE = re.compile(r"late p50 (?P<late50>[\d.]+) p99 (?P<late99>[\d.]+) max [\d.]+ ms, "
                   r"work p50 (?P<work50>[\d.]+) p99 (?P<work99>[\d.]+) max [\d.]+ us")


def build(rev: str) -> tuple[Path, Path]:
    """(worktree, its python) of `rev`, made once and then reused."""
    sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                         check=True, capture_output=True, text=True).stdout.strip()
    tree = Path(tempfile.gettempdir()) / f"lateral-can-ab-{sha[:12]}"
    python = tree / ".venv" / "bin" / "python"
    if not (tree / ".git").exists():
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), sha], check=True)
    if not python.exists():
        print(f"building {sha[:12]} in {tree} ...", file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(tree / ".venv")], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "-q", "-e", str(tree)], check=True)
    return tree, python


def run(tree: Path, python: Path, seconds: float) -> dict[str, float]:
    """One `bench_service.py SECONDS auto 0` run of the build in `tree`: its tick work (us) and lateness (ms)."""
    out = subprocess.run([str(python), str(tree / "tests" / "bench" / "bench_service.py"), f"{seconds:g}", "auto", "0"],
                         cwd=tree, check=True, capture_output=True, text=True).stdout
    m = _LINE.search(out)
    if m is None:
        raise SystemExit(f"ab_service: no figures in the output of {tree}'s bench_service.py:\n{out}")
    return {k: float(v) for k, v in m.groupdict().items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rev", help="the commit to measure beside this checkout")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=20.0, help="each run's length (s)")
    args = ap.parse_args(argv)
    builds = {"base": build(args.rev), "this": (REPO, Path(sys.executable))}
    runs: dict[str, list[dict[str, float]]] = {"base": [], "this": []}
    for i in range(args.rounds):
        for label in (("base", "this") if i % 2 == 0 else ("this", "base")):
            r = run(*builds[label], args.seconds)
            runs[label].append(r)
            print(f"round {i + 1} {label}: tick work p50 {r['work50']:.0f} p99 {r['work99']:.0f} us, "
                  f"lateness p50 {r['late50']:.2f} p99 {r['late99']:.2f} ms", flush=True)
    med = {label: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for label, rs in runs.items()}
    worse = []
    for key, name in (("work50", "tick work p50"), ("work99", "tick work p99")):
        base, this = med["base"][key], med["this"][key]
        print(f"{name}: {this:.0f} us here against {base:.0f} us on {args.rev} ({this / base - 1.0:+.0%})")
        if this > base * (1.0 + REGRESSION):
            worse.append(name)
    print(f"lateness p99: {med['this']['late99']:.2f} ms here against {med['base']['late99']:.2f} ms (not checked)")
    print("no regression" if not worse else f"REGRESSION: {', '.join(worse)} {REGRESSION:.0%} above {args.rev}'s")
    return 1 if worse else 0


if __name__ == "__main__":
    sys.exit(main())
