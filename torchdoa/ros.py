"""Moved to :mod:`torchdoa.apps.ros`; this path re-exports it for one release."""
from .apps import ros as _impl
from .apps.ros import *  # noqa: F401,F403


def __getattr__(name):
    return getattr(_impl, name)


if __name__ == "__main__":
    main()  # noqa: F405
