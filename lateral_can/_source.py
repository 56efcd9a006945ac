"""LATERAL_CAN_PURE=1 at run time: this project's modules imported from their Python source.

setup.py compiles some modules with mypyc; the compiled extension sits beside its source
and is found first.  With LATERAL_CAN_PURE set, lateral_can/__init__.py installs the path
hook below for lateral_can's and hil's directories, so every submodule is loaded from its
.py file: to compare the two builds (tests/test_compiled.py) or to trace the source.
"""

from __future__ import annotations

import sys
from importlib.machinery import SOURCE_SUFFIXES, FileFinder, SourceFileLoader
from pathlib import Path

_HERE = Path(__file__).resolve().parent
ROOTS = (str(_HERE), str(_HERE.parent / "hil"))


def _source_finder(path: str) -> FileFinder:
    if not path.startswith(ROOTS):
        raise ImportError("not lateral-can's")
    return FileFinder(path, (SourceFileLoader, SOURCE_SUFFIXES))


def prefer_source() -> None:
    if _source_finder not in sys.path_hooks:
        sys.path_hooks.insert(0, _source_finder)
    for path in [p for p in sys.path_importer_cache if p.startswith(ROOTS)]:
        del sys.path_importer_cache[path]
