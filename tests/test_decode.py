"""Vectorized decoding against cantools frame by frame, and against the real truck reference."""

import json
import math
from pathlib import Path

import cantools
import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcdiag.capture import read_capture
from tcdiag.capture.frames import build_frames
from tcdiag.decode import Decoder, bundled_dbc_paths, j1939_pgn, load_dbcs
from tcdiag.decode.vectorized import encode_message
from tcdiag.errors import DBCError
from conftest import needs_shared as _needs_shared

HERE = Path(__file__).resolve().parent
EDGE = HERE / "data" / "edge_cases.dbc"
SHARED = HERE.parents[1] / "shared"
REAL = SHARED / "real"
needs_shared = _needs_shared(not (REAL / "j1939_truck_1.log").exists(), reason=f"the real truck capture is not at {REAL / 'j1939_truck_1.log'} (the shared data beside the checkout)")


def _frames_for(msg, payloads, dlc=None, ids=None):
    n = len(payloads)
    data = np.frombuffer(b"".join(p.ljust(8, b"\0") for p in payloads), np.uint8).reshape(n, 8).copy()
    return build_frames(np.arange(n) * 0.01, np.zeros(n), ["can0"], np.full(n, msg.frame_id) if ids is None else ids,
                        np.full(n, msg.is_extended), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool),
                        np.full(n, msg.length) if dlc is None else dlc, data)


def _check_against_cantools(dbcs, msg, payloads):
    dec = Decoder(dbcs)
    out = dec.decode(_frames_for(msg, payloads))
    cm = msg.cantools_message
    for i, p in enumerate(payloads):
        try:
            ref = cm.decode(p[: msg.length], decode_choices=False, scaling=True)
        except cantools.database.DecodeError:
            # a multiplexer value with no page: cantools refuses the frame; here only the
            # non-multiplexed signals may appear for it
            present = {n for n, sr in out.signals.items() if np.any(np.isclose(sr.timestamp_s, i * 0.01, atol=1e-9, rtol=0))}
            assert all(sig.mux_ids is None for sig in msg.signals if sig.out_name in present)
            continue
        for sig in msg.signals:
            if sig.name not in ref:
                continue  # multiplexed signal absent from this frame
            s = out.signals[sig.out_name]
            j = np.flatnonzero(np.isclose(s.timestamp_s, i * 0.01, atol=1e-9, rtol=0))
            assert j.size == 1, (msg.name, sig.name, i)
            got = s.value[j[0]]
            want = float(ref[sig.name])
            if np.isnan(got) and math.isnan(want):
                continue  # IEEE NaN payloads of float signals
            if np.isnan(got):
                # only J1939 error / not-available codes decode to missing
                assert sig.j1939_na, (msg.name, sig.name, p.hex())
                raw = int(round((want - sig.offset) / sig.scale))
                lim = (0xFE << (sig.length - 8)) if sig.length >= 8 else (1 << sig.length) - 2
                assert raw >= lim
            elif math.isnan(want):
                assert np.isnan(got)
            else:
                assert got == want, (msg.name, sig.name, p.hex(), got, want)
        # multiplexed signals absent from cantools' decode must be absent here too
        present = {n for n, sr in out.signals.items() if np.any(np.isclose(sr.timestamp_s, i * 0.01, atol=1e-9, rtol=0))}
        for sig in msg.signals:
            if sig.mux_ids is not None:
                assert (sig.out_name in present) == (sig.name in ref), (msg.name, sig.name)


ALL_DBCS = load_dbcs(bundled_dbc_paths() + [EDGE])
MESSAGES = [m for m in ALL_DBCS.messages]


@pytest.mark.parametrize("msg", MESSAGES, ids=[m.name for m in MESSAGES])
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payloads=st.lists(st.binary(min_size=8, max_size=8), min_size=1, max_size=40))
def test_vectorized_decode_equals_cantools(msg, payloads):
    _check_against_cantools(ALL_DBCS, msg, payloads)


