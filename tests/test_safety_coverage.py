"""The torque gate, the driver override, the engagement state machine and the supervisor are
covered to 100 % of lines and branches by their own tests (issue #4).  Runs those tests once
more under coverage in a subprocess (about a minute) and fails on any line or branch missed.
The subprocess imports the source (LATERAL_CAN_PURE=1): controller.py is compiled otherwise."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = ("lateral_can.safety.torque_gate", "lateral_can.safety.override", "lateral_can.safety.engagement",
           "lateral_can.safety.supervisor", "lateral_can.controller")
TESTS = ("tests/test_torque_gate.py", "tests/test_override.py", "tests/test_engagement.py", "tests/test_supervisor.py")


def test_gate_and_state_machine_fully_covered(tmp_path):
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *TESTS,
           *(f"--cov={m}" for m in MODULES), "--cov-branch", "--cov-report=term-missing:skip-covered",
           "--cov-fail-under=100", f"--junitxml={tmp_path / 'junit.xml'}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "COVERAGE_FILE": str(tmp_path / ".coverage"), "LATERAL_CAN_PURE": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "Required test coverage of 100% reached" in proc.stdout
    assert f"{len(MODULES)} files skipped due to complete coverage" in proc.stdout     # every one measured
