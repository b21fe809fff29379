"""Moved to :mod:`torchdoa.io.dataset`; this path re-exports it for one release."""
from .io import dataset as _impl
from .io.dataset import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
