"""Moved to :mod:`torchdoa.tuning.learn`; this path re-exports it for one release."""
from .tuning import learn as _impl
from .tuning.learn import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
