"""The service's life cycle on python-can's virtual bus: SIGHUP reload semantics (gains live when not
engaged, held while engaged, the rest refused with a log line), learned state saved and picked up on
restart, SIGTERM/SIGINT ending `lateral-can run` with exit 0."""

import asyncio
import itertools
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from hil.bus_car import BusCar
from lateral_can import scenarios
from lateral_can.config import load_config
from lateral_can.lifecycle import Lifecycle, plan_reload
from lateral_can.persistence import STATE_FILE, StateStore, decode
from lateral_can.safety.engagement import State
from lateral_can.scheduler import ManualClock, Tick
from lateral_can.service import Service
from test_sd_notify import Car

ROOT = Path(__file__).resolve().parents[1]
_n = itertools.count()


def cfg(**sections) -> str:
    return "".join(f"[{name}]\n" + "".join(f"{k} = {v}\n" for k, v in keys.items()) for name, keys in sections.items())


# ---------------------------------------------------------------- what a reload may change (pure)


def test_plan_reload_applies_gains_and_refuses_everything_else():
    base = load_config(overrides=["controller.sac=abs"])
    same = load_config(overrides=["controller.sac=abs"])
    assert plan_reload(base, same) == ([], [])
    new = load_config(overrides=["controller.sac=abs", "sac.c1=30", "ttc.c2=4", "bus.channel=can1",
                                 "vehicle.mass=1900", "controller.rate_hz=50", "torque_gate.max_torque=30",
                                 "state.save_every=5"])
    live, refused = plan_reload(base, new)
    assert live == ["ttc.c2", "sac.c1"]
    assert refused == ["bus.channel", "controller.rate_hz", "vehicle.mass", "torque_gate.max_torque",
                       "state.save_every"]


def test_a_new_controller_choice_is_refused_with_its_gains():
    base = load_config(overrides=["controller.sac=abs"])
    live, refused = plan_reload(base, load_config(overrides=["controller.sac=vg_smc", "ttc.c1=4"]))
    assert live == [] and refused == ["controller.sac", "[sac] (another controller's keys)"]


# ---------------------------------------------------------------- SIGHUP on a running service


class Rig:
    """A service with a reloadable config file, ticked by hand on a running asyncio loop."""

    def __init__(self, path: Path) -> None:
        self.path = path
        channel = f"test-lifecycle-{os.getpid()}-{next(_n)}"
        self.car_bus, bus = can.Bus(channel, interface="virtual"), can.Bus(channel, interface="virtual")
        self.car = Car(self.car_bus)
        self.lifecycle = Lifecycle(reload=lambda: load_config(path))
        self.service = Service(load_config(path), bus=bus, timer=ManualClock(), poll=True, lifecycle=self.lifecycle)
        self.k = 0

    async def ticks(self, n: int, mode: int = 0):
        for _ in range(n):
            t = self.k * 0.01
            self.car.send(t, mode)
            tick = Tick(self.k, t, t, 0.0, 0)
            r = self.service.tick(tick)
            self.lifecycle.after_tick(self.service, tick, r)
            self.k += 1
            await asyncio.sleep(0.001)          # the reload's worker thread runs meanwhile
        return r

    async def reload(self, text: str, mode: int = 0, ticks: int = 100):
        self.path.write_text(text)
        self.lifecycle.request_reload()
        return await self.ticks(ticks, mode)

    def close(self):
        self.service.close()
        self.car_bus.shutdown()


@pytest.fixture
def rig(tmp_path):
    path = tmp_path / "config.toml"
    path.write_text(cfg(controller={"sac": '"abs"'}, sac={"c1": 40.0}))
    r = Rig(path)
    yield r
    r.close()


def test_sighup_applies_gains_at_once_when_not_engaged_and_keeps_the_learned_state(rig, caplog):
    caplog.set_level(logging.INFO, "lateral_can.lifecycle")

    async def go():
        r = await rig.ticks(20)
        assert r.safety.state == State.READY
        old = rig.service.chain.sac
        old.phi1_hat, old.p2_hat = 60.0, 0.06                     # as if adapted
        await rig.reload(cfg(controller={"sac": '"abs"'}, sac={"c1": 30.0}, bus={"channel": '"can9"'},
                             vehicle={"mass": 1900.0}))
        return old

    old = asyncio.run(go())
    sac = rig.service.chain.sac
    assert sac is not old and sac.params.c1 == 30.0 and sac._c1 == 30.0
    assert (sac.phi1_hat, sac.p2_hat) == (60.0, 0.06), "the new block starts from the old one's learned state"
    assert rig.service.config.chain.sac_params.c1 == 30.0 and rig.service.chain.params.sac_params.c1 == 30.0
    assert rig.service.config.bus.channel is None and rig.service.config.chain.vehicle.mass == 1600.0
    assert "SIGHUP: not applied, needs a restart: bus.channel, vehicle.mass" in caplog.text
    assert "SIGHUP: gains to apply: sac.c1 40.0 -> 30.0" in caplog.text
    assert "SIGHUP: applied: sac.c1" in caplog.text


