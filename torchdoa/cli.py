"""Moved to :mod:`torchdoa.apps.cli`; this path re-exports it for one release."""
from .apps import cli as _impl
from .apps.cli import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)


if __name__ == "__main__":
    import sys

    sys.exit(main())  # noqa: F405
