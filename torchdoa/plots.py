"""Moved to :mod:`torchdoa.io.plots`; this path re-exports it for one release."""
from .io import plots as _impl
from .io.plots import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
