"""Moved to :mod:`torchdoa.io.config`; this path re-exports it for one release."""
from .io import config as _impl
from .io.config import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
