"""The seed's results as numbers on the emulated plant (issue #5, "the paper's results").

Each function runs shipped scenarios in-process (lateral_can.sim: the emulator with its
friction, backlash, EPS delay, lag, gradient and torque limits, sensor noise) and reduces
the trace to the figure the seed claims:

    square_wave         4.2.5, figs. 4.20-4.23: rise, overshoot, steady error of each step
    fg_vs_vg            4.2.4: FG SMC (K = 15 / 100) against VG SMC (one gain set), 30 and 200 deg
    disturbance_tracking  4.2.3, fig. 4.2: the SMO's load estimate against the plant's load
    bank_segments       2.2.2, figs. 2.2-2.11: the EKF's bank on each constant-bank stretch
    curvature_segments  5.3.2, fig. 5.11: the ABS TTC's curvature estimate on each steady curve
    curvature_tracking  5.2.2, 5.3.2: lateral error and yaw rate against v*kappa

`python -m lateral_can.evidence` prints the table of docs/paper_results.md.
Pure functions of (scenario, seed, parameters): the same call gives the same numbers.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from hil.plant import Emulator

from .can.signal_map import load_interface
from .control.smc import FgSmcParams, FixedGainSMC, VariableGainSMC, VgSmcParams
from .controller import Controller
from .scenarios import Scenario, load, service_config
from .sim import DEG, SimConfig, SimResult, role_store, run

STEADY_WINDOW = 0.5      # s: the steady error of a step is taken over the last STEADY_WINDOW of its hold
STEADY_BOUND_DEG = 0.2   # deg: the steady-error target, also the band of the settling time
KAPPA_BAND = 0.05        # relative band of the curvature estimate's convergence
SEGMENT_MIN = 4.0        # s: shortest constant stretch taken as a segment (bank 3 s settled, curvature 4 s)


def config_for(spec: Mapping, seed: int = 0, **chain_changes: Any) -> SimConfig:
    """The configuration `lateral-can sim` uses for the scenario (its settings over the defaults),
    with ChainParams fields replaced by `chain_changes` (e.g. sac="fg_smc", sac_params=...)."""
    c = service_config(spec)
    chain = dataclasses.replace(c.chain, **chain_changes) if chain_changes else c.chain
    return SimConfig(chain=chain, safety=c.safety, dt=c.controller.period, seed=seed)


def simulate(name: str, seed: int = 0, **chain_changes: Any) -> SimResult:
    spec = load(name)
    return run(spec, config_for(spec, seed, **chain_changes))


# ---------------------------------------------------------------- 4.2.5: the square wave


class StepFigures(NamedTuple):
    rise_s: float            # 10-90 % of the swing
    overshoot_pct: float     # of the swing
    steady_err_deg: float    # max |theta - request| over the last STEADY_WINDOW of the hold
    settle_s: float          # from the request's step until |theta - request| stays <= STEADY_BOUND_DEG


def step_figures(result: SimResult) -> list[StepFigures]:
    """Per step of an angle request (a jump of more than 1 deg), until the next step."""
    tr, sc = result.trace, result.scenario
    t, theta = tr["t"], tr["theta"]
    target = np.array([sc.angle(x)[0] for x in t])
    jumps = np.flatnonzero(np.abs(np.diff(target)) > math.radians(1.0)) + 1
    out = []
    for i0, i1 in zip(jumps, [*jumps[1:], len(t)]):
        start, goal = theta[i0 - 1], target[i0]
        frac = (theta[i0:i1] - start) / (goal - start)
        k10, k90 = np.flatnonzero(frac >= 0.1), np.flatnonzero(frac >= 0.9)
        rise = float(t[i0 + k90[0]] - t[i0 + k10[0]]) if k10.size and k90.size else math.nan
        err = np.abs(theta[i0:i1] - goal) * DEG
        hold = t[i0:i1] >= t[i1 - 1] - STEADY_WINDOW + 1e-9
        outside = np.flatnonzero(err > STEADY_BOUND_DEG)
        settle = float(t[i0 + outside[-1] + 1] - t[i0]) if outside.size and outside[-1] + 1 < i1 - i0 else (
            0.0 if not outside.size else math.nan)
        out.append(StepFigures(rise, max(0.0, float(frac.max()) - 1.0) * 100.0, float(err[hold].max()), settle))
    return out


def square_wave(name: str = "sac-square-18", seed: int = 0, **chain_changes: Any) -> dict[str, float]:
    """The first step (the seed's fig. 4.20 figure) and the worst over every step."""
    steps = step_figures(simulate(name, seed, **chain_changes))
    first = steps[0]
    return {"rise_s": first.rise_s, "overshoot_pct": first.overshoot_pct,
            "rise_worst_s": max(s.rise_s for s in steps), "overshoot_worst_pct": max(s.overshoot_pct for s in steps),
            "steady_err_deg": max(s.steady_err_deg for s in steps), "settle_worst_s": max(s.settle_s for s in steps),
            "steps": float(len(steps))}


# ---------------------------------------------------------------- 4.2.4: FG against VG


def fg_vs_vg(seed: int = 0) -> dict[str, dict[str, float]]:
    """Torque total variation (N m/s) and RMS error against the shaped reference (deg) on the
    30 and 200 deg steps.  VG: the seed's one gain set.  FG: K = 15 and K = 100, each with
    its own boundary layer (this project's design, Phi = K dt/(g J)) and with the VG's layer
    (the seed's: one switching function for both laws)."""
    dt = config_for(load("sac-step-30")).dt
    vg = VgSmcParams()
    shared = VariableGainSMC(vg).boundary_layer(dt)
    variants: dict[str, tuple[str, Any]] = {"vg": ("vg_smc", vg)}
    for k in (15.0, 100.0):
        variants[f"fg{k:g}"] = ("fg_smc", FgSmcParams(gain=k))
        variants[f"fg{k:g}_shared"] = ("fg_smc", FgSmcParams(gain=k, boundary_layer=shared))
    out: dict[str, dict[str, float]] = {"layer": {"vg": shared, **{f"fg{k:g}": FixedGainSMC(FgSmcParams(gain=k))
                                                                   .boundary_layer(dt) for k in (15.0, 100.0)}}}
    for name in ("sac-step-30", "sac-step-200"):
        for label, (sac, params) in variants.items():
            m = simulate(name, seed, sac=sac, sac_params=params).metrics
            out[f"{name}/{label}"] = {k: m[k] for k in ("torque_tv_nm_per_s", "steer_err_rms_deg", "rise_time_s",
                                                         "overshoot_pct", "steer_err_final_deg")}
    return out


# ---------------------------------------------------------------- 4.2.3: the observer's load


class LoadTrace(NamedTuple):
    t: np.ndarray            # s, end of each tick interval
    estimate: np.ndarray     # N m, the SMO's tau_d at that tick
    truth: np.ndarray        # N m, the lumped load over the interval: mean tau_motor - J w' - b w (pinion)
    aligning: np.ndarray     # N m, aligning moment + driver load at the tick (the seed's "actual disturbance")


def load_trace(spec: Mapping, config: SimConfig) -> LoadTrace:
    """sim.run's loop with the plant stepped at its own 1 kHz so that the torque the EPS applied
    is averaged over each tick.  The truth is the load the lumped model (3.1) needs to
    reproduce the pinion's motion: aligning moment, both sides' Coulomb friction and
    stiction, the driver's torque and what the rigid model misses of the gear (compliance,
    backlash) -- what the observer is meant to estimate."""
    scenario = Scenario.from_spec(spec)
    _, smap = load_interface(config.signal_map)
    store = role_store(smap)
    emu = Emulator(spec, config.emulator, seed=config.seed, roles=config.roles, store=store)
    controller = Controller(store, config.chain, config.safety, smap)
    eps = config.chain.eps
    h = config.emulator.step
    sub = int(round(config.dt / h))
    dt = sub * h
    torque, active, sent_at = 0.0, False, -math.inf
    prev = None
    rows = []
    for k in range(int(round(scenario.duration / dt))):
        t = k * dt
        applied = 0.0
        for j in range(sub - 1, -1, -1) if k else (0,):
            x = emu.step(t - j * h, torque, active, sent_at)[1]     # the torque applied over that plant step
            applied += x.torque
        _, out, safety = controller.step(t, config.dt)
        torque, active, sent_at = safety[0], safety[1], t
        if prev is not None:
            accel = (x.rate - prev.rate) / dt
            mean_rate = (x.theta - prev.theta) / dt
            truth = applied / sub - eps.inertia * accel - eps.damping * mean_rate
            rows.append((t, out.disturbance, truth, x.aligning + x.driver_torque))
        prev = x
    a = np.array(rows).T
    return LoadTrace(a[0], a[1], a[2], a[3])


def disturbance_tracking(name: str = "sac-sine-40", seed: int = 0, skip: float = 1.0) -> dict[str, float]:
    """RMS error of the SMO's load estimate against the lumped load, relative to the load's peak,
    after `skip` s (the engagement).  Also against the aligning moment + driver load alone
    (the seed's fig. 4.2 truth), which leaves out the friction the observer also carries."""
    spec = load(name)
    tr = load_trace(spec, config_for(spec, seed))
    m = tr.t >= skip
    est, truth, align = tr.estimate[m], tr.truth[m], tr.aligning[m]
    peak = float(np.abs(truth).max())
    rms = float(np.sqrt(np.mean((est - truth) ** 2)))
    return {"rms_err_nm": rms, "peak_nm": peak, "rms_err_pct_of_peak": 100.0 * rms / peak,
            "rms_err_vs_aligning_pct": 100.0 * float(np.sqrt(np.mean((est - align) ** 2))) / float(np.abs(align).max()),
            "friction_rms_nm": float(np.sqrt(np.mean((truth - align) ** 2)))}


# ---------------------------------------------------------------- 2.2.2 and 5.3.2: segments


def _segments(t: np.ndarray, *signals: np.ndarray, settle: float = 0.0) -> list[tuple[int, int]]:
    """[i0, i1) index ranges where every signal is constant (changes <= 1e-9) for at least
    SEGMENT_MIN s; i0 is `settle` s after the stretch begins."""
    changed = np.zeros(len(t), dtype=bool)
    changed[0] = True
    for s in signals:
        changed[1:] |= np.abs(np.diff(s)) > 1e-9
    starts = np.flatnonzero(changed)
    out = []
    for a, b in zip(starts, [*starts[1:], len(t)]):
        if t[b - 1] - t[a] + (t[1] - t[0]) >= SEGMENT_MIN + settle - 1e-9:
            out.append((int(np.searchsorted(t, t[a] + settle - 1e-9)), int(b)))
    return out


def bank_segments(name: str, seed: int = 0) -> list[dict[str, float]]:
    """`bank_errors` of the scenario's run."""
    return bank_errors(simulate(name, seed).trace)


def bank_errors(tr: Mapping[str, np.ndarray]) -> list[dict[str, float]]:
    """Per stretch of constant bank (and speed and curvature) of a run's trace, from 3 s after it
    begins (the metric's settling, sim.compute_metrics): the true bank and the max |estimate - truth|."""
    out = []
    for i0, i1 in _segments(tr["t"], tr["bank"], settle=3.0):
        err = np.abs(tr["bank_est"][i0:i1] - tr["bank"][i0:i1]) * DEG
        out.append({"t0": float(tr["t"][i0]), "t1": float(tr["t"][i1 - 1]), "bank_deg": float(tr["bank"][i0] * DEG),
                    "speed": float(tr["v"][i0]), "err_max_deg": float(err.max()),
                    "err_mean_deg": float(np.mean((tr["bank_est"][i0:i1] - tr["bank"][i0:i1]) * DEG))})
    return out


def curvature_segments(name: str, seed: int = 0, **chain_changes: Any) -> list[dict[str, float]]:
    """Per stretch of constant non-zero curvature and bank (the speed may vary: the estimate is
    of kappa, not of v^2 kappa): when the ABS TTC's estimate
    enters the KAPPA_BAND band for good (s after the stretch begins; NaN: never), and its
    largest relative error from 4 s on."""
    tr = simulate(name, seed, **chain_changes).trace
    t, kappa, kh = tr["t"], tr["kappa"], tr["kappa_est"]
    out = []
    for i0, i1 in _segments(t, kappa, tr["bank"]):
        if abs(kappa[i0]) < 1e-6:
            continue
        err = np.abs(kh[i0:i1] - kappa[i0:i1]) / abs(kappa[i0])
        bad = np.flatnonzero(~(err <= KAPPA_BAND))
        conv = 0.0 if not bad.size else (float(t[i0 + bad[-1] + 1] - t[i0]) if bad[-1] + 1 < i1 - i0 else math.nan)
        late = t[i0:i1] >= t[i0] + 4.0 - 1e-9
        out.append({"t0": float(t[i0]), "t1": float(t[i1 - 1]), "kappa": float(kappa[i0]), "speed": float(tr["v"][i0]),
                    "converged_s": conv, "err_after_4s_max_pct": 100.0 * float(err[late].max()),
                    "err_after_4s_mean_pct": 100.0 * float(err[late].mean()),
                    "err_last_s_mean_pct": 100.0 * float(err[t[i0:i1] >= t[i1 - 1] - 1.0 + 1e-9].mean())})
    return out


def curvature_tracking(name: str, seed: int = 0, **chain_changes: Any) -> dict[str, float]:
    """Lateral error (max, last second) and the yaw rate's peak against the path's v*kappa peak
    (the seed: the yaw rate did not exceed v*kappa)."""
    r = simulate(name, seed, **chain_changes)
    tr = r.trace
    return {"lat_err_max_m": r.metrics["lat_err_max_m"], "lat_err_final_m": r.metrics["lat_err_final_m"],
            "yaw_rate_peak": float(np.abs(tr["yaw_rate"]).max()), "v_kappa_peak": float(np.abs(tr["v"] * tr["kappa"]).max())}


# ---------------------------------------------------------------- the table


def table(seed: int = 0) -> str:
    """The Markdown rows of docs/paper_results.md (scenario, metric, seed, ours, target)."""
    rows: list[tuple[str, str, str, str, str]] = []
    sq = square_wave("sac-square-18", seed)
    rows += [("sac-square-18", "rise 10-90 %, first step (s)", "< 0.2", f"{sq['rise_s']:.2f}", "<= 0.2"),
             ("sac-square-18", "overshoot, first step (%)", "about 20", f"{sq['overshoot_pct']:.1f}", "<= 10"),
             ("sac-square-18", "overshoot, worst of all steps (% of the swing)", "", f"{sq['overshoot_worst_pct']:.1f}", ""),
             ("sac-square-18", f"steady error, last {STEADY_WINDOW:g} s of each hold (deg)", "very close to zero",
              f"{sq['steady_err_deg']:.2f}", "<= 0.2"),
             ("sac-square-18", f"settling to {STEADY_BOUND_DEG:g} deg, worst step (s)", "", f"{sq['settle_worst_s']:.2f}", "")]
    fast = square_wave("sac-square-18-fast", seed)
    rows += [("sac-square-18-fast", "rise / overshoot / steady error", "shown, no figure",
              f"{fast['rise_s']:.2f} s / {fast['overshoot_pct']:.1f} % / {fast['steady_err_deg']:.2f} deg", "")]
    fv = fg_vs_vg(seed)
    for name, fg in (("sac-step-30", "fg15"), ("sac-step-200", "fg100")):
        vg, f_own, f_sh = fv[f"{name}/vg"], fv[f"{name}/{fg}"], fv[f"{name}/{fg}_shared"]
        k = fg[2:]
        rows += [(name, "VG SMC torque TV (N m/s) / RMS error (deg)", "smooth",
                  f"{vg['torque_tv_nm_per_s']:.1f} / {vg['steer_err_rms_deg']:.2f}", ""),
                 (name, f"FG K = {k}, own layer: TV / RMS", "", f"{f_own['torque_tv_nm_per_s']:.1f} / "
                  f"{f_own['steer_err_rms_deg']:.2f}", ""),
                 (name, f"FG K = {k}, VG's layer (seed): TV / RMS", "obvious chattering",
                  f"{f_sh['torque_tv_nm_per_s']:.1f} / {f_sh['steer_err_rms_deg']:.2f}", ""),
                 (name, "VG TV / FG TV (VG's layer)", "much smaller",
                  f"{vg['torque_tv_nm_per_s'] / f_sh['torque_tv_nm_per_s']:.3f}", "<= 1/3, RMS <= FG's")]
    k15 = fv["sac-step-200/fg15"]
    rows += [("sac-step-200", "FG K = 15 (own layer): final error (deg) / rise (s)", "K = 15 not sufficient",
              f"{k15['steer_err_final_deg']:.2f} / {k15['rise_time_s']:.2f}", "")]
    for name in ("sac-sine-40", "sac-ramp-150"):
        d = disturbance_tracking(name, seed)
        rows += [(name, "SMO load estimate RMS error / peak load (%)", "estimated very well",
                  f"{d['rms_err_pct_of_peak']:.1f} ({d['rms_err_nm']:.2f} / {d['peak_nm']:.1f} N m)", "<= 10"),
                 (name, "the same against aligning moment + driver only (%)", "", f"{d['rms_err_vs_aligning_pct']:.1f}", "")]
    for name in ("bank-13-19", "bank-lanes"):
        for s in bank_segments(name, seed):
            rows.append((name, f"bank {s['bank_deg']:.1f} deg at {s['speed']:.1f} m/s: max error (deg)",
                         "reasonably well" if s["bank_deg"] > 1.5 else "little bank", f"{s['err_max_deg']:.2f}",
                         "<= 1" if round(s["bank_deg"]) in (13, 19, 38) else ""))
    for name in ("ttc-ramp-0.003", "ttc-ramp-0.001", "bank-13-19", "bank-lanes"):
        for s in curvature_segments(name, seed):
            rows.append((name, f"curvature estimate, {s['kappa']:.5f} 1/m at {s['speed']:.1f} m/s: within 5 % for good "
                               f"after (s) / mean, max error from 4 s on (%)",
                         "fast and accurate" if name == "ttc-ramp-0.003" else "",
                         f"{s['converged_s']:.2f} / {s['err_after_4s_mean_pct']:.1f}, {s['err_after_4s_max_pct']:.1f}",
                         "<= 4 s"))
    for name in ("ttc-ramp-0.003", "ttc-sine-0.005", "ttc-sine-0.01", "ttc-ramp-0.001"):
        c = curvature_tracking(name, seed)
        rows.append((name, "lateral error max / last second (m); peak yaw rate / v kappa (rad/s)", "converge to zero",
                     f"{c['lat_err_max_m']:.3f} / {c['lat_err_final_m']:.3f}; {c['yaw_rate_peak']:.3f} / "
                     f"{c['v_kappa_peak']:.3f}", ""))
    lines = ["| scenario | metric | seed | ours | target |", "|---|---|---|---|---|"]
    lines += [f"| {' | '.join(r)} |" for r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(int(sys.argv[1]) if len(sys.argv) > 1 else 0))
