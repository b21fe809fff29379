"""Moved to :mod:`torchdoa.functional.voice`; this path re-exports it for one release."""
from .functional import voice as _impl
from .functional.voice import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
