"""Moved to :mod:`torchdoa.functional.head`; this path re-exports it for one release."""
from .functional import head as _impl
from .functional.head import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
