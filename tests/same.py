"""Equality of results that may hold NaN.

`==` on tuples, lists and dicts matches a NaN only by identity (NaN != NaN); a compiled
block boxes a new float for each result, so two NaN results are two objects.
"""

import math


def same(a, b) -> bool:
    """a == b, element by element, with NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return a == b