def test_edge_cases_hit_their_corners():
    # deterministic corners the random payloads may miss: all zeros, all ones, sign bits
    corners = [b"\x00" * 8, b"\xff" * 8, b"\x80" * 8, b"\x7f" * 8, bytes(range(8)), bytes(range(0xF8, 0x100))]
    for msg in MESSAGES:
        _check_against_cantools(ALL_DBCS, msg, corners + [bytes([m, 0, 0, 0, 0, 0, 0, 0]) for m in range(4)])


def test_vectorized_encode_equals_cantools():
    rng = np.random.default_rng(7)
    for msg in load_dbcs().messages:
        cm = msg.cantools_message
        vals = {s.name: rng.uniform(s.minimum, s.maximum, 300) for s in cm.signals}
        data = encode_message(msg, vals, 300)
        for i in range(300):
            assert bytes(data[i]) == cm.encode({k: float(v[i]) for k, v in vals.items()}, strict=False)


def test_j1939_matches_by_pgn_not_by_id():
    dbcs = load_dbcs()
    eec1 = dbcs.by_name("EEC1")
    p = bytes.fromhex("F07D7DC012000000")
    # priority 6 instead of 3, source address 0x17 instead of 0x00
    other = (6 << 26) | (0xF004 << 8) | 0x17
    fr = _frames_for(eec1, [p, p], ids=np.array([eec1.frame_id, other], np.uint32))
    out = Decoder(dbcs).decode(fr)
    s = out.signals["engine_speed_rpm"]
    assert s.value.tolist() == [0x12C0 * 0.125] * 2
    assert s.source.tolist() == [0x00, 0x17]
    only = Decoder(dbcs, source_filter=[0x17]).decode(fr).signals["engine_speed_rpm"]
    assert only.source.tolist() == [0x17]


def test_pdu1_destination_is_not_part_of_the_pgn():
    assert j1939_pgn(0x18EAFF00) == 0xEA00
    assert j1939_pgn(0x18EA0300) == 0xEA00
    assert j1939_pgn(0x18FEF100) == 0xFEF1
    assert j1939_pgn(0x0CF00400) == 0xF004


def test_not_available_values_become_missing():
    dbcs = load_dbcs()
    etc1 = dbcs.by_name("ETC1")
    # input speed 0xFFFF (not available), output 0xFE00 (error), lockup bits 0b11
    p = bytes([0b00001100, 0x00, 0xFE, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF])
    good = bytes([0b00000100, 0x40, 0x1F, 0xFF, 0xFF, 0x80, 0x25, 0xFF])
    out = Decoder(dbcs).decode(_frames_for(etc1, [p, good]))
    assert np.isnan(out.signals["trans_output_speed_rpm"].value[0])
    assert np.isnan(out.signals["trans_input_speed_rpm"].value[0])
    assert np.isnan(out.signals["tc_lockup_engaged"].value[0])
    assert out.signals["tc_lockup_engaged"].value[1] == 1.0
    assert out.signals["trans_output_speed_rpm"].value[1] == 0x1F40 * 0.125
    assert out.signals["trans_input_speed_rpm"].value[1] == 0x2580 * 0.125
    assert out.stats["not_available_samples"]["trans_input_speed_rpm"] == 1
    lt = out.long_table().to_pandas()
    row = lt[(lt.signal == "tc_lockup_engaged")].sort_values("timestamp_s")
    assert row.label.tolist() == ["not_available", "engaged"]


def test_short_frames_leave_their_missing_signals_out():
    dbcs = load_dbcs()
    eec1 = dbcs.by_name("EEC1")
    p = bytes.fromhex("F07D7DC012000000")
    out = Decoder(dbcs).decode(_frames_for(eec1, [p, p], dlc=np.array([8, 3])))
    assert out.signals["engine_speed_rpm"].value.size == 1  # needs bytes 3-4
    assert out.signals["engine_torque_pct"].value.size == 2
    assert out.stats["short_frames"] == 1


