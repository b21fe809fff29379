"""Moved to :mod:`torchdoa.core.streaming`; this path re-exports it for one release."""
from .core import streaming as _impl
from .core.streaming import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
