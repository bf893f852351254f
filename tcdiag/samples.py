"""Deprecated alias of :mod:`tcdiag.cycles` (the bundled drive cycles; ``tcdiag/data/samples/`` holds
captures, not cycles). Kept while ``tcdiag/vehicle/model.py`` imports it; import :mod:`tcdiag.cycles`."""

import sys

from . import cycles

sys.modules[__name__] = cycles  # the same module: one set of functions whichever name imports it
