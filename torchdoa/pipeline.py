"""Moved to :mod:`torchdoa.core.pipeline`; this path re-exports it for one release."""
from .core import pipeline as _impl
from .core.pipeline import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