def test_sighup_holds_gains_while_engaged_and_applies_them_after(rig, caplog):
    caplog.set_level(logging.INFO, "lateral_can.lifecycle")

    async def go():
        await rig.ticks(5, mode=0)
        r = await rig.ticks(20, mode=1)                           # the driver switches angle mode on
        assert r.safety.state == State.ACTIVE
        r = await rig.reload(cfg(controller={"sac": '"abs"'}, sac={"c1": 30.0}), mode=1)
        assert r.safety.state == State.ACTIVE
        assert rig.service.chain.sac.params.c1 == 40.0, "held while engaged"
        assert "SIGHUP: gains held until the controller disengages" in caplog.text
        r = await rig.ticks(100, mode=0)                          # switched off: ramp down, READY
        assert r.safety.state == State.READY

    asyncio.run(go())
    assert rig.service.chain.sac.params.c1 == 30.0
    assert caplog.text.count("SIGHUP: gains held") == 1


@pytest.mark.parametrize("text, why", [
    (cfg(controller={"sac": '"abs"'}, sac={"c1": -1.0}), "abs_sac.c1 must be > 0"),
    (cfg(controller={"sac": '"abs"'}, sac={"bogus": 1}), "unknown key sac.bogus"),
    ("[sac\n", "not valid TOML"),
])
def test_a_bad_file_on_sighup_changes_nothing(rig, caplog, text, why):
    async def go():
        await rig.ticks(5)
        await rig.reload(text)

    asyncio.run(go())
    assert rig.service.chain.sac.params.c1 == 40.0
    assert "SIGHUP: configuration rejected, nothing changed" in caplog.text and why in caplog.text


def test_sighup_refuses_a_new_controller_and_reports_no_change(rig, caplog):
    caplog.set_level(logging.INFO, "lateral_can.lifecycle")

    async def go():
        await rig.ticks(5)
        await rig.reload(cfg(controller={"sac": '"vg_smc"'}))
        await rig.reload(cfg(controller={"sac": '"abs"'}, sac={"c1": 40.0}))

    sac = rig.service.chain.sac
    asyncio.run(go())
    assert rig.service.chain.sac is sac
    assert "needs a restart: controller.sac, [sac] (another controller's keys)" in caplog.text
    assert "SIGHUP: no change" in caplog.text


def test_periodic_saves_while_running(tmp_path):
    path = tmp_path / "config.toml"
    path.write_text(cfg(controller={"sac": '"abs"'}))
    rig = Rig(path)
    rig.lifecycle.store, rig.lifecycle.save_every = StateStore(tmp_path / "state"), 0.2

    async def go():
        for _ in range(101):       # the schedule is the point, not the disk: each write lands before the next tick
            await rig.ticks(1)
            for _ in range(5000):
                if not rig.lifecycle.saving:
                    break
                await asyncio.sleep(0.001)
        await rig.lifecycle.finish(rig.service)

    try:
        asyncio.run(go())
    finally:
        rig.close()
    assert rig.lifecycle.store.saves == 5 + 1, "at 0.2, 0.4, 0.6, 0.8, 1.0 s (a period from the first tick) and at the end"


# ---------------------------------------------------------------- learned state across a restart


def fast_run(config, lifecycle, duration, scenario="ttc-ramp-0.003"):
    """The service and the emulated car step-locked on one ManualClock (as `demo --fast`)."""
    spec = {**scenarios.load(scenario), "duration": duration}
    channel = f"test-lifecycle-fast-{os.getpid()}-{next(_n)}"
    car_bus, bus = can.Bus(channel, interface="virtual"), can.Bus(channel, interface="virtual")
    clock = ManualClock()
    service = Service(config, bus=bus, timer=clock, poll=True, lifecycle=lifecycle)
    car = BusCar(spec, car_bus)

    async def go():
        tasks = [clock.spawn(car.run(clock, duration, poll=True)), clock.spawn(service.run(duration))]
        await clock.advance_to(duration + 0.05)
        await asyncio.gather(*tasks)

    try:
        asyncio.run(go())
    finally:
        service.close()
        car_bus.shutdown()
    return service


