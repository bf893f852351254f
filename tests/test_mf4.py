"""MDF 4 bus logs (tcdiag.capture.mf4) against asammdf, the reference reader, on files as loggers
write them: python-can's MF4Writer (plain, deflate, transposed + deflate), CANedge-style
(unsorted, unfinalized, packed bits, fixed or VLSD data bytes), asammdf's own sorted copies; the
decoded values against asammdf's ``extract_bus_logging``; cut files."""

import re
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from asammdf import MDF

from tcdiag.capture import read_capture
from tcdiag.capture.mf4 import header_start_s, read_mf4
from tcdiag.decode import Decoder, bundled_dbc_paths, load_dbcs
from tcdiag.errors import CaptureFormatError

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from mdf_writer import write_canedge_style  # noqa: E402

RNG = np.random.default_rng(27)
T0 = 1_760_000_000.0


def _bus(n_per=30, fd=True):
    """cantools-encoded frames of every bundled single-frame message on two channels, with remote,
    error and (optionally) CAN FD frames between them, in time order (python-can Messages)."""
    dbcs = load_dbcs()
    msgs = []
    for k, m in enumerate(dbcs.messages):
        if m.length > 8:
            continue
        cm = m.cantools_message
        for i in range(n_per):
            data = cm.encode({s.name: float(RNG.uniform(s.minimum, s.maximum)) for s in cm.signals}, strict=False)
            ts = T0 + 0.01 * i + 0.0001 * k
            msgs.append(can.Message(timestamp=ts, arbitration_id=m.frame_id, is_extended_id=m.is_extended, data=data,
                                    channel="can0" if m.j1939 else "can1", is_rx=True))
    for i in range(10):
        ts = T0 + 0.0333 * i + 0.00005
        msgs.append(can.Message(timestamp=ts, arbitration_id=0x7E0 + i, is_remote_frame=True, dlc=i % 9, channel="can1"))
        msgs.append(can.Message(timestamp=ts + 0.00001, arbitration_id=0x4, is_error_frame=True, channel="can0",
                                data=bytes([0, 0, 8, 0, 0, 0, 0, 0])))
        msgs.append(can.Message(timestamp=ts + 0.00002, arbitration_id=0x18FF0000 + i, is_extended_id=True, channel="can0",
                                data=bytes(range(i % 8))))  # short frames: DataLength below 8
        if fd:
            msgs.append(can.Message(timestamp=ts + 0.00003, arbitration_id=0x123, is_fd=True, bitrate_switch=True, channel="can1",
                                    data=bytes(range(12 + 4 * (i % 4)))))
    msgs.sort(key=lambda m: m.timestamp)
    return dbcs, msgs


def _write_pycan(msgs, path, level):
    w = can.MF4Writer(str(path), compression_level=level)
    for m in msgs:
        w.on_message_received(m)
    w.stop()
    return path


def _asammdf_frames(path):
    """Every CAN frame of an MDF bus log as asammdf reads it (its channels, group by group):
    (kind, absolute time, bus, id, ide, payload bytes) in file-group order."""
    mdf = MDF(str(path))
    start = mdf.header.start_time.timestamp()
    rows = []
    for gi, g in enumerate(mdf.groups):
        names = {c.name for c in g.channels}
        kind = next((k for k in ("CAN_DataFrame", "CAN_RemoteFrame", "CAN_ErrorFrame") if f"{k}.ID" in names), None)
        if kind is None:
            continue

        def get(name, _gi=gi):
            return mdf.get(f"{kind}.{name}", _gi, raw=True)

        ids = get("ID")
        t = ids.timestamps + start
        bus = get("BusChannel").samples.astype(int)
        ide = get("IDE").samples.astype(bool)
        dl = get("DataLength").samples.astype(int) if f"{kind}.DataLength" in names else np.zeros(t.size, int)
        db = get("DataBytes").samples if f"{kind}.DataBytes" in names else None
        for i in range(t.size):
            payload = b"" if db is None or kind == "CAN_RemoteFrame" else bytes(np.asarray(db[i], np.uint8)[: dl[i]])
            rows.append((kind, float(t[i]), int(bus[i]), int(ids.samples[i]) & 0x1FFFFFFF, bool(ide[i]), payload))
    mdf.close()
    return rows


