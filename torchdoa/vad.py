"""Moved to :mod:`torchdoa.selectors.silero`; this path re-exports it for one release."""
from .selectors import silero as _impl
from .selectors.silero import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
