"""``python -m tcdiag.cli``: the console script."""

from . import run

run()
