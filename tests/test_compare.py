"""The comparison sweep: cases, perturbations, seeds, serial against Dask, the files, the CLI."""

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from lateral_can import compare, compare_report, perturb, scenarios, sim
from lateral_can.chain import SACS, TTCS
from lateral_can.cli import main
from lateral_can.sim import SimConfig

RAMP, STEP = "ttc-ramp-0.003", "sac-step-30"


def _small(duration=2.0, perturbations=("nominal", "delay+40")):
    return compare.build_cases([RAMP, STEP], ["abs", "stanley"], ["vg_smc"], [20.0], list(perturbations),
                               duration=duration)


@pytest.fixture(scope="module")
def serial_rows():
    return compare.run_serial(_small())


# ---------------------------------------------------------------- cases


def test_cases_enumerate_pairs_in_cascade_and_sacs_alone_in_angle_mode():
    cases = compare.build_cases([RAMP, STEP], ["abs", "stanley"], ["vg_smc", "pid"], [10, 20], ["nominal", "mass+30"])
    assert len(cases) == 2 * 2 * 2 * 2 + 2 * 2 * 2          # cascade: speeds x pairs x perts; angle: speeds x sacs x perts
    assert [c.name for c in cases[:5]] == [
        "ttc-ramp-0.003@10/abs+vg_smc/nominal", "ttc-ramp-0.003@10/abs+vg_smc/mass+30",
        "ttc-ramp-0.003@10/abs+pid/nominal", "ttc-ramp-0.003@10/abs+pid/mass+30",
        "ttc-ramp-0.003@10/stanley+vg_smc/nominal"]
    assert cases[-1].name == "sac-step-30@20/pid/mass+30" and cases[-1].ttc == "" and cases[-1].mode == "angle"
    assert len({c.name for c in cases}) == len(cases)
    c = cases[0]
    assert (c.spec["speed"], c.spec["duration"], c.chain.ttc, c.chain.sac) == (10.0, 20.0, "abs", "vg_smc")


def test_all_expands_to_every_nominal_scenario_and_controller():
    cases = compare.build_cases(["all"], ["all", "abs"], ["all"], [20.0], ["nominal"])
    steering = [n for n in scenarios.names() if "command" not in scenarios.load(n)]
    assert compare.steering_scenarios() == steering and RAMP in steering and STEP in steering
    modes = [scenarios.load(n).get("mode", "cascade") for n in steering]
    assert len(cases) == modes.count("cascade") * len(TTCS) * len(SACS) + modes.count("angle") * len(SACS)
    assert not any(c.scenario.startswith("fault-") for c in cases)
    assert len(compare.build_cases([RAMP], ["abs"], ["vg_smc"], [20], ["all"])) == len(perturb.PERTURBATIONS)


def test_duration_caps_and_speed_replaces_the_profile():
    spec = scenarios.load("bank-lanes")
    out = compare.with_speed(spec, 30.0, duration=5.0)
    assert (out["speed"], out["duration"]) == (30.0, 5.0) and spec["speed"] != 30.0
    assert compare.with_speed(spec, 30.0, duration=1e6)["duration"] == spec["duration"]
    for bad in (0.0, -5.0, math.nan):
        with pytest.raises(ValueError, match="speed"):
            compare.with_speed(spec, bad)


@pytest.mark.parametrize("kind, args", [("scenario", (["nope"],)), ("scenario", (["fault-eps"],)),
                                        ("ttc", ([RAMP], ["mpc"])), ("sac", ([RAMP], ["abs"], ["lqr"])),
                                        ("perturbation", ([RAMP], ["abs"], ["pid"], [20], ["mass+99"]))])
def test_unknown_names_are_refused_by_name(kind, args):
    with pytest.raises(ValueError, match=f"unknown {kind} '.*'; known: "):
        compare.build_cases(*args)


# ---------------------------------------------------------------- perturbations


def _leaves(obj, prefix=()):
    if dataclasses.is_dataclass(obj):
        out = {}
        for f in dataclasses.fields(obj):
            out.update(_leaves(getattr(obj, f.name), (*prefix, f.name)))
        return out
    return {prefix: obj}


def _changed(a, b):
    la, lb = _leaves(a), _leaves(b)
    return {k: lb[k] for k in la if la[k] != lb[k]}