@needs_shared
def test_real_truck_capture_reproduces_reference_exactly():
    frames = read_capture(REAL / "j1939_truck_1.log")
    dbcs = load_dbcs([REAL / "j1939_demo.dbc"])
    # the truck's DBC names signals its own way; their SPN attributes give the canonical names
    assert dbcs.mapping == {"engine_speed_rpm": "SPN 190 (EEC1.EngineSpeed)",
                            "vehicle_speed_kph": "SPN 84 (CCVS1.WheelBasedVehicleSpeed)"}
    out = Decoder(dbcs).decode(frames)
    lt = out.long_table().to_pandas()
    ref = pd.read_csv(REAL / "j1939_truck_1.reference.csv", dtype={"arbitration_id": str})
    ref["signal"] = ref.signal.map({"EngineSpeed": "engine_speed_rpm", "WheelBasedVehicleSpeed": "vehicle_speed_kph"})
    # frame order: the reference lists values as decoded frame by frame
    lt = lt.sort_values(["timestamp_s", "signal"], kind="stable").reset_index(drop=True)
    ref = ref.sort_values(["timestamp", "signal"], kind="stable").reset_index(drop=True)
    assert len(lt) == len(ref) == 13991
    assert (lt.signal.astype(str).to_numpy() == ref.signal.to_numpy()).all()
    assert (lt.message.astype(str).to_numpy() == ref.message.to_numpy()).all()
    assert np.array_equal(lt.value.to_numpy(), ref.value.to_numpy())
    # the same timestamps, to the printed microsecond and as parsed doubles
    assert (np.array([f"{x:.6f}" for x in lt.timestamp_s]) == np.array([f"{x:.6f}" for x in ref.timestamp])).all()
    assert np.array_equal(lt.timestamp_s.to_numpy(), ref.timestamp.to_numpy())


def test_wide_table_holds_and_keeps_gaps():
    dbcs = load_dbcs()
    eec1 = dbcs.by_name("EEC1")
    n = 300
    ts = np.arange(n) * 0.01
    ts = np.concatenate([ts[:100], ts[200:]])  # a 1 s hole
    vals = {"engine_speed_rpm": np.linspace(700, 1500, ts.size)}
    data = encode_message(eec1, vals, ts.size)
    fr = build_frames(ts, np.zeros(ts.size), ["can0"], np.full(ts.size, eec1.frame_id), np.ones(ts.size, bool),
                      np.zeros(ts.size, bool), np.zeros(ts.size, bool), np.zeros(ts.size, bool), np.full(ts.size, 8), data)
    w = Decoder(dbcs).decode(fr).wide(rate_hz=10)
    assert w.timestamp_s.iloc[0] == 0.0 and np.allclose(np.diff(w.timestamp_s), 0.1)
    # staleness: 3 periods (0.03 s) but at least 2 grid steps (0.2 s) after the last sample at 0.99 s
    gap = (w.timestamp_s > 0.99 + 0.2) & (w.timestamp_s < 1.95)
    assert w.loc[gap, "engine_speed_rpm"].isna().all()
    assert w.loc[~gap, "engine_speed_rpm"].notna().all()
    # zero-order hold: the value at t is the last sample at or before t
    k = 5
    t = w.timestamp_s.iloc[k]
    j = np.searchsorted(ts, t + 1e-12) - 1
    assert w.engine_speed_rpm.iloc[k] == pytest.approx(np.round(vals["engine_speed_rpm"][j] / 0.125) * 0.125)


def test_conflicting_dbcs_are_refused(tmp_path):
    with pytest.raises(DBCError, match="already defined"):
        load_dbcs([bundled_dbc_paths()[0], bundled_dbc_paths()[0]])
    with pytest.raises(DBCError, match="not found"):
        load_dbcs([tmp_path / "nope.dbc"])
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a dbc")
    with pytest.raises(DBCError, match="cannot load"):
        load_dbcs([bad])


