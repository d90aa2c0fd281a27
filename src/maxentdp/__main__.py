"""``python -m maxentdp`` = the ``maxentdp`` command (used by the sweep to launch trials)."""

import sys

from .cli import main

sys.exit(main())
