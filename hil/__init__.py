"""Plant emulator for closed-loop tests: a car with EPS, road and sensors, stepped at 1 kHz.

A separate package from the controller: it uses only lateral_can.models (physics),
lateral_can.profiles (time profiles) and lateral_can.numeric, never the controller, the
estimators or the chain.
"""

import lateral_can  # noqa: F401  (first: its LATERAL_CAN_PURE switch applies to hil's modules too)

from .eps import EpsControllerParams, EpsState, SteeringParams
from .plant import Emulator, EmulatorParams, StepResult
from .sensors import Channel, Group, SensorParams, Truth
from .vehicle import CarParams

__all__ = ["CarParams", "Channel", "Emulator", "EmulatorParams", "EpsControllerParams", "EpsState", "Group",
           "SensorParams", "SteeringParams", "StepResult", "Truth"]
