"""Moved to :mod:`torchdoa.selectors.learned`; this path re-exports it for one release."""
from .selectors import learned as _impl
from .selectors.learned import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