def test_multiplexed_pages_decode_only_where_present():
    msg = ALL_DBCS.by_name("MUXED")
    p0 = bytes([0x30, 0x10, 0x27, 0xFE, 0, 0, 0, 0])
    p1 = bytes([0x31, 0x10, 0x27, 0xFE, 0, 0, 0, 0])
    out = Decoder(ALL_DBCS).decode(_frames_for(msg, [p0, p1, p0]))
    assert out.signals["page0_a"].value.size == 2
    assert out.signals["page1_a"].value.size == 1
    assert out.signals["common"].value.size == 3
    assert "page2_x" not in out.signals or out.signals["page2_x"].value.size == 0


def test_read_wide_on_two_cores_equals_one(tmp_path):
    import lzma

    from tcdiag.decode.pipeline import read_wide

    src = Path(__file__).resolve().parents[1] / "fixtures" / "candumps" / "wvu_suburban_overrun_braking.log.xz"
    p = tmp_path / "big.log"
    p.write_bytes(lzma.decompress(src.read_bytes()))  # 30 MB: above the size the split starts at
    for method in ("zoh", "linear"):
        w1, n1, s1 = read_wide(p, rate_hz=20.0, method=method, workers=1)
        w2, n2, s2 = read_wide(p, rate_hz=20.0, method=method, workers=2)
        assert n1 == n2 == p.read_bytes().count(b"\n") and s1["total"] == s2["total"] == 0  # every line a frame
        assert list(w2.columns) == list(w1.columns)
        np.testing.assert_array_equal(w1.timestamp_s.to_numpy(), w2.timestamp_s.to_numpy())
        for c in w1.columns:
            np.testing.assert_array_equal(w1[c].to_numpy(), w2[c].to_numpy())


def test_one_pgn_from_two_sources_and_a_signal_that_never_fits(tmp_path):
    """CCVS1 defined for source 0x00 and for source 0x21 (cantools loads such DBCs): both decode,
    each from its own source, equal to cantools' per-frame decode; a signal past the end of its
    message is warned about at load, not dropped in silence."""
    import warnings

    import cantools

    from tcdiag.capture.frames import build_frames
    from tcdiag.decode import Decoder, load_dbcs

    dbc = Path(__file__).parent / "data" / "shared_pgn.dbc"
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        dbcs = load_dbcs([dbc])
    assert any("NeverFits" in str(x.message) and "never be decoded" in str(x.message) for x in w)
    assert any("NeverFits" in x for x in dbcs.warnings)
    assert any("PastLength" in x and "only from frames longer" in x for x in dbcs.warnings)
    ref = cantools.database.load_file(str(dbc), strict=False)
    rng = np.random.default_rng(0)
    n = 600
    sa = rng.choice([0x00, 0x21, 0x17], n)  # 0x17: a source the DBC does not define for this PGN
    ids = (0x18FEF100 | sa).astype(np.uint32)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    data[:, 2] = rng.integers(0, 0xFA, n)  # speeds inside J1939's valid range (0xFA00+ is not-available/error)
    fr = build_frames(np.arange(n) * 0.01, np.zeros(n, np.int16), ["can0"], ids, np.ones(n, bool), np.zeros(n, bool),
                      np.zeros(n, bool), np.zeros(n, bool), np.full(n, 8, np.uint8), data, lines_read=n)
    dec = Decoder(dbcs).decode(fr)
    assert dec.stats["unknown_frames"] == int((sa == 0x17).sum())
    for name, src, msg in (("WheelBasedVehicleSpeed", 0x00, "CCVS1_Engine"), ("WheelBasedVehicleSpeed_Body", 0x21, "CCVS1_Body")):
        rows = np.flatnonzero(sa == src)
        want = [ref.get_message_by_name(msg).decode(bytes(data[i]), decode_choices=False)[name] for i in rows]
        s = dec.signals[name]
        np.testing.assert_allclose(s.value, want, rtol=0, atol=1e-12)
        assert set(s.source.tolist()) == {src}


