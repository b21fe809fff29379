"""``python -m torchdoa.apps.cli``."""
import sys

from .parser import main

sys.exit(main())
