"""Moved to :mod:`torchdoa.functional.metrics`; this path re-exports it for one release."""
from .functional import metrics as _impl
from .functional.metrics import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
