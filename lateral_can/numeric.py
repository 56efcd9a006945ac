"""Small helpers shared by the numeric blocks' hot paths (pure, allocation-free)."""

from __future__ import annotations

import dataclasses
import math

isfinite = math.isfinite

# Build a NamedTuple from a tuple of all its fields, without the generated __new__'s
# argument handling: new_tuple(Cls, (a, b, ...)).  Saves about 0.4 us a call on hot paths.
new_tuple = tuple.__new__


class FrozenParams:
    """Base of the frozen parameter dataclasses: copied and pickled by their fields.

    A compiled (mypyc) dataclass has no __dict__ for copy and pickle to restore, and a frozen
    one refuses setattr; rebuilding it from its fields works either way."""

    def __reduce__(self) -> tuple[type, tuple]:
        return type(self), tuple(getattr(self, f.name) for f in dataclasses.fields(self))  # type: ignore[arg-type]