def _ours(fr):
    kind = np.where(fr.is_remote, "CAN_RemoteFrame", np.where(fr.is_error, "CAN_ErrorFrame", "CAN_DataFrame"))
    names = fr.channel_names()
    return [(str(kind[i]), float(fr.timestamp_s[i]), int(names[i][3:]), int(fr.arbitration_id[i]), bool(fr.is_extended[i]),
             b"" if fr.is_remote[i] else bytes(fr.data[i, : fr.dlc[i]])) for i in range(len(fr))]


def _assert_same_frames(fr, ref, atol=1e-6):
    """Frame for frame (each kind and bus in its own order, as asammdf keeps each group, ours in
    time order across groups), times to 1 µs."""
    ours = _ours(fr)
    assert len(ours) == len(ref)
    for kind, bus in {(r[0], r[2]) for r in ref} | {(r[0], r[2]) for r in ours}:
        a = [r for r in ours if r[0] == kind and r[2] == bus]
        b = [r for r in ref if r[0] == kind and r[2] == bus]
        assert [r[2:] for r in a] == [r[2:] for r in b], (kind, bus)
        if a:
            np.testing.assert_allclose([r[1] for r in a], [r[1] for r in b], rtol=0, atol=atol)
    assert np.all(np.diff(fr.timestamp_s) >= 0)


@pytest.mark.parametrize("level", [0, 1, 2])
def test_python_can_mf4writer_files_equal_asammdf_frame_for_frame(tmp_path, level):
    _, msgs = _bus()
    p = _write_pycan(msgs, tmp_path / f"pc{level}.mf4", level)
    fr = read_capture(p)
    assert not fr.ended_early and fr.skipped.total == 0
    _assert_same_frames(fr, _asammdf_frames(p))
    # and the frames are the messages written (times from the header's absolute start)
    assert len(fr) == len(msgs)
    np.testing.assert_allclose(fr.timestamp_s, [m.timestamp for m in msgs], rtol=0, atol=2e-6)
    assert fr.is_fd.sum() == sum(m.is_fd for m in msgs) and fr.width == 64
    assert fr.is_remote.sum() == 10 and fr.is_error.sum() == 10
    assert fr.dlc[fr.is_remote].tolist() == [m.dlc for m in msgs if m.is_remote_frame]  # the length asked for
    assert set(fr.channels) == {"CAN0", "CAN1"}
    i = int(np.flatnonzero(fr.is_fd)[-1])
    m = [x for x in msgs if x.is_fd][-1]
    assert bytes(fr.data[i, : fr.dlc[i]]) == bytes(m.data) and not fr.data[i, fr.dlc[i]:].any()


