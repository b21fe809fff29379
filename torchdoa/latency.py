"""Moved to :mod:`torchdoa.experiments.latency`; this path re-exports it for one release."""
from .experiments import latency as _impl
from .experiments.latency import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
