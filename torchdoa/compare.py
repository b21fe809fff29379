"""Moved to :mod:`torchdoa.experiments.compare`; this path re-exports it for one release."""
from .experiments import compare as _impl
from .experiments.compare import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