def _write_pycan_layout(path, t, bus, ids, ide, dlen, data, edl, compression=2):
    """A python-can MF4Writer-layout bus log (its CAN_DataFrame record: BusChannel, ID, IDE, DLC,
    DataLength, 64 data bytes, Dir, EDL, BRS, ESI) written by asammdf from whole arrays, so that a
    test can have many data blocks (asammdf cuts them at 4 MiB: ~50,000 records each)."""
    import datetime as dt

    from asammdf import Signal
    from asammdf.blocks.v4_blocks import SourceInformation
    from asammdf.blocks.v4_constants import BUS_TYPE_CAN, SOURCE_BUS

    f = "CAN_DataFrame."
    dtype = np.dtype([(f + "BusChannel", "<u1"), (f + "ID", "<u4"), (f + "IDE", "<u1"), (f + "DLC", "<u1"),
                      (f + "DataLength", "<u1"), (f + "DataBytes", "(64,)u1"), (f + "Dir", "<u1"), (f + "EDL", "<u1"),
                      (f + "BRS", "<u1"), (f + "ESI", "<u1")])
    rec = np.zeros(t.size, dtype)
    rec[f + "BusChannel"], rec[f + "ID"], rec[f + "IDE"] = bus, ids | (ide.astype(np.uint32) << np.uint32(31)), ide
    rec[f + "DataLength"], rec[f + "DataBytes"], rec[f + "EDL"] = dlen, data, edl
    rec[f + "DLC"] = np.searchsorted([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64], dlen)
    mdf = MDF(version="4.10")
    mdf.header.start_time = dt.datetime.fromtimestamp(T0, dt.timezone.utc)
    src = SourceInformation(source_type=SOURCE_BUS, bus_type=BUS_TYPE_CAN)
    mdf.append(Signal(name="CAN_DataFrame", samples=rec, timestamps=t, source=src))
    mdf.save(str(path), compression=compression, overwrite=True)
    mdf.close()
    return path


def _blocks_of_mixed_traffic(n=130_000, buses=(1, 2, 7), fd_at=60_000):
    """Frames for three data blocks: CAN FD frames in one block only (from ``fd_at``), classic
    frames with stale bytes past their length in another, plain 8-byte traffic in the others."""
    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0, 0.001, n))
    bus = np.asarray(buses)[rng.integers(0, len(buses), n)]
    ide = rng.random(n) < 0.7
    ids = np.where(ide, rng.integers(0, 1 << 29, n), rng.integers(0, 2048, n)).astype(np.uint32)
    dlen = np.where(rng.random(n) < 0.9, 8, rng.integers(0, 9, n))
    data = np.zeros((n, 64), np.uint8)
    data[:, :8] = rng.integers(0, 256, (n, 8))
    fd = np.zeros(n, bool)
    fd[fd_at:fd_at + 500:7] = True
    dlen[fd] = rng.choice([12, 16, 24, 32, 48, 64], int(fd.sum()))
    data[fd] = rng.integers(0, 256, (int(fd.sum()), 64))
    data[1000:1200, 8:] = rng.integers(1, 256, (200, 56))  # stale bytes past an 8-byte frame's length, first block
    data[:, :8] *= np.arange(8)[None, :] < dlen[:, None]  # (a classic frame's bytes past its length are zero...)
    data[2000:2010, dlen[2000:2010].min():8] = 0xAA  # ...except a few: not the frame's
    return t, bus, ids, ide, dlen, data, fd


@pytest.mark.parametrize("buses,compression", [((1, 2, 7), 2), ((0, 40), 2), ((0, 40), 1), ((1, 2, 7), 0)])
def test_blocks_with_and_without_fd_frames_equal_asammdf(tmp_path, buses, compression):
    """Many data blocks (transposed + deflate, deflate, plain): the reader copies each block's
    channel bytes out as it reads it, and of the 64 data bytes only the first 8 where the rest are
    zero in the whole block. CAN FD frames lie in one block only, another block holds classic
    frames with stale bytes past their length (not zero: kept, and zero in the frames), the
    others are plain 8-byte traffic; the bus numbers are a few close ones, or far apart."""
    n = 130_000  # three blocks
    t, bus, ids, ide, dlen, data, fd = _blocks_of_mixed_traffic(n, buses)
    p = _write_pycan_layout(tmp_path / "many.mf4", t, bus, ids, ide, dlen, data, fd, compression)
    fr = read_capture(p)
    assert not fr.ended_early and fr.skipped.total == 0 and len(fr) == n
    assert fr.width == 64 and fr.is_fd.sum() == fd.sum()
    assert fr.channels == [f"CAN{b}" for b in sorted(buses)]
    np.testing.assert_array_equal(np.asarray(fr.channels)[fr.channel], [f"CAN{b}" for b in bus])
    np.testing.assert_array_equal(fr.arbitration_id, ids)
    np.testing.assert_array_equal(fr.is_extended, ide)
    np.testing.assert_array_equal(fr.dlc, dlen)
    want = np.where(np.arange(64)[None, :] < dlen[:, None], data, 0)
    np.testing.assert_array_equal(fr.data, want)
    np.testing.assert_allclose(fr.timestamp_s, T0 + t, rtol=0, atol=1e-6)
    ref = _asammdf_frames(p)  # and asammdf's reading of the same file, frame for frame
    assert [r[2:] for r in ref] == [r[2:] for r in _ours(fr)]


