"""What is shipped for a vehicle computer: the systemd unit (checked by systemd-analyze verify where it
is installed), the systemd-networkd example, journald-friendly log lines, the default config path."""

import configparser
import io
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.scenario import SCENARIO_DIR
from lateral_can.can.signal_map import REFERENCE_MAP
from lateral_can.cli import main
from lateral_can.config import SYSTEM_CONFIG, load_config, service_config_path
from lateral_can.log_setup import JournalFormatter, formatter, is_journal, syslog_priority

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "lateral_can" / "deploy"


def unit_text(*args: str) -> str:
    result = CliRunner().invoke(main, ["systemd-unit", *args])
    assert result.exit_code == 0, result.output
    return result.output


def keys(text: str) -> dict[str, list[str]]:
    """'Section.Key' -> values, comments and blank lines skipped (a key may repeat)."""
    out: dict[str, list[str]] = {}
    section = ""
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key}", []).append(value)
    return out


def test_the_unit_has_what_the_issue_asks_for():
    k = keys(unit_text("--exec", "/opt/lateral-can/bin/lateral-can"))
    want = {"Service.Type": ["notify"], "Service.NotifyAccess": ["main"], "Service.WatchdogSec": ["2s"],
            "Service.Restart": ["on-failure"], "Service.DynamicUser": ["yes"], "Service.StateDirectory": ["lateral-can"],
            "Service.ProtectSystem": ["strict"], "Service.RestrictAddressFamilies": ["AF_CAN AF_UNIX"],
            "Service.NoNewPrivileges": ["yes"], "Service.CapabilityBoundingSet": [""],
            "Service.ExecStart": ["/opt/lateral-can/bin/lateral-can run"],
            "Service.ExecReload": ["/bin/kill -HUP $MAINPID"], "Install.WantedBy": ["multi-user.target"]}
    for key, value in want.items():
        assert k.get(key) == value, key
    assert "Service.PrivateNetwork" not in k, "can0 lives in the host's network namespace"
    assert "Service.CPUSchedulingPolicy" not in k, "real-time scheduling is an option"
    assert "#CPUSchedulingPolicy=fifo" in unit_text()


def test_the_shipped_unit_is_package_data_and_the_command_prints_it():
    shipped = (DEPLOY / "lateral-can.service").read_text()
    assert unit_text("--exec", "/usr/local/bin/lateral-can") == shipped
    assert unit_text("--network") == (DEPLOY / "80-can0.network").read_text()
    import tomllib
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert {"deploy/*.service", "deploy/*.network"} <= set(data["tool"]["setuptools"]["package-data"]["lateral_can"])


def test_a_wheel_carries_the_reference_interface_and_the_scenarios():
    """package-data covers what the service and the emulator open by default: lateral_can/dbc is the
    repository's dbc/ (a symbolic link), hil/scenarios the scenarios.  (A wheel built and installed
    outside the tree ran `lateral-can sim -s ttc-ramp-0.003` to PASSED, 2026-12-14.)"""
    import tomllib
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    shipped = {p.resolve() for package, patterns in data.items() for pattern in patterns
               for p in (ROOT / package).glob(pattern)}
    assert (ROOT / "lateral_can" / "dbc").is_symlink()
    assert {REFERENCE_MAP.resolve(), REFERENCE_MAP.with_name("lateral_can.dbc").resolve()} <= shipped
    assert set(SCENARIO_DIR.resolve().glob("*.toml")) <= shipped and len(list(SCENARIO_DIR.glob("*.toml"))) >= 13


def test_the_network_example_brings_up_can0_at_500_kbit():
    net = configparser.ConfigParser()
    net.optionxform = str
    net.read_string((DEPLOY / "80-can0.network").read_text())
    assert net["Match"]["Name"] == "can0"
    assert net["CAN"]["BitRate"] == "500K" and net["CAN"]["RestartSec"] == "100ms"


def verify(tmp_path, text: str) -> subprocess.CompletedProcess:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd)")
    unit = tmp_path / "lateral-can.service"
    unit.write_text(text)
    return subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)


def test_systemd_analyze_verify_accepts_the_unit_without_a_warning(tmp_path):
    exe = shutil.which("lateral-can", path=os.path.dirname(sys.executable)) or sys.executable
    result = verify(tmp_path, unit_text("--exec", exe))
    assert result.returncode == 0 and result.stdout + result.stderr == "", result.stdout + result.stderr


