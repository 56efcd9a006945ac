"""Service configuration: defaults < TOML file < LATERAL_CAN_* environment < ``--set key=value``.

Sections and what they build:

    [bus]         lateral_can.can.bus.BusParams (python-can interface, channel, bitrate, ...)
    [link]        lateral_can.can.link.LinkParams (bus errors: error-frame bursts, reconnect backoff)
    [dbc]         DbcConfig: the signal map and, optionally, the DBC it names
    [controller]  ControllerConfig: TTC and SAC by name, tick rate, timer
    [vehicle] [eps] [ekf] [smo] [reference] ...   the ChainParams field of that name
    [ttc] [sac]   the parameter class of the chosen controller (chain.TTCS / chain.SACS)
    [supervisor] [torque_gate] [override] [plausibility] [estimator_health]
                  the safety layer: the SafetyParams field of that name
    [state]       lateral_can.persistence.StateParams: where learned state is kept, how often saved

Every key maps onto a frozen dataclass field by name.  A value is checked against the
field's type (an int is accepted for a float; a TOML array for a tuple), then the
dataclass' own ``__post_init__`` checks its range.  Any problem raises a ValueError
that names the key, where it came from and what is allowed.

Override values (``--set`` and environment) are TOML literals: ``vehicle.mass=1900``,
``ekf.q=[1e-7, 1e-6, 4e-4, 2500]``, ``ttc.feedforward="kinematic"``; text that is not
a TOML literal is taken as a string (``ttc.feedforward=kinematic``).  The environment
form is ``LATERAL_CAN_<SECTION>_<KEY>`` (``LATERAL_CAN_SAC_K1=12``); LATERAL_CAN_*
variables that do not start with a section name are not configuration, and
``LATERAL_CAN_CONFIG`` names the file when none is given.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from .can.bus import BusParams, LinkParams
from .chain import SACS, TTCS, Chain, ChainParams
from .persistence import StateParams
from .safety.supervisor import SafetyParams
from .scheduler import TIMERS

ENV_PREFIX = "LATERAL_CAN_"
ENV_CONFIG = "LATERAL_CAN_CONFIG"
SYSTEM_CONFIG = Path("/etc/lateral-can/config.toml")   # the service's file when none is named
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 1000.0


@dataclass(frozen=True)
class DbcConfig:
    """Relative paths in a config file are relative to that file."""

    map: str | None = None     # signal map TOML; unset: the reference interface dbc/lateral_can.map.toml
    path: str | None = None    # DBC file; unset: the one the map names (map.dbc)


@dataclass(frozen=True)
class ControllerConfig:
    ttc: str = ChainParams().ttc    # trajectory tracking controller (cascade mode)
    sac: str = ChainParams().sac    # steering angle controller
    rate_hz: float = 100.0          # chain tick rate
    timer: str = "auto"             # tick timer: timerfd, loop (asyncio.sleep), auto (timerfd where available)

    def __post_init__(self) -> None:
        for key, table in (("ttc", TTCS), ("sac", SACS)):
            if getattr(self, key) not in table:
                raise ValueError(f"controller.{key} must be one of {', '.join(table)}; got {getattr(self, key)!r}")
        if not (math.isfinite(self.rate_hz) and MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ):
            raise ValueError(f"controller.rate_hz must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, "
                             f"got {self.rate_hz!r}")
        if self.timer not in TIMERS:
            raise ValueError(f"controller.timer must be one of {', '.join(TIMERS)}; got {self.timer!r}")

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class ServiceConfig:
    bus: BusParams = field(default_factory=BusParams)
    link: LinkParams = field(default_factory=LinkParams)
    dbc: DbcConfig = field(default_factory=DbcConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    chain: ChainParams = field(default_factory=ChainParams)
    safety: SafetyParams = field(default_factory=SafetyParams)
    state: StateParams = field(default_factory=StateParams)


_SHELL_SECTIONS: dict[str, type] = {"bus": BusParams, "link": LinkParams, "dbc": DbcConfig,
                                    "controller": ControllerConfig}
# ChainParams fields that are parameter dataclasses: each is a section of the same name
_CHAIN_SECTIONS: dict[str, type] = {
    f.name: hint for f in dataclasses.fields(ChainParams)
    if dataclasses.is_dataclass(hint := typing.get_type_hints(ChainParams)[f.name])
}
# SafetyParams fields: each is a section of the same name
_SAFETY_SECTIONS: dict[str, type] = {f.name: typing.get_type_hints(SafetyParams)[f.name]
                                     for f in dataclasses.fields(SafetyParams)}
SECTIONS: tuple[str, ...] = (*_SHELL_SECTIONS, *_CHAIN_SECTIONS, "ttc", "sac", *_SAFETY_SECTIONS, "state")
_DBC_PATH_KEYS = ("map", "path")

# section -> key -> (value, where it came from)
_Layers = dict[str, dict[str, tuple[Any, str]]]


# ---------------------------------------------------------------- values and types


def parse_value(text: str) -> Any:
    """A TOML literal (number, bool, string, array), else the text itself as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` -> (section, key, value)."""
    name, sep, value = text.partition("=")
    section, dot, key = name.strip().partition(".")
    if not sep or not dot or not key or "." in key:
        raise ValueError(f"--set {text!r}: expected section.key=value (e.g. vehicle.mass=1900)")
    return section, key, parse_value(value)


_NAMES = {float: ("a number", "numbers"), int: ("an integer", "integers"), bool: ("true or false", "booleans"),
          str: ("a string", "strings")}


def _describe(hint: Any, plural: bool = False) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a, plural) for a in args if a is not type(None))
    if origin is tuple:
        head = "arrays" if plural else "an array"
        if len(args) == 2 and args[1] is Ellipsis:
            return f"{head} of {_describe(args[0], True)}"
        inner = {_describe(a, True) for a in args}
        return f"{head} of {len(args)} {inner.pop() if len(inner) == 1 else 'values'}"
    name = getattr(hint, "__name__", str(hint))
    return _NAMES.get(hint, (name, name))[plural]


def _show(value: Any) -> str:
    kind = {bool: "boolean", int: "integer", float: "number", str: "string", list: "array", dict: "table"}
    return f"{value!r} ({kind.get(type(value), type(value).__name__)})"


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """``value`` as the field type ``hint``, or ValueError naming the key and the type."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    ok, out = True, value
    if hint is Any:
        pass
    elif origin in (typing.Union, types.UnionType):
        for option in args:
            if option is type(None):
                continue
            try:
                return _coerce(key, value, option)
            except ValueError:
                pass
        ok = False
    elif origin is tuple:
        items = list(value) if isinstance(value, (list, tuple)) else None
        variadic = len(args) == 2 and args[1] is Ellipsis
        if items is None or (not variadic and len(items) != len(args)):
            ok = False
        else:
            types_ = [args[0]] * len(items) if variadic else list(args)
            out = tuple(_coerce(f"{key}[{i}]", x, t) for i, (x, t) in enumerate(zip(items, types_)))
    elif hint is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        out = float(value) if ok else value
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(hint, type):
        ok = isinstance(value, hint)
    if not ok:
        raise ValueError(f"{key} must be {_describe(hint)}, got {_show(value)}")
    return out


def _fields(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: _hint(hints[f.name], f.default) for f in dataclasses.fields(cls) if f.init}


def _hint(hint: Any, default: Any) -> Any:
    """The field's type.  A compiled (mypyc) dataclass keeps `type` for a generic annotation
    (tuple[float, float], Optional[float]); the default then tells it: a tuple its elements'
    types, None an optional number (the only kind of None default in the parameters)."""
    if hint is not type:
        return hint
    if isinstance(default, tuple):
        return tuple[tuple(_hint(type, x) if isinstance(x, tuple) else type(x) for x in default)]
    if default is None:
        return typing.Optional[float]
    return type(default)


def _name_the_key(section: str, values: Mapping[str, tuple[Any, str]], exc: ValueError) -> str:
    """Make a dataclass' own message name the config key (its prefixes vary: sac., abs.)."""
    message = str(exc)
    named = [k for k in values if re.search(rf"\b{re.escape(k)}\b", message)]
    if re.search(rf"(?<![\w.]){section}\.\w", message):
        return message
    if len(named) == 1:
        return f"{values[named[0]][1]}: {section}.{named[0]}: {message}"
    return f"[{section}]: {message}"


def _build(section: str, cls: type, values: Mapping[str, tuple[Any, str]], note: str = "") -> Any:
    hints = _fields(cls)
    kwargs = {}
    for key, (value, origin) in values.items():
        if key not in hints:
            raise ValueError(f"{origin}: unknown key {section}.{key}{note}; [{section}] keys: {', '.join(hints)}")
        try:
            kwargs[key] = _coerce(f"{section}.{key}", value, hints[key])
        except ValueError as exc:
            raise ValueError(f"{origin}: {exc}") from None
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(_name_the_key(section, values, exc)) from None


# ---------------------------------------------------------------- layers


def _add(layers: _Layers, section: str, key: str, value: Any, origin: str) -> None:
    if section not in SECTIONS:
        raise ValueError(f"{origin}: unknown section {section!r}; sections: {', '.join(SECTIONS)}")
    layers.setdefault(section, {})[key] = (value, origin)


def _file_layer(layers: _Layers, path: Path) -> None:
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the config file: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    for section, table in data.items():
        if not isinstance(table, dict):
            raise ValueError(f"{path}: {section!r} at the top level: keys go in sections, "
                             f"one of {', '.join(SECTIONS)}")
        for key, value in table.items():
            if section == "dbc" and key in _DBC_PATH_KEYS and isinstance(value, str):
                value = str(path.parent / value)
            _add(layers, section, key, value, str(path))


def env_overrides(environ: Mapping[str, str]) -> list[tuple[str, str, Any, str]]:
    """(section, key, value, variable) for each LATERAL_CAN_<SECTION>_<KEY> variable, sorted."""
    out = []
    for name in sorted(environ):
        if not name.startswith(ENV_PREFIX) or name == ENV_CONFIG:
            continue
        section, _, key = name[len(ENV_PREFIX):].lower().partition("_")
        if section in SECTIONS:
            out.append((section, key, parse_value(environ[name]), name))
    return out


def build_config(layers: _Layers) -> ServiceConfig:
    """A validated ServiceConfig from section -> key -> (value, origin)."""
    controller = _build("controller", ControllerConfig, layers.get("controller", {}))
    shell = {name: _build(name, cls, layers.get(name, {})) for name, cls in _SHELL_SECTIONS.items()
             if name != "controller"}
    sections = {name: _build(name, cls, layers.get(name, {})) for name, cls in _CHAIN_SECTIONS.items()}
    ttc = _build("ttc", TTCS[controller.ttc][1], layers.get("ttc", {}), f" for controller.ttc = {controller.ttc!r}")
    sac = _build("sac", SACS[controller.sac][1], layers.get("sac", {}), f" for controller.sac = {controller.sac!r}")
    chain = ChainParams(ttc=controller.ttc, sac=controller.sac, ttc_params=ttc, sac_params=sac, **sections)
    safety = SafetyParams(**{name: _build(name, cls, layers.get(name, {})) for name, cls in _SAFETY_SECTIONS.items()})
    state = _build("state", StateParams, layers.get("state", {}))
    return ServiceConfig(controller=controller, chain=chain, safety=safety, state=state, **shell)


def check_chain(config: ServiceConfig) -> None:
    """Build the chain once: the checks that need a block and its model together (the SMO's
    switching gain against b/J, the LQR's Riccati solutions) raise here, at load time."""
    try:
        Chain(config.chain)
    except ValueError as exc:
        message = str(exc)
        if not any(message.startswith(f"{section}.") for section in SECTIONS):
            message = f"the chain rejects this configuration: {message}"
        raise ValueError(message) from None


def load_config(path: str | Path | None = None, overrides: Iterable[str] = (),
                environ: Mapping[str, str] | None = None, check: bool = True,
                settings: Mapping[str, Mapping[str, Any]] | None = None, settings_origin: str = "scenario") -> ServiceConfig:
    """Defaults < `settings` (a scenario's) < the TOML file < the environment (when given) < ``--set``.

    ``check`` builds the chain once (``check_chain``); the LQR baseline takes about 70 ms.
    """
    environ = environ or {}
    if path is None:
        path = environ.get(ENV_CONFIG)
    layers: _Layers = {}
    for section, table in (settings or {}).items():
        for key, value in table.items():
            _add(layers, section, key, value, settings_origin)
    if path is not None:
        _file_layer(layers, Path(path))
    for section, key, value, name in env_overrides(environ):
        _add(layers, section, key, value, name)
    for text in overrides:
        section, key, value = parse_override(text)
        _add(layers, section, key, value, "--set")
    config = build_config(layers)
    if check:
        check_chain(config)
    return config


def service_config_path(path: str | Path | None, environ: Mapping[str, str],
                        system: Path = SYSTEM_CONFIG) -> Path | None:
    """The service's file: ``path`` (--config), else $LATERAL_CAN_CONFIG, else ``system`` when it
    exists, else None (the defaults)."""
    if path is not None:
        return Path(path)
    if environ.get(ENV_CONFIG):
        return Path(environ[ENV_CONFIG])
    return system if system.is_file() else None


def default_config(ttc: str | None = None, sac: str | None = None) -> ServiceConfig:
    """The defaults, with the chosen controllers' parameter classes filled in."""
    layers: _Layers = {"controller": {}}
    for key, name in (("ttc", ttc), ("sac", sac)):
        if name is not None:
            layers["controller"][key] = (name, "default_config")
    return build_config(layers)


# ---------------------------------------------------------------- rendering


def config_sections(config: ServiceConfig) -> dict[str, Any]:
    """section name -> the dataclass instance it configures."""
    chain = config.chain
    out: dict[str, Any] = {"bus": config.bus, "link": config.link, "dbc": config.dbc, "controller": config.controller}
    out.update({name: getattr(chain, name) for name in _CHAIN_SECTIONS})
    out["ttc"] = chain.ttc_params or TTCS[chain.ttc][1]()
    out["sac"] = chain.sac_params or SACS[chain.sac][1]()
    out.update({name: getattr(config.safety, name) for name in _SAFETY_SECTIONS})
    out["state"] = config.state
    return out


def _literal(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)          # repr of a float is a TOML float (1e-07, inf, nan) and round-trips
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_literal(v) for v in value) + "]"
    raise TypeError(f"no TOML literal for {value!r}")


def _source_comments(cls: type) -> dict[str, str]:
    """The trailing comment of each field's line in the class source (empty without source)."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    return dict(re.findall(r"^ {4}(\w+)\s*:[^\n#]*#\s*([^\n]*)$", source, flags=re.MULTILINE))


def _section_title(name: str, obj: Any, chain: ChainParams) -> str:
    cls = type(obj)
    title = f"{cls.__module__}.{cls.__qualname__}"
    if name in ("ttc", "sac"):
        table = TTCS if name == "ttc" else SACS
        chosen = getattr(chain, name)
        others = ", ".join(n for n in table if n != chosen)
        return f"{title}: the keys of controller.{name} = {chosen!r} (the others, {others}, take their own)"
    return title


def render_config(config: ServiceConfig | None = None) -> str:
    """The complete configuration as commented TOML; ``load_config`` reads it back equal."""
    config = config or default_config()
    lines = ["# lateral-can service configuration.",
             "# Precedence: defaults < this file < LATERAL_CAN_<SECTION>_<KEY> environment < --set section.key=value.",
             "# A commented-out key is unset (its value is chosen at run time, see its note)."]
    for name, obj in config_sections(config).items():
        comments = _source_comments(type(obj))
        lines += ["", f"[{name}]", f"# {_section_title(name, obj, config.chain)}"]
        for key, hint in _fields(type(obj)).items():
            value = getattr(obj, key)
            note = comments.get(key, "")
            kind = _describe(hint)
            note = f"  # {kind}{': ' + note if note else ''}"
            lines.append(f"# {key} = (unset){note}" if value is None else f"{key} = {_literal(value)}{note}")
    return "\n".join(lines) + "\n"
