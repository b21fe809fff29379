"""Moved to :mod:`torchdoa.functional.itd`; this path re-exports it for one release."""
from .functional import itd as _impl
from .functional.itd import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
