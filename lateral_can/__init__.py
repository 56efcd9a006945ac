"""lateral-can: a CAN-bus in-the-loop lateral controller for vehicles with electric power steering.

The numeric core (``models``, ``estimation``, ``control``) is pure and deterministic:
no I/O, no clocks, no globals.  SI units and ISO 8855 signs (x forward, y left,
z up; yaw rate and steering angles positive to the left) everywhere inside.
"""

import os

__version__ = "0.1.0"

if os.environ.get("LATERAL_CAN_PURE"):      # the Python source even where a compiled build is (_source.py)
    from ._source import prefer_source

    prefer_source()
