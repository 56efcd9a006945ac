"""Bits that say which limit acted and which fault is present (status frames, tick summary, logs).

A limit shapes a command and is reported; it never cuts one silently.  A fault stops
torque (the engagement state machine latches it).  Both fit the 12-bit fields of the
LATERAL_STATUS / LATERAL_SAFETY frames.
"""

from __future__ import annotations

import enum


class Limit(enum.IntFlag):
    """A limit that changed the command at this tick."""

    NONE = 0
    TORQUE_MAX = 1 << 0          # |torque| above the maximum
    TORQUE_RATE_UP = 1 << 1      # |torque| rising faster than the up-rate
    TORQUE_RATE_DOWN = 1 << 2    # |torque| falling faster than the down-rate
    TORQUE_RT = 1 << 3           # change over the real-time window above its bound (panda's 250 ms check)
    TORQUE_MEASURED = 1 << 4     # request too far from the measured EPS torque
    LAT_ACCEL = 1 << 5           # commanded curvature above the ISO 11270 lateral acceleration
    LAT_JERK = 1 << 6            # commanded curvature changing faster than the ISO 11270 jerk
    ANGLE = 1 << 7               # desired steering angle above its bound
    ANGLE_RATE = 1 << 8          # desired steering angle changing faster than its bound
    OVERRUN_HOLD = 1 << 9        # late tick: torque held at the previous value
    RAMP_DOWN = 1 << 10          # leaving ACTIVE: torque ramped toward zero


class Fault(enum.IntFlag):
    """A condition under which no torque may be sent."""

    NONE = 0
    STALE = 1 << 0               # a required input missing for longer than its timeout
    BUS_SILENT = 1 << 1          # no frame at all for longer than the bus timeout
    BAD_FRAMES = 1 << 2          # N frames in a row of a required message failed counter/checksum/DLC/format
    IMPLAUSIBLE = 1 << 3         # a signal out of range, non-finite, stuck or inconsistent with the others
    ESTIMATOR = 1 << 4           # EKF/SMO covariance blow-up or innovation far outside its bound
    BUS_ERROR = 1 << 5           # error frames, bus-off, interface down
    OVERRUN = 1 << 6             # ticks late beyond the bound, repeatedly
    EPS = 1 << 7                 # the EPS reports a fault or is unavailable
    CHAIN = 1 << 8               # the chain's output is invalid (a controller rejected its input)
