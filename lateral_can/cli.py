"""`lateral-can`: the command line (the imperative shell around the numeric core)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import os
import signal
import sys
from pathlib import Path

import click

from . import __version__, scenarios
from .chain import SACS, TTCS
from .config import ServiceConfig, load_config, render_config, service_config_path

DEFAULT_SCENARIO = "ttc-ramp-0.003"
DEFAULT_PLOT = Path("lateral-can-demo.png")

_REPORT = (
    ("lat_err_max_m", "lateral error max", "m"),
    ("lat_err_rms_m", "lateral error RMS", "m"),
    ("lat_err_final_m", "lateral error, last 1 s", "m"),
    ("steer_err_rms_deg", "steering error RMS", "deg"),
    ("steer_err_final_deg", "steering error, last 1 s", "deg"),
    ("rise_time_s", "rise time 10-90 %", "s"),
    ("overshoot_pct", "overshoot", "%"),
    ("torque_tv_nm_per_s", "torque total variation", "N m/s"),
    ("bank_err_max_deg", "bank error max (settled)", "deg"),
    ("slip_err_rms_deg", "side slip error RMS", "deg"),
    ("curvature_est_err_pct", "curvature estimate error", "%"),
    ("disengaged_s", "not steering after engaging", "s"),
    ("tick_late_p99_ms", "tick lateness p99", "ms"),
    ("missed_ticks", "missed ticks", ""),
    ("tick_work_p50_us", "tick work p50", "us"),
    ("tick_work_p99_us", "tick work p99", "us"),
)


def _logging(verbose: bool) -> None:
    """Lines on stderr as a terminal, a pipe or journald keeps them (lateral_can.logs; no colour)."""
    from .log_setup import configure

    configure(verbose)


def _config(config_path: Path | None, overrides: tuple[str, ...], ttc: str | None = None,
            sac: str | None = None, spec: dict | None = None) -> ServiceConfig:
    """The service configuration; for a scenario (`spec`), its settings under the user's."""
    sets = list(overrides)
    if ttc:
        sets.insert(0, f"controller.ttc={ttc}")
    if sac:
        sets.insert(0, f"controller.sac={sac}")
    try:
        if spec is not None:
            return scenarios.service_config(spec, config_path, sets, os.environ)
        return load_config(config_path, sets, environ=os.environ)
    except (ValueError, OSError) as exc:
        raise click.UsageError(str(exc)) from None


def _scenario(name: str) -> dict:
    try:
        return scenarios.load(name)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--scenario") from None


def _report(result, config: ServiceConfig, json_path: Path | None, plot_path: Path | None, extra: dict) -> None:
    from .sim import failed_criteria

    scen = result.scenario
    for key, label, unit in _REPORT:
        value = result.metrics.get(key, math.nan)
        if math.isfinite(value):
            bound = scen.criteria.get(key)
            limit = f"  (limit {bound:g})" if bound is not None else ""
            click.echo(f"  {label:28s} {value:10.4g} {unit}{limit}")
    failed = failed_criteria(result)
    click.echo("  PASSED" if not failed else "  FAILED: " + "; ".join(failed))
    if json_path:
        json_path.write_text(json.dumps({"scenario": scen.name, "ttc": config.chain.ttc, "sac": config.chain.sac,
                                         **extra, **result.metrics}, indent=2, allow_nan=True) + "\n")
    if plot_path:
        from .plot import plot_run

        plot_run(result, plot_path)
        click.echo(f"  plot: {plot_path}")
    if failed:
        sys.exit(1)


def _header(spec: dict, config: ServiceConfig, how: str) -> None:
    chain = config.chain
    controllers = f"{chain.ttc} + {chain.sac}" if spec.get("mode", "cascade") == "cascade" else chain.sac
    click.echo(f"scenario {spec['name']} ({spec.get('description', '')})\n  {controllers}, "
               f"{spec['duration']:g} s, {how}")


config_option = click.option("--config", "config_path", type=click.Path(dir_okay=False, exists=True, path_type=Path),
                             help="Service configuration TOML (see `lateral-can config --print-defaults`).")
