"""``python -m nerfkern.bench ...``: the benchmark suite (see :mod:`nerfkern.bench.run`)."""

import sys

from .run import main

sys.exit(main())
