"""Build hook: the numeric core and the plant emulator compiled with mypyc (docs/performance.md).

Compiled: the blocks of the chain (models, estimation, control, chain.py), the tick's input
reader and controller, the supervisor and its monitors (plausibility, estimator health,
engagement, lateral limits), the codec, replay's loop, and the emulator's plant.  Plain
Python: the torque gate and the driver override (they run as the source their mutation
tests measured), the shell, the CLI.  A compiled module computes what its source does, to
the bit (tests/test_compiled.py: closed loops and real-car log replays, against the source).

LATERAL_CAN_PURE=1 at install time builds plain Python only; a machine without a C compiler
gets plain Python too, with a warning.
"""

import os

from setuptools import setup
from setuptools.command.build_ext import build_ext
from setuptools.errors import CCompilerError, CompileError, ExecError, PlatformError

COMPILED = [
    "lateral_can/numeric.py",
    "lateral_can/models/eps.py",
    "lateral_can/models/tire.py",
    "lateral_can/models/vehicle.py",
    "lateral_can/estimation/curvature_tf.py",
    "lateral_can/estimation/ekf.py",
    "lateral_can/estimation/path_predictor.py",
    "lateral_can/estimation/rls.py",
    "lateral_can/estimation/smo.py",
    "lateral_can/estimation/stiffness.py",
    "lateral_can/control/abs_sac.py",
    "lateral_can/control/baselines.py",
    "lateral_can/control/feedforward.py",
    "lateral_can/control/interfaces.py",
    "lateral_can/control/merge.py",
    "lateral_can/control/pid.py",
    "lateral_can/control/reference.py",
    "lateral_can/control/smc.py",
    "lateral_can/control/ttc_abs.py",
    "lateral_can/control/ttc_bs.py",
    "lateral_can/chain.py",
    "lateral_can/inputs.py",
    "lateral_can/controller.py",
    "lateral_can/profiles.py",
    "lateral_can/can/codec.py",
    "lateral_can/replay.py",
    "lateral_can/safety/engagement.py",
    "lateral_can/safety/estimator_health.py",
    "lateral_can/safety/lateral_limits.py",
    "lateral_can/safety/plausibility.py",
    "lateral_can/safety/supervisor.py",
    "hil/eps.py",
    "hil/plant.py",
    "hil/road.py",
    "hil/sensors.py",
    "hil/vehicle.py",
]


def _plain_python(why: object) -> None:
    print(f"WARNING: lateral-can's compiled modules could not be built ({why}); "
          "installing plain Python (sim about 2x slower, the same results)")


class OptionalBuildExt(build_ext):
    """Plain Python, with a warning, where the extensions cannot be compiled."""

    def run(self) -> None:
        try:
            super().run()
        except (CCompilerError, CompileError, ExecError, PlatformError, OSError) as exc:
            _plain_python(exc)


def extensions() -> list:
    if os.environ.get("LATERAL_CAN_PURE"):
        return []
    try:
        from mypyc.build import mypycify
        return mypycify(["--ignore-missing-imports", "--follow-imports=silent", *COMPILED],
                        group_name="lateral_can_native")
    except (ImportError, SystemExit) as exc:      # no mypyc, or its type check refused a module
        _plain_python(f"mypyc: {exc!r}")
        return []


setup(ext_modules=extensions(), cmdclass={"build_ext": OptionalBuildExt})
