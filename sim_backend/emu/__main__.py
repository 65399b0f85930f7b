"""``python -m emass.sim_backend.emu serve ...`` (see :mod:`emass.sim_backend.emu.cli`)."""

import sys

from .cli import main

sys.exit(main())