_V, _E, _S = ("chain", "vehicle"), ("chain", "eps"), ("emulator", "sensors")
EXPECTED = {
    "nominal": {},
    "mass+30": {(*_V, "mass"): 2080.0}, "mass-30": {(*_V, "mass"): 1120.0},
    "yaw_inertia+30": {(*_V, "yaw_inertia"): 3250.0}, "yaw_inertia-30": {(*_V, "yaw_inertia"): 1750.0},
    "cornering+30": {(*_V, "cf"): 130_000.0, (*_V, "cr"): 156_000.0},
    "cornering-30": {(*_V, "cf"): 70_000.0, (*_V, "cr"): 84_000.0},
    "model+30": {(*_V, "mass"): 2080.0, (*_V, "yaw_inertia"): 3250.0, (*_V, "cf"): 70_000.0, (*_V, "cr"): 84_000.0},
    "model-30": {(*_V, "mass"): 1120.0, (*_V, "yaw_inertia"): 1750.0, (*_V, "cf"): 130_000.0,
                 (*_V, "cr"): 156_000.0},
    "eps-J+50": {(*_E, "inertia"): 0.075}, "eps-J-50": {(*_E, "inertia"): 0.025},
    "eps-b+50": {(*_E, "damping"): 1.5 * 0.05 * 75.415}, "eps-b-50": {(*_E, "damping"): 0.5 * 0.05 * 75.415},
    "eps-F+50": {(*_E, "friction"): 1.5}, "eps-F-50": {(*_E, "friction"): 0.5},
    "bias-yaw": {(*_S, "yaw_rate", "bias"): 0.0005 + math.radians(0.5)},
    "bias-ay": {(*_S, "lat_accel", "bias"): 0.02 + 0.2},
    "bias-steer": {(*_S, "steer_angle", "bias"): math.radians(1.0)},
    "delay+20": {("emulator", "ecu", "delay"): 0.030}, "delay+40": {("emulator", "ecu", "delay"): 0.050},
    "delay+60": {("emulator", "ecu", "delay"): 0.070},
}


def test_the_table_of_perturbations_is_the_issue_s_list():
    assert set(EXPECTED) == set(perturb.PERTURBATIONS) and len(EXPECTED) == 21


@pytest.mark.parametrize("name", list(EXPECTED))
def test_each_perturbation_changes_its_parameter_and_only_it(name):
    spec, config = scenarios.load(RAMP), SimConfig()
    new_spec, new_config = perturb.apply(name, spec, config)
    assert new_spec == spec and new_spec["speed"] == 20.0
    changed = _changed(config, new_config)
    assert changed.keys() == EXPECTED[name].keys()
    for key, value in EXPECTED[name].items():
        assert changed[key] == pytest.approx(value, rel=1e-12), key
    assert config == SimConfig()            # the input is not modified


def test_combined_model_error_moves_every_bicycle_coefficient():
    nominal = SimConfig().chain.vehicle.coefficients()
    for name in ("model+30", "model-30"):
        c = perturb.apply(name, {}, SimConfig())[1].chain.vehicle.coefficients()
        assert all(abs(x / y - 1.0) > 0.2 for x, y in zip(c, nominal)), name


def test_a_perturbation_reaches_the_run(serial_rows):
    by = {r["case"]: r for r in serial_rows}
    nominal, delayed = by["sac-step-30@20/vg_smc/nominal"], by["sac-step-30@20/vg_smc/delay+40"]
    assert delayed["steer_err_rms_deg"] > 1.3 * nominal["steer_err_rms_deg"]


# ---------------------------------------------------------------- seeds


def test_seeds_are_stable_hashes_of_the_road():
    assert compare.case_seed("ttc-ramp-0.003@20") == 0xC4C996EF == compare.case_seed("ttc-ramp-0.003@20")
    code = "from lateral_can.compare import case_seed; print(case_seed('ttc-ramp-0.003@20'))"
    for hashseed in ("1", "2"):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={"PYTHONHASHSEED": hashseed, "PATH": ""}).stdout
        assert int(out) == 0xC4C996EF
    cases = compare.build_cases([RAMP, STEP], ["abs", "stanley"], ["vg_smc"], [10, 20], ["nominal", "mass+30"])
    seeds = {}
    for c in cases:
        assert c.seed == compare.case_seed(c.road) and c.sim_config().seed == c.seed
        seeds.setdefault(c.road, set()).add(c.seed)
    assert all(len(s) == 1 for s in seeds.values())              # one noise sequence per road and speed
    assert len({s.pop() for s in seeds.values()}) == 4            # four roads: four seeds


# ---------------------------------------------------------------- execution


