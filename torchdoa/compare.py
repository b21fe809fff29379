"""Moved to :mod:`torchdoa.experiments.compare` (the threshold fit to
:mod:`torchdoa.tuning.thresholds`); this path re-exports them for one release."""
from .experiments import compare as _impl
from .experiments.compare import *  # noqa: F401,F403
from .tuning.thresholds import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
