"""Moved to :mod:`torchdoa.core.pipeline` (and the calibration to
:mod:`torchdoa.experiments.calibration`); this path re-exports them for one release."""
from .core import pipeline as _impl
from .core.pipeline import *  # noqa: F401,F403
from .experiments.calibration import Calibration, calibrate_ear_distance  # noqa: F401
from .io.reports import json_number as _json_number  # noqa: F401


def __getattr__(name):
    return getattr(_impl, name)