def test_serial_runs_repeat_and_dask_gives_the_same_rows(serial_rows):
    assert [r["case"] for r in serial_rows] == [c.name for c in _small()]
    cascade = [r for r in serial_rows if r["mode"] == "cascade"]
    assert all(0.0 < r["lat_err_rms_m"] < 0.5 and r["wall_s"] > 0.0 for r in cascade)
    assert all(math.isnan(r["lat_err_rms_m"]) and r["steer_err_rms_deg"] > 0.0 for r in serial_rows
               if r["mode"] == "angle")
    again = compare.run_serial(_small()[:2])
    assert compare.same_rows(again, serial_rows[:2])
    done = []
    two = compare.build_cases([RAMP], ["abs"], ["abs"], [20.0], duration=2.0, drives=2)   # the learned state travels
    *on_dask, last = compare.run_dask([*_small(), *two], workers=2, progress=done.append)
    assert compare.same_rows([last], compare.run_serial(two)) and last["drives"] == 2
    assert len(done) == len(on_dask) + 1 and len(on_dask) == len(serial_rows)
    assert compare.same_rows(on_dask, serial_rows)
    assert compare.without_wall_time(on_dask)[0] == compare.without_wall_time(serial_rows)[0]
    changed = [dict(r) for r in on_dask]
    changed[1]["lat_err_rms_m"] = np.nextafter(changed[1]["lat_err_rms_m"], 1.0)
    assert not compare.same_rows(changed, serial_rows)


def test_a_case_of_two_drives_is_the_second_run_from_the_first_one_s_learned_state(tmp_path):
    """The stiffness factor, the ABS TTC, the ABS SAC and the gyro's offset learn; the second drive starts where the first
    ended (as a service restarted between drives loads its state file) and its figures are the row's."""
    (once,) = compare.build_cases([RAMP], ["abs"], ["abs"], [20.0], ["model+30"], duration=4.0)
    (twice,) = compare.build_cases([RAMP], ["abs"], ["abs"], [20.0], ["model+30"], duration=4.0, drives=2)
    first = sim.run(once.spec, once.sim_config())
    assert set(first.learned["blocks"]) == {"stiffness", "ttc", "sac", "path"}
    second = sim.run(once.spec, once.sim_config(), first.learned)
    row = compare.run_case(twice)
    assert row["drives"] == 2 and row["lat_err_rms_m"] == second.metrics["lat_err_rms_m"]
    assert row["lat_err_rms_m"] != compare.run_case(once)["lat_err_rms_m"], "the learned state changed the drive"
    assert row["case"] == compare.run_case(once)["case"] and row["seed"] == once.seed
    files = compare_report.write_all([row], tmp_path, plot=False)
    assert compare_report.read_csv(files[0])[0]["drives"] == 2
    assert "Each case is 2 drives in a row" in files[1].read_text()
    with pytest.raises(ValueError, match="drives must be an integer >= 1"):
        compare.build_cases([RAMP], ["abs"], ["abs"], [20.0], drives=0)


def test_lateral_acceleration_and_jerk_from_the_trace():
    t = np.arange(0.0, 2.0, 0.01)
    tr = {"t": t, "v": np.full_like(t, 10.0), "beta": 0.002 * t, "yaw_rate": 0.01 * t}
    a = compare.lateral_accel(tr)
    assert np.allclose(a, 10.0 * 0.002 + 10.0 * 0.01 * t, atol=1e-12)      # d(v beta)/dt + v psi'
    assert np.allclose(compare.lateral_jerk(tr), 0.1, atol=1e-9)


def test_road_demand_is_the_felt_acceleration_the_path_asks_for():
    sine = compare.with_speed(scenarios.load("ttc-sine-0.01"), 20.0)
    a, rate = compare.road_demand(sine)
    assert a == pytest.approx(400.0 * 0.01, rel=1e-4) and rate == pytest.approx(400.0 * 0.01 * 2 * math.pi / 10, rel=1e-3)
    case = compare.build_cases(["ttc-sine-0.01"], ["abs"], ["vg_smc"], [10, 20])
    assert [compare.within_limits(c, compare.road_demand(c.spec)) for c in case] == [True, False]   # 1 and 4 m/s^2
    bank = compare.with_speed(scenarios.load("bank-13-19"), 20.0)     # 0.0066 1/m on 13 deg, 0.0087 on 19 deg
    felt = [abs(400 * k - 9.80665 * math.sin(math.radians(d))) for k, d in ((0.0066, 13.0), (0.0087, 19.0))]
    assert compare.road_demand(bank)[0] == pytest.approx(max(felt), rel=1e-3)
    assert all(math.isnan(x) for x in compare.road_demand(scenarios.load(STEP)))


# ---------------------------------------------------------------- files