set_option = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                          help="Override one parameter, e.g. --set vehicle.mass=1900 --set sac.k1=12 (repeatable).")
scenario_option = click.option("--scenario", "-s", default=DEFAULT_SCENARIO, show_default=True,
                               help="Scenario name (see --list) or a scenario TOML file.")
ttc_option = click.option("--ttc", type=click.Choice(sorted(TTCS)), help="Trajectory tracking controller.")
sac_option = click.option("--sac", type=click.Choice(sorted(SACS)), help="Steering angle controller.")
seed_option = click.option("--seed", type=int, default=0, show_default=True,
                           help="Sensor-noise seed (runs are deterministic for a seed).")
json_option = click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path),
                           help="Write the scenario's metrics to this JSON file.")
list_option = click.option("--list", "list_only", is_flag=True, help="List the scenarios and exit.")


def run_options(command):
    """The options sim and demo share: what to run, with which controllers and parameters."""
    for option in (json_option, seed_option, set_option, config_option, sac_option, ttc_option, scenario_option):
        command = option(command)
    return command


def _list() -> None:
    for name in scenarios.names():
        click.echo(f"{name:20s} {scenarios.load(name).get('description', '')}")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="lateral-can")
def main() -> None:
    """CAN-bus in-the-loop lateral controller for vehicles with electric power steering."""


@main.command()
@run_options
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write a PNG plot of the run (needs matplotlib: pip install 'lateral-can[plot]').")
@list_option
def sim(scenario, ttc, sac, config_path, overrides, seed, json_path, plot_path, list_only) -> None:
    """Run a scenario closed loop in-process: the chain against the emulated car, no bus,
    as fast as the CPU allows (for tuning and tests)."""
    from .sim import SimConfig, run

    if list_only:
        return _list()
    spec = _scenario(scenario)
    config = _config(config_path, overrides, ttc, sac, spec)
    _header(spec, config, "in-process")
    result = run(spec, SimConfig(chain=config.chain, safety=config.safety, dt=config.controller.period, seed=seed))
    _report(result, config, json_path, plot_path, {"seed": seed, "transport": "none"})


@main.command()
@run_options
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False, path_type=Path), default=DEFAULT_PLOT,
              show_default=True, help="PNG plot of the run.")
@click.option("--no-plot", is_flag=True, help="Do not write the plot.")
@click.option("--fast", is_flag=True, help="Step-locked virtual time: as fast as the CPU allows, deterministic.")
@list_option
def demo(scenario, ttc, sac, config_path, overrides, seed, json_path, plot_path, no_plot, fast, list_only) -> None:
    """The main job in one process: the emulated car and the service on python-can's virtual
    bus, talking only through CAN frames; prints a table of results and writes a plot."""
    from .demo import run_demo

    if list_only:
        return _list()
    _logging(False)
    logging.getLogger("lateral_can.service").setLevel(logging.WARNING)
    spec = _scenario(scenario)
    config = _config(config_path, overrides, ttc, sac, spec)
    _header(spec, config, "virtual CAN, " + ("step-locked virtual time" if fast else "real time"))
    with click.progressbar(length=int(spec["duration"] * config.controller.rate_hz), label="  running",
                           file=sys.stderr) as bar:
        result = asyncio.run(run_demo(spec, config, fast=fast, seed=seed, progress=bar.update))
    _report(result, config, json_path, None if no_plot else plot_path,
            {"seed": seed, "transport": "virtual CAN", "fast": fast})


