"""Units and the unit-like rules of the decode: every conversion of tcdiag.units from its definition
and through a round trip, road grade in percent, net engine torque's sign with and without EEC3,
and the J1939 PDU1/PDU2 boundary wherever an identifier is taken apart or put together (the PGN of
an id, the decoder's lookup, the id of a message reassembled from a transport session).

The references are the definitions (international inch and pound agreement of 1959, the US gallon
of 231 cubic inches, the CGPM's standard gravity, J1939-21's identifier layout), never tcdiag's own
constants.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcdiag import units as U

INCH_M = 0.0254                 # exact, by the 1959 agreement
MILE_M = 5280 * 12 * INCH_M     # statute mile: 5280 ft of 12 in
HOUR_S = 3600.0
GALLON_M3 = 231 * INCH_M ** 3   # US liquid gallon: 231 cubic inches
FOOT_M = 12 * INCH_M
POUND_KG = 0.45359237           # exact, by the 1959 agreement


def test_conversions_from_their_definitions():
    assert U.MILE_M == pytest.approx(MILE_M, rel=1e-15)
    assert U.KM_PER_MILE == pytest.approx(MILE_M / 1000.0, rel=1e-15)
    assert U.MPH == pytest.approx(MILE_M / HOUR_S, rel=1e-15)
    assert U.KPH == pytest.approx(1000.0 / HOUR_S, rel=1e-15)
    assert U.RPM == pytest.approx(2 * math.pi / 60.0, rel=1e-15)
    assert U.RAD_S_TO_RPM == pytest.approx(60.0 / (2 * math.pi), rel=1e-15)
    assert U.G == 9.80665  # standard gravity, exact by definition (3rd CGPM, 1901)
    assert U.J_PER_WH == 3600.0
    assert U.L_PER_GAL == pytest.approx(GALLON_M3 * 1000.0, rel=1e-15)
    assert U.M_S_TO_KPH == pytest.approx(HOUR_S / 1000.0, rel=1e-15)
    assert U.S_PER_H == HOUR_S
    assert U.WH_PER_KWH == 1000.0 and U.W_PER_KW == 1000.0
    # pound-force foot: a pound mass under standard gravity at one foot (NIST SP 811: 1.355818 N·m)
    assert U.NM_PER_LBFT == pytest.approx(FOOT_M * POUND_KG * 9.80665, rel=1e-15)
    assert U.NM_PER_LBFT == pytest.approx(1.355818, rel=1e-6)
    assert U.rpm_to_rad_s(60.0) == pytest.approx(2 * math.pi, rel=1e-15)  # one turn per second
    assert U.rad_s_to_rpm(2 * math.pi) == pytest.approx(60.0, rel=1e-15)
    np.testing.assert_allclose(U.rpm_to_rad_s(np.array([0.0, 700.0, 1800.0])), np.array([0.0, 700.0, 1800.0]) * 2 * math.pi / 60.0, rtol=1e-15)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e5, 1e5, allow_nan=False))
def test_every_conversion_round_trips(x):
    assert x * U.RPM * U.RAD_S_TO_RPM == pytest.approx(x, rel=1e-12, abs=1e-12)  # rpm -> rad/s -> rpm
    assert x * U.MPH / U.KPH / U.KM_PER_MILE == pytest.approx(x, rel=1e-12, abs=1e-12)  # mph -> m/s -> km/h -> mph
    assert x * U.KM_PER_MILE * 1000.0 / U.MILE_M == pytest.approx(x, rel=1e-12, abs=1e-12)  # mi -> km -> m -> mi
    assert x * U.L_PER_GAL / U.L_PER_GAL == pytest.approx(x, rel=1e-12, abs=1e-12)
    assert U.rad_s_to_rpm(U.rpm_to_rad_s(x)) == pytest.approx(x, rel=1e-12, abs=1e-12)  # rpm -> rad/s -> rpm
    assert U.rpm_to_rad_s(x) == pytest.approx(x * U.RPM, rel=1e-15, abs=1e-300)  # the helper and the constant agree
    assert x * U.KPH * U.M_S_TO_KPH == pytest.approx(x, rel=1e-12, abs=1e-12)  # km/h -> m/s -> km/h
    assert x * U.S_PER_H / HOUR_S == pytest.approx(x, rel=1e-12, abs=1e-12)  # h -> s -> h
    assert x * U.J_PER_WH / HOUR_S == pytest.approx(x, rel=1e-12, abs=1e-12)  # Wh -> J (W·s) -> Wh
    assert x * U.WH_PER_KWH / U.WH_PER_KWH == pytest.approx(x, rel=1e-12, abs=1e-12)  # kWh -> Wh -> kWh
    assert x * U.W_PER_KW / U.W_PER_KW == pytest.approx(x, rel=1e-12, abs=1e-12)  # kW -> W -> kW
    assert x * U.NM_PER_LBFT / FOOT_M / POUND_KG / 9.80665 == pytest.approx(x, rel=1e-12, abs=1e-12)  # lbf·ft -> N·m -> lbf·ft
    assert U.wh(np.full(4, x), 900.0) == pytest.approx(x, rel=1e-12, abs=1e-12)  # 4 x 900 s = 1 h of x W


@pytest.mark.parametrize("energy", ["units.wh", "trace.energy_wh"])
def test_energy_counts_a_missing_sample_as_zero_not_as_nan(energy):
    from tcdiag import trace

    f = U.wh if energy == "units.wh" else trace.energy_wh
    p = np.array([1000.0, np.nan, 1000.0, 2000.0])
    assert f(p, 1.8) == pytest.approx((1000 + 1000 + 2000) * 1.8 / 3600.0)
    assert f(p, np.array([1.0, 5.0, 2.0, 0.5])) == pytest.approx((1000 + 2000 + 1000) / 3600.0)
    assert f(np.full(4, 250.0), 900.0) == pytest.approx(250.0)  # 4 x 900 s = 1 h of 250 W


# -- road grade: percent (rise over run), not degrees ---------------------------------------------
@pytest.mark.parametrize("logged", [False, True])
@pytest.mark.parametrize("grade_pct", [-6.0, 2.5, 8.0])
def test_road_grade_is_percent_rise_over_run(grade_pct, logged):
    """A bus at a steady 8 m/s for 60 s on a grade of g % (the vehicle's own, or logged per step):
    the grade force is m·G·sin θ with tan θ = g/100, so sin θ = g/√(100² + g²) and cos θ =
    100/√(100² + g²) (a grade read as degrees gives sin(g°): 7 % off at 8 %)."""
    from tcdiag.vehicle.model import simulate_trace
    from tcdiag.vehicle.params import load_vehicle

    veh = load_vehicle()
    t = np.arange(0.0, 60.0 + 1e-9, 0.1)
    if logged:
        r = simulate_trace(t, np.full(t.size, 8.0), vehicle=veh, grade_pct=np.full(t.size - 1, grade_pct))
    else:
        veh = dataclasses.replace(veh, body=dataclasses.replace(veh.body, grade_pct=grade_pct))
        r = simulate_trace(t, np.full(t.size, 8.0), vehicle=veh)
    b = veh.body
    dist_m = 8.0 * 60.0
    hyp = math.hypot(100.0, grade_pct)
    assert r.ledger["sinks"]["grade_wh"] == pytest.approx(b.mass_kg * 9.80665 * grade_pct / hyp * dist_m / HOUR_S, rel=1e-9)
    assert r.ledger["sinks"]["rolling_wh"] == pytest.approx(b.mass_kg * 9.80665 * b.crr * 100.0 / hyp * dist_m / HOUR_S, rel=1e-9)


@pytest.mark.parametrize("grade_pct", [-10.0, 10.0])
def test_a_logged_grade_is_the_vehicles_grade_even_where_the_bus_falls_behind(grade_pct):
    """A launch the powertrain cannot follow (3 m/s² to 20 m/s) on a 10 % grade up or down: the
    same grade given as the vehicle's constant or logged per step gives the same run, also where
    the bus accelerates at its limit and catches up (the tracking computes the road force again)."""
    from tcdiag.vehicle.model import simulate_trace
    from tcdiag.vehicle.params import load_vehicle

    veh = load_vehicle()
    t = np.arange(0.0, 40.0 + 1e-9, 0.1)
    v = np.minimum(t * 3.0, 20.0)
    logged = simulate_trace(t, v, vehicle=veh, grade_pct=np.full(t.size - 1, grade_pct))
    const = simulate_trace(t, v, vehicle=dataclasses.replace(veh, body=dataclasses.replace(veh.body, grade_pct=grade_pct)))
    behind = logged.trace.vehicle_speed_kph.to_numpy() < logged.trace.cycle_speed_kph.to_numpy() - 1.0
    assert behind.sum() > 20  # the case is the one it is meant to be
    np.testing.assert_allclose(logged.trace.vehicle_speed_kph, const.trace.vehicle_speed_kph, rtol=1e-12, atol=1e-9)
    assert logged.ledger["sinks"]["grade_wh"] == pytest.approx(const.ledger["sinks"]["grade_wh"], rel=1e-12)


# -- net engine torque: indicated minus friction, with and without EEC3 ----------------------------
def _veh():
    from tcdiag.vehicle.params import load_vehicle

    return load_vehicle()


def test_net_engine_torque_without_eec3_is_indicated_minus_the_presets_friction():
    from tcdiag.analysis.analyze import engine_net_torque

    veh = _veh()
    e = veh.engine
    pct = np.array([0.0, 0.0, 10.0, 50.0, 100.0])
    rpm = np.array([700.0, 2000.0, 1000.0, 1500.0, 2000.0])
    notes = []
    got, src = engine_net_torque({"engine_torque_pct": pct, "engine_speed_rpm": rpm}, veh, notes)
    want = pct / 100.0 * e.reference_torque_nm - (e.friction_a_nm + e.friction_b_nm_per_rpm * rpm)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert e.friction_a_nm > 0 and e.friction_b_nm_per_rpm > 0
    assert np.all(got[:2] < 0)  # nothing indicated: the engine is dragged, its net torque negative
    assert np.all(np.diff(got[:2]) < 0)  # and more so the faster it turns
    assert "preset" in src and any("EEC3" in n for n in notes)


def test_net_engine_torque_with_eec3_is_indicated_minus_the_logged_friction():
    from tcdiag.analysis.analyze import engine_net_torque, friction_line_nm

    veh = _veh()
    pct = np.array([0.0, 10.0, 50.0, 100.0])
    fric = np.array([6.0, 7.0, np.nan, 12.0])  # a friction sample missing: the preset's line stands in there
    got, src = engine_net_torque({"engine_torque_pct": pct, "engine_friction_torque_pct": fric,
                                  "engine_speed_rpm": np.full(4, 1200.0)}, veh, [])
    want = (pct - np.array([6.0, 7.0, 0.0, 12.0])) / 100.0 * veh.engine.reference_torque_nm
    want[2] -= friction_line_nm(veh, 1200.0)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert got[0] < 0 and "EEC3" in src


# -- the PDU1/PDU2 boundary -------------------------------------------------------------------------
def _id(prio, edp, dp, pf, ps, sa):
    """A 29-bit J1939 identifier from its fields (J1939-21: P 3, EDP 1, DP 1, PF 8, PS 8, SA 8 bits)."""
    return (prio << 26) | (edp << 25) | (dp << 24) | (pf << 16) | (ps << 8) | sa


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 7), st.integers(0, 1), st.integers(0, 1), st.integers(0, 255), st.integers(0, 255), st.integers(0, 255))
def test_pgn_of_an_identifier(prio, edp, dp, pf, ps, sa):
    """PF < 240: PDU1, the PS byte is a destination address and not part of the PGN; PF >= 240:
    PDU2, the PS byte is the group extension and part of it."""
    from tcdiag.decode.dbc import j1939_pgn

    want = (edp << 17) | (dp << 16) | (pf << 8) | (ps if pf >= 240 else 0)
    assert j1939_pgn(_id(prio, edp, dp, pf, ps, sa)) == want


def test_pgn_at_the_boundary_for_every_destination():
    from tcdiag.decode.dbc import j1939_pgn

    for ps in range(256):
        assert j1939_pgn(_id(6, 0, 0, 239, ps, 0x17)) == 0xEF00
        assert j1939_pgn(_id(6, 0, 0, 240, ps, 0x17)) == 0xF000 | ps


BOUNDARY_PGNS = [0x0100, 0xEE00, 0xEF00, 0xF000, 0xF001, 0xF0FE, 0xF100, 0xFEF1, 0x1EF00, 0x1F001]

HEAD = '''VERSION ""
NS_ :
BS_:
BU_: ECU
'''
TAIL = '''BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG";
BA_DEF_ "ProtocolType" STRING ;
BA_DEF_DEF_ "VFrameFormat" "J1939PG";
BA_DEF_DEF_ "ProtocolType" "";
BA_ "ProtocolType" "J1939";
'''


def _dbc(tmp_path, pgns, length=8, sources=None):
    """A J1939 DBC with one message per PGN (an 8-bit signal in its last byte), of ``length``
    bytes; with ``sources``, one message per PGN and source address (signal ``s_<PGN>_<SA>``)."""
    body, attrs = [], []
    for p in pgns:
        for sa in sources or (None,):
            fid = (6 << 26) | (p << 8) | (sa or 0) | 0x80000000
            name = f"{p:05X}" if sa is None else f"{p:05X}_{sa:02X}"
            body.append(f"BO_ {fid} m_{name}: {length} ECU\n SG_ s_{name} : {8 * (length - 1)}|8@1+ (1,0) [0|255] \"\" Vector__XXX\n")
            attrs.append(f'BA_ "VFrameFormat" BO_ {fid} 3;\n')
    f = tmp_path / f"pdu{length}{'-by-source' if sources else ''}.dbc"
    f.write_text(HEAD + "\n" + "\n".join(body) + "\n" + TAIL + "".join(attrs))
    return f


@pytest.mark.parametrize("per_source", [False, True])
def test_the_decoder_matches_pdu1_by_pgn_for_any_destination_and_pdu2_by_group_extension(tmp_path, per_source):
    """One message per PGN either side of the boundary (or, ``per_source``, one per PGN and source
    address: the decoder's by-source lookup); frames sent to several destinations (PDU1) or with
    their group extension (PDU2), from two sources: each decodes as its own message."""
    from tcdiag.capture import read_capture
    from tcdiag.decode import Decoder, load_dbcs

    lines, want = [], {}
    t = 1.0
    for k, p in enumerate(BOUNDARY_PGNS):
        pf = (p >> 8) & 0xFF
        dests = [0x00, 0x21, 0xFF] if pf < 240 else [p & 0xFF]
        for da in dests:
            for sa in (0x00, 0x3D):
                val = (k * 16 + da + sa) % 250
                fid = _id(6, (p >> 17) & 1, (p >> 16) & 1, pf, da, sa)
                lines.append(f"({t:.6f}) can0 {fid:08X}#FFFFFFFFFFFFFF{val:02X}")
                want.setdefault(f"s_{p:05X}" + (f"_{sa:02X}" if per_source else ""), []).append(float(val))
                t += 0.01
    cap = tmp_path / "pdu.log"
    cap.write_text("\n".join(lines) + "\n")
    dbc = _dbc(tmp_path, BOUNDARY_PGNS, sources=(0x00, 0x3D) if per_source else None)
    out = Decoder(load_dbcs([dbc])).decode(read_capture(cap))
    assert out.stats["unknown_frames"] == 0
    got = {k: out.signals[k].value.tolist() for k in want if k in out.signals}
    assert got == want


def _session_lines(t0, pgn, payload, sa, da):
    """A transport session written from J1939-21: BAM to all (da 0xFF) or RTS to one destination,
    then the TP.DT packets (a receiver's CTS is not needed to read a capture)."""
    size, npk = len(payload), (len(payload) + 6) // 7
    ctrl = 32 if da == 0xFF else 16
    cm = bytes([ctrl, size & 0xFF, size >> 8, npk, 0xFF if ctrl == 32 else npk, pgn & 0xFF, (pgn >> 8) & 0xFF, pgn >> 16])
    out = [f"({t0:.6f}) can0 {_id(7, 0, 0, 0xEC, da, sa):08X}#{cm.hex().upper()}"]
    pad = payload + b"\xff" * (7 * npk - size)
    for k in range(npk):
        out.append(f"({t0 + 0.01 * (k + 1):.6f}) can0 {_id(7, 0, 0, 0xEB, da, sa):08X}#{bytes([k + 1]).hex()}{pad[7 * k: 7 * k + 7].hex()}")
    return out


@pytest.mark.parametrize("ps", [0x05, 0xFE])
def test_a_reassembled_message_gets_the_identifier_of_its_pgn(tmp_path, ps):
    """Every PF but the transport's own (0xEB, 0xEC): a PDU1 PGN sent to destination 0x21 (RTS) or
    to all (BAM), a PDU2 PGN with its group extension (BAM); the message reassembled from the
    session has the identifier a single frame of that PGN would have — priority 6, the sender's
    address, for PDU1 the destination in the PS byte — and that identifier's PGN is the PGN sent."""
    from tcdiag.capture import read_capture
    from tcdiag.decode.dbc import j1939_pgn
    from tcdiag.decode.transport import reassemble, tp_kind

    lines, sent = [], []
    t = 1.0
    for pf in range(256):
        if pf in (0xEB, 0xEC):
            continue
        for dp in (0, 1):
            pgn = (dp << 16) | (pf << 8) | (ps if pf >= 240 else 0)
            da = (0x21 if pf % 2 else 0xFF) if pf < 240 else 0xFF
            sa = pf % 200
            lines += _session_lines(t, pgn, bytes(range(10)), sa, da)
            sent.append((pgn, _id(6, 0, dp, pf, da if pf < 240 else ps, sa)))
            t += 0.2
    cap = tmp_path / "tp.log"
    cap.write_text("\n".join(lines) + "\n")
    fr = read_capture(cap)
    kind = tp_kind(fr)
    msgs, rep = reassemble(fr, np.flatnonzero(kind == 1), np.flatnonzero(kind == 2), {p: 10 for p, _ in sent})
    assert rep["complete"] == len(sent)
    ids = [int(i) for i in msgs.arbitration_id]
    assert ids == [i for _, i in sent]
    assert [j1939_pgn(i) for i in ids] == [p for p, _ in sent]


def test_reassembled_messages_either_side_of_the_boundary_decode_as_their_own(tmp_path):
    from tcdiag.capture import read_capture
    from tcdiag.decode import Decoder, load_dbcs

    pgns = [0xEF00, 0xF000, 0xF001, 0xF0FE]
    lines, want = [], {}
    for k, p in enumerate(pgns):
        pay = bytes([0xFF] * 15 + [10 + k])
        da = 0x21 if p == 0xEF00 else 0xFF
        lines += _session_lines(1.0 + k, p, pay, 0x00, da)
        want[f"s_{p:05X}"] = [float(10 + k)]
    cap = tmp_path / "tp.log"
    cap.write_text("\n".join(lines) + "\n")
    out = Decoder(load_dbcs([_dbc(tmp_path, pgns, length=16)])).decode(read_capture(cap))
    assert {k: out.signals[k].value.tolist() for k in want if k in out.signals} == want