def test_zlib_reads_what_isal_reads(tmp_path, monkeypatch):
    """The compressed blocks inflated by zlib (no ISA-L installed) give the same frames."""
    import tcdiag.capture.mf4 as mf4

    t, bus, ids, ide, dlen, data, fd = _blocks_of_mixed_traffic(60_000, fd_at=55_000)
    p = _write_pycan_layout(tmp_path / "z.mf4", t, bus, ids, ide, dlen, data, fd)
    first = read_mf4(p)
    monkeypatch.setattr(mf4, "_ZLIB", __import__("zlib"))
    again = read_mf4(p)
    for k in ("timestamp_s", "arbitration_id", "is_extended", "is_fd", "dlc", "data", "channel"):
        np.testing.assert_array_equal(getattr(first, k), getattr(again, k), err_msg=k)
    assert len(again) == 60_000 and again.is_fd.sum() == fd.sum()


def test_a_damaged_block_before_the_fd_frames_keeps_them_whole(tmp_path):
    """The first of three transposed blocks corrupt: its frames are lost and said so; the CAN FD
    frames of the last block (their bytes past the 8th kept for that block only) keep every byte."""
    n = 130_000
    t, bus, ids, ide, dlen, data, fd = _blocks_of_mixed_traffic(n, fd_at=110_000)
    p = _write_pycan_layout(tmp_path / "many.mf4", t, bus, ids, ide, dlen, data, fd)
    raw = bytearray(p.read_bytes())
    dz = [i for i in range(len(raw) - 4) if raw[i:i + 4] == b"##DZ"]
    assert len(dz) == 3
    raw[dz[0] + 48 + 100: dz[0] + 48 + 164] = bytes(64)
    q = tmp_path / "bad.mf4"
    q.write_bytes(bytes(raw))
    fr = read_capture(q)
    assert "corrupt compressed" in fr.ended_early and "records of a damaged data block lost" in fr.ended_early
    keep = np.isin(np.round((T0 + t) * 1e6), np.round(fr.timestamp_s * 1e6))
    assert keep.sum() == len(fr) and not keep[0] and keep[-1] and 0 < n - len(fr) <= 60_000
    assert fr.is_fd.sum() == fd.sum() and fr.width == 64
    np.testing.assert_array_equal(fr.arbitration_id, ids[keep])
    np.testing.assert_array_equal(fr.dlc, dlen[keep])
    np.testing.assert_array_equal(fr.data, np.where(np.arange(64)[None, :] < dlen[keep][:, None], data[keep], 0))