def test_learned_state_is_saved_at_shutdown_and_picked_up_on_restart(tmp_path, caplog):
    caplog.set_level(logging.INFO, "lateral_can.persistence")
    config = load_config(overrides=["controller.ttc=abs", "controller.sac=abs"])
    first = fast_run(config, Lifecycle(store=StateStore(tmp_path)), 6.0)
    learned = {name: getattr(first.chain, name).learned_state() for name in ("stiffness", "ttc", "sac", "path")}
    saved = decode((tmp_path / STATE_FILE).read_bytes())["blocks"]
    assert {name: b["values"] for name, b in saved.items()} == learned
    ttc, sac = first.chain.ttc, first.chain.sac
    nominal = {"ttc": {"vartheta_hat": ttc.vartheta_nominal, "p_hat": ttc.p_nominal},
               "sac": {"phi1_hat": sac.eps.b_over_j, "p2_hat": sac.eps.inertia}}
    print(f"\nlearned in 6 s: {learned}\nnominal: {nominal}")
    assert all(learned[b][k] != nominal[b][k] for b in nominal for k in learned[b]), "the run adapted every parameter"

    channel = f"test-lifecycle-restart-{os.getpid()}-{next(_n)}"
    second = Service(config, bus=can.Bus(channel, interface="virtual"), timer=ManualClock(), poll=True,
                     lifecycle=Lifecycle(store=StateStore(tmp_path)))
    second.lifecycle.start(second)
    second.close()
    assert {name: getattr(second.chain, name).learned_state() for name in learned} == learned
    assert "learned state loaded from" in caplog.text


def test_a_corrupt_state_file_is_ignored_on_start(tmp_path, caplog):
    (tmp_path / STATE_FILE).write_text('{"format": "lateral-can/learned-state", "version": 1, "state": {')
    config = load_config(overrides=["controller.ttc=abs"])
    service = Service(config, bus=can.Bus(f"test-lifecycle-corrupt-{next(_n)}", interface="virtual"),
                      timer=ManualClock(), poll=True, lifecycle=Lifecycle(store=StateStore(tmp_path)))
    service.lifecycle.start(service)
    service.close()
    assert service.chain.ttc.vartheta_hat == service.chain.ttc.vartheta_nominal
    assert "ignored, not trusted: not JSON" in caplog.text


# ---------------------------------------------------------------- signals to `lateral-can run`

CLI = "from lateral_can.cli import main; main(prog_name='lateral-can')"


def start_run(tmp_path, config: Path):
    """`lateral-can run` on a virtual bus of its own; (process, wait_for(text), finish() -> stderr lines)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), STATE_DIRECTORY=str(tmp_path / "state"))
    proc = subprocess.Popen([sys.executable, "-c", CLI, "run", "--interface", "virtual", "--channel",
                             f"test-run-{os.getpid()}-{next(_n)}", "--config", str(config)],
                            stderr=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(s.rstrip("\n") for s in proc.stderr), daemon=True)
    reader.start()

    def wait_for(text, timeout=30.0):
        deadline = time.monotonic() + timeout
        while not any(text in s for s in list(lines)):
            assert time.monotonic() < deadline and proc.poll() is None, f"no {text!r}: {lines}"
            time.sleep(0.02)

    def finish():
        proc.wait(15)
        reader.join(5)
        return lines

    return proc, wait_for, finish


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_run_reloads_on_sighup_and_exits_0_on_sigterm_or_sigint(tmp_path, sig):
    config = tmp_path / "config.toml"
    config.write_text(cfg(controller={"ttc": '"abs"', "sac": '"abs"'}, sac={"c1": 40.0}))
    proc, wait_for, finish = start_run(tmp_path, config)
    wait_for("running:")
    config.write_text(cfg(controller={"ttc": '"abs"', "sac": '"abs"'}, sac={"c1": 35.0}, dbc={"map": '"other.toml"'}))
    proc.send_signal(signal.SIGHUP)
    wait_for("SIGHUP: applied: sac.c1")
    proc.send_signal(sig)
    lines = finish()
    print("\n" + "\n".join(lines))
    assert proc.returncode == 0
    assert any("SIGHUP: not applied, needs a restart: dbc.map" in s for s in lines)
    assert any("learned state saved to" in s for s in lines)
    assert lines[-1].startswith("INFO lateral_can.service: total: ticks ")
    assert (tmp_path / "state" / STATE_FILE).is_file()
