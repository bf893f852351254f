"""Capture readers: round trips through python-can's writers, candump variants, bad input."""

import gzip
import os
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcdiag.capture import detect_format, read_capture
from tcdiag.capture.candump import read_candump_log, write_candump_log
from tcdiag.decode import Decoder, load_dbcs
from tcdiag.decode.vectorized import encode_message
from tcdiag.errors import CaptureFormatError
from tcdiag.fixtures import BAD_LINES

RNG = np.random.default_rng(42)
T0 = 1_760_000_000.0


def _messages(n_per=40):
    """Frames encoded with cantools for every bundled message that fits a classic CAN frame (EC1's
    40 bytes travel as a J1939 transport session: tests/test_transport.py): J1939 on can0, hybrid
    on can1."""
    dbcs = load_dbcs()
    msgs = []
    for k, m in enumerate(dbcs.messages):
        if m.length > 8:
            continue
        cm = m.cantools_message
        for i in range(n_per):
            vals = {s.name: float(RNG.uniform(s.minimum, s.maximum)) for s in cm.signals}
            data = cm.encode(vals, strict=False)
            ch = "can0" if m.j1939 else "can1"
            ts = T0 + 0.001 * (i * len(dbcs.messages) + k) + 0.0000013 * k
            msgs.append(can.Message(timestamp=round(ts, 6), arbitration_id=m.frame_id, is_extended_id=m.is_extended,
                                    data=data, channel=ch, is_rx=True))
    msgs.sort(key=lambda x: x.timestamp)
    return dbcs, msgs


def _write(msgs, path, writer_cls, **kw):
    w = writer_cls(str(path), **kw)
    for m in msgs:
        w.on_message_received(m)
    w.stop()


def _decoded_values(frames, dbcs):
    out = Decoder(dbcs).decode(frames)
    return {k: (s.timestamp_s, s.value) for k, s in out.signals.items()}


@pytest.mark.parametrize("suffix,writer", [
    (".log", can.CanutilsLogWriter), (".asc", can.ASCWriter), (".blf", can.BLFWriter),
    (".trc", can.TRCWriter), (".csv", can.CSVWriter), (".mf4", can.MF4Writer),
])
def test_round_trip_through_python_can_writers(tmp_path, suffix, writer):
    dbcs, msgs = _messages()
    p = tmp_path / f"cap{suffix}"
    _write(msgs, p, writer)
    fr = read_capture(p)
    assert len(fr) == len(msgs), fr.skipped.describe()
    ids = np.array([m.arbitration_id for m in msgs], np.uint32)
    np.testing.assert_array_equal(fr.arbitration_id, ids)
    np.testing.assert_array_equal(fr.is_extended, [m.is_extended_id for m in msgs])
    for i in (0, len(msgs) // 2, len(msgs) - 1):
        assert bytes(fr.data[i, : fr.dlc[i]]) == bytes(msgs[i].data)
    # timestamps: each format keeps at least 10 µs (ASC and TRC print fewer digits than candump)
    ts = np.array([m.timestamp for m in msgs])
    tol = {".log": 1e-6, ".csv": 1e-6, ".blf": 1e-6, ".mf4": 1e-6}.get(suffix, 1e-4)
    np.testing.assert_allclose(fr.timestamp_s - fr.timestamp_s[0], ts - ts[0], atol=tol)
    # decoded values equal the values decoded from the original frames
    orig = read_capture(_canutils(tmp_path, msgs))
    a, b = _decoded_values(fr, dbcs), _decoded_values(orig, dbcs)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k][1], b[k][1])


def _canutils(tmp_path, msgs):
    p = tmp_path / "reference.log"
    if not p.exists():
        _write(msgs, p, can.CanutilsLogWriter)
    return p


def test_multichannel_captures_keep_their_channel(tmp_path):
    dbcs, msgs = _messages(5)
    p = tmp_path / "two.log"
    _write(msgs, p, can.CanutilsLogWriter)
    fr = read_capture(p)
    names = fr.channel_names()
    assert set(fr.channels) == {"can0", "can1"}
    assert list(names) == [m.channel for m in msgs]


