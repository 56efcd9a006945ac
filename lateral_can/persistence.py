"""Learned state across restarts: the adapted parameters of the chain's learning blocks, on disk.

Which state: every block of the chain with ``learned_state()`` / ``load_learned_state()``
(the adaptive backstepping TTC's a22 and 1/b2, the adaptive backstepping SAC's b/J and J, the
gyro's offset, the cornering-stiffness factors when that option is on).  The TTC's values are on
the model the factors retuned, so the factors load first and retune the chain before the TTC loads.
Situational estimates (the road's curvature, the present load torque) and the estimators'
filter states are not learned state: they start from nominal on every start.

The file (``learned-state.json`` in the state directory) is JSON:

    {"format": "lateral-can/learned-state", "version": 1, "sha256": "<hex>",
     "state": {"saved_at": "...", "model": "<fingerprint>", "blocks": {"ttc": {"type": "ABSTracker",
               "values": {"vartheta_hat": ..., "p_hat": ...}}, ...}}}

``sha256`` is over the canonical JSON (sorted keys, no spaces) of the other three members.
``model`` fingerprints the nominal vehicle and EPS models the values were learned against
(an adapted a22 is a correction to one car's model).  On start a file that is unreadable,
truncated, not ours, of another version, with a wrong checksum, of another model, or of
values a block rejects is reported in the log and ignored; a block whose type changed (another
controller chosen) is skipped with a log line.

Writes are atomic: a temp file in the same directory, fsync, rename over the old file, fsync
of the directory.  A writer killed at any moment leaves the old file or the new one (and at
worst a stale temp file, removed at the next start).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import logging
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("lateral_can.persistence")

FORMAT = "lateral-can/learned-state"
VERSION = 1
STATE_FILE = "learned-state.json"
ENV_STATE_DIRECTORY = "STATE_DIRECTORY"


@dataclass(frozen=True)
class StateParams:
    """The [state] section: where learned state is kept and how often it is saved."""

    dir: str | None = None       # state directory; unset: $STATE_DIRECTORY (systemd StateDirectory=), else none kept
    save_every: float = 60.0     # s between periodic saves while running (0: only at shutdown)

    def __post_init__(self) -> None:
        if self.dir is not None and not self.dir.strip():
            raise ValueError("state.dir must be a directory path (leave it out for $STATE_DIRECTORY)")
        if not (math.isfinite(self.save_every) and self.save_every >= 0.0):
            raise ValueError(f"state.save_every must be a finite number of seconds >= 0, got {self.save_every!r}")


def state_dir(params: StateParams, environ: Mapping[str, str]) -> Path | None:
    """state.dir, else the first directory of $STATE_DIRECTORY (a colon-separated list), else None."""
    if params.dir is not None:
        return Path(params.dir)
    first = environ.get(ENV_STATE_DIRECTORY, "").split(":")[0]
    return Path(first) if first else None


class StateFileError(ValueError):
    """A state file that must not be trusted; the message says why."""


# ---------------------------------------------------------------- the format (pure)


def _canonical(doc: Mapping[str, Any]) -> bytes:
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def encode(state: Mapping[str, Any]) -> bytes:
    """The file's bytes for ``state`` (a JSON-able mapping of finite numbers)."""
    doc = {"format": FORMAT, "version": VERSION, "state": state}
    digest = hashlib.sha256(_canonical(doc)).hexdigest()
    return json.dumps({**doc, "sha256": digest}, indent=1, sort_keys=True, allow_nan=False).encode() + b"\n"


