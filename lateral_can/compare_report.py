"""A sweep's rows as files: results.csv, results.md (the rows and two summaries) and PNG plots.

Summaries, over the cases whose path is within the lateral limits (`within_limits`: beyond
them the chain cuts every controller's command alike, and those cases would swamp the means):

- per controller pair and speed, over the nominal rows (all rows if the sweep has none): the
  mean over the scenarios of each figure, and the share of cases that met their scenario's
  criteria;
- robustness: per controller pair and perturbation, the tracking error as a ratio to the
  same case without the perturbation (same scenario, speed and pair): lateral error RMS in
  cascade scenarios, steering error RMS in angle scenarios; the mean of the ratios over
  scenarios and speeds, and their maximum in brackets.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from .compare import DEMAND_KEYS, FIGURE_KEYS, ROW_KEYS, Row

NOMINAL = "nominal"
_LABELS = {
    "lat_err_rms_m": "lat RMS m", "lat_err_max_m": "lat max m", "heading_err_rms_deg": "heading RMS deg",
    "steer_err_rms_deg": "steer RMS deg", "torque_tv_nm_per_s": "torque TV N m/s",
    "peak_lat_accel_mps2": "peak a_y m/s²", "peak_lat_jerk_mps3": "peak jerk m/s³",
}


def pair(row: Row) -> str:
    """The controller pair's label: `ttc+sac` in cascade, `sac (angle)` in angle mode."""
    return f"{row['ttc']}+{row['sac']}" if row["ttc"] else f"{row['sac']} (angle)"


def tracking_key(row: Row) -> str:
    """The figure robustness is judged on: lateral RMS in cascade, steering RMS in angle mode."""
    return "lat_err_rms_m" if row["mode"] == "cascade" else "steer_err_rms_deg"