def test_gzip_and_plain_read_the_same(tmp_path):
    dbcs, msgs = _messages(10)
    p = tmp_path / "a.log"
    _write(msgs, p, can.CanutilsLogWriter)
    g = tmp_path / "a.log.gz"
    g.write_bytes(gzip.compress(p.read_bytes()))
    a, b = read_capture(p), read_capture(g)
    np.testing.assert_array_equal(a.data, b.data)
    np.testing.assert_array_equal(a.timestamp_s, b.timestamp_s)


def test_chunked_parse_equals_one_chunk(tmp_path):
    dbcs, msgs = _messages(30)
    p = tmp_path / "a.log"
    _write(msgs, p, can.CanutilsLogWriter)
    whole = read_candump_log(p, chunk_bytes=1 << 30)
    tiny = read_candump_log(p, chunk_bytes=997)
    small = read_candump_log(p, chunk_bytes=4096)
    for other in (tiny, small):
        np.testing.assert_array_equal(whole.data, other.data)
        np.testing.assert_array_equal(whole.timestamp_s, other.timestamp_s)
        np.testing.assert_array_equal(whole.arbitration_id, other.arbitration_id)


def test_candump_log_variants():
    text = "\n".join([
        "(1760000000.000100) can0 123#DEADBEEF",            # no direction flag
        "(1760000000.000200) can0 123#DEADBEEF R",          # with flag
        "(1760000000.000300) vcan0 1ABCDEF0#00 T",          # extended, 1 byte
        "(1760000000.000400) can1 321##211223344556677889900AABB",  # CAN FD, 12 bytes, flags 2
        "(1760000000.000500) can0 7FF#R",                   # remote
        "(1760000000.000600) can0 7FF#R3",                  # remote with length
        "(1760000000.000700) can0 20000004#0000080000000000",  # error frame (controller)
        "(1760000000.000800) can0 123#",                    # zero-length data
        "(1760000000.000900) can0 123#1122334455667788_C",  # classic with raw DLC 12
    ]) + "\n"
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".log", delete=False) as f:
        f.write(text)
    fr = read_capture(f.name)
    assert len(fr) == 9 and fr.skipped.total == 0, fr.skipped.describe()
    assert fr.arbitration_id.tolist()[:3] == [0x123, 0x123, 0x1ABCDEF0]
    assert fr.is_extended.tolist() == [False, False, True, False, False, False, False, False, False]
    assert fr.is_fd.tolist()[3] and fr.dlc[3] == 12 and bytes(fr.data[3, :12]).hex() == "11223344556677889900aabb"
    assert fr.is_remote.tolist()[4:6] == [True, True] and fr.dlc[5] == 3
    assert fr.is_error[6] and fr.arbitration_id[6] == 0x4
    assert fr.dlc[7] == 0 and fr.dlc[8] == 8
    assert set(fr.channels) == {"can0", "vcan0", "can1"}
    assert fr.timestamp_s[0] == 1760000000.0001


def test_candump_screen_output_variants(tmp_path):
    plain = "  can0  18FEF100   [8]  F7 00 00 04 00 00 00 FF\n  can0  123   [2]  DE AD\n  can0  123   [0]  remote request\n"
    p = tmp_path / "screen.txt"
    p.write_text(plain)
    assert detect_format(p) == "candump-screen"
    fr = read_capture(p)
    assert len(fr) == 3 and fr.is_extended.tolist() == [True, False, False] and fr.is_remote[2]
    assert bytes(fr.data[0]).hex() == "f7000004000000ff"
    ta = (" (1760000000.100000)  can0  18FEF100   [8]  F7 00 00 04 00 00 00 FF\n"
          " (1760000000.200000)  can1  120   [8]  01 02 03 04 05 06 07 08\n")
    p.write_text(ta)
    fr = read_capture(p)
    assert fr.timestamp_s.tolist() == [1760000000.1, 1760000000.2] and fr.channels == ["can0", "can1"]
    tA = " (2025-10-09 08:53:20.100000)  can0  18FEF100   [8]  F7 00 00 04 00 00 00 FF\n (2025-10-09 08:53:20.350000)  can0  123   [1]  AA\n"
    p.write_text(tA)
    fr = read_capture(p)
    assert fr.timestamp_s[1] - fr.timestamp_s[0] == pytest.approx(0.25)
    td = " (000.000000)  can0  123   [1]  AA\n (000.010000)  can0  123   [1]  AB\n (000.005000)  can0  123   [1]  AC\n (000.020000)  can0  123   [1]  AD\n"
    p.write_text(td)
    fr = read_capture(p)
    np.testing.assert_allclose(fr.timestamp_s, [0.0, 0.01, 0.015, 0.035])
    bad = "  can0  123   [2]  DE\n  can0  123   [2]  DE AD\ngarbage\n  can0  12G   [1]  AA\n"
    p.write_text(bad)
    fr = read_capture(p, fmt="candump-screen")
    assert len(fr) == 1
    assert fr.skipped.counts == {"DLC/length mismatch": 1, "malformed line": 2}