def test_signal_map_renames_and_converts_units(tmp_path):
    """A proprietary DBC: a --signal-map names its signals canonically and converts mph, rad/s and
    lb-ft (a pound-force foot: 0.3048 m × 0.45359237 kg × 9.80665 m/s²)."""
    import cantools

    from tcdiag.capture.frames import build_frames
    from tcdiag.decode import Decoder, load_dbcs
    from tcdiag.errors import DBCError

    dbc = tmp_path / "prop.dbc"
    dbc.write_text('''VERSION ""
NS_ :
BS_:
BU_: ECU
BO_ 256 Drive: 8 ECU
 SG_ VehSpd : 0|16@1+ (0.01,0) [0|655] "mph" Vector__XXX
 SG_ MotSpd : 16|16@1+ (0.1,-3000) [-3000|3000] "rad/s" Vector__XXX
 SG_ Odd : 32|8@1+ (1,0) [0|255] "furlong" Vector__XXX
 SG_ MotTq : 40|16@1- (0.1,0) [-3000|3000] "lb-ft" Vector__XXX
''')
    sm = tmp_path / "map.toml"
    sm.write_text('[signals]\nvehicle_speed_kph = "VehSpd"\nmotor_speed_rpm = "Drive.MotSpd"\nmotor_torque_nm = "MotTq"\n')
    dbcs = load_dbcs([dbc], sm)
    assert dbcs.mapping["vehicle_speed_kph"].startswith("signal map (Drive.VehSpd, mph -> kph")
    ref = cantools.database.load_file(str(dbc)).get_message_by_name("Drive")
    rng = np.random.default_rng(1)
    n = 200
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    fr = build_frames(np.arange(n) * 0.01, np.zeros(n, np.int16), ["can1"], np.full(n, 256, np.uint32), np.zeros(n, bool),
                      np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.full(n, 8, np.uint8), data, lines_read=n)
    dec = Decoder(dbcs).decode(fr)
    want = [ref.decode(bytes(d)) for d in data]
    np.testing.assert_allclose(dec.signals["vehicle_speed_kph"].value, [w["VehSpd"] * 1.609344 for w in want], rtol=1e-12)
    np.testing.assert_allclose(dec.signals["motor_speed_rpm"].value, [w["MotSpd"] * 30 / np.pi for w in want], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(dec.signals["motor_torque_nm"].value, [w["MotTq"] * 0.3048 * 0.45359237 * 9.80665 for w in want],
                               rtol=1e-12, atol=1e-9)
    bad = tmp_path / "bad.toml"
    bad.write_text('[signals]\nbattery_temp_c = "Odd"\n')
    with pytest.raises(DBCError, match="cannot convert its unit 'furlong'"):
        load_dbcs([dbc], bad)
    bad.write_text('[signals]\nwarp_factor = "Odd"\n')
    with pytest.raises(DBCError, match="not a canonical signal name"):
        load_dbcs([dbc], bad)


def test_bundled_value_tables_are_raw_values_as_dbc_defines_them():
    """DBC value tables map raw values: with cantools' own choices, raw 126 of ETC2 is gear 1 (not
    "park"), raw 125 is neutral (physical 0) and raw 251 park (physical 126, as J1939 SPN 523 says)."""
    import cantools

    from tcdiag.decode import bundled_dbc_paths

    db = cantools.database.load_file(str(bundled_dbc_paths()[0]))
    m = db.get_message_by_name("ETC2")
    assert m.decode(bytes([126, 0, 0, 126, 0, 0, 0, 0]))["gear_current"] == 1
    assert str(m.decode(bytes([125, 0, 0, 125, 0, 0, 0, 0]))["gear_current"]) == "neutral"
    assert str(m.decode(bytes([251, 0, 0, 251, 0, 0, 0, 0]))["gear_selected"]) == "park"
    for msg in db.messages:  # every table's raw keys fit the signal's field
        for s in msg.signals:
            for raw in (s.choices or {}):
                assert 0 <= raw < (1 << s.length), (msg.name, s.name, raw)


def test_compiled_dbcs_cached_between_processes(tmp_path):
    """A second process loads the compiled DBCs from the cache without importing cantools, and the
    set equals a fresh compile field by field; a corrupt cache file and an edited DBC are compiled
    again; cantools' own messages are still there on demand."""
    import os
    import pickle
    import subprocess
    import sys

    env = dict(os.environ, TCDIAG_CACHE_DIR=str(tmp_path / "cache"))
    prog = ("import sys, pickle; from tcdiag.decode.dbc import load_dbcs; d = load_dbcs(sys.argv[1:] or None); "
            "sys.stdout.buffer.write(pickle.dumps((d, 'cantools' in sys.modules)))")

    def load(*paths):
        r = subprocess.run([sys.executable, "-c", prog, *map(str, paths)], env=env, capture_output=True, check=True)
        return pickle.loads(r.stdout)

    fresh, imported = load()
    assert imported and len(list((tmp_path / "cache").glob("dbc-*.pickle"))) == 1
    cached, imported = load()
    assert not imported
    assert [m.__getstate__() for m in cached.messages] == [m.__getstate__() for m in fresh.messages]
    assert (cached.files, cached.warnings, cached.mapping) == (fresh.files, fresh.warnings, fresh.mapping)
    eec1 = cached.by_name("EEC1").cantools_message
    assert eec1 is not None and eec1.frame_id == fresh.by_name("EEC1").frame_id
    next((tmp_path / "cache").glob("dbc-*.pickle")).write_bytes(b"not a pickle")
    again, imported = load()
    assert imported and [m.__getstate__() for m in again.messages] == [m.__getstate__() for m in fresh.messages]
    edited = tmp_path / "j1939_bus.dbc"
    text = bundled_dbc_paths()[0].read_text().replace("engine_speed_rpm : 24|16@1+ (0.125,0)", "engine_speed_rpm : 24|16@1+ (0.25,0)")
    assert text != bundled_dbc_paths()[0].read_text()
    edited.write_text(text)
    d, imported = load(edited)
    assert imported and next(s for s in d.by_name("EEC1").signals if s.name == "engine_speed_rpm").scale == 0.25
    d, imported = load(edited)
    assert not imported and next(s for s in d.by_name("EEC1").signals if s.name == "engine_speed_rpm").scale == 0.25


def test_signals_parquet_rows_are_each_signals_samples(tmp_path):
    """The long table (built column by column over the signals' own arrays) read back from
    signals.parquet equals the per-signal samples joined row by row with pandas: values, times,
    names, value-table labels (missing where a raw value has none), channels and J1939 sources
    (missing on the 11-bit hybrid bus)."""
    import pyarrow.parquet as pq

    from tcdiag.decode.pipeline import decode_capture
    from tcdiag.jobs.decode import write_decoded

    cap = Path(__file__).resolve().parents[1] / "tcdiag" / "data" / "samples" / "wvu_suburban_overrun_braking.log.xz"
    frames, dec, dbcs = decode_capture(cap)
    write_decoded(tmp_path, cap, frames, dec, dbcs)
    got = pq.read_table(tmp_path / "signals.parquet").to_pandas()
    parts = []
    for name, s in dec.signals.items():
        lab = [s.choices.get(int(r)) for r in s.raw] if s.choices else [None] * s.value.size
        parts.append(pd.DataFrame({
            "timestamp_s": s.timestamp_s, "signal": name, "value": s.value, "label": lab, "message": s.message,
            "channel": [dec.channels[c] for c in s.channel],
            "source": pd.array(s.source if s.source is not None else [None] * s.value.size, dtype="UInt8")}))
    want = pd.concat(parts, ignore_index=True)
    assert len(got) == len(want) > 10_000
    assert got.source.isna().any() and got.source.notna().any() and got.label.notna().any()
    for c in ("signal", "label", "message", "channel"):
        assert (got[c].astype(object).where(got[c].notna(), None).tolist() == want[c].tolist()), c
    assert np.array_equal(got.timestamp_s.to_numpy(), want.timestamp_s.to_numpy())
    assert np.array_equal(got.value.to_numpy(), want.value.to_numpy(), equal_nan=True)
    assert (pd.array(got.source, dtype="UInt8") == want.source).fillna(True).all()
    assert (got.source.isna().to_numpy() == want.source.isna().to_numpy()).all()
    assert pq.read_schema(tmp_path / "signals.parquet").field("signal").nullable is False


SAMPLE = Path(__file__).resolve().parents[1] / "tcdiag" / "data" / "samples" / "wvu_suburban_overrun_braking.log.xz"


@pytest.mark.parametrize("flush_rows", [None, 700])
def test_signals_written_during_the_decode_equal_one_write(tmp_path, monkeypatch, flush_rows):
    """`tcdiag decode` writes signals.parquet while it decodes (row groups on a thread, the schema
    and metadata at the end): the file reads back as the one written in one go from the finished
    decode — the same schema with its metadata, the same rows — also cut into many row groups."""
    import hashlib

    import pyarrow as pa
    import pyarrow.parquet as pq

    import tcdiag.jobs.decode as jd

    if flush_rows:
        monkeypatch.setattr(jd, "FLUSH_ROWS", flush_rows)
    frames, dec, dbcs, summary = jd.decode_to(tmp_path / "streamed", SAMPLE)
    jd.write_decoded(tmp_path / "one", SAMPLE, frames, dec, dbcs)
    a = pq.read_table(tmp_path / "streamed" / "signals.parquet")
    b = pq.read_table(tmp_path / "one" / "signals.parquet")
    assert a.schema.equals(b.schema, check_metadata=True)
    assert summary["rows_long"] == a.num_rows == b.num_rows > 10_000
    # the same rows, column by column, dictionaries decoded (Arrow compares whole columns at once;
    # pandas' assert_frame_equal walks 2.4 M categorical rows one by one: 100 s per case)
    for name in b.column_names:
        ca, cb = a.column(name), b.column(name)
        if pa.types.is_dictionary(cb.type):
            ca, cb = ca.cast(cb.type.value_type), cb.cast(cb.type.value_type)
        assert ca.type == cb.type and ca.null_count == cb.null_count, name
        if pa.types.is_floating(cb.type):  # NaN is a value here (Arrow's equals counts it unequal)
            assert np.array_equal(ca.to_numpy(), cb.to_numpy(), equal_nan=True), name
        else:
            assert ca.equals(cb), name
    groups = pq.ParquetFile(tmp_path / "streamed" / "signals.parquet").metadata.num_row_groups
    assert groups >= (8 if flush_rows else 1)  # one per message when the flush size is small
    md = a.schema.metadata
    assert md[b"tcdiag.capture_sha256"].decode() == hashlib.sha256(SAMPLE.read_bytes()).hexdigest()
    assert json.loads(md[b"tcdiag.stats"])["frames"] == len(frames)
    # what other readers see: the footer's key-value pairs carry the same entries
    kv = pq.read_metadata(tmp_path / "streamed" / "signals.parquet").metadata
    assert {k: v for k, v in kv.items() if k.startswith(b"tcdiag.")} == {k: v for k, v in md.items()}


def test_a_decode_that_fails_leaves_no_partial_output(tmp_path, monkeypatch):
    """A decode that fails midway (after row groups went to the writer) leaves neither a partial
    signals.parquet nor the folder it would have created, nor a writer thread."""
    import threading

    import tcdiag.decode.decoder as dd
    import tcdiag.jobs.decode as jd
    from tcdiag.outdir import RunDir

    monkeypatch.setattr(jd, "FLUSH_ROWS", 100)
    real, calls = dd.decode_message, []

    def failing(*a, **k):
        calls.append(1)
        if len(calls) == 6:
            raise RuntimeError("decoder broke on message 6")
        return real(*a, **k)

    monkeypatch.setattr(dd, "decode_message", failing)
    out = tmp_path / "new" / "out"
    with pytest.raises(RuntimeError, match="message 6"):
        with RunDir(out) as tmp:
            jd.decode_to(tmp, SAMPLE)
    assert len(calls) == 6
    assert not out.exists() and (tmp_path / "new").exists()
    calls.clear()
    with pytest.raises(RuntimeError, match="message 6"):
        jd.decode_to(tmp_path / "direct", SAMPLE)  # the writer itself removes its partial file
    assert (tmp_path / "direct").is_dir() and not list((tmp_path / "direct").iterdir())
    assert not [t for t in threading.enumerate() if t.name.startswith("signals.parquet")]


def test_a_write_that_fails_after_the_decode_stops_the_signals_writer(tmp_path, monkeypatch):
    """The decode finished, the signals writer still encoding, then the wide table fails: the
    writer's thread is stopped and its file removed before the error reaches the caller."""
    import threading

    import tcdiag.decode.decoder as dd
    import tcdiag.jobs.decode as jd

    monkeypatch.setattr(jd, "FLUSH_ROWS", 100)

    def broken(self, *a, **k):
        raise RuntimeError("wide table broke")

    monkeypatch.setattr(dd.DecodedCapture, "wide", broken)
    with pytest.raises(RuntimeError, match="wide table broke"):
        jd.decode_to(tmp_path / "out", SAMPLE)
    assert not (tmp_path / "out" / "signals.parquet").exists()
    assert not [t for t in threading.enumerate() if t.name.startswith("signals.parquet")]


def test_grouping_and_matching_by_blocks_equal_the_whole_table(monkeypatch):
    """Decoder.match and Decoder._groups work block by block: equal, for any block size, to the
    whole-table lookup and to one stable sort of the frames by message (rows of each message in
    frame order, transport frames first, the unknown ids and counts of np.unique over the unknown
    frames, error and remote frames aside, a source filter's frames counted as filtered)."""
    from tcdiag.decode import decoder as dec_mod

    dbcs = load_dbcs(None)
    rng = np.random.default_rng(7)
    known = [m.frame_id for m in dbcs.messages]
    pool = np.array(known + [0x18EC00F9, 0x18EBFF00, 0x18FEF1FE, 0x0CF00327, 0x1FFFFFF0, 0x123, 0x7FF], np.uint32)
    n = 5000
    ids = rng.choice(pool, n)
    ext = ids > 0x7FF
    err = rng.random(n) < 0.02
    rtr = ~err & (rng.random(n) < 0.02)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    fr = build_frames(np.arange(n) * 0.001, rng.integers(0, 2, n), ["can0", "can1"], ids, ext, np.zeros(n, bool), err, rtr,
                      np.full(n, 8), data)
    m = len(dbcs.messages)
    for source in (None, [0x00, 0xFE]):
        d = Decoder(dbcs, source_filter=source)
        whole = d._match(fr.arbitration_id, fr.is_extended, fr.is_error, fr.is_remote)
        keys = whole.astype(np.int8)
        order = np.argsort(keys, kind="stable")
        bounds = np.searchsorted(keys[order], np.arange(-1, m + 1).astype(np.int8))
        unk = order[bounds[0]: bounds[1]]
        unk = unk[~(err[unk] | rtr[unk])]
        filtered = 0
        if source is not None:
            uid = ids[unk]
            drop = ext[unk] & (d._lut[(uid >> 8) & 0x3FFFF] != -1) & ~np.isin(uid & 0xFF, source)
            filtered, unk = int(drop.sum()), unk[~drop]
        ref_ids, ref_counts = np.unique(ids[unk], return_counts=True)
        assert bounds[0] > 0 and unk.size > 0 and (source is None or filtered > 0)
        for block in (1, 7, 1 << 16):
            monkeypatch.setattr(dec_mod, "MATCH_BLOCK", block)
            monkeypatch.setattr(dec_mod, "GROUP_BLOCK", block)
            np.testing.assert_array_equal(d.match(fr), whole)
            rows, u, c, n_unk, filt = d._groups(fr, keys)
            np.testing.assert_array_equal(rows[0], order[: bounds[0]])
            for k in range(m):
                np.testing.assert_array_equal(rows[k + 1], order[bounds[k + 1]: bounds[k + 2]])
            np.testing.assert_array_equal(u, ref_ids)
            np.testing.assert_array_equal(c, ref_counts)
            assert n_unk == (bounds[1] - bounds[0], unk.size) and filt == filtered