def _canedge_columns(n=3000, fd=False, seed=3, regular=False):
    """Frames as a logger sees them: random ids, mostly 8 data bytes, remote and error frames
    between them; ``regular``: every frame 8 bytes, none remote or error (long runs of equal
    records, the walk's strided path; else its gathering path)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0, 0.002, n))
    bus = rng.integers(1, 3, n)
    ext = rng.random(n) < 0.7
    ids = np.where(ext, rng.integers(0, 1 << 29, n), rng.integers(0, 2048, n))
    dlc = np.where(rng.random(n) < 0.9, 8, rng.integers(0, 9, n))
    if fd:
        dlc[rng.random(n) < 0.1] = 64
    data = rng.integers(0, 256, (n, 64), dtype=np.uint8)
    rem = rng.random(n) < 0.02
    err = (rng.random(n) < 0.01) & ~rem
    if regular:
        dlc[:] = 8
        rem[:] = err[:] = False
        rem[n // 2] = True  # one break in the runs
    return t, bus, ids, ext, dlc, data, rem, err


@pytest.mark.parametrize("vlsd,finalized,regular,per_bus", [
    (False, False, False, False), (True, False, False, False), (False, True, False, False), (True, True, False, False),
    (False, False, True, False), (True, False, True, False), (False, False, False, True), (False, False, True, True)])
def test_canedge_style_unsorted_files_equal_asammdf(tmp_path, vlsd, finalized, regular, per_bus):
    cols = _canedge_columns(n=20000 if regular else 3000, fd=not vlsd and not regular, regular=regular)
    p = write_canedge_style(tmp_path / "00000001.MF4", *cols, vlsd=vlsd, finalized=finalized, group_per_bus=per_bus)
    fr = read_capture(p)
    assert fr.skipped.total == 0 and not fr.ended_early, fr.ended_early
    _assert_same_frames(fr, _asammdf_frames(p))
    t, bus, ids, ext, dlc, data, rem, err = cols
    ok = ~rem & ~err
    d = ~fr.is_remote & ~fr.is_error
    np.testing.assert_array_equal(fr.arbitration_id[d], ids[ok])
    np.testing.assert_array_equal(fr.dlc[d], dlc[ok])
    assert fr.channels == ["CAN1", "CAN2"]
    np.testing.assert_allclose(fr.timestamp_s[d], T0 + t[ok], rtol=0, atol=1e-5)  # 10 µs ticks


@pytest.mark.parametrize("compression", [0, 1, 2])
def test_asammdf_sorted_copies_of_a_logger_file_read_the_same(tmp_path, compression):
    """What CANedge users do: asammdf sorts (and compresses) the logger's file; VLSD data bytes
    then live in SD blocks."""
    cols = _canedge_columns(n=5000)
    src = write_canedge_style(tmp_path / "raw.mf4", *cols, vlsd=True)
    out = tmp_path / f"sorted{compression}.mf4"
    mdf = MDF(str(src))
    mdf.save(str(out), compression=compression, overwrite=True)
    mdf.close()
    a, b = read_capture(src), read_capture(out)
    _assert_same_frames(b, _asammdf_frames(out))
    for k in ("arbitration_id", "is_extended", "dlc", "data", "is_remote", "is_error", "channel"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    np.testing.assert_allclose(a.timestamp_s, b.timestamp_s, rtol=0, atol=1e-6)


def _extract_values(path):
    """asammdf's extract_bus_logging with the bundled DBCs: {(message, bus, source address or -1,
    signal): (absolute times, values)}."""
    mdf = MDF(str(path))
    start = mdf.header.start_time.timestamp()
    out = mdf.extract_bus_logging({"CAN": [(str(p), 0) for p in bundled_dbc_paths()]})
    res = {}
    for g in out.groups:
        # the group's comment: "CAN1 - message MOTOR_STATUS 0x120 EXT=False", J1939: "CAN0 ID=0xCF00203
        # ETC1 PGN=0xF002 SA=0x3"
        text = g.channel_group.comment
        m = re.match(r"CAN(\d+) (?:- message (\S+)|ID=0x[0-9A-Fa-f]+ (\S+))", text)
        bus, msg = int(m.group(1)), m.group(2) or m.group(3)
        m_sa = re.search(r"\bSA=0x([0-9A-Fa-f]+)", text)
        sa = int(m_sa.group(1), 16) if m_sa else -1
        gi = out.groups.index(g)
        for c in g.channels:
            if c.name == "time":
                continue
            s = out.get(c.name, gi, raw=False)
            r = out.get(c.name, gi, raw=True)  # signals with a value table are compared by raw field
            phys = np.asarray(s.samples, float) if s.samples.dtype.kind not in "SUO" else None
            res[(msg, bus, sa, c.name)] = (s.timestamps + start, phys, np.asarray(r.samples, float))
    mdf.close()
    out.close()
    return res


def _compare_with_extract(fr, path):
    dbcs = load_dbcs()
    dec = Decoder(dbcs).decode(fr)
    ref = _extract_values(path)
    assert ref
    checked = 0
    for (msg, bus, sa, name), (t_ref, phys, raw_ref) in ref.items():
        s = dec.signals[name]
        raw = bool(s.choices)
        v_ref = raw_ref if raw else phys
        assert s.message == msg
        keep = np.asarray(fr.channels)[s.channel] == f"CAN{bus}"
        if sa >= 0:
            keep &= s.source == sa
        t, v = s.timestamp_s[keep], (s.raw if raw else s.value)[keep].astype(float)
        assert t.size == t_ref.size, (msg, name)  # frame for frame
        np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-6)
        # value for value; tcdiag marks J1939's "not available" raw fields NaN, asammdf keeps the number
        both = np.isfinite(v)
        np.testing.assert_allclose(v[both], v_ref[both], rtol=1e-12, atol=1e-9, err_msg=f"{msg}.{name}")
        checked += int(both.sum())
    assert checked > 500


@pytest.mark.parametrize("kind", ["python-can", "canedge"])
def test_decoded_values_equal_asammdf_extract_bus_logging(tmp_path, kind):
    if kind == "python-can":
        _, msgs = _bus(fd=False)
        p = _write_pycan(msgs, tmp_path / "bus.mf4", 2)
    else:
        dbcs, msgs = _bus(fd=False)
        msgs = [m for m in msgs if not m.is_remote_frame and not m.is_error_frame]
        n = len(msgs)
        data = np.zeros((n, 64), np.uint8)
        for i, m in enumerate(msgs):
            data[i, : len(m.data)] = np.frombuffer(bytes(m.data), np.uint8)
        p = write_canedge_style(tmp_path / "bus.mf4", np.array([m.timestamp - T0 for m in msgs]),
                                np.array([int(m.channel[-1]) + 1 for m in msgs]), np.array([m.arbitration_id for m in msgs]),
                                np.array([m.is_extended_id for m in msgs]), np.array([len(m.data) for m in msgs]), data,
                                vlsd=True, tick_s=1e-6)
    _compare_with_extract(read_capture(p), p)


def test_a_cut_logger_file_keeps_every_frame_before_the_cut(tmp_path):
    cols = _canedge_columns(n=4000)
    for vlsd in (False, True):
        p = write_canedge_style(tmp_path / f"whole{vlsd}.mf4", *cols, vlsd=vlsd)
        whole = read_mf4(p)
        raw = p.read_bytes()
        for frac in (0.999, 0.7, 0.31):
            cut = tmp_path / f"cut{vlsd}{frac}.mf4"
            cut.write_bytes(raw[: int(len(raw) * frac)])
            fr = read_capture(cut)
            k = len(fr)
            assert 0 < k < len(whole)
            assert fr.ended_early  # said, not silent
            # every whole record before the cut is kept: a prefix of the file's frames, and at
            # most the one record the cut ran through is lost
            lost_bytes = len(raw) - len(cut.read_bytes())
            assert len(whole) - k <= lost_bytes // 23 + 2
            np.testing.assert_array_equal(fr.arbitration_id, whole.arbitration_id[:k])
            np.testing.assert_array_equal(fr.data, whole.data[:k, : fr.width])
            np.testing.assert_array_equal(fr.timestamp_s, whole.timestamp_s[:k])
            with pytest.raises(CaptureFormatError, match="strict"):
                read_mf4(cut, strict=True)


def test_a_file_cut_before_its_metadata_is_a_clear_error(tmp_path):
    _, msgs = _bus(n_per=5)
    p = _write_pycan(msgs, tmp_path / "pc.mf4", 0)  # asammdf writes the data first, the channel tree last
    cut = tmp_path / "cut.mf4"
    cut.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(CaptureFormatError) as e:
        read_capture(cut)
    assert "cut.mf4" in str(e.value) and "\n" not in str(e.value)


def test_not_an_mdf_file_and_other_bus_logs(tmp_path):
    p = tmp_path / "x.mf4"
    p.write_text("(1760000000.000000) can0 123#00\n")
    with pytest.raises(CaptureFormatError, match="not an MDF file"):
        read_capture(p)
    # an MDF file without CAN groups: said so
    from asammdf import Signal

    mdf = MDF(version="4.10")
    mdf.append(Signal(np.arange(10.0), np.arange(10.0), name="speed"))
    q = tmp_path / "signals.mf4"
    mdf.save(str(q), overwrite=True)
    with pytest.raises(CaptureFormatError, match="no CAN_DataFrame"):
        read_capture(q)


def test_header_start_time_is_the_absolute_clock(tmp_path):
    cols = _canedge_columns(n=50)
    start_ns = 1_735_787_045_250_000_000  # 2025-01-02 03:04:05.25 UTC
    p = write_canedge_style(tmp_path / "a.mf4", *cols, start_ns=start_ns)
    assert header_start_s(p) == start_ns / 1e9
    fr = read_capture(p)
    assert abs(fr.timestamp_s[0] - (start_ns / 1e9 + cols[0][0])) < 1e-5
    mdf = MDF(str(p))
    assert abs(mdf.header.start_time.timestamp() - header_start_s(p)) < 1e-6
    mdf.close()
    assert header_start_s(tmp_path / "missing.mf4") is None


def test_fleet_dates_mf4_and_asc_captures_from_their_headers(tmp_path):
    """An ASC's frames carry times from the file's start and an MF4's from its header's start: the
    fleet dates both from the header's absolute start time, not date=unknown."""
    import datetime as dt

    import pyarrow.parquet as pq

    from tcdiag.fleet.ingest import ingest
    from tcdiag.fleet.sources import capture_start_s

    src = read_capture(Path(__file__).resolve().parents[1] / "fixtures" / "candumps" / "udds_hdv_overrun_braking.log.xz")
    fr = src.take(np.arange(min(len(src), 40000)))
    shift = 1_735_787_045.0 - float(fr.timestamp_s[0])  # the trip starts 2025-01-02 03:04:05 UTC
    root = tmp_path / "fleet" / "north" / "B7"
    root.mkdir(parents=True)
    names = fr.channel_names()
    w = can.ASCWriter(str(root / "trip.asc"))
    for i in range(len(fr)):
        w.on_message_received(can.Message(timestamp=float(fr.timestamp_s[i]) + shift, arbitration_id=int(fr.arbitration_id[i]),
                                          is_extended_id=bool(fr.is_extended[i]), data=bytes(fr.data[i, : fr.dlc[i]]),
                                          channel=int(names[i][-1]) + 1))
    w.stop()
    write_canedge_style(root / "00000001.MF4", fr.timestamp_s - fr.timestamp_s[0], np.array([int(c[-1]) + 1 for c in names]),
                        fr.arbitration_id, fr.is_extended, fr.dlc, np.pad(fr.data, ((0, 0), (0, 64 - fr.width))),
                        start_ns=int(round((float(fr.timestamp_s[0]) + shift) * 1e9)), tick_s=1e-6)
    asc = read_capture(root / "trip.asc")
    assert asc.timestamp_s[0] < 1e9  # relative in the file
    assert abs(capture_start_s(root / "trip.asc") - 1_735_787_045.0) < 1.0  # the date line keeps milliseconds
    assert abs(capture_start_s(root / "00000001.MF4") - 1_735_787_045.0) < 1e-6
    assert capture_start_s(tmp_path / "none.asc") is None
    s = ingest([tmp_path / "fleet"], tmp_path / "store", workers=1)
    assert s["done"] == 2, s
    rows = pq.read_table(tmp_path / "store" / "trips").to_pylist()
    want = dt.date(2025, 1, 2).isoformat()
    assert sorted(r["date"] for r in rows) == [want, want]
    assert all(r["start_utc"].startswith("2025-01-02T03:0") for r in rows)


