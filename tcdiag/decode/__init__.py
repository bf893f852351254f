"""DBC decoding: vectorized signal extraction, J1939 PGN matching, long and wide tables."""

from .dbc import DBCSet, bundled_dbc_paths, j1939_pgn, load_dbcs
from .decoder import DecodedCapture, Decoder, SignalSeries
from .pipeline import capture_info, decode_capture, write_decoded

__all__ = ["DBCSet", "bundled_dbc_paths", "j1939_pgn", "load_dbcs", "DecodedCapture", "Decoder", "SignalSeries",
           "capture_info", "decode_capture", "write_decoded"]
