"""``python -m quadtcn ...``: the same as the ``quadtcn`` command."""

import sys

from .cli import main

sys.exit(main())