@main.command()
@config_option
@set_option
@click.option("--interface", help="python-can interface (socketcan, virtual, ...); default: the config / python-can's.")
@click.option("--channel", help="Bus channel, e.g. can0 or vcan0.")
@click.option("--duration", type=float, help="Stop after this many seconds (default: until SIGINT/SIGTERM).")
@click.option("--record", "record_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the whole bus, the service's own frames too, to this candump -L log (docs/replay.md).")
@click.option("-v", "--verbose", is_flag=True, help="Debug logging.")
def run(config_path, overrides, interface, channel, duration, record_path, verbose) -> None:
    """The service: read the car's sensors from CAN, run the chain at 100 Hz, send torque requests.

    The configuration is --config, else $LATERAL_CAN_CONFIG, else /etc/lateral-can/config.toml
    when it exists.  Under systemd (docs/deployment.md): READY/STATUS/WATCHDOG/STOPPING
    notifications, learned state in $STATE_DIRECTORY; SIGHUP reloads the controllers' gains."""
    from .lifecycle import Lifecycle
    from .service import Service

    _logging(verbose)
    path = service_config_path(config_path, os.environ)
    config = _with_bus(_config(path, overrides), interface, channel)

    def reload() -> ServiceConfig:
        return _with_bus(load_config(path, overrides, environ=os.environ), interface, channel)

    lifecycle = Lifecycle.from_env(config, os.environ, reload)
    try:
        service = Service(config, lifecycle=lifecycle)
    except Exception as exc:  # a bus that does not open: a clear message, not a trace
        raise click.ClickException(f"cannot start: {exc}") from None
    recorder = _recorder(config, record_path) if record_path else None

    async def body(stop):
        if recorder is None:
            return await service.run(duration, stop)
        done = asyncio.Event()
        task = asyncio.ensure_future(recorder.run(stop=done))
        try:
            await service.run(duration, stop)
        finally:
            await asyncio.sleep(RECORD_TAIL)      # the final inactive request reaches the log
            done.set()
            await task

    try:
        asyncio.run(_until_signal(body, on_hup=lifecycle.request_reload))
    finally:
        service.close()
        if recorder is not None:
            _close_recorder(recorder, record_path)


@main.command()
@scenario_option
@click.option("--interface", default="socketcan", show_default=True, help="python-can interface.")
@click.option("--channel", default="vcan0", show_default=True, help="Bus channel.")
@seed_option
@click.option("--duration", type=float, help="Seconds to run (default: the scenario's duration).")
@click.option("--commands/--no-commands", default=True, show_default=True,
              help="Play the driver's engage switch (LATERAL_COMMAND) from the scenario, or leave it to another client.")
@json_option
@click.option("--log", "log_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write what is on the bus (the car's frames and every frame it receives) to this candump -L log, "
                   "times in s from the start.")
@list_option
def emulate(scenario, interface, channel, seed, duration, commands, json_path, log_path, list_only) -> None:
    """The plant emulator: a car on a bus (sensors out, torque requests in), no controller inside.

    With --json it writes the scenario's metrics as the car sees them: its true state, the
    torque requests it received and the estimates in the controller's status frames."""
    import can

    from hil.bus_car import BusCar

    from .scheduler import make_timer

    if list_only:
        return _list()
    _logging(False)
    spec = _scenario(scenario)
    from .record import CandumpWriter

    try:
        writer = CandumpWriter(log_path, channel=channel) if log_path else None
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--log") from None
    bus = can.Bus(channel=channel, interface=interface)
    car = BusCar(spec, bus, seed=seed, commands=commands, tap=writer.write if writer is not None else None)
    length = duration if duration is not None else float(spec["duration"])
    click.echo(f"emulating {spec['name']} on {interface}:{channel} for {length:g} s", err=True)

    async def go(stop):
        task = asyncio.ensure_future(car.run(make_timer("auto"), length, log_every=10))
        waiter = asyncio.ensure_future(stop.wait())
        await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
        waiter.cancel()
        task.cancel()

    try:
        asyncio.run(_until_signal(go))
    finally:
        bus.shutdown()
        if writer is not None:
            writer.close()
    click.echo(f"sent {car.sent} frames, {car.rejected_requests} torque requests rejected", err=True)
    if writer is not None:
        click.echo(f"log: {writer.frames} frames in {log_path}", err=True)
    if json_path and car.log:
        from .sim import metrics_from_car_log

        metrics = metrics_from_car_log(spec, car.log)
        json_path.write_text(json.dumps({"scenario": spec["name"], "seed": seed, "transport": f"{interface}:{channel}",
                                         "frames_sent_car": car.sent, "rejected_requests": car.rejected_requests,
                                         **metrics}, indent=2, allow_nan=True) + "\n")


@main.command("config")
@click.option("--print-defaults", is_flag=True, help="Print the complete default configuration as commented TOML.")
@config_option
@set_option
def config_cmd(print_defaults, config_path, overrides) -> None:
    """Check a configuration (every key validated), or print the defaults."""
    if print_defaults:      # the defaults, whatever the files around say
        click.echo(render_config(None), nl=False)
        return
    config = _config(service_config_path(config_path, os.environ), overrides)
    click.echo(render_config(config), nl=False)


