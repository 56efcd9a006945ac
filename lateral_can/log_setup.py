"""Log lines on stderr as a terminal, a pipe or journald keeps them best; never colour.

- stderr connected to the journal (systemd sets JOURNAL_STREAM to its device:inode):
  ``<N>name: message`` with N the syslog priority (sd-daemon(3)), on every line of a
  multi-line record, so journald files each line at the record's level.  journald adds
  the time.
- a terminal: ``time LEVEL name: message``.
- anything else (a pipe, a file): ``LEVEL name: message``.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import TextIO

SYSLOG_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


def syslog_priority(levelno: int) -> int:
    """The syslog priority of a logging level (levels between the named ones round to the more severe)."""
    return next((p for level, p in sorted(SYSLOG_PRIORITY.items(), reverse=True) if levelno >= level), 7)


def is_journal(stream: TextIO, environ: Mapping[str, str]) -> bool:
    """The stream is the journal stream systemd connected us to (JOURNAL_STREAM=dev:inode)."""
    try:
        dev, ino = (int(x) for x in environ.get("JOURNAL_STREAM", "").split(":"))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


class JournalFormatter(logging.Formatter):
    def __init__(self) -> None:
        super().__init__("%(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in super().format(record).split("\n"))


def formatter(stream: TextIO, environ: Mapping[str, str]) -> logging.Formatter:
    if is_journal(stream, environ):
        return JournalFormatter()
    if stream.isatty():
        return logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    return logging.Formatter("%(levelname)s %(name)s: %(message)s")


def configure(verbose: bool = False, stream: TextIO | None = None, environ: Mapping[str, str] | None = None) -> None:
    """Root logging to ``stream`` (stderr) in the form above (a no-op if logging is set up already)."""
    stream = sys.stderr if stream is None else stream
    handler = logging.StreamHandler(stream)
    handler.setFormatter(formatter(stream, os.environ if environ is None else environ))
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, handlers=[handler])
