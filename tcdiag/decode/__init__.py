"""DBC decoding: vectorized signal extraction, J1939 PGN matching, long and wide tables."""

from .dbc import DBCSet, bundled_dbc_paths, j1939_pgn, load_dbcs
from .decoder import DecodedCapture, Decoder, SignalSeries
from .pipeline import cycle_from_capture, decode_capture

__all__ = ["DBCSet", "bundled_dbc_paths", "j1939_pgn", "load_dbcs", "DecodedCapture", "Decoder", "SignalSeries",
           "decode_capture", "cycle_from_capture"]


# ``tcdiag.decode`` is both this package and the notebook call ``tcdiag.decode(path)``: importing the
# package rebinds the name on ``tcdiag``, so the package itself must answer the call the same way.
class _CallablePackage(__import__("types").ModuleType):
    def __call__(self, path, dbc=None, fmt=None, strict: bool = False, source_filter=None):
        """Decode a capture with DBCs into canonical signals (see :func:`tcdiag.decode`)."""
        return decode_capture(path, dbc, fmt=fmt, strict=strict, source_filter=source_filter)[1]


__import__("sys").modules[__name__].__class__ = _CallablePackage
