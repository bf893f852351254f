"""Deprecated alias of :mod:`tcdiag.analysis.analyze` (the analysis of a logged trip; the decoder's
pipeline is :mod:`tcdiag.decode.pipeline`). Kept while ``tcdiag/gap/trips.py`` imports it; import
:mod:`tcdiag.analysis.analyze`."""

import sys

from . import analyze

sys.modules[__name__] = analyze  # the same module: a patch through either name reaches both