def test_a_damaged_compressed_block_loses_only_its_own_frames(tmp_path):
    """A corrupt DZ block inside a data list (bytes flipped, or a size no deflate stream can have):
    its frames are lost and said so, the blocks before and after it read as usual."""
    import struct

    from tcdiag.capture.frames import build_frames
    from floor import write_mf4  # noqa: F401  (benchmarks/ on the path below)

    n = 120_000
    rng = np.random.default_rng(5)
    fr0 = build_frames(T0 + np.arange(n) * 1e-3, np.zeros(n), ["can0"], rng.integers(0, 1 << 29, n), np.ones(n, bool),
                       np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.full(n, 8), rng.integers(0, 256, (n, 8)))
    p = tmp_path / "big.mf4"
    write_mf4(fr0, p, compression=1)  # asammdf: a data list of deflated blocks (about 50k records each)
    whole = read_mf4(p)
    assert len(whole) == n
    raw = bytearray(p.read_bytes())
    dz = [i for i in range(len(raw) - 4) if raw[i:i + 4] == b"##DZ"]
    assert len(dz) >= 3
    for how in ("flip", "claim"):
        bad = bytearray(raw)
        if how == "flip":
            mid = dz[1] + 24 + 24 + 100
            bad[mid: mid + 64] = bytes(64)
        else:
            struct.pack_into("<Q", bad, dz[1] + 24 + 8, 1 << 45)  # 32 TiB from a few hundred kB
        q = tmp_path / f"{how}.mf4"
        q.write_bytes(bytes(bad))
        fr = read_capture(q)
        assert "corrupt compressed" in fr.ended_early
        lost = n - len(fr)
        assert 0 < lost <= 60_000
        # every frame read is the file's own, in order: the first block's and the last blocks'
        keep = np.isin(whole.timestamp_s, fr.timestamp_s)
        assert keep.sum() == len(fr)
        np.testing.assert_array_equal(fr.data, whole.data[keep])
        assert keep[0] and keep[-1]