@main.command()
@click.argument("log_path", metavar="LOG", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--map", "map_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Signal map TOML (default: the config's dbc.map, else dbc/lateral_can.map.toml).")
@click.option("--dbc", "dbc_path", type=click.Path(dir_okay=False, path_type=Path),
              help="DBC file (default: the one the map names).")
@click.option("--mode", type=click.Choice(["estimate", "shadow", "closed-loop"]), default="estimate", show_default=True,
              help="estimate: estimation only; shadow: the chain as if engaged, beside what the car did; "
                   "closed-loop: the controller against the emulator from the log's state at --at.")
@click.option("--at", "at_s", type=float, default=0.0, show_default=True,
              help="closed-loop: the time in the log (s from its start) whose state the emulator starts in.")
@click.option("--for", "for_s", type=float, default=10.0, show_default=True,
              help="closed-loop: seconds to run from there.")
@click.option("--engage", type=click.Choice(["angle", "cascade", "log"]), default="angle", show_default=True,
              help="shadow: the mode to engage in (log: the log's own command roles).")
@click.option("--channel", "channels", multiple=True, metavar="NAME",
              help="Replay only this channel of a multi-bus log (repeatable; default: all).")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Trace CSV, one row per tick (default: LOG's name + .replay.csv in the current directory).")
@click.option("--no-csv", is_flag=True, help="Do not write the CSV.")
@click.option("--parquet", "parquet_path", type=click.Path(dir_okay=False, path_type=Path),
              help="The trace as Parquet too (needs pyarrow).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the summary to this JSON file.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False, path_type=Path),
              help="PNG of the signals, estimates and flags (needs matplotlib: pip install 'lateral-can[plot]').")
@ttc_option
@sac_option
@config_option
@set_option
def replay(log_path, map_path, dbc_path, mode, at_s, for_s, engage, channels, csv_path, no_csv, parquet_path,
           json_path, plot_path, ttc, sac, config_path, overrides) -> None:
    """Replay a recorded log (candump -L .log, or any format python-can reads: .asc .blf .csv
    .trc .mf4) through the service's own tick on the log's time; prints a summary."""
    from .can.logs import Log, LogError
    from .can.signal_map import SignalMapError
    from .replay import Replay, ReplayParams, load
    from .replay_report import format_summary, log_summary, plot, write_csv, write_json, write_parquet
    from .service import map_path as config_map_path

    config = _config(config_path, overrides, ttc, sac)
    the_map = map_path or config_map_path(config)
    try:
        db, smap = load(the_map, dbc_path or config.dbc.path)
    except (SignalMapError, OSError) as exc:
        raise click.BadParameter(str(exc), param_hint="--map / --dbc") from None
    closed = mode == "closed-loop"
    mode = "estimate" if closed else mode
    try:
        rp = Replay(db, smap, ReplayParams(mode, engage, config.controller.period, config.chain, config.safety))
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--engage") from None
    if parquet_path:
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise click.BadParameter("Parquet output needs pyarrow: pip install pyarrow", param_hint="--parquet") from None
    try:
        log = Log(log_path, channels or None, rp.ids)
        if sys.stderr.isatty() and log.format == ".log":    # python-can's readers do not tell their position
            with click.progressbar(length=log.size, label="replaying", file=sys.stderr) as bar:
                log.progress = bar.update
                result = rp.run(log)
        else:
            result = rp.run(log)
        log.check_channels()
    except LogError as exc:
        raise click.BadParameter(str(exc), param_hint="--channel" if "channel" in str(exc) else "LOG") from None
    if closed:
        return _closed_loop(result.trace, log_path, at_s, for_s, config, csv_path, no_csv, json_path, plot_path)
    summary = {"log": log_summary(log), **result.summary}
    click.echo(format_summary(summary))
    if not no_csv:
        csv_path = csv_path or Path(log_path.name + ".replay.csv")
        write_csv(result.trace, csv_path)
        click.echo(f"  trace: {csv_path}")
    if parquet_path:
        write_parquet(result.trace, parquet_path)
        click.echo(f"  trace: {parquet_path}")
    if json_path:
        write_json(summary, json_path)
    if plot_path:
        try:
            plot(result.trace, summary, plot_path)
        except ImportError:
            raise click.ClickException("plotting needs matplotlib: pip install 'lateral-can[plot]'") from None
        click.echo(f"  plot: {plot_path}")


def _closed_loop(trace, log_path: Path, at_s: float, for_s: float, config: ServiceConfig, csv_path, no_csv: bool,
                 json_path, plot_path) -> None:
    """replay --mode closed-loop: the emulator started in the log's state (lateral_can.replay_closed)."""
    from .replay_closed import closed_loop_spec
    from .replay_report import write_csv
    from .sim import SimConfig
    from .sim import run as sim_run

    try:
        spec = closed_loop_spec(trace, at_s, for_s, log_path.name)
        from .scenarios import Scenario

        Scenario.from_spec(spec)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--at / --for") from None
    init = spec["initial"]
    click.echo(f"closed loop from {log_path.name} at {at_s:g} s ({spec['mode']}): {spec['speed']:.2f} m/s, "
               f"curvature {spec['curvature']:.5f} 1/m, yaw rate {init['yaw_rate']:.4f} rad/s, "
               f"steering {math.degrees(init['theta']):.2f} deg"
               + (f", lateral error {init['e_y']:.3f} m" if "e_y" in init else ""))
    result = sim_run(spec, SimConfig(chain=config.chain, safety=config.safety, dt=config.controller.period))
    if not no_csv:
        csv_path = csv_path or Path(log_path.name + ".closed-loop.csv")
        write_csv(result.trace, csv_path)
        click.echo(f"  trace: {csv_path}")
    _report(result, config, json_path, plot_path, {"log": str(log_path), "at_s": at_s})


RECORD_TAIL = 0.05   # s the recorder keeps reading after the service's last frame


def _recorder(config: ServiceConfig, path: Path):
    """A recorder on a bus of its own (no filters: every node's frames) and its candump writer."""
    from .can.bus import open_bus
    from .record import BusRecorder, CandumpWriter

    try:
        writer = CandumpWriter(path, channel=config.bus.channel or None)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="LOG / --record") from None
    try:
        bus = open_bus(config.bus)
    except Exception as exc:  # a bus that does not open: a clear message, not a trace
        writer.close()
        raise click.ClickException(f"cannot open the bus to record: {exc}") from None
    return BusRecorder(bus, writer)


def _close_recorder(recorder, path: Path) -> None:
    recorder.bus.shutdown()
    recorder.writer.close()
    click.echo(f"recorded {recorder.writer.frames} frames to {path}", err=True)


@main.command()
@click.argument("log_path", metavar="LOG", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--interface", help="python-can interface (socketcan, virtual, ...); default: the config / python-can's.")
@click.option("--channel", help="Bus channel, e.g. can0 or vcan0.")
@click.option("--duration", type=click.FloatRange(min=0.0, min_open=True),
              help="Stop after this many seconds (default: until SIGINT/SIGTERM).")
@config_option
@set_option
def record(log_path, interface, channel, duration, config_path, overrides) -> None:
    """Write every frame on the bus to LOG as candump -L (replay it with `lateral-can replay`).

    The bus is the config's [bus] (as for `run`) unless --interface/--channel say otherwise.
    To record a session of the service with its own frames, `lateral-can run --record LOG`."""
    config = _with_bus(_config(service_config_path(config_path, os.environ), overrides), interface, channel)
    recorder = _recorder(config, log_path)
    click.echo(f"recording {config.bus.interface or 'default'}:{config.bus.channel or 'default'} to {log_path}",
               err=True)
    try:
        asyncio.run(_until_signal(lambda stop: recorder.run(duration, stop)))
    finally:
        _close_recorder(recorder, log_path)


@main.command()
@click.argument("log_paths", metavar="LOG...", nargs=-1, required=True,
                type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--map", "map_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Signal map TOML (default: the config's dbc.map, else dbc/lateral_can.map.toml).")
@click.option("--dbc", "dbc_path", type=click.Path(dir_okay=False, path_type=Path),
              help="DBC file (default: the one the map names).")
@click.option("--channel", "channels", multiple=True, metavar="NAME", help="Only this channel of the logs (repeatable).")
@click.option("-o", "--output", "output", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the parameter file here (default: print it).")
@config_option
@set_option
def identify(log_paths, map_path, dbc_path, channels, output, config_path, overrides) -> None:
    """Identify model parameters from logs and write them as a config file (--config of run, sim, demo).

    Each LOG is what its speed says: a hoist sweep (never above 0.5 m/s, e.g. `lateral-can
    emulate --scenario eps-sweep --log sweep.log`) gives the EPS's J, b, F; a drive gives the
    curvature -> steer transfer function per speed bin and the effective steering ratio."""
    from .can.codec import Codec
    from .can.logs import LogError
    from .can.signal_map import SignalMapError
    from .identify import CurvatureIdentification, identify_log, parameter_file
    from .replay import load
    from .service import map_path as config_map_path

    config = _config(service_config_path(config_path, os.environ), overrides)
    try:
        db, smap = load(map_path or config_map_path(config), dbc_path or config.dbc.path)
    except (SignalMapError, OSError) as exc:
        raise click.BadParameter(str(exc), param_hint="--map / --dbc") from None
    eps = curvature = None
    eps_log = drive_log = None
    for path in log_paths:
        try:
            found = identify_log(path, Codec(db, smap), config.chain.vehicle, channels=channels or None)
        except (LogError, ValueError) as exc:
            raise click.BadParameter(f"{path}: {exc}" if str(path) not in str(exc) else str(exc),
                                     param_hint="LOG") from None
        if isinstance(found, CurvatureIdentification):
            curvature, drive_log = found, path.name
            click.echo(f"{path.name}: drive, {len(found.bins)} speed bin(s), effective steering ratio "
                       f"{found.steering_ratio:.3f}", err=True)
        else:
            eps, eps_log = found, path.name
            click.echo(f"{path.name}: hoist sweep, J = {found.inertia:.5g} kg m^2, b = {found.damping:.5g} N m s/rad, "
                       f"F = {found.friction:.4g} N m ({found.samples_used} samples)", err=True)
    text = parameter_file(eps, eps_log, curvature, drive_log, config.chain.vehicle)
    if output:
        output.write_text(text)
        click.echo(f"parameters: {output}", err=True)
    else:
        click.echo(text, nl=False)


def _with_bus(config: ServiceConfig, interface: str | None, channel: str | None) -> ServiceConfig:
    bus = config.bus
    if interface or channel:
        bus = dataclasses.replace(bus, interface=interface or bus.interface, channel=channel or bus.channel)
    return dataclasses.replace(config, bus=bus)


@main.command("systemd-unit")
@click.option("--exec", "exec_path", type=click.Path(dir_okay=False, path_type=Path),
              help="The lateral-can for ExecStart= (default: the one running this command).")
@click.option("--network", is_flag=True, help="Print the systemd-networkd example for can0 (500 kbit/s) instead.")
def systemd_unit(exec_path, network) -> None:
    """Print the systemd unit (or the can0 .network example); see docs/deployment.md."""
    from importlib.resources import files

    deploy = files("lateral_can") / "deploy"
    if network:
        click.echo((deploy / "80-can0.network").read_text(), nl=False)
        return
    if exec_path is None and Path(sys.argv[0]).name == "lateral-can":
        exec_path = Path(os.path.abspath(sys.argv[0]))
    unit = (deploy / "lateral-can.service").read_text()
    if exec_path is not None:
        unit = unit.replace("ExecStart=/usr/local/bin/lateral-can ", f"ExecStart={exec_path} ")
    click.echo(unit, nl=False)


from .compare_cli import compare as _compare  # noqa: E402  (the command lives beside its sweep)

main.add_command(_compare)


async def _until_signal(body, on_hup=None) -> None:
    """Run body(stop_event); SIGINT and SIGTERM set the event, so the body ends cleanly; SIGHUP calls on_hup."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    if on_hup is not None:
        loop.add_signal_handler(signal.SIGHUP, on_hup)
    await body(stop)



if __name__ == "__main__":
    main(prog_name="lateral-can")