def write_csv(rows: Sequence[Row], path: Path) -> None:
    """Every row, every column (floats in full precision: repr)."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(ROW_KEYS)
        for row in rows:
            w.writerow([repr(v) if isinstance(v, float) else v for v in (row[k] for k in ROW_KEYS)])


def read_csv(path: Path) -> list[Row]:
    """Rows as write_csv wrote them (numbers back as float/int, passed as bool)."""
    out = []
    with path.open(newline="") as f:
        for rec in csv.DictReader(f):
            row: Row = dict(rec)
            for k in (*FIGURE_KEYS, *DEMAND_KEYS[:2], "speed_mps", "wall_s"):
                row[k] = float(rec[k])
            row["seed"], row["drives"] = int(rec["seed"]), int(rec["drives"])
            row["passed"] = rec["passed"] == "True"
            row["within_limits"] = rec["within_limits"] == "True"
            out.append(row)
    return out


def _fmt(value: object) -> str:
    if isinstance(value, bool):
        return "yes" if value else "**no**"
    if isinstance(value, float):
        return "–" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def _table(header: Sequence[str], lines: Iterable[Sequence[object]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(_fmt(v) for v in line) + " |" for line in lines]
    return "\n".join(out)


def _nanmean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def pair_summary(rows: Sequence[Row]) -> list[tuple]:
    """(pair, speed, n cases, mean of each figure, share passed) per pair and speed, over the
    nominal rows (every row if the sweep has no nominal ones) within the lateral limits."""
    chosen = [r for r in rows if r["perturbation"] == NOMINAL] or list(rows)
    chosen = [r for r in chosen if r["within_limits"]]
    groups: dict[tuple[str, float], list[Row]] = defaultdict(list)
    for r in chosen:
        groups[pair(r), r["speed_mps"]].append(r)
    return [(p, s, len(g), *(_nanmean([r[k] for r in g]) for k in FIGURE_KEYS),
             sum(r["passed"] for r in g) / len(g))
            for (p, s), g in groups.items()]


def robustness(rows: Sequence[Row]) -> dict[tuple[str, str], tuple[float, float]]:
    """(pair, perturbation) -> (mean, max) over scenarios and speeds of the tracking error's
    ratio to the nominal case (only cases within the lateral limits whose nominal is in the
    sweep and finite > 0)."""
    nominal = {(r["scenario"], r["speed_mps"], pair(r)): r[tracking_key(r)] for r in rows
               if r["perturbation"] == NOMINAL and r["within_limits"]}
    ratios: dict[tuple[str, str], list[float]] = defaultdict(list)
    for r in rows:
        base = nominal.get((r["scenario"], r["speed_mps"], pair(r)))
        if r["perturbation"] != NOMINAL and base is not None and math.isfinite(base) and base > 0.0:
            ratios[pair(r), r["perturbation"]].append(r[tracking_key(r)] / base)
    return {k: (_nanmean(v), max(v)) for k, v in ratios.items()}


def markdown(rows: Sequence[Row], title: str = "Controller comparison", cases: bool = True) -> str:
    """The summaries and (with `cases`) the table of every case."""
    pairs = list(dict.fromkeys(pair(r) for r in rows))
    perts = list(dict.fromkeys(r["perturbation"] for r in rows if r["perturbation"] != NOMINAL))
    beyond = sorted({f"{r['scenario']} at {r['speed_mps']:g} m/s ({r['road_lat_accel_mps2']:.2g} m/s², "
                     f"{r['road_lat_jerk_mps3']:.2g} m/s³)" for r in rows if not r["within_limits"]})
    drives = sorted({r["drives"] for r in rows})
    each = "" if drives == [1] else (f" Each case is {'/'.join(map(str, drives))} drives in a row, each from the "
                                     "learned state the one before left; the figures are the last drive's.")
    parts = [f"# {title}", "", f"{len(rows)} cases.{each}", ""]
    if beyond:
        parts += [f"Beyond the lateral limits (the path's felt acceleration or its rate; these cases are in "
                  f"the table of cases, not in the summaries): {'; '.join(beyond)}.", ""]
    parts += ["## Controller pairs", "",
              "Mean over the scenarios within the lateral limits"
              + (" (nominal cases)" if any(r["perturbation"] == NOMINAL for r in rows) else " (all cases)")
              + "; lateral and heading figures are cascade only.",
              "", _table(["pair", "speed m/s", "cases", *(_LABELS[k] for k in FIGURE_KEYS), "passed"],
                         ((p, s, n, *vals[:-1], f"{vals[-1]:.0%}") for p, s, n, *vals in pair_summary(rows))), ""]
    rob = robustness(rows)
    if rob:
        parts += ["## Robustness", "",
                  "Tracking error under each perturbation as a ratio to the same case nominal "
                  "(cascade: lateral RMS; angle: steering RMS): mean over scenarios and speeds (max).", "",
                  _table(["perturbation", *pairs],
                         ((pt, *(f"{rob[p, pt][0]:.3g} ({rob[p, pt][1]:.3g})" if (p, pt) in rob else "–"
                                 for p in pairs)) for pt in perts)), ""]
    if not cases:
        return "\n".join(parts)
    parts += ["## Cases", "",
              _table(["scenario", "speed m/s", "ttc", "sac", "perturbation", "seed",
                      *(_LABELS[k] for k in FIGURE_KEYS), "road a_y m/s²", "within limits", "passed", "wall s"],
                     ((r["scenario"], r["speed_mps"], r["ttc"] or "–", r["sac"], r["perturbation"], r["seed"],
                       *(r[k] for k in FIGURE_KEYS), r["road_lat_accel_mps2"], "yes" if r["within_limits"] else "no",
                       r["passed"], r["wall_s"]) for r in rows)), ""]
    return "\n".join(parts)


def plots(rows: Sequence[Row], out: Path) -> list[Path]:
    """PNGs into `out`: tracking error by pair and speed (cascade: lateral RMS; angle: steering
    RMS), and the robustness ratios as a heat map.  Returns the files written."""
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise SystemExit("plotting needs matplotlib: pip install 'lateral-can[plot]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    summary = pair_summary(rows)
    for mode, key, name, label in (("cascade", "lat_err_rms_m", "lat_rms_by_speed.png", "lateral error RMS [m]"),
                                   ("angle", "steer_err_rms_deg", "steer_rms_by_speed.png",
                                    "steering error RMS [deg]")):
        sel = [s for s in summary if s[0].endswith("(angle)") == (mode == "angle")]
        if not sel:
            continue
        labels = list(dict.fromkeys(s[0] for s in sel))
        speeds = sorted(dict.fromkeys(s[1] for s in sel))
        value = {(s[0], s[1]): s[3 + FIGURE_KEYS.index(key)] for s in sel}
        fig, ax = plt.subplots(figsize=(max(6.0, 0.6 * len(labels) * len(speeds) / 2 + 3), 4.5))
        width = 0.8 / len(speeds)
        x = np.arange(len(labels))
        for i, s in enumerate(speeds):
            ax.bar(x + (i - (len(speeds) - 1) / 2) * width, [value.get((p, s), math.nan) for p in labels], width,
                   label=f"{s:g} m/s")
        ax.set_xticks(x, labels, rotation=45, ha="right")
        ax.set_ylabel(label + " (mean over scenarios)")
        ax.set_yscale("log")
        ax.legend()
        ax.grid(True, axis="y", alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        written.append(out / name)
    rob = robustness(rows)
    if rob:
        pairs = list(dict.fromkeys(p for p, _ in rob))
        perts = list(dict.fromkeys(pt for _, pt in rob))
        grid = np.array([[rob.get((p, pt), (math.nan, math.nan))[0] for p in pairs] for pt in perts])
        fig, ax = plt.subplots(figsize=(2.0 + 0.9 * len(pairs), 1.5 + 0.35 * len(perts)))
        im = ax.imshow(np.log2(grid), cmap="RdYlGn_r", vmin=-1.5, vmax=1.5, aspect="auto")
        for i in range(len(perts)):
            for j in range(len(pairs)):
                if math.isfinite(grid[i, j]):
                    ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=8)
        ax.set_xticks(range(len(pairs)), pairs, rotation=45, ha="right")
        ax.set_yticks(range(len(perts)), perts)
        ax.set_title("tracking error / nominal (mean over scenarios and speeds)")
        fig.colorbar(im, ax=ax, label="log2 ratio")
        fig.tight_layout()
        fig.savefig(out / "robustness.png", dpi=90)
        plt.close(fig)
        written.append(out / "robustness.png")
    return written


def write_all(rows: Sequence[Row], out: Path, plot: bool = True) -> list[Path]:
    """results.csv, results.md and (with `plot`) the PNGs into the directory `out` (created)."""
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "results.csv")
    (out / "results.md").write_text(markdown(rows))
    return [out / "results.csv", out / "results.md", *(plots(rows, out) if plot else [])]