def test_csv_round_trip_and_markdown_tables(serial_rows, tmp_path):
    files = compare_report.write_all(serial_rows, tmp_path)
    assert [f.name for f in files] == ["results.csv", "results.md", "lat_rms_by_speed.png", "steer_rms_by_speed.png",
                                       "robustness.png"]
    assert all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in files[2:])
    back = compare_report.read_csv(tmp_path / "results.csv")
    assert compare.same_rows(back, serial_rows) and [r["wall_s"] for r in back] == [r["wall_s"] for r in serial_rows]
    md = (tmp_path / "results.md").read_text()
    by = {r["case"]: r for r in serial_rows}
    ratio = (by["ttc-ramp-0.003@20/stanley+vg_smc/delay+40"]["lat_err_rms_m"]
             / by["ttc-ramp-0.003@20/stanley+vg_smc/nominal"]["lat_err_rms_m"])
    assert "| delay+40 | " in md and f"{ratio:.3g} ({ratio:.3g})" in md
    nominal = by["ttc-ramp-0.003@20/abs+vg_smc/nominal"]
    assert f"| abs+vg_smc | 20 | 1 | {nominal['lat_err_rms_m']:.4g} | {nominal['lat_err_max_m']:.4g} |" in md
    case_lines = [line for line in md.split("## Cases")[1].splitlines() if line.startswith("| ttc-") or
                  line.startswith("| sac-")]
    assert len(case_lines) == len(serial_rows)


def test_summaries_leave_out_paths_beyond_the_lateral_limits():
    rows = [{"scenario": s, "speed_mps": 20.0, "mode": "cascade", "ttc": "abs", "sac": "pid", "perturbation": p,
             "lat_err_rms_m": v, "within_limits": s != "d", "passed": True,
             **{k: 1.0 for k in compare.FIGURE_KEYS if k != "lat_err_rms_m"}}
            for s, p, v in (("a", "nominal", 0.1), ("a", "x", 0.2), ("b", "nominal", 0.4), ("b", "x", 0.2),
                            ("c", "x", 9.0), ("d", "nominal", 30.0), ("d", "x", 90.0))]
    assert compare_report.robustness(rows) == {("abs+pid", "x"): (pytest.approx(1.25), 2.0)}   # a: 2, b: 0.5
    (summary,) = compare_report.pair_summary(rows)
    assert summary[:4] == ("abs+pid", 20.0, 2, pytest.approx(0.25))                           # a and b nominal


# ---------------------------------------------------------------- the command


@pytest.mark.parametrize("args, message", [
    (["-s", "nope"], "unknown scenario 'nope'"), (["--ttc", "abs,mpc"], "unknown ttc 'mpc'"),
    (["--sac", "lqr"], "unknown sac 'lqr'"), (["-p", "wind"], "unknown perturbation 'wind'"),
    (["--speeds", "fast"], "'fast' is not a speed"), (["--speeds", "-3"], "speed must be a positive"),
    (["--serial", "--workers", "2"], "--serial runs in this process"), (["--duration", "0"], "duration must be"),
    (["--drives", "0"], "drives must be an integer >= 1"),
])
def test_compare_refuses_bad_input_with_exit_2(args, message):
    r = CliRunner().invoke(main, ["compare", *args])
    assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output
    assert isinstance(r.exception, SystemExit)


def test_compare_list_and_a_serial_run(tmp_path):
    r = CliRunner().invoke(main, ["compare", "--list"])
    assert r.exit_code == 0 and all(name in r.output for name in perturb.PERTURBATIONS)
    assert all(name in r.output for name in scenarios.names())
    r = CliRunner().invoke(main, ["compare", "-s", STEP, "--sac", "vg_smc,pid", "--speeds", "10,20", "-p",
                                  "nominal,eps-F+50", "--duration", "1", "--serial", "--no-plot",
                                  "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    rows = compare_report.read_csv(tmp_path / "results.csv")
    assert [x["case"] for x in rows] == [f"sac-step-30@{v}/{s}/{p}" for v in (10, 20) for s in ("vg_smc", "pid")
                                          for p in ("nominal", "eps-F+50")]
    assert "| eps-F+50 |" in r.output and "8 cases in" in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.csv", "results.md"]


@pytest.mark.slow
def test_every_scenario_and_controller_on_dask():
    cases = compare.build_cases(speeds=[20.0], perturbations=["nominal", "model-30", "delay+60"], duration=10.0)
    rows = compare.run_dask(cases)
    assert compare.same_rows(compare.run_serial(cases[::25]), rows[::25])
    assert all(math.isfinite(r["steer_err_rms_deg"]) and math.isfinite(r["peak_lat_jerk_mps3"]) for r in rows)
    assert all(math.isfinite(r["lat_err_rms_m"]) for r in rows if r["mode"] == "cascade")
