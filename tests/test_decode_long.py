"""Messages longer than 8 bytes (CAN FD, J1939 transport) against cantools: signals that span nine
bytes, where the vectorized decode's 64-bit window needs the byte after it, little- and
big-endian, signed and unsigned, scaled (tests/data/long_frames.dbc). The 8-byte messages of the
bundled DBCs never reach that byte."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcdiag.capture.frames import build_frames
from tcdiag.decode import Decoder, load_dbcs

DBC = Path(__file__).resolve().parent / "data" / "long_frames.dbc"
DBCS = load_dbcs([DBC])
MESSAGES = list(DBCS.messages)


def _decode_both(msg, payloads):
    n, w = len(payloads), msg.length
    data = np.frombuffer(b"".join(payloads), np.uint8).reshape(n, w).copy()
    fr = build_frames(np.arange(n) * 0.01, np.zeros(n), ["can0"], np.full(n, msg.frame_id), np.zeros(n, bool),
                      np.ones(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.full(n, w), data)
    out = Decoder(DBCS).decode(fr)
    (sig,) = msg.signals
    got = out.signals[sig.out_name].value
    want = [float(msg.cantools_message.decode(p, decode_choices=False)[sig.name]) for p in payloads]
    return got, np.array(want)


@pytest.mark.parametrize("msg", MESSAGES, ids=[m.name for m in MESSAGES])
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_nine_byte_signals_equal_cantools(msg, data):
    payloads = data.draw(st.lists(st.binary(min_size=msg.length, max_size=msg.length), min_size=1, max_size=20))
    got, want = _decode_both(msg, payloads)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("msg", MESSAGES, ids=[m.name for m in MESSAGES])
def test_nine_byte_signals_at_their_corners(msg):
    """One bit set at a time across the whole payload (each bit of the signal, its neighbours
    outside it), and all zeros / all ones."""
    w = msg.length
    payloads = [bytes(w), b"\xff" * w] + [(1 << k).to_bytes(w, "little") for k in range(8 * w)]
    got, want = _decode_both(msg, payloads)
    np.testing.assert_array_equal(got, want)
