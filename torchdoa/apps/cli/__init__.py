"""The ``torchdoa`` command line: one module per command, the shared flags in
:mod:`~torchdoa.apps.cli.parser`.

Each command module holds ``NAME``, ``HELP``, ``EXAMPLE`` (the example its help ends
with), ``PARENTS`` (the shared argument groups it takes), ``add_arguments(parser)``
and ``run(args) -> exit status``.
"""
from . import (
    calibrate,
    compare,
    confidence,
    estimate,
    evaluate,
    export,
    latency,
    listen,
    optimize,
    simulate,
    train_selector,
    train_weighting,
)

COMMANDS = (estimate, evaluate, calibrate, optimize, train_selector, train_weighting, compare,
            confidence, export, listen, latency, simulate)
EXAMPLES = {c.NAME: c.EXAMPLE for c in COMMANDS}

from .parser import build_parser, main, resolve_params  # noqa: E402

__all__ = ["main", "build_parser", "resolve_params", "COMMANDS", "EXAMPLES"]
