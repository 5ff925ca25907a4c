"""``python -m sim``: run simulated vehicles standalone."""

import sys

from .cli import main

sys.exit(main())
