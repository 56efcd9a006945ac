"""Learned state on disk: the blocks' export/import, the versioned checksummed format, atomic writes
(a writer killed with SIGKILL at random moments leaves the old file or the new one, never a broken one)."""

import json
import logging
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lateral_can.chain import Chain, ChainParams
from lateral_can.control.abs_sac import AbsSteeringAngleController
from lateral_can.control.ttc_abs import ABSTracker
from lateral_can.models.vehicle import VehicleParams
from lateral_can.persistence import (STATE_FILE, StateFileError, StateParams, StateStore, atomic_write, decode,
                                     encode, export_chain, import_chain, learning_blocks, state_dir)

ROOT = Path(__file__).resolve().parents[1]


def learned_chain(ttc="abs", sac="abs", **kw) -> Chain:
    chain = Chain(ChainParams(ttc=ttc, sac=sac, **kw))
    if ttc == "abs":
        chain.ttc.vartheta_hat, chain.ttc.p_hat = -150.25, 0.0221
    if sac == "abs":
        chain.sac.phi1_hat, chain.sac.p2_hat, chain.sac.phi2_hat = 60.5, 0.061, 3.0
    return chain


# ---------------------------------------------------------------- the blocks' API


def test_abs_tracker_exports_its_plant_parameters_and_loads_them_clipped_to_its_bounds():
    ttc = ABSTracker()
    assert ttc.learned_state() == {"vartheta_hat": ttc.vartheta_nominal, "p_hat": ttc.p_nominal}
    ttc.kappa_hat = 0.01
    ttc.load_learned_state({"vartheta_hat": -150.25, "p_hat": 0.0221})
    assert ttc.learned_state() == {"vartheta_hat": -150.25, "p_hat": 0.0221}
    assert ttc.kappa_hat == 0.01                       # the road's curvature is not learned state
    ttc.load_learned_state({"vartheta_hat": -1e6, "p_hat": 1.0})
    assert ttc.learned_state() == {"vartheta_hat": 1.2 * ttc.vartheta_nominal, "p_hat": 1.2 * ttc.p_nominal}
    with pytest.raises(ValueError, match="abs learned state must be finite"):
        ttc.load_learned_state({"vartheta_hat": float("nan"), "p_hat": 0.02})
    assert ttc.learned_state()["p_hat"] == 1.2 * ttc.p_nominal     # untouched by the rejected load


def test_abs_sac_exports_b_over_j_and_j_and_loads_them_clipped():
    sac = AbsSteeringAngleController()
    j, b_over_j = sac.eps.inertia, sac.eps.b_over_j
    assert sac.learned_state() == {"phi1_hat": b_over_j, "p2_hat": j}
    sac.load_learned_state({"phi1_hat": 60.5, "p2_hat": 0.061})
    assert (sac.phi1_hat, sac.p2_hat, sac.phi2_hat) == (60.5, 0.061, 0.0)
    sac.load_learned_state({"phi1_hat": 0.0, "p2_hat": 99.0})
    assert (sac.phi1_hat, sac.p2_hat) == (0.5 * b_over_j, 1.5 * j)
    with pytest.raises(ValueError, match="abs_sac learned state must be finite"):
        sac.load_learned_state({"phi1_hat": float("inf"), "p2_hat": 0.05})


def test_only_the_adaptive_blocks_are_learning_blocks():
    assert set(learning_blocks(Chain(ChainParams(ttc="abs", sac="abs")))) == {"stiffness", "ttc", "sac", "path"}
    assert set(learning_blocks(Chain(ChainParams(ttc="abs", sac="vg_smc")))) == {"stiffness", "ttc", "path"}
    assert set(learning_blocks(Chain(ChainParams(ttc="bs", sac="pid")))) == {"path"}    # the gyro's offset; the BS does not retune


# ---------------------------------------------------------------- the format


def test_chain_state_round_trips_through_the_file_format_bit_for_bit():
    state = export_chain(learned_chain(), "2026-12-01T00:00:00+00:00")
    fresh = Chain(ChainParams(ttc="abs", sac="abs"))
    loaded, notes = import_chain(fresh, decode(encode(state)))
    assert loaded == {"stiffness": {"factor": 1.0, "yaw_factor": 1.0}, "ttc": {"vartheta_hat": -150.25, "p_hat": 0.0221},
                      "sac": {"phi1_hat": 60.5, "p2_hat": 0.061}, "path": {"yaw_bias": 0.0}}
    assert notes == []
    assert fresh.sac.phi2_hat == 0.0
    doc = json.loads(encode(state))
    assert (doc["format"], doc["version"], len(doc["sha256"])) == ("lateral-can/learned-state", 1, 64)


