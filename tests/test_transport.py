"""J1939 transport protocol: messages longer than 8 bytes reassembled from TP.CM/TP.DT frames.

The frames are written out by hand from SAE J1939-21's layout (not by tcdiag's own sender), the
payloads checked against cantools' decode of the bytes, and every way a session fails — a lost
packet, an abort, a new announcement first, the 750 ms T1 time-out, packets without an
announcement — is counted and yields no sample.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tcdiag.capture import read_capture
from tcdiag.decode import Decoder, load_dbcs
from tcdiag.decode.transport import bam_frames


def _ec1_payload(ref_nm: int) -> bytes:
    """EC1 (PGN 65251) as J1939-71 lays it out: 40 bytes, the reference torque (SPN 544, 1 N·m/bit)
    little-endian in bytes 20-21 (1-based), every field this test does not fill 0xFF."""
    b = bytearray(b"\xff" * 40)
    b[19], b[20] = ref_nm & 0xFF, ref_nm >> 8
    return bytes(b)


def _bam_lines(t0: float, payload: bytes, pgn: int = 0xFEE3, sa: int = 0x00, drop=(), gap=0.05, prio=7):
    size, npk = len(payload), (len(payload) + 6) // 7
    cm = bytes([32, size & 0xFF, size >> 8, npk, 0xFF, pgn & 0xFF, (pgn >> 8) & 0xFF, pgn >> 16])
    lines = [f"({t0:.6f}) can0 {(prio << 26) | 0xECFF00 | sa:08X}#{cm.hex().upper()}"]
    pad = payload + b"\xff" * (7 * npk - size)
    for k in range(npk):
        if k + 1 in drop:
            continue
        dt = bytes([k + 1]) + pad[7 * k: 7 * k + 7]
        lines.append(f"({t0 + gap * (k + 1):.6f}) can0 {(prio << 26) | 0xEBFF00 | sa:08X}#{dt.hex().upper()}")
    return lines


def _decode(tmp_path, lines, name="tp.log"):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return Decoder(load_dbcs()).decode(read_capture(p))


def test_bam_sessions_decode_to_the_reference_torque_cantools_reads(tmp_path):
    import cantools

    dbcs = load_dbcs()
    cm = dbcs.by_name("EC1").cantools_message
    want = {r: cm.decode(_ec1_payload(r), decode_choices=False)["engine_reference_torque_nm"] for r in (1100, 1835)}
    assert want == {1100: 1100, 1835: 1835}
    eec1 = "(%.6f) can0 0CF00400#F07D7DC012000000"
    lines = _bam_lines(10.0, _ec1_payload(1100)) + [eec1 % 10.02] + _bam_lines(15.0, _ec1_payload(1835))
    lines.sort(key=lambda s: float(s[1:s.index(")")]))
    out = _decode(tmp_path, lines)
    s = out.signals["engine_reference_torque_nm"]
    assert s.value.tolist() == [1100.0, 1835.0]
    assert s.timestamp_s.tolist() == pytest.approx([10.30, 15.30])  # timed at the last packet
    assert "engine_speed_rpm" in out.signals  # single frames around the sessions decode as before
    tp = out.stats["transport"]
    assert tp == {"sessions": 2, "complete": 2, "incomplete": 0, "aborted": 0, "other_pgns": 0, "orphan_packets": 0, "frames": 14,
                  "malformed_frames": 0}
    assert out.stats["unknown_frames"] == 0 and out.stats["decoded_frames"] == 1
    assert isinstance(cantools.__version__, str)


def test_sessions_that_fail_are_counted_and_give_no_sample(tmp_path):
    good = _bam_lines(1.0, _ec1_payload(900))
    lost = _bam_lines(6.0, _ec1_payload(901), drop={4})  # one packet lost on the bus
    late = _bam_lines(11.0, _ec1_payload(902), gap=0.8)  # packets 800 ms apart: past J1939-21's T1 (750 ms)
    cut = _bam_lines(16.0, _ec1_payload(903))[:3] + _bam_lines(16.5, _ec1_payload(904))  # re-announced first
    abort = _bam_lines(21.0, _ec1_payload(905))[:2] + ["(21.070000) can0 1CECFF00#FF01FFFFFFE3FE00"]
    abort += [ln.replace("(21.", "(21.1") for ln in _bam_lines(21.0, _ec1_payload(905))[2:]]  # after the abort
    orphan = ["(30.000000) can0 1CEBFF00#01FFFFFFFFFFFFFF"]
    short = _bam_lines(26.0, _ec1_payload(906))
    short[3] = short[3][: short[3].index("#") + 9]  # packet 3 cut to 4 bytes: not a packet, the session incomplete
    other = _bam_lines(31.0, bytes(range(20)), pgn=0xFECA, sa=0x03)  # DM1 from the transmission: not in the DBCs
    lines = good + lost + late + cut + abort + short + orphan + other
    lines.sort(key=lambda s: float(s[1:s.index(")")]))
    out = _decode(tmp_path, lines)
    assert out.signals["engine_reference_torque_nm"].value.tolist() == [900.0, 904.0]
    tp = out.stats["transport"]
    assert tp["sessions"] == 8 and tp["complete"] == 2 and tp["other_pgns"] == 1
    assert tp["incomplete"] == 4 and tp["aborted"] == 1 and tp["malformed_frames"] == 1
    # the orphan, the 5 packets after the abort and the 6 late ones past T1 belong to no session
    assert tp["orphan_packets"] == 1 + 5 + 6
    assert tp["frames"] == len(lines) and out.stats["unknown_frames"] == 0


def test_rts_cts_session_with_a_packet_sent_again(tmp_path):
    """Connection mode: RTS from the engine to the transmission (0x03), CTS and end-of-message
    acknowledgement back; packet 3 is sent twice (the receiver asked again): its last copy counts."""
    pay = _ec1_payload(1250)
    size, npk = len(pay), 6
    rts = bytes([16, size, 0, npk, 3, 0xE3, 0xFE, 0x00])
    lines = [f"(1.000000) can0 1CEC0300#{rts.hex().upper()}",
             "(1.010000) can0 1CEC0003#1106" + "01FFFFE3FE00"]
    pad = pay + b"\xff" * (7 * npk - size)
    t = 1.02
    for k in [1, 2, 3, 3, 4, 5, 6]:
        d = bytearray([k]) + pad[7 * (k - 1): 7 * k]
        if k == 3 and t < 1.045:
            d[6] ^= 0x55  # the first copy, corrupted: asked for again
        lines.append(f"({t:.6f}) can0 1CEB0300#{bytes(d).hex().upper()}")
        t += 0.01
    lines.append(f"({t:.6f}) can0 1CEC0003#13280006FFE3FE00")
    out = _decode(tmp_path, lines)
    assert out.signals["engine_reference_torque_nm"].value.tolist() == [1250.0]
    assert out.signals["engine_reference_torque_nm"].source.tolist() == [0x00]
    assert out.stats["transport"]["complete"] == 1 and out.stats["transport"]["orphan_packets"] == 0


def test_the_synth_sends_ec1_as_an_ecu_does():
    """tcdiag's own sender (used by the synthetic captures) writes the frames these tests write by hand."""
    t, ids, d = bam_frames(_ec1_payload(1100), 0xFEE3, 0x00, 10.0)
    hand = _bam_lines(10.0, _ec1_payload(1100))
    got = [f"({a:.6f}) can0 {int(i):08X}#{bytes(row).hex().upper()}" for a, i, row in zip(t, ids, d)]
    assert got == hand
    assert np.all(np.diff(t) == pytest.approx(0.05))