def test_systemd_analyze_verify_accepts_the_real_time_variant(tmp_path):
    exe = shutil.which("lateral-can", path=os.path.dirname(sys.executable)) or sys.executable
    text = unit_text("--exec", exe)
    rt = (text.replace("#CPUSchedulingPolicy=fifo", "CPUSchedulingPolicy=fifo")
          .replace("#CPUSchedulingPriority=50", "CPUSchedulingPriority=50")
          .replace("RestrictRealtime=yes\n", "").replace("#RestrictRealtime=no", "RestrictRealtime=no"))
    assert keys(rt)["Service.CPUSchedulingPolicy"] == ["fifo"] and keys(rt)["Service.RestrictRealtime"] == ["no"]
    result = verify(tmp_path, rt)
    assert result.returncode == 0 and result.stdout + result.stderr == "", result.stdout + result.stderr


def test_systemd_analyze_verify_does_catch_a_broken_unit(tmp_path):
    """The check above can fail: a misspelt key is reported."""
    text = unit_text("--exec", sys.executable).replace("WatchdogSec=2s", "WatchdogSecs=2s")
    result = verify(tmp_path, text)
    assert "Unknown key 'WatchdogSecs'" in result.stdout + result.stderr


# ---------------------------------------------------------------- log lines


def record(level, msg="tick summary", name="lateral_can.service"):
    return logging.LogRecord(name, level, __file__, 1, msg, None, None)


def test_syslog_priorities_of_the_levels():
    assert [syslog_priority(lv) for lv in (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR,
                                           logging.CRITICAL, 25, 5)] == [7, 6, 4, 3, 2, 6, 7]


def test_journal_lines_carry_the_priority_on_every_line():
    f = JournalFormatter()
    assert f.format(record(logging.WARNING, "bus error")) == "<4>lateral_can.service: bus error"
    assert f.format(record(logging.ERROR, "a\nb")) == "<3>lateral_can.service: a\n<3>b"


def test_the_journal_is_recognised_by_the_device_and_inode_of_stderr(tmp_path):
    with open(tmp_path / "stream", "w") as stream:
        st = os.fstat(stream.fileno())
        env = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        assert is_journal(stream, env)
        assert isinstance(formatter(stream, env), JournalFormatter)
        assert not is_journal(stream, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
        assert not is_journal(stream, {}) and not is_journal(stream, {"JOURNAL_STREAM": "x"})
        plain = formatter(stream, {})
        assert plain.format(record(logging.INFO, "ticks 500 missed 0")) == "INFO lateral_can.service: ticks 500 missed 0"
    assert not is_journal(io.StringIO(), env), "a stream without a descriptor"


def test_the_tick_summary_is_one_line():
    from lateral_can.safety_report import SafetyReport
    from lateral_can.tick_stats import TickStats

    stats = TickStats()
    for i in range(100):
        stats.record(1e-4 * i, 2e-4, 0)
    line = "ticks: %s; %s" % (stats.interval().format(), SafetyReport().format())
    assert "\n" not in line and line.startswith("ticks: ticks 100 missed 0 late p50")


# ---------------------------------------------------------------- the configuration file


def test_the_service_reads_etc_lateral_can_config_toml_when_it_exists(tmp_path):
    assert SYSTEM_CONFIG == Path("/etc/lateral-can/config.toml")
    system = tmp_path / "config.toml"
    assert service_config_path(None, {}, system) is None
    system.write_text("[sac]\nk1 = 12.0\n")
    assert service_config_path(None, {}, system) == system
    assert service_config_path(None, {"LATERAL_CAN_CONFIG": "/x.toml"}, system) == Path("/x.toml")
    assert service_config_path("/y.toml", {"LATERAL_CAN_CONFIG": "/x.toml"}, system) == Path("/y.toml")
    assert load_config(service_config_path(None, {}, system)).chain.sac_params.k1 == 12.0


def test_a_bad_key_in_the_file_stops_the_start_naming_the_key_and_the_allowed_values(tmp_path):
    bad = tmp_path / "config.toml"
    for text, message in (("[state]\nsave_every = -1\n", "state.save_every must be a finite number of seconds >= 0"),
                          ("[state]\ndirectory = \"/x\"\n", "unknown key state.directory; [state] keys: dir, save_every"),
                          ("[state]\nsave_every = \"often\"\n", "state.save_every must be a number, got 'often'"),
                          ("[controller]\nrate_hz = 5000\n", "controller.rate_hz must be in [1, 1000] Hz")):
        bad.write_text(text)
        result = CliRunner().invoke(main, ["run", "--config", str(bad), "--interface", "virtual"])
        assert result.exit_code == 2 and message in result.output, result.output
        assert "Traceback" not in result.output
