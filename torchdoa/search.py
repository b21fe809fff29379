"""Moved to :mod:`torchdoa.tuning` (``grid``, ``tpe``, ``lattice``) and
:mod:`torchdoa.functional.counts`; this path re-exports them for one release."""
from .functional.counts import *  # noqa: F401,F403
from .tuning.grid import *  # noqa: F401,F403
from .tuning.lattice import *  # noqa: F401,F403
from .tuning.tpe import *  # noqa: F401,F403
