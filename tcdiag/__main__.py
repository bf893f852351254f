"""``python -m tcdiag``: the console script (tcdiag.cli.run)."""

from .cli import run

run()
