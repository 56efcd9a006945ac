"""What a replay produced, as files and text: CSV / Parquet trace, summary table, JSON, PNG plot."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .can.logs import Log
from .safety.plausibility import ROLES as PLAUSIBILITY_ROLES

DEG = 180.0 / math.pi
# estimate -> (label, factor from SI, unit shown)
_ESTIMATE_ROWS = (
    ("beta", "side slip (EKF)", DEG, "deg"),
    ("bank_angle", "road bank (EKF)", DEG, "deg"),
    ("yaw_rate_est", "yaw rate (EKF)", DEG, "deg/s"),
    ("speed_est", "speed (EKF)", 1.0, "m/s"),
    ("curvature", "driven curvature r/v", 1.0, "1/m"),
    ("disturbance", "load torque (SMO)", 1.0, "N m"),
)


def log_summary(log: Log) -> dict[str, Any]:
    """The log's side of the summary: file, format, frames per channel, span."""
    span = log.last - log.first
    return {"path": str(log.path), "format": log.format, "frames": log.frames,
            "frames_per_s": log.frames / span if span > 0 else math.nan,
            "channels": dict(log.per_channel), "selected_channels": sorted(log.channels) if log.channels else None,
            "first": log.first, "last": log.last}


def write_csv(trace: dict[str, np.ndarray], path: Path) -> None:
    """One row per tick, a header of the column names; NaN as 'nan'; 9 significant digits
    (17 for t, so tick times stay exact)."""
    names = list(trace)
    data = np.column_stack([trace[n] for n in names]) if names else np.empty((0, 0))
    fmt = ["%.17g" if n == "t" else "%.9g" for n in names]
    np.savetxt(path, data, fmt=fmt, delimiter=",", header=",".join(names), comments="")


def write_parquet(trace: dict[str, np.ndarray], path: Path) -> None:
    """The trace as a Parquet table (needs pyarrow; ImportError with the fix otherwise)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ImportError("Parquet output needs pyarrow: pip install pyarrow") from None
    pq.write_table(pa.table({name: pa.array(col) for name, col in trace.items()}), path)


def write_json(summary: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(summary, indent=2, allow_nan=True) + "\n")


def _pct(n: int, total: int) -> str:
    return f"{n} ({100.0 * n / total:.1f} %)" if total else str(n)


def _g(x: float, digits: int = 4) -> str:
    return f"{x:.{digits}g}" if math.isfinite(x) else "-"


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as a text table (the JSON has everything, in SI)."""
    lines = []
    log = summary.get("log", {})
    frames, ticks = summary["frames"], summary["ticks"]
    kind = "candump -L" if log.get("format") == ".log" else log.get("format")
    head = f"replay {Path(log['path']).name} ({kind})" if log else "replay"
    lines.append(f"{head}: {summary['map']}, {summary['mode']}"
                 + (f" (engage {summary['shadow']['engage']})" if "shadow" in summary else ""))
    if log:
        chans = ", ".join(f"{c} {n}" for c, n in log["channels"].items())
        lines.append(f"  log: {log['frames']} frames, {_g(log['frames_per_s'])}/s; channels: {chans or '-'}"
                     + (f"; replayed: {', '.join(log['selected_channels'])}" if log["selected_channels"] else ""))
    rejected = ", ".join(f"{k} {v}" for k, v in frames["rejected"].items()) or "none"
    lines.append(f"  {summary['duration_s']:.2f} s, {ticks} ticks; {frames['decoded']} frames decoded, "
                 f"rejected: {rejected}; error frames {frames['error_frames']}; "
                 f"out of order {frames['out_of_order']}")
    lines.append("")
    lines.append(f"  {'role':22s} {'message':26s} {'frames':>7s} {'Hz':>6s} {'stale ticks':>16s} "
                 f"{'rejected':>8s} {'implausible ticks':>18s}")
    for name, r in summary["roles"].items():
        rej = sum(r["value_rejects"].values())
        impl = _pct(r["implausible_ticks"], ticks) if "implausible_ticks" in r else "-"
        lines.append(f"  {name:22s} {r['message']:26s} {r['frames']:7d} {_g(r['rate_hz']):>6s} "
                     f"{_pct(r['stale_ticks'], ticks):>16s} {rej:8d} {impl:>18s}")
    s = summary["safety"]
    faults = ", ".join(f"{k} {v}" for k, v in s["fault_ticks"].items()) or "none"
    states = ", ".join(f"{k} {v}" for k, v in s["state_ticks"].items())
    lines.append("")
    lines.append(f"  safety: estimation ready {_pct(s['estimation_ready_ticks'], ticks)} ticks; "
                 f"fault ticks: {faults}; states: {states}")
    lines.append("")
    lines.append(f"  {'estimate (ticks ready)':30s} {'mean':>10s} {'std':>10s} {'min':>10s} {'max':>10s}")
    for key, label, k, unit in _ESTIMATE_ROWS:
        e = summary["estimates"][key]
        lines.append(f"  {label + ' [' + unit + ']':30s} " + " ".join(f"{_g(e[m] * k):>10s}"
                                                                    for m in ("mean", "std", "min", "max")))
    if "shadow" in summary:
        sh = summary["shadow"]
        lines.append("")
        lines.append(f"  shadow: active {_pct(sh['active_ticks'], ticks)} ticks; torque [N m] mean "
                     f"{_g(sh['torque']['mean'])}, min {_g(sh['torque']['min'])}, max {_g(sh['torque']['max'])}; "
                     f"chain request max |.| {_g(max(abs(sh['request']['min']), abs(sh['request']['max'])))}")
        if sh["recorded_frames"]:
            lines.append(f"  recorded torque command: {sh['recorded_frames']} frames, mean "
                         f"{_g(sh['recorded_torque']['mean'])} N m; ours minus recorded: RMS "
                         f"{_g(sh['torque_minus_recorded_rms'])}, max {_g(sh['torque_minus_recorded_max'])} N m")
    return "\n".join(lines)