def test_engine_torque_takes_the_engines_own_reference_torque(tmp_path):
    """A bus whose engine has another reference torque than the vehicle preset (880 N·m against
    1100; the percent torques it sends are of 880): with EC1 on the bus the analysis's engine
    braking is that of the same bus with the preset's engine, whose percent torques differ; with
    EC1 taken out of the capture the preset's 1100 N·m scales every logged engine torque by 1.25."""
    from pathlib import Path

    from tcdiag.analysis.analyze import analyze_capture
    from tcdiag.synth.capture import synth_capture
    from tcdiag.vehicle.params import load_vehicle

    eb = {}
    for name, ref in (("preset", None), ("880", 880.0)):
        veh = load_vehicle(None) if ref is None else load_vehicle(None).replace("engine", reference_torque_nm=ref)
        synth_capture("udds_hdv", tmp_path / f"{name}.log", effects=("engine_braking",), vehicle=veh)
        a, _, _ = analyze_capture(tmp_path / f"{name}.log")
        eb[name] = a.ledger["engine_braking_wh"]
        assert a.capabilities["engine_reference_torque"] == f"EC1 (SPN 544): {ref or 1100:.0f} N·m"
    lines = Path(tmp_path / "880.log").read_text().splitlines(keepends=True)
    kept = [ln for ln in lines if " 1CECFF00#" not in ln and " 1CEBFF00#" not in ln]
    assert len(lines) - len(kept) > 100
    (tmp_path / "880_no_ec1.log").write_text("".join(kept))
    a, _, _ = analyze_capture(tmp_path / "880_no_ec1.log")
    assert a.capabilities["engine_reference_torque"].startswith("vehicle preset")
    assert eb["880"] == pytest.approx(eb["preset"], rel=0.01)
    assert abs(a.ledger["engine_braking_wh"] / eb["preset"] - 1) > 0.08


