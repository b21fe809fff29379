"""Moved to :mod:`torchdoa.core.features`; this path re-exports it for one release."""
from .core import features as _impl
from .core.features import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
