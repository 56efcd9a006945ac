"""Costs on a shared machine: judged against a plain Python loop timed in alternation with them
(both grow alike under the other jobs' load), never as absolute microseconds."""

from __future__ import annotations

import timeit
from collections.abc import Callable

PLAIN_LOOP = "s = 0\nfor i in range(100): s += i"


def cost_in_loops(call: Callable[[], object], number: int, rounds: int, per_call: int = 1,
                  loop_number: int | None = None) -> float:
    """Best time of one unit of work (`call` does `per_call` of them) over the best time of the
    plain 100-iteration loop, `rounds` of `number` calls each, timed in alternation."""
    loop_number = number if loop_number is None else loop_number
    work, loops = [], []
    for _ in range(rounds):
        work.append(timeit.timeit(call, number=number) / (number * per_call))
        loops.append(timeit.timeit(PLAIN_LOOP, number=loop_number) / loop_number)
    return min(work) / min(loops)
