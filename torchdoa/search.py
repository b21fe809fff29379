"""Moved to :mod:`torchdoa.tuning.search`; this path re-exports it for one release."""
from .tuning import search as _impl
from .tuning.search import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
