"""Moved to :mod:`torchdoa.tuning.gradient` and :mod:`torchdoa.tuning.selector_training`;
this path re-exports them for one release."""
from .tuning.gradient import *  # noqa: F401,F403
from .tuning.selector_training import *  # noqa: F401,F403
