"""Moved to :mod:`torchdoa.core.frame_model`; this path re-exports it for one release."""
from .core import frame_model as _impl
from .core.frame_model import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
