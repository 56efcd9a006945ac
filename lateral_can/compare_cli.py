"""`lateral-can compare`: a sweep of scenarios x controllers x speeds x perturbations."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import click

from . import perturb, scenarios
from .chain import SACS, TTCS
from .compare import DEFAULT_SPEEDS


def _names(values: tuple[str, ...]) -> list[str]:
    """Repeated and comma-separated option values as one list."""
    return [n.strip() for v in values for n in v.split(",") if n.strip()]


def _speeds(values: tuple[str, ...]) -> list[float]:
    out = []
    for text in _names(values):
        try:
            out.append(float(text))
        except ValueError:
            raise click.BadParameter(f"{text!r} is not a speed in m/s", param_hint="--speeds") from None
    return out


def _list() -> None:
    click.echo("scenarios (nominal; cascade: every TTC x every SAC, angle: every SAC):")
    for name in scenarios.names():
        spec = scenarios.load(name)
        click.echo(f"  {name:20s} {spec.get('mode', 'cascade'):8s} {spec['duration']:5g} s  "
                   f"{spec.get('description', '')}")
    click.echo(f"ttc: {', '.join(TTCS)}")
    click.echo(f"sac: {', '.join(SACS)}")
    click.echo(f"speeds (default): {', '.join(f'{s:g}' for s in DEFAULT_SPEEDS)} m/s")
    click.echo("perturbations:")
    for p in perturb.PERTURBATIONS.values():
        click.echo(f"  {p.name:14s} {p.description}")


@click.command("compare")
@click.option("--scenarios", "-s", "scenario_names", multiple=True, default=("all",), show_default=True,
              metavar="NAMES", help="Scenarios, comma-separated or repeated (see --list), or all.")
@click.option("--ttc", "ttcs", multiple=True, default=("all",), show_default=True, metavar="NAMES",
              help="Trajectory tracking controllers (cascade scenarios), or all.")
@click.option("--sac", "sacs", multiple=True, default=("all",), show_default=True, metavar="NAMES",
              help="Steering angle controllers, or all.")
@click.option("--speeds", "speed_values", multiple=True, default=(",".join(f"{s:g}" for s in DEFAULT_SPEEDS),),
              show_default=True, metavar="M/S", help="Constant speeds replacing each scenario's speed profile.")
@click.option("--perturbations", "-p", "perturbation_names", multiple=True, default=("nominal",),
              show_default=True, metavar="NAMES", help="Perturbations (see --list), or all.")
@click.option("--duration", type=float, help="Cut every scenario to at most this many seconds.")
@click.option("--drives", type=int, default=1, show_default=True,
              help="Drive each case this many times in a row, each from the learned state the one before "
                   "left (as restarts of the service); the row is the last drive's.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="Service configuration TOML applied to every case (over the scenario's settings).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override one parameter in every case.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("compare-out"),
              show_default=True, help="Directory for results.csv, results.md and the PNG plots.")
@click.option("--no-plot", is_flag=True, help="Do not write the PNG plots.")
@click.option("--serial", is_flag=True, help="Run the cases one after another in this process (no Dask).")
@click.option("--scheduler", metavar="ADDRESS", help="An existing Dask scheduler, e.g. tcp://10.0.0.5:8786.")
@click.option("--workers", type=click.IntRange(min=1), help="LocalCluster worker processes (default: every core).")
@click.option("--list", "list_only", is_flag=True, help="List what can be swept and exit.")
def compare(scenario_names, ttcs, sacs, speed_values, perturbation_names, duration, drives, config_path, overrides,
            out_dir, no_plot, serial, scheduler, workers, list_only) -> None:
    """Run a sweep in parallel (Dask distributed: a LocalCluster on all cores by default) and
    write the table (CSV, Markdown) and plots.  Every case is deterministic (its seed comes
    from its name), so the results are the same serially, locally or on a cluster."""
    from .compare import build_cases, run_dask, run_serial
    from .compare_report import markdown, write_all

    if list_only:
        return _list()
    if serial and (scheduler or workers):
        raise click.UsageError("--serial runs in this process: it takes neither --scheduler nor --workers")
    if scheduler and workers:
        raise click.UsageError("--workers sizes the LocalCluster; a --scheduler's cluster has its own workers")
    try:
        cases = build_cases(_names(scenario_names), _names(ttcs), _names(sacs), _speeds(speed_values),
                            _names(perturbation_names), duration, config_path, overrides, drives)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    where = "serial" if serial else (f"Dask scheduler {scheduler}" if scheduler else
                                     f"Dask LocalCluster ({workers or os.cpu_count()} workers)")
    click.echo(f"{len(cases)} cases, {where}", err=True)
    t0 = time.perf_counter()
    with click.progressbar(length=len(cases), label="cases", file=sys.stderr) as bar:
        def progress(_row) -> None:
            bar.update(1)
        if serial:
            rows = run_serial(cases, progress)
        else:
            try:
                rows = run_dask(cases, scheduler, workers, progress)
            except ImportError:
                raise click.ClickException("the Dask sweep needs dask[distributed]: "
                                           "pip install 'lateral-can[compare]' (or use --serial)") from None
            except OSError as exc:
                raise click.ClickException(f"Dask scheduler {scheduler}: {exc}") from None
    wall = time.perf_counter() - t0
    files = write_all(rows, out_dir, plot=not no_plot)
    click.echo(markdown(rows, cases=False).rstrip())
    click.echo(f"\n{len(rows)} cases in {wall:.1f} s wall ({sum(r['wall_s'] for r in rows):.1f} s in the runs); "
               f"{sum(r['passed'] for r in rows)} met their scenario's criteria")
    for f in files:
        click.echo(f"  {f}")
