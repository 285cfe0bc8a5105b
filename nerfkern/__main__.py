"""``python -m nerfkern ...``: the ``nerfkern`` command (see :mod:`nerfkern.cli`)."""

import sys

from nerfkern.cli import main

sys.exit(main())
