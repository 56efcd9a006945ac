import json

from click.testing import CliRunner

from lateral_can.cli import main

KEYS = {"lat_err_max_m", "lat_err_rms_m", "lat_err_final_m", "steer_err_rms_deg", "rise_time_s", "overshoot_pct",
        "torque_tv_nm_per_s", "bank_err_max_deg", "slip_err_rms_deg", "curvature_est_err_pct", "ticks",
        "missed_ticks", "tick_work_p99_us", "passed"}


def test_sim_writes_metrics_and_plot(tmp_path):
    out, png = tmp_path / "m.json", tmp_path / "p.png"
    res = CliRunner().invoke(main, ["sim", "-s", "sac-square-18", "--sac", "vg_smc", "--json", str(out), "--plot", str(png)])
    assert res.exit_code == 0, res.output
    assert "PASSED" in res.output and "rise time" in res.output
    metrics = json.loads(out.read_text())
    assert KEYS <= set(metrics) and metrics["passed"] == 1.0 and metrics["ticks"] == 800  # the scenario runs 8 s at 100 Hz
    assert 0.05 < metrics["rise_time_s"] <= 0.2
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_sim_lists_and_rejects_unknown_scenarios():
    runner = CliRunner()
    res = runner.invoke(main, ["sim", "--list"])
    assert res.exit_code == 0 and "ttc-ramp-0.003" in res.output
    res = runner.invoke(main, ["sim", "-s", "nope"])
    assert res.exit_code == 2 and "unknown scenario 'nope'" in res.output
    res = runner.invoke(main, ["sim", "--ttc", "mpc"])
    assert res.exit_code == 2


def test_print_defaults_prints_them_whatever_config_file_is_around(tmp_path):
    broken = tmp_path / "config.toml"
    broken.write_text("[vehicle]\nmass = -1\n")
    res = CliRunner().invoke(main, ["config", "--print-defaults"], env={"LATERAL_CAN_CONFIG": str(broken)})
    assert res.exit_code == 0 and "mass = 1600.0" in res.output
    res = CliRunner().invoke(main, ["config"], env={"LATERAL_CAN_CONFIG": str(broken)})
    assert res.exit_code == 2 and "vehicle.mass" in res.output       # checking it names the key