def test_an_unfinalized_logger_file_is_known_by_its_content(tmp_path):
    cols = _canedge_columns(n=100)
    p = write_canedge_style(tmp_path / "00000001.bin", *cols)
    from tcdiag.capture import detect_format

    assert detect_format(p) == "mf4"
    assert len(read_capture(p)) == 100


def test_a_damaged_stretch_of_a_logger_file_loses_only_its_records(tmp_path):
    """Bytes overwritten in the middle of a CANedge-style data block (an SD card's bad sector): the
    records before and after it are read, the stretch is said."""
    cols = _canedge_columns(n=6000, regular=True)
    for vlsd in (False, True):
        p = write_canedge_style(tmp_path / f"ok{vlsd}.mf4", *cols, vlsd=vlsd)
        whole = read_mf4(p)
        raw = bytearray(p.read_bytes())
        dt = raw.rfind(b"##DT")
        mid = dt + 24 + (len(raw) - dt - 24) // 2
        raw[mid: mid + 300] = b"\xee" * 300
        q = tmp_path / f"bad{vlsd}.mf4"
        q.write_bytes(bytes(raw))
        fr = read_capture(q)
        assert "damaged stretches of the data skipped" in fr.ended_early
        lost = len(whole) - len(fr)
        assert 1 <= lost <= 300 // 23 + 2
        keep = np.isin(whole.timestamp_s, fr.timestamp_s)
        assert keep.sum() == len(fr) and keep[0] and keep[-1]
        np.testing.assert_array_equal(fr.data, whole.data[keep])
        np.testing.assert_array_equal(fr.arbitration_id, whole.arbitration_id[keep])