def test_every_truncation_of_a_file_is_rejected():
    data = encode(export_chain(learned_chain()))
    for n in range(len(data) - 1):          # the last byte is the newline: dropping it leaves valid JSON
        with pytest.raises(StateFileError):
            decode(data[:n])
    assert decode(data[:-1]) == decode(data)


def test_a_changed_digit_fails_the_checksum():
    data = encode(export_chain(learned_chain()))
    tampered = data.replace(b"-150.25", b"-150.26")
    assert tampered != data
    with pytest.raises(StateFileError, match="checksum mismatch"):
        decode(tampered)


@pytest.mark.parametrize("data, why", [
    (b'{"hello": 1}', "not a lateral-can state file"),
    (b'[1, 2, 3]', "not a lateral-can state file"),
    (b'[bus]\nchannel = "can0"\n', "not JSON"),
    (b'\xff\xfe\x00garbage', "not JSON"),
    (b'{"format": "lateral-can/learned-state", "version": 2, "state": {}, "sha256": "00"}', "version 2"),
    (b'{"format": "lateral-can/learned-state", "version": 1, "state": {"x": NaN}, "sha256": "00"}', "non-finite"),
])
def test_foreign_and_future_files_are_rejected_with_the_reason(data, why):
    with pytest.raises(StateFileError, match=why):
        decode(data)


def test_state_of_another_vehicle_model_is_not_loaded():
    state = export_chain(learned_chain())
    other = Chain(ChainParams(ttc="abs", sac="abs", vehicle=VehicleParams(mass=1900.0)))
    with pytest.raises(StateFileError, match="another vehicle/EPS model"):
        import_chain(other, state)
    assert other.ttc.vartheta_hat == other.ttc.vartheta_nominal


def test_a_block_of_another_type_is_skipped_and_the_others_load():
    state = export_chain(learned_chain(ttc="abs", sac="abs"))
    chain = Chain(ChainParams(ttc="bs", sac="abs"))
    loaded, notes = import_chain(chain, state)
    assert loaded == {"sac": {"phi1_hat": 60.5, "p2_hat": 0.061}, "path": {"yaw_bias": 0.0}}
    assert notes == []
    chain = Chain(ChainParams(ttc="abs", sac="vg_smc"))
    loaded, notes = import_chain(chain, state)
    assert loaded == {"stiffness": {"factor": 1.0, "yaw_factor": 1.0}, "ttc": {"vartheta_hat": -150.25, "p_hat": 0.0221},
                      "path": {"yaw_bias": 0.0}} and notes == []
    state["blocks"]["ttc"]["type"] = "SomethingElse"
    loaded, notes = import_chain(chain, state)
    assert loaded == {"stiffness": {"factor": 1.0, "yaw_factor": 1.0}, "path": {"yaw_bias": 0.0}}
    assert notes == ["ttc: saved for 'SomethingElse', now ABSTracker: skipped"]


def test_values_a_block_does_not_know_reject_the_whole_state():
    chain = Chain(ChainParams(ttc="abs", sac="abs"))
    for bad in ({"vartheta_hat": -150.0}, {"vartheta_hat": -150.0, "p_hat": 0.02, "x": 1.0},
                {"vartheta_hat": -150.0, "p_hat": "0.02"}, {"vartheta_hat": True, "p_hat": 0.02}):
        state = export_chain(learned_chain())
        state["blocks"]["ttc"]["values"] = bad
        with pytest.raises(StateFileError, match="ttc: values must be finite numbers for exactly p_hat, vartheta_hat"):
            import_chain(chain, state)
        assert chain.sac.phi1_hat == chain.sac.eps.b_over_j, "nothing loaded, not even the good block"


# ---------------------------------------------------------------- the store


def test_store_saves_and_loads_and_logs_each_outcome(tmp_path, caplog):
    caplog.set_level(logging.INFO, "lateral_can.persistence")
    store = StateStore(tmp_path)
    chain = Chain(ChainParams(ttc="abs", sac="abs"))
    assert not store.load_into(chain)
    assert "no learned state in" in caplog.text
    assert store.write(store.snapshot(learned_chain()))
    assert store.load_into(chain)
    assert chain.ttc.learned_state() == {"vartheta_hat": -150.25, "p_hat": 0.0221}
    assert "learned state loaded from" in caplog.text and "ttc vartheta_hat=-150.25 p_hat=0.0221" in caplog.text
    assert sorted(p.name for p in tmp_path.iterdir()) == [STATE_FILE]


