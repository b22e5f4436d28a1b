"""``python -m workers.cli ...``: the same as the ``tessera`` console script."""

import sys

from workers.cli import main

sys.exit(main())
