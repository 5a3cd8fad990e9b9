"""``python -m fmapflow.cli``: the ``fmapflow`` command."""

import sys

from . import main

sys.exit(main())