def test_bad_lines_are_counted_and_good_frames_survive(tmp_path):
    p = tmp_path / "bad.log"
    p.write_text(BAD_LINES)
    fr = read_capture(p)
    assert fr.skipped.counts == {
        "malformed line": 2, "bad timestamp": 1, "bad identifier": 1, "DLC/length mismatch": 2,
        "non-hex data": 1, "truncated last line": 1,
    }
    assert fr.skipped.first_lines["malformed line"] == [4, 17]
    assert fr.skipped.first_lines["truncated last line"] == [19]
    # line 7 is 5 ms behind line 6: out of order, not bad; kept and sorted into place
    assert len(fr) == 10 and fr.clock["sorted"] == 2 and fr.clock["retimed"] == 0
    good_ts = [0.0, 0.02, 0.035, 0.04, 0.07, 0.09, 0.10, 0.11, 0.12, 0.14]
    np.testing.assert_allclose(fr.timestamp_s - 1760000000.0, good_ts, atol=1e-6)
    # decoding keeps working on what survived
    out = Decoder().decode(fr)
    assert out.signals["engine_speed_rpm"].value.size == 6
    with pytest.raises(CaptureFormatError, match=r"\(strict=True\)$"):
        read_capture(p, strict=True)


def test_empty_and_unknown_files(tmp_path):
    e = tmp_path / "empty.log"
    e.write_text("")
    fr = read_capture(e)
    assert len(fr) == 0 and fr.skipped.counts == {"empty file": 1}
    with pytest.raises(CaptureFormatError, match="empty file"):
        read_capture(e, strict=True)
    u = tmp_path / "mystery.bin"
    u.write_bytes(b"\x00\x01\x02 nothing like a capture")
    with pytest.raises(CaptureFormatError, match="cannot tell the capture format"):
        read_capture(u)
    with pytest.raises(CaptureFormatError, match="not found"):
        read_capture(tmp_path / "missing.log")


def test_truncated_blf_keeps_what_was_read(tmp_path):
    dbcs, msgs = _messages(200)
    p = tmp_path / "a.blf"
    _write(msgs, p, can.BLFWriter)
    raw = p.read_bytes()
    t = tmp_path / "t.blf"
    t.write_bytes(raw[: int(len(raw) * 0.6)])
    fr = read_capture(t)
    assert 0 < len(fr) < len(msgs)
    np.testing.assert_array_equal(fr.arbitration_id, [m.arbitration_id for m in msgs[: len(fr)]])


def test_writer_round_trip_of_own_candump_writer(tmp_path):
    dbcs = load_dbcs()
    m = dbcs.by_name("MOTOR_STATUS")
    n = 50
    data = encode_message(m, {"motor_speed_rpm": np.linspace(-500, 3000, n), "motor_torque_nm": np.linspace(-800, 900, n)}, n)
    from tcdiag.capture.frames import build_frames

    fr = build_frames(T0 + np.arange(n) * 0.01, np.zeros(n), ["can1"], np.full(n, m.frame_id), np.zeros(n, bool),
                      np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.full(n, 8), data)
    p = tmp_path / "w.log"
    write_candump_log(fr, p)
    back = read_capture(p)
    np.testing.assert_array_equal(back.data, fr.data)
    np.testing.assert_allclose(back.timestamp_s, fr.timestamp_s, atol=1e-6)
    assert Path(p).read_text().splitlines()[0].startswith("(1760000000.000000) can1 120#")