def plot(trace: dict[str, np.ndarray], summary: dict[str, Any], path: Path) -> None:
    """PNG: the decoded signals, the estimates, the safety flags (and the shadow torque)."""
    import matplotlib                   # the caller turns ImportError into the install hint
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = trace["t"]
    shadow = "torque" in trace
    fig, axes = plt.subplots(4 if shadow else 3, 1, figsize=(10, 11 if shadow else 9), sharex=True)
    ax = axes[0]
    for role, k, label in (("yaw_rate", DEG, "yaw rate [deg/s]"), ("lat_accel", 1.0, "lat. accel [m/s^2]"),
                           ("speed", 1.0, "speed [m/s]"), ("steer_angle", DEG / 10.0, "steering angle [deg/10]"),
                           ("driver_torque", 1.0, "driver torque [N m]"), ("eps_torque", 1.0, "EPS torque [N m]")):
        if role in trace:
            ax.plot(t, trace[role] * k, lw=0.8, label=label)
    ax.set_title(f"{Path(summary.get('log', {}).get('path', '')).name}: {summary['map']}, {summary['mode']}")
    ax.legend(loc="upper right", fontsize="small")
    ax = axes[1]
    ax.plot(t, trace["beta"] * DEG, label="side slip, EKF [deg]")
    ax.plot(t, trace["bank_angle"] * DEG, label="bank, EKF [deg]")
    ax.plot(t, trace["curvature"] * 1e3, label="curvature r/v [1/km]")
    ax.plot(t, trace["disturbance"], label="load torque, SMO [N m]")
    ax.legend(loc="upper right", fontsize="small")
    ax = axes[2]
    mask = trace["implausible"].astype(np.int64)
    for i, role in enumerate(PLAUSIBILITY_ROLES):
        if role in trace:
            ax.fill_between(t, i, i + 0.8 * ((mask >> i) & 1), step="post", alpha=0.6, label=f"{role} implausible")
    ax.plot(t, trace["state"] + len(PLAUSIBILITY_ROLES) + 0.5, "k", lw=1.0,
            label="state (0 off, 1 ready, 2 active, 3 ramp, 4 fault)")
    ax.legend(loc="upper right", fontsize="x-small")
    if shadow:
        ax = axes[3]
        ax.plot(t, trace["request"], lw=0.8, label="chain request [N m]")
        ax.plot(t, trace["torque"], label="torque the gate would send [N m]")
        if np.isfinite(trace["recorded_torque"]).any():
            ax.plot(t, trace["recorded_torque"], "--", label="recorded command [N m]")
        ax.legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("t [s] from the first frame")
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
