"""Synthetic captures: simulation runs written as CAN frames through the DBCs, with their ground truth.

A package of its own on top of the vehicle model and the decode layer (it needs both: the model for
the trace, the DBCs' encoder for the frames), so that neither of those imports the other.

>>> from tcdiag.synth import synth_capture, frames_from_trace   # doctest: +SKIP
"""

from .capture import NOISE, synth_capture
from .frames import DEFAULT_CHANNELS, frames_from_trace

__all__ = ["synth_capture", "frames_from_trace", "NOISE", "DEFAULT_CHANNELS"]
