"""Moved to :mod:`torchdoa.apps.live`; this path re-exports it for one release."""
from .apps import live as _impl
from .apps.live import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