def _reference_receiver(frames, wanted):
    """An independent reassembly, written as a J1939-21 receiver runs: frames one by one in file
    order, one state per (channel, sender, destination); a session is judged when it ends (the
    sender's next announcement, an abort from either end, a packet past T1, the end of the capture)."""
    from tcdiag.decode.transport import ABORT, BAM, RTS, T1_S

    rep = dict(sessions=0, complete=0, incomplete=0, aborted=0, other_pgns=0, orphan_packets=0)
    msgs, live, dead = [], {}, set()

    def judge(k, how):
        s = live.pop(k)
        if not s["want"]:
            return
        ok = 9 <= s["size"] <= 1785 and s["npk"] == (s["size"] + 6) // 7 and len(s["pk"]) == s["npk"]
        if ok:
            rep["complete"] += 1
            body = b"".join(s["pk"][q][0] for q in range(1, s["npk"] + 1))[: min(s["size"], wanted[s["pgn"]])]
            msgs.append((max(v[1] for v in s["pk"].values()), s["pgn"], s["sa"], body))
        else:
            rep["aborted" if how == "abort" else "incomplete"] += 1

    for i in range(len(frames)):
        fid = int(frames.arbitration_id[i])
        pf, sa, da = (fid >> 16) & 0xFF, fid & 0xFF, (fid >> 8) & 0xFF
        ch, d, t = int(frames.channel[i]), bytes(frames.data[i]), float(frames.timestamp_s[i])
        k = (ch, sa, da)
        if pf == 0xEC:
            if d[0] in (BAM, RTS):
                if k in live:
                    judge(k, "next")
                dead.discard(k)
                rep["sessions"] += 1
                pgn = d[5] | (d[6] << 8) | ((d[7] & 3) << 16)
                want = pgn in wanted
                rep["other_pgns"] += not want
                live[k] = dict(size=d[1] | (d[2] << 8), npk=d[3], pgn=pgn, sa=sa, want=want, pk={}, last=t)
            elif d[0] == ABORT:
                for kk in (k, (ch, da, sa)):
                    if kk in live:
                        judge(kk, "abort")
                        dead.add(kk)
        elif pf == 0xEB:
            if k not in live or k in dead:
                rep["orphan_packets"] += 1
                continue
            s = live[k]
            if t - s["last"] > T1_S:
                judge(k, "timeout")
                dead.add(k)
                rep["orphan_packets"] += 1
                continue
            s["last"] = t
            if 1 <= d[0] <= s["npk"]:
                s["pk"][d[0]] = (d[1:8], t)
    for k in list(live):
        judge(k, "end")
    return sorted(msgs), rep


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1))
def test_reassembly_equals_a_frame_by_frame_receiver(seed):
    """Random interleaved sessions — BAM from three senders, RTS/CTS to the transmission, a PGN the
    DBCs lack, lost and repeated packets, aborts, pauses past T1 — give what a receiver reading
    the frames one by one gives: the same messages (bytes, times, ids) and the same counts."""
    from tcdiag.capture.frames import build_frames
    from tcdiag.decode.transport import reassemble, tp_kind

    rng = np.random.default_rng(seed)
    rows = []  # (t, id, data)
    t = 0.0
    for _ in range(int(rng.integers(3, 12))):
        sa = int(rng.choice([0x00, 0x03, 0x10]))
        rts = rng.random() < 0.3
        da = 0x03 if rts else 0xFF
        pgn = 0xFEE3 if rng.random() < 0.8 else 0xFECA
        size = 40 if pgn == 0xFEE3 else int(rng.integers(9, 30))
        pay = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        npk = (size + 6) // 7 if rng.random() < 0.95 else 3  # now and then an announcement that contradicts itself
        t += float(rng.uniform(0.0, 0.3))
        rows.append((t, (7 << 26) | 0xEC0000 | (da << 8) | sa, bytes([16 if rts else 32, size, 0, npk, 0xFF, pgn & 0xFF, pgn >> 8, 0])))
        tt = t
        for q in range(1, (size + 6) // 7 + 1):
            tt += float(rng.choice([0.05, 0.05, 0.05, 0.2, 0.8]))
            if rng.random() < 0.08:
                continue  # lost
            body = (pay + b"\xff" * 7)[7 * (q - 1): 7 * q]
            for _ in range(2 if rng.random() < 0.1 else 1):  # sent again
                rows.append((tt, (7 << 26) | 0xEB0000 | (da << 8) | sa, bytes([q]) + body))
        if rng.random() < 0.1:
            rows.append((tt - 0.01, (7 << 26) | 0xEC0000 | (sa << 8) | da, bytes([255, 1, 0xFF, 0xFF, 0xFF, 0xE3, 0xFE, 0])))
        if rng.random() < 0.05:
            rows.append((tt + 0.01, (7 << 26) | 0xEB0000 | (0xFF << 8) | 0x21, bytes([1]) + b"\xff" * 7))  # orphan
        t = tt if rng.random() < 0.5 else t  # sessions of different senders overlap
    rows.sort(key=lambda r: r[0])
    n = len(rows)
    fr = build_frames([r[0] for r in rows], np.zeros(n), ["can0"], [r[1] for r in rows], np.ones(n, bool), np.zeros(n, bool),
                      np.zeros(n, bool), np.zeros(n, bool), np.full(n, 8), np.frombuffer(b"".join(r[2] for r in rows), np.uint8).reshape(n, 8))
    wanted = {0xFEE3: 40}
    k = tp_kind(fr)
    got, rep = reassemble(fr, np.flatnonzero(k == 1), np.flatnonzero(k == 2), wanted)
    want_msgs, want_rep = _reference_receiver(fr, wanted)
    assert rep == want_rep
    mine = sorted((float(got.timestamp_s[i]), (int(got.arbitration_id[i]) >> 8) & 0x3FFFF, int(got.arbitration_id[i]) & 0xFF,
                   bytes(got.data[i, : got.dlc[i]])) for i in range(len(got)))
    assert mine == want_msgs


REAL = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared" / "real"


def _needs_real():
    from conftest import needs_shared

    return needs_shared(not (REAL / "j1939_truck_1.log").exists(), reason=f"the real truck capture is not at {REAL / 'j1939_truck_1.log'} (the shared data beside the checkout)")


@_needs_real()
def test_the_real_trucks_engine_sends_its_reference_torque():
    """The real truck capture carries 152 BAM sessions from its engine (SA 0x00): 25 of EC1 (39
    bytes: the older J1939-71 length) and 127 DM1. All are complete, the messages are those the
    frame-by-frame receiver assembles, and the reference torque (bytes 20-21) reads 2386 N·m in
    each — by the bundled DBC and by cantools on the same bytes."""
    from tcdiag.decode.transport import reassemble, tp_kind

    fr = read_capture(REAL / "j1939_truck_1.log")
    out = Decoder(load_dbcs()).decode(fr)
    tp = out.stats["transport"]
    assert tp == {"sessions": 152, "complete": 25, "incomplete": 0, "aborted": 0, "other_pgns": 127,
                  "orphan_packets": 0, "frames": 152 + 531, "malformed_frames": 0}
    ref = out.signals["engine_reference_torque_nm"]
    assert ref.value.size == 25 and set(ref.value.tolist()) == {2386.0} and set(ref.source.tolist()) == {0}
    k = tp_kind(fr)
    got, _ = reassemble(fr, np.flatnonzero(k == 1), np.flatnonzero(k == 2), None)
    want_msgs, want_rep = _reference_receiver(fr, {0xFEE3: 40, 0xFECA: 1785})
    assert want_rep["complete"] == 152
    mine = sorted((float(got.timestamp_s[i]), (int(got.arbitration_id[i]) >> 8) & 0x3FFFF, int(got.arbitration_id[i]) & 0xFF,
                   bytes(got.data[i, : got.dlc[i]])) for i in range(len(got)))
    assert mine == want_msgs
    cm = load_dbcs().by_name("EC1").cantools_message
    ec1 = [m for m in mine if m[1] == 0xFEE3]
    assert len(ec1) == 25 and all(len(m[3]) == 39 for m in ec1)
    assert {cm.decode(m[3] + b"\xff", decode_choices=False)["engine_reference_torque_nm"] for m in ec1} == {2386}


def test_info_lists_dm1_trouble_codes_from_single_frames_and_sessions(tmp_path):
    """DM1 (SAE J1939-73) as an engine sends it: one DTC fits a single frame, more go by BAM.
    Bytes written by hand from the layout: SPN 3216 / FMI 20 / 2 occurrences is 90 0C 14 02
    (SPN low byte, middle byte, top 3 bits with the FMI, count); SPN 524287 is "no DTC"."""
    from tcdiag.jobs.decode import capture_info

    single = "(1.000000) can0 18FECA00#0400900C1402FFFF"  # lamps 04 00, SPN 3216 FMI 20 x2
    three = bytes.fromhex("0400" "900C1402" "61020901" "D4030919" "FFFFFFFF")  # +SPN 609/9 x1, SPN 980/9 x25
    lines = [single] + _bam_lines(2.0, three, pgn=0xFECA) + ["(3.000000) can0 18FECA03#0000000000000000"]  # no DTC
    p = tmp_path / "dm1.log"
    p.write_text("\n".join(lines) + "\n")
    info = capture_info(p)
    got = {(d["source"], d["spn"], d["fmi"]): (d["occurrences"], d["messages"]) for d in info["active_dtcs"]}
    assert got == {(0, 3216, 20): (2, 2), (0, 609, 9): (1, 1), (0, 980, 9): (25, 1)}
    assert info["transport"]["messages"] == {"DM1": 1}
    assert info["transport"]["sessions"] == info["transport"]["complete"] == 1


@_needs_real()
def test_the_real_trucks_trouble_codes():
    """What the real truck's engine reports in its 127 DM1 sessions (SAE J1939-73 layout: SPN 609
    is controller #2, 980 the engine PTO enable switch, 3216 the aftertreatment intake NOx; FMI 9
    an abnormal update rate, 12 a bad device, 20 data drifted high)."""
    from tcdiag.jobs.decode import capture_info

    info = capture_info(REAL / "j1939_truck_1.log")
    assert {(d["spn"], d["fmi"]) for d in info["active_dtcs"]} == {(609, 9), (609, 12), (980, 9), (3216, 20)}
    assert info["transport"]["messages"] == {"DM1": 127, "EC1": 25}