@pytest.mark.parametrize("damage", ["truncate", "flip", "foreign", "empty"])
def test_store_ignores_a_damaged_file_and_keeps_the_nominal_model(tmp_path, caplog, damage):
    store = StateStore(tmp_path)
    store.write(store.snapshot(learned_chain()))
    data = store.path.read_bytes()
    store.path.write_bytes({"truncate": data[: len(data) // 2], "flip": data.replace(b"0.061", b"0.062"),
                            "foreign": b'{"format": "something/else"}', "empty": b""}[damage])
    chain = Chain(ChainParams(ttc="abs", sac="abs"))
    assert not store.load_into(chain)
    assert "ignored, not trusted" in caplog.text
    assert chain.ttc.learned_state() == {"vartheta_hat": chain.ttc.vartheta_nominal, "p_hat": chain.ttc.p_nominal}
    assert chain.sac.learned_state() == {"phi1_hat": chain.sac.eps.b_over_j, "p2_hat": chain.sac.eps.inertia}


def test_a_failed_write_is_a_log_line_not_an_exception(tmp_path, caplog):
    (tmp_path / "file").write_text("")
    store = StateStore(tmp_path / "file" / "state")      # the directory cannot be made
    assert not store.write(b"new")
    assert (store.saves, store.save_errors) == (0, 1)
    assert "learned state not saved to" in caplog.text


def test_state_directory_from_the_config_key_or_systemd():
    assert state_dir(StateParams(dir="/x/y"), {"STATE_DIRECTORY": "/var/lib/lateral-can"}) == Path("/x/y")
    assert state_dir(StateParams(), {"STATE_DIRECTORY": "/var/lib/a:/var/lib/b"}) == Path("/var/lib/a")
    assert state_dir(StateParams(), {}) is None
    with pytest.raises(ValueError, match="state.save_every must be a finite number of seconds >= 0"):
        StateParams(save_every=-1.0)
    with pytest.raises(ValueError, match="state.dir must be a directory path"):
        StateParams(dir=" ")


# ---------------------------------------------------------------- kill -9 at random moments

WRITER = """
import sys
from pathlib import Path
from lateral_can.persistence import atomic_write, encode
path, seq = Path(sys.argv[1]), int(sys.argv[2])
print("go", flush=True)
while True:
    seq += 1
    atomic_write(path, encode({"seq": seq, "payload": [seq + 0.5] * 200}))
    print(seq, flush=True)
"""


def content(seq: int) -> bytes:
    return encode({"seq": seq, "payload": [seq + 0.5] * 200})


def test_a_writer_killed_at_random_moments_leaves_the_old_or_the_new_file(tmp_path):
    path = tmp_path / STATE_FILE
    atomic_write(path, content(0))
    rng = random.Random(7)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    seq, kills, mid_write = 0, 30, 0
    for _ in range(kills):
        temps_before = set(tmp_path.glob(".*.tmp"))
        writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(seq)], stdout=subprocess.PIPE,
                                  text=True, env=env)
        assert writer.stdout.readline() == "go\n"
        time.sleep(rng.uniform(0.0, 0.06))
        writer.send_signal(signal.SIGKILL)
        out = writer.communicate()[0].split()
        assert writer.returncode == -signal.SIGKILL
        done = int(out[-1]) if out else seq            # the last write that returned
        data = path.read_bytes()
        state = decode(data)                           # never broken
        assert state["seq"] in (done, done + 1), "the old file or the new one"
        assert data == content(state["seq"]), "exactly that write's bytes"
        mid_write += state["seq"] == done + 1 or bool(set(tmp_path.glob(".*.tmp")) - temps_before)
        seq = state["seq"]
    temps = list(tmp_path.glob(f".{STATE_FILE}.*.tmp"))
    assert StateStore(tmp_path).remove_stale_temps() == len(temps)
    assert sorted(p.name for p in tmp_path.iterdir()) == [STATE_FILE]
    print(f"\n{kills} kills, {seq} writes completed, {mid_write} kills inside a write "
          f"(temp file left or rename done but not reported), {len(temps)} stale temp files removed")
    assert seq > kills, "the writers did write"
    assert mid_write >= 3, "some kills landed inside a write (else the test proves little)"