_LINE_TEMPLATES = [
    b"(1760000000.000345) can0 0CF00400#005C6430C4000000 R", b"(1760000000.001885) vcan12 0CF00203#3A342B0000B5E200",
    b"(1760000000.004542) c 120#6262c119425fca68 T", b"(1760000000.004542) can1 12F#62", b"(1760000000.004542) can1 12F#",
    b"(1760000000.004542) abcdefg 1FFFFFFF#0102030405060708", b"(0000000000.000001) can0 20000004#0000000000000000",
    b"(1760000000.004542) can1 12F#R", b"(1760000000.004542) can1 12F##1AABB", b"(1.5) can0 123#11",
    b"(1760000000.004542) can0 123#1122334455667788_9", b"(1760000000.004542) can0 123#1122 R\r",
]


@settings(max_examples=int(os.environ.get("TCDIAG_FUZZ_EXAMPLES", "300")), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(_LINE_TEMPLATES),
                          st.lists(st.tuples(st.integers(0, 2), st.integers(0, 60), st.sampled_from(list(b"0123456789abcdefAFgG#.() R\r_:\x00\xff"))),
                                   max_size=3)), min_size=1, max_size=30),
       st.booleans())
def test_word_parallel_parser_agrees_with_the_generic_one(tmp_path, lines, final_newline):
    """The SWAR fast path takes the common lines; the generic parser (delimiter searches, byte
    tables) can parse every line on its own. On mutated lines both must give the same frames and
    the same skip report."""
    import tcdiag.capture.candump as cd

    text = []
    for tmpl, edits in lines:
        b = bytearray(tmpl)
        for op, pos, ch in edits:
            i = min(pos, len(b) - 1)
            if op == 0 and b:
                b[i] = ch
            elif op == 1:
                b.insert(min(pos, len(b)), ch)
            elif b:
                del b[i]
        text.append(bytes(b))
    path = tmp_path / "fuzz.log"
    path.write_bytes(b"\n".join(text) + (b"\n" if final_newline else b""))

    def read():
        try:
            return read_candump_log(path)
        except CaptureFormatError as e:  # no line has the shape of a record: not a candump log
            return str(e)

    fast = read()
    real = cd._parse_fast
    try:
        cd._parse_fast = lambda pb, words, s, e: (np.zeros(s.size, bool), None)
        generic = read()
    finally:
        cd._parse_fast = real
    if isinstance(fast, str) or isinstance(generic, str):
        assert fast == generic
        return
    assert fast.skipped.as_dict() == generic.skipped.as_dict()
    assert fast.channels == generic.channels
    for col in ("timestamp_s", "channel", "arbitration_id", "is_extended", "is_fd", "is_error", "is_remote", "dlc", "data"):
        assert np.array_equal(getattr(fast, col), getattr(generic, col)), col


