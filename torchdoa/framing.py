"""Moved to :mod:`torchdoa.functional.framing`; this path re-exports it for one release."""
from .functional import framing as _impl
from .functional.framing import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)
