"""``python -m workers.cli ...``: the same as the ``tessera`` console script."""

from workers.cli import run

run()