def test_split_reader_equals_one_process(tmp_path):
    """A big plain log read by 2 and 3 processes gives the one-process result exactly: every frame
    column, the skip report with its line numbers, the clock repair with its line numbers. Bad
    lines, an out-of-order block and a clock step sit next to the cut points, where an offset error
    between the ranges would show."""
    import lzma

    from tcdiag.capture import candump

    src = Path(__file__).resolve().parents[1] / "fixtures" / "candumps" / "wvu_suburban_overrun_braking.log.xz"
    lines = lzma.decompress(src.read_bytes()).split(b"\n")[:-1]
    n = len(lines)
    for cut in (n // 3, n // 2, 2 * n // 3):  # around the cuts of 2 and 3 ranges
        lines[cut - 1] = b"(garbage line"
        lines[cut + 2] = lines[cut + 2].replace(b"#", b"#ZZ", 1)  # non-hex data
        lines[cut - 5], lines[cut - 4] = lines[cut - 4], lines[cut - 5]  # two lines out of order
    # a bad timestamp and a clock step back of an hour, both in the second half
    t_bad = 3 * n // 5
    lines[t_bad] = b"(1999999999.000000)" + lines[t_bad][19:]
    step = 4 * n // 5
    lines[step:] = [b"(%.6f)" % (float(x[1:18]) - 3600.0) + x[19:] for x in lines[step:]]
    p = tmp_path / "big.log"
    p.write_bytes(b"\n".join(lines) + b"\n")
    assert candump._split_workers(p, 3) == 3 and candump._split_workers(p, 1) == 1
    shm = Path("/dev/shm")
    before = set(shm.glob("tcdiag-*")) if shm.is_dir() else set()
    one = read_candump_log(p, workers=1)
    assert one.skipped.total == 6 and one.clock["retimed"] == 1 and one.clock["segments"] == 2
    for w in (2, 3):
        many = read_candump_log(p, workers=w)
        for c in ("timestamp_s", "channel", "arbitration_id", "is_extended", "is_fd", "is_error", "is_remote", "dlc", "data"):
            np.testing.assert_array_equal(getattr(many, c), getattr(one, c), err_msg=f"{c} with {w} workers")
        assert many.channels == one.channels and many.lines_read == one.lines_read == n
        assert many.skipped.as_dict() == one.skipped.as_dict()
        assert many.clock == one.clock
    assert (set(shm.glob("tcdiag-*")) if shm.is_dir() else set()) <= before  # every shipped range taken back


_COLS = ("timestamp_s", "channel", "arbitration_id", "is_extended", "is_fd", "is_error", "is_remote", "dlc", "data")


def _mixed_lines(n, fd_at=(), first_chan=0):
    """n candump -l lines: classic frames on can0, on can1 from line ``first_chan`` on,
    with remote, error, malformed, blank and CAN FD lines (at ``fd_at``) among them."""
    out = []
    for i in range(n):
        ch = "can1" if i >= first_chan else "can0"
        ts = b"(%d.%06d)" % (1760000000 + i // 1000, (i * 997) % 1000000)
        if i in fd_at:
            out.append(ts + b" can1 18FEF100##1" + b"AB" * 12)
        elif i % 997 == 5:
            out.append(ts + b" can0 7FF#R")
        elif i % 1499 == 7:
            out.append(ts + b" can0 20000004#0000080000000000")
        elif i % 1201 == 11:
            out.append(b"(not a line")
        elif i % 1703 == 13:
            out.append(b"")
        else:
            out.append(ts + (" %s 18F00E%02X#%016X" % (ch, i % 7, (i * 2654435761) % (1 << 64))).encode())
    return b"\n".join(out) + b"\n"


def test_reader_in_place_equals_the_join_of_its_chunks(tmp_path):
    """Frames written chunk by chunk into one arena (tcdiag.capture.candump._Arena) are the frames
    of the chunks parsed apart and joined: channel names met in another order by later chunks, CAN
    FD chunks (which do not fit the arena's 8-byte payloads), bad, blank, remote and error lines,
    an overlong line."""
    from tcdiag.capture import candump
    from tcdiag.capture.frames import Frames

    for fd_at, first_chan in (((), 2000), ((2500,), 3000), ((10, 5999), 0)):
        p = tmp_path / "mixed.log"
        text = _mixed_lines(6000, fd_at, first_chan)
        if fd_at == ():
            text += b"x" * (candump.MAX_LINE_BYTES + 10) + b"\n" + _mixed_lines(50)
        p.write_bytes(text)
        for chunk in (4096, 1 << 20):
            got = read_candump_log(p, chunk_bytes=chunk, workers=1)
            with candump.open_tolerant(p) as fh:
                parts = candump.parse_log_stream(fh, chunk)
            assert not any(hasattr(x, "_arena") for x in parts)
            ref = candump._finish(parts, p, False)
            for c in _COLS:
                np.testing.assert_array_equal(getattr(got, c), getattr(ref, c), err_msg=c)
                assert getattr(got, c).dtype == getattr(ref, c).dtype, c
            assert got.channels == ref.channels and got.lines_read == ref.lines_read
            assert got.skipped.as_dict() == ref.skipped.as_dict() and got.clock == ref.clock
            assert not hasattr(got, "_arena")
            assert Frames.concat([got]).channels == got.channels
        assert got.is_fd.any() == bool(fd_at) and got.skipped.total > 0


def test_split_reader_in_place_with_channels_fd_and_skips(tmp_path):
    """The split reader's ranges written into one /dev/shm arena give the one-process frames when
    a later range meets the channels in another order, when a range has CAN FD frames (shipped
    back as before) and when lines were skipped before a range (its rows moved down)."""
    from tcdiag.capture import candump

    n = candump.SPLIT_MIN_BYTES // 45 + 20000
    shm = Path("/dev/shm")
    before = set(shm.glob("tcdiag-*")) if shm.is_dir() else set()
    for fd_at, first_chan in (((), n // 4), ((n - 5,), n // 4), ((3,), n // 2)):
        p = tmp_path / "big.log"
        p.write_bytes(_mixed_lines(n, fd_at, first_chan))
        one = read_candump_log(p, workers=1)
        assert one.skipped.total > 0
        for w in (2, 3):
            many = read_candump_log(p, workers=w)
            for c in _COLS:
                np.testing.assert_array_equal(getattr(many, c), getattr(one, c), err_msg=f"{c} with {w} workers")
            assert many.channels == one.channels and many.lines_read == one.lines_read
            assert many.skipped.as_dict() == one.skipped.as_dict() and many.clock == one.clock
    assert (set(shm.glob("tcdiag-*")) if shm.is_dir() else set()) <= before


def test_split_reader_without_room_in_dev_shm(tmp_path, monkeypatch):
    """Where /dev/shm has no room for the arena (a container's small one: a full mapped tmpfs file
    is a SIGBUS, not an error) the ranges come back shipped as before, with the same frames."""
    from tcdiag.capture import candump

    n = candump.SPLIT_MIN_BYTES // 45 + 20000
    p = tmp_path / "big.log"
    p.write_bytes(_mixed_lines(n, (), n // 4))
    one = read_candump_log(p, workers=1)
    made = []
    real = candump._Arena.__init__

    def spy(self, rows, path=None, create=False):
        made.append(path)
        real(self, rows, path, create)

    monkeypatch.setattr(candump._Arena, "__init__", spy)
    monkeypatch.setattr(candump._Arena, "fits_in", classmethod(lambda cls, rows, folder: False))
    many = read_candump_log(p, workers=2)
    assert made == []  # no arena in this process: the worker got none to write into
    for c in _COLS:
        np.testing.assert_array_equal(getattr(many, c), getattr(one, c), err_msg=c)
    assert many.channels == one.channels and many.skipped.as_dict() == one.skipped.as_dict()
    assert candump._Arena.fits_in.__func__(candump._Arena, 10, str(tmp_path)) is False  # the patch itself
    monkeypatch.undo()
    assert candump._Arena.fits_in(10, str(tmp_path)) and not candump._Arena.fits_in(1 << 50, str(tmp_path))


def _failing_last_range(path, lo, hi, chunk, *rest):
    from tcdiag.capture import candump

    if hi == os.path.getsize(path):
        raise OSError("disk went away")
    return candump._real_range_worker(path, lo, hi, chunk, *rest)


def test_split_reader_leaves_nothing_when_a_range_fails(tmp_path, monkeypatch):
    """A child's range that fails raises in the caller (no partial result), and the ranges that did
    come back leave no /dev/shm file behind."""
    from tcdiag import _procs
    from tcdiag.capture import candump

    p = tmp_path / "big.log"
    row = b"(1635188455.020850) can0 18F00E00#821639C4FFFFFFFF\n"
    p.write_bytes(row * (candump.SPLIT_MIN_BYTES // len(row) * 2 + 10))
    shm = Path("/dev/shm")
    before = set(shm.glob("tcdiag-*")) if shm.is_dir() else set()
    monkeypatch.setattr(candump, "_real_range_worker", candump._range_worker, raising=False)
    monkeypatch.setattr(candump, "_range_worker", _failing_last_range)
    for ex in _procs._POOLS.values():  # fresh children: forked with the patched module
        ex.shutdown()
    _procs._POOLS.clear()
    try:
        with pytest.raises(OSError, match="disk went away"):
            candump.read_candump_log(p, workers=3)
    finally:
        for ex in _procs._POOLS.values():
            ex.shutdown()
        _procs._POOLS.clear()
    after = set(shm.glob("tcdiag-*")) if shm.is_dir() else set()
    assert after <= before


def _split_count_here(path):
    from tcdiag import _tuning
    from tcdiag.capture import candump

    _tuning.FAST_CLI = True  # as inherited by a worker forked from the command's process
    return candump._split_workers(Path(path), None)


def test_split_only_in_the_commands_main_process(tmp_path, monkeypatch):
    """The command's main process splits a big log; a pool or Dask worker (a child process, maybe
    daemonic, which may not fork) reads it alone, and a library caller does too."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from tcdiag import _tuning
    from tcdiag.capture import candump

    p = tmp_path / "big.log"
    row = b"(1635188455.020850) can0 18F00E00#821639C4FFFFFFFF\n"
    p.write_bytes(row * (candump.SPLIT_MIN_BYTES // len(row) * 2 + 10))
    assert candump._split_workers(p, None) == 1  # a library caller (FAST_CLI not set)
    monkeypatch.setattr(_tuning, "FAST_CLI", True)
    assert candump._split_workers(p, None) == min(os.cpu_count() or 1, 8, 4)
    with ProcessPoolExecutor(1, mp_context=mp.get_context("fork")) as ex:
        assert ex.submit(_split_count_here, str(p)).result() == 1


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.floats(-0.5, 6.0), st.just(float("nan")), st.just(float("inf"))), max_size=40),
       st.integers(1, 7))
def test_clock_in_order_check_equals_the_plain_one(steps, block):
    """The block-by-block in-order check agrees with the whole-array one for any block size:
    finite, never back, no step over JUMP_S (a step exactly at a block edge included)."""
    from tcdiag.capture.clock import JUMP_S, in_order

    t = np.concatenate([[100.0], 100.0 + np.cumsum(steps)]) if steps else np.array([100.0])
    with np.errstate(invalid="ignore"):
        d = np.diff(t)
        got = in_order(t, block=block)
    plain = bool(np.isfinite(t).all() and (d >= 0).all() and (d <= JUMP_S).all())
    assert got == plain


WRITERS = {"candump-log": (".log", can.CanutilsLogWriter), "asc": (".asc", can.ASCWriter), "blf": (".blf", can.BLFWriter),
           "trc": (".trc", can.TRCWriter), "csv": (".csv", can.CSVWriter), "mf4": (".mf4", can.MF4Writer)}


@pytest.mark.parametrize("fmt", sorted(WRITERS))
def test_the_format_registry_names_and_sniffs_every_format(tmp_path, fmt):
    """One registry (tcdiag.capture.formats): a file python-can's writer made is known by its name
    (also compressed) and, renamed to say nothing, by its content where the format has a
    signature; TRC and CSV have none and are refused in one line. read_capture reads the renamed
    file by its format name as it reads the named one."""
    from tcdiag.capture.formats import BY_NAME, REGISTRY, format_of_name, is_capture_name, sniff

    _, msgs = _messages(5)
    suffix, writer = WRITERS[fmt]
    p = tmp_path / f"cap{suffix}"
    _write(msgs, p, writer)
    assert detect_format(p) == fmt and is_capture_name(p)
    assert format_of_name(tmp_path / f"x{suffix.upper()}.gz") == (None if fmt == "candump-log" else fmt)
    anon = tmp_path / "capture.bin"
    anon.write_bytes(p.read_bytes())
    assert not is_capture_name(anon)
    if fmt in ("trc", "csv"):
        assert BY_NAME[fmt].magic == () and BY_NAME[fmt].sniff is None
        with pytest.raises(CaptureFormatError, match="cannot tell the capture format"):
            detect_format(anon)
    else:
        assert detect_format(anon) == fmt == sniff(p.read_bytes()[:8192])
    a, b = read_capture(p), read_capture(anon, fmt=fmt)
    np.testing.assert_array_equal(a.arbitration_id, b.arbitration_id)
    assert len(a) == len(msgs)
    assert [f.name for f in REGISTRY if f.name == fmt] == [fmt]  # one row per format


def test_batch_and_fleet_find_the_same_captures(tmp_path):
    """A folder's captures are the same for `decode DIR` / `analyze DIR` (batch.expand) and for the
    fleet (fleet.sources.discover): both ask the registry; what it does not name is left out."""
    from tcdiag.batch import expand
    from tcdiag.fleet.sources import discover

    names = ["a.log", "b.log.gz", "c.asc", "d.BLF", "e.trc.xz", "f.csv", "g.mf4", "h.mdf", "i.candump.bz2",
             "notes.txt", "j.log.zip", "k.parquet", "l"]
    d = tmp_path / "dist" / "bus1"
    d.mkdir(parents=True)
    for n in names:
        (d / n).write_bytes(b"")
    got = {p.name for p in expand([tmp_path])}
    assert got == {"a.log", "b.log.gz", "c.asc", "d.BLF", "e.trc.xz", "f.csv", "g.mf4", "h.mdf", "i.candump.bz2"}
    sources, ignored, _ = discover([tmp_path])
    assert {Path(s.path).name for s in sources} == got