def decode(data: bytes) -> dict[str, Any]:
    """The ``state`` of a file written by ``encode``; StateFileError naming what is wrong."""
    try:
        doc = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StateFileError(f"not JSON (truncated or corrupt): {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise StateFileError(f"not a lateral-can state file (format {doc.get('format') if isinstance(doc, dict) else None!r})")
    if doc.get("version") != VERSION:
        raise StateFileError(f"version {doc.get('version')!r}, this build reads version {VERSION}")
    digest = doc.pop("sha256", None)
    try:
        expected = hashlib.sha256(_canonical(doc)).hexdigest()
    except ValueError as exc:          # NaN/inf smuggled in: allow_nan=False
        raise StateFileError(f"non-finite number: {exc}") from None
    if digest != expected:
        raise StateFileError("checksum mismatch (the file was changed or damaged)")
    if set(doc) != {"format", "version", "state"} or not isinstance(doc["state"], dict):
        raise StateFileError("unexpected members")
    return doc["state"]


def model_fingerprint(chain) -> str:
    """16 hex digits identifying the nominal vehicle and EPS models of ``chain``."""
    p = chain.params
    return hashlib.sha256(repr((p.vehicle, p.eps)).encode()).hexdigest()[:16]


def learning_blocks(chain) -> dict[str, Any]:
    """The chain's blocks that expose learned state, by attribute name."""
    return {name: block for name, block in chain.blocks().items()
            if hasattr(block, "learned_state") and hasattr(block, "load_learned_state")}


def export_chain(chain, saved_at: str = "") -> dict[str, Any]:
    blocks = {name: {"type": type(block).__name__, "values": dict(block.learned_state())}
              for name, block in learning_blocks(chain).items()}
    return {"saved_at": saved_at, "model": model_fingerprint(chain), "blocks": blocks}


def import_chain(chain, state: Mapping[str, Any]) -> tuple[dict[str, dict[str, float]], list[str]]:
    """Load ``state`` (from ``decode``) into the chain: (values loaded by block, notes on what was skipped).

    StateFileError when the state as a whole is not for this chain (another model, bad
    structure, values a block rejects); then nothing is loaded."""
    if state.get("model") != model_fingerprint(chain):
        raise StateFileError(f"learned against another vehicle/EPS model ({state.get('model')!r}, "
                             f"this configuration is {model_fingerprint(chain)!r})")
    saved = state.get("blocks")
    if not isinstance(saved, dict):
        raise StateFileError("no blocks table")
    plan, notes = [], []
    for name, block in learning_blocks(chain).items():
        entry = saved.get(name)
        if entry is None:
            notes.append(f"{name}: nothing saved")
            continue
        kind = type(block).__name__
        if not isinstance(entry, dict) or entry.get("type") != kind:
            notes.append(f"{name}: saved for {entry.get('type') if isinstance(entry, dict) else None!r}, "
                         f"now {kind}: skipped")
            continue
        values = entry.get("values")
        keys = set(block.learned_state())
        if not isinstance(values, dict) or set(values) != keys or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values.values()):
            raise StateFileError(f"{name}: values must be finite numbers for exactly {', '.join(sorted(keys))}")
        plan.append((name, block, {k: float(v) for k, v in values.items()}))
    for name, block, values in plan:        # blocks() order: the stiffness factors before the TTC
        chain.load_block_state(name, values)
    loaded = {name: dict(block.learned_state()) for name, block, _ in plan}
    return loaded, notes


# ---------------------------------------------------------------- files (the shell)


def atomic_write(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data``: temp file in the same directory, fsync, rename, fsync the directory."""
    directory = path.parent
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    dfd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


class StateStore:
    """The learned-state file of one state directory."""

    def __init__(self, directory: Path, name: str = STATE_FILE) -> None:
        self.directory = Path(directory)
        self.path = self.directory / name
        self.saves = 0
        self.save_errors = 0

    def remove_stale_temps(self) -> int:
        """Temp files left by a writer that was killed; how many were removed."""
        n = 0
        for stale in self.directory.glob(f".{self.path.name}.*.tmp"):
            try:
                stale.unlink()
                n += 1
            except OSError:
                pass
        return n

    def load_into(self, chain) -> bool:
        """Load the file into the chain if it is trustworthy; every outcome is one log line."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            log.info("no learned state in %s: starting from the nominal model", self.directory)
            return False
        except OSError as exc:
            log.warning("learned state %s not read (%s): starting from the nominal model", self.path, exc.strerror)
            return False
        try:
            loaded, notes = import_chain(chain, decode(data))
        except StateFileError as exc:
            log.warning("learned state %s ignored, not trusted: %s", self.path, exc)
            return False
        shown = "; ".join(f"{name} " + " ".join(f"{k}={v:.6g}" for k, v in values.items())
                          for name, values in loaded.items()) or "nothing"
        log.info("learned state loaded from %s: %s%s", self.path, shown, "".join(f" ({n})" for n in notes))
        return bool(loaded)

    def snapshot(self, chain) -> bytes:
        """The file's bytes for the chain now (cheap: take it in the control loop, write elsewhere)."""
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        return encode(export_chain(chain, now))

    def write(self, data: bytes) -> bool:
        """Atomically write a snapshot; a failure is a log line, never an exception."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            atomic_write(self.path, data)
        except OSError as exc:
            self.save_errors += 1
            log.warning("learned state not saved to %s: %s", self.path, exc)
            return False
        self.saves += 1
        return True
