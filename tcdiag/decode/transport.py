"""J1939 transport protocol (SAE J1939-21): messages longer than 8 bytes, reassembled from a capture.

A J1939 ECU sends a parameter group of 9 to 1785 bytes as a transport session: a connection
management frame (TP.CM, PGN 60416 = 0xEC00) announces it, data transfer frames (TP.DT, PGN 60160 =
0xEB00) carry it seven bytes at a time.

* TP.CM: byte 0 the control byte — 32 BAM (broadcast announce: to everyone, DA 0xFF, no handshake),
  16 RTS (request to send: to one destination), 17 CTS (clear to send, from the receiver), 19
  end-of-message acknowledgement, 255 abort; bytes 1-2 the message size (little-endian), byte 3 the
  number of packets, bytes 5-7 the PGN carried (little-endian, 24 bits).
* TP.DT: byte 0 the sequence number (1 to the number of packets), bytes 1-7 the data; the last
  packet's unused bytes are 0xFF.
* The session is the sender's source address and the destination (its TP frames' PDU-specific
  byte); a sender has at most one session per destination at a time. J1939-21's T1: a receiver
  gives up 750 ms after the last packet.

:func:`reassemble` does this for a whole capture: only the TP frames are looked at (a few per
second against thousands of others), one pass per announcement. A session becomes one message,
timed at its last packet, with the identifier the PGN would have as a single frame (priority 6,
the sender's source address; a PDU1 PGN takes the destination address), so the DBC lookup that
decodes single frames decodes it. Sessions that never complete (a lost packet, an abort, a new
announcement first, the T1 timeout) are counted, never guessed at.
"""

from __future__ import annotations

import numpy as np

from ..capture.frames import Frames

TP_CM = 0xEC00
TP_DT = 0xEB00
BAM, RTS, CTS, EOMA, ABORT = 32, 16, 17, 19, 255
T1_S = 0.75  # J1939-21: a receiver's time-out after the last packet of a session


def tp_kind(frames: Frames, idx=None) -> np.ndarray:
    """Per frame (of ``idx``, default all): 1 for TP.CM, 2 for TP.DT, 0 otherwise. J1939-21 transport
    frames are classic 8-byte data frames with a 29-bit id: a shorter or CAN FD one is no packet."""
    sl = slice(None) if idx is None else idx
    ids = frames.arbitration_id[sl]
    pf = (ids >> 16) & 0xFF
    dp = (ids >> 24) & 0x3  # EDP, DP: both 0 for the transport PGNs
    ok = (frames.is_extended[sl] & ~frames.is_error[sl] & ~frames.is_remote[sl] & ~frames.is_fd[sl] & (dp == 0)
          & (frames.dlc[sl] >= 8))
    return np.where(ok & (pf == 0xEC), 1, np.where(ok & (pf == 0xEB), 2, 0)).astype(np.int8)


def _key(frames: Frames, ix: np.ndarray, reverse: bool = False) -> np.ndarray:
    """A TP frame's session key: channel, sender (source address), destination (PDU-specific byte);
    ``reverse``: the key of the session it answers (a CTS, acknowledgement or abort from the receiver)."""
    ids = frames.arbitration_id[ix].astype(np.int64)
    sa, da = ids & 0xFF, (ids >> 8) & 0xFF
    if reverse:
        sa, da = da, sa
    return (frames.channel[ix].astype(np.int64) << 16) | (sa << 8) | da


def reassemble(frames: Frames, idx_cm: np.ndarray, idx_dt: np.ndarray, wanted: dict | None = None):
    """Messages carried by transport sessions. ``idx_cm``/``idx_dt``: indices of the TP.CM and
    TP.DT frames (file order); ``wanted``: {PGN: bytes} to keep (sessions of other PGNs are
    counted, not assembled). Returns (Frames of the messages, width = the longest, report).

    Whole columns, no loop over sessions (an hour of EC1 from two ECUs is 720 of them): each
    packet finds its session by a search on (session key, file position), the session's end is the
    sender's next announcement or an abort from either end, T1 and the sequence numbers are checked
    per packet, and the last copy of each sequence number is placed at its offset."""
    rep = {"sessions": 0, "complete": 0, "incomplete": 0, "aborted": 0, "other_pgns": 0, "orphan_packets": 0}
    empty = _frames(frames, [], [], [], [], [])
    idx_cm = np.asarray(idx_cm, np.int64)
    idx_dt = np.asarray(idx_dt, np.int64)
    ctrl = frames.data[idx_cm, 0]
    st = idx_cm[(ctrl == BAM) | (ctrl == RTS)]
    ab = idx_cm[ctrl == ABORT]
    if st.size == 0:
        rep["orphan_packets"] = int(idx_dt.size)
        return empty, rep
    N = np.int64(len(frames) + 1)
    keys = [_key(frames, st), _key(frames, idx_dt), _key(frames, ab), _key(frames, ab, reverse=True)]
    uniq, inv = np.unique(np.concatenate(keys), return_inverse=True)
    cuts = np.cumsum([k.size for k in keys])[:-1]
    kid_s, kid_d, kid_a, kid_ar = np.split(inv.astype(np.int64), cuts)
    # announcements sorted by (session key, position)
    cs = kid_s * N + st
    o = np.argsort(cs, kind="stable")
    st, cs, kid_s = st[o], cs[o], kid_s[o]
    n_s = st.size
    rep["sessions"] = int(n_s)
    end = np.full(n_s, N, np.int64)
    same = kid_s[1:] == kid_s[:-1]
    end[:-1][same] = st[1:][same]  # the sender's next announcement to the same destination
    ab_end = np.full(n_s, N, np.int64)
    for kid in (kid_a, kid_ar):  # the first abort after the announcement, from the sender or the receiver
        if kid.size:
            ca = np.sort(kid * N + ab)
            j = np.searchsorted(ca, cs, side="right")
            jj = np.minimum(j, ca.size - 1)
            hit = (j < ca.size) & (ca[jj] // N == kid_s)
            ab_end = np.where(hit, np.minimum(ab_end, ca[jj] % N), ab_end)
    aborted = ab_end < end  # (unless T1 ended it before the abort came: below)
    end = np.minimum(end, ab_end)
    d = frames.data[st]
    size = d[:, 1].astype(np.int64) | (d[:, 2].astype(np.int64) << 8)
    npk = d[:, 3].astype(np.int64)
    pgn = d[:, 5].astype(np.int64) | (d[:, 6].astype(np.int64) << 8) | ((d[:, 7].astype(np.int64) & 0x3) << 16)
    want = np.isin(pgn, np.fromiter(wanted, np.int64)) if wanted is not None else np.ones(n_s, bool)
    rep["other_pgns"] = int((~want).sum())
    # each packet's session: the last announcement with its key before it, if the session has not ended
    cd = kid_d * N + idx_dt
    od = np.argsort(cd, kind="stable")
    dt, cd = idx_dt[od], cd[od]
    j = np.searchsorted(cs, cd, side="right") - 1
    jj = np.maximum(j, 0)
    inside = (j >= 0) & (kid_s[jj] == kid_d[od]) & (dt < end[jj])
    dt, j = dt[inside], j[inside]
    # J1939-21 T1: a packet more than 750 ms after the one before it (the first: after the
    # announcement) ends the session there
    t = frames.timestamp_s[dt]
    first = np.ones(dt.size, bool)
    first[1:] = j[1:] != j[:-1]
    prev = np.empty_like(t)
    prev[1:] = t[:-1]
    prev[first] = frames.timestamp_s[st[j[first]]]
    late = (t - prev) > T1_S
    died = np.full(n_s, N, np.int64)
    np.minimum.at(died, j[late], dt[late])
    aborted &= ab_end < died  # a session T1 had ended was not aborted by a later abort
    c = np.cumsum(late)
    base = np.maximum.accumulate(np.where(first, np.arange(dt.size), 0))  # each packet's session's first packet
    seen_late = (c - (c[base] - late[base])) > 0
    dt, j = dt[~seen_late], j[~seen_late]
    rep["orphan_packets"] = int(idx_dt.size - dt.size)
    # sequence numbers within 1..packets, the last copy of each; a session is complete with all of them
    seq = frames.data[dt, 0].astype(np.int64)
    ok = (seq >= 1) & (seq <= npk[j]) & want[j]
    dt, j, seq = dt[ok], j[ok], seq[ok]
    g = j * 256 + seq
    og = np.argsort(g, kind="stable")  # positions stay in file order within a (session, sequence) group
    g_s = g[og]
    last = np.ones(og.size, bool)
    last[:-1] = g_s[1:] != g_s[:-1]
    pick = og[last]
    dt, j, seq = dt[pick], j[pick], seq[pick]
    have = np.bincount(j, minlength=n_s)
    sane = (size >= 9) & (size <= 1785) & (npk == (size + 6) // 7)
    complete = want & sane & (have == npk)
    rep["complete"] = int(complete.sum())
    failed = want & ~complete
    rep["aborted"] = int((failed & aborted).sum())
    rep["incomplete"] = int((failed & ~aborted).sum())
    if not complete.any():
        return empty, rep
    sel = complete[j]
    dt, j, seq = dt[sel], j[sel], seq[sel]
    sess = np.flatnonzero(complete)
    row = np.searchsorted(sess, j)  # the message row of each packet
    width = int(npk[sess].max()) * 7
    buf = np.zeros((sess.size, width), np.uint8)
    cols = (seq - 1)[:, None] * 7 + np.arange(7)
    buf[row[:, None], cols] = frames.data[dt, 1:8]
    t_end = np.full(sess.size, -np.inf)
    np.maximum.at(t_end, row, frames.timestamp_s[dt])
    keep = size[sess]
    if wanted is not None:
        keep = np.minimum(keep, np.array([wanted[int(x)] for x in pgn[sess]], np.int64))
    sa = (frames.arbitration_id[st[sess]] & 0xFF).astype(np.int64)
    da = ((frames.arbitration_id[st[sess]] >> 8) & 0xFF).astype(np.int64)
    p = pgn[sess]
    pgn_id = np.where(((p >> 8) & 0xFF) < 240, (p & 0x3FF00) | da, p)  # a PDU1 PGN carries its destination
    ids = (6 << 26) | (pgn_id << 8) | sa
    data = [buf[i, : keep[i]] for i in range(sess.size)]
    return _frames(frames, t_end.tolist(), frames.channel[st[sess]].tolist(), ids.tolist(), keep.tolist(), data), rep


def _frames(src: Frames, t, ch, ids, lens, data) -> Frames:
    n = len(t)
    width = max(lens) if lens else 8
    buf = np.zeros((n, width), np.uint8)
    for i, d in enumerate(data):
        buf[i, : d.size] = d
    order = np.argsort(np.asarray(t, float), kind="stable")
    lens_a = np.minimum(np.asarray(lens, np.int64), 255).astype(np.uint8) if n else np.zeros(0, np.uint8)
    return Frames(np.asarray(t, float)[order], np.asarray(ch, np.int16)[order], list(src.channels),
                  np.asarray(ids, np.uint32)[order], np.ones(n, bool), np.zeros(n, bool), np.zeros(n, bool),
                  np.zeros(n, bool), lens_a[order], buf[order])


def bam_frames(payload: bytes, pgn: int, sa: int, t0: float, gap_s: float = 0.05, priority: int = 7):
    """The frames a J1939 ECU sends to broadcast ``payload`` (> 8 bytes) with BAM: (times, ids,
    8-byte data rows). TP.CM first, then the TP.DT packets ``gap_s`` apart (J1939-21 asks 50-200 ms),
    the last padded with 0xFF."""
    size = len(payload)
    npk = (size + 6) // 7
    cm = bytes([BAM, size & 0xFF, size >> 8, npk, 0xFF, pgn & 0xFF, (pgn >> 8) & 0xFF, (pgn >> 16) & 0xFF])
    rows = [cm]
    padded = payload + b"\xff" * (npk * 7 - size)
    for k in range(npk):
        rows.append(bytes([k + 1]) + padded[7 * k: 7 * k + 7])
    ids = [(priority << 26) | (TP_CM << 8) | (0xFF << 8) | sa] + [(priority << 26) | (TP_DT << 8) | (0xFF << 8) | sa] * npk
    times = t0 + gap_s * np.arange(npk + 1)
    return times, np.asarray(ids, np.uint32), np.frombuffer(b"".join(rows), np.uint8).reshape(npk + 1, 8)


# parameter groups often carried by transport sessions, for reports (the DBCs name their own)
KNOWN_PGNS = {0xFECA: "DM1", 0xFECB: "DM2", 0xFEDA: "SOFT", 0xFEE3: "EC1", 0xFEEB: "CI", 0xFEEC: "VI", 0xFDC5: "ECUID"}
DM1 = 0xFECA


def active_dtcs(payloads) -> list:
    """Active diagnostic trouble codes from DM1 payloads (SAE J1939-73): after the two lamp-status
    bytes, four bytes per DTC — SPN (19 bits: byte 1, byte 2, top 3 bits of byte 3), FMI (low 5
    bits of byte 3), occurrence count (low 7 bits of byte 4; its top bit the SPN conversion method,
    0 in current editions). "No DTC" (SPN 0 / FMI 0, or all 1s) is left out. ``payloads``:
    (source address, time, bytes) per DM1. Returns one dict per (source, SPN, FMI): first and last
    time seen, messages carrying it, the last occurrence count."""
    seen: dict = {}
    for sa, t, b in payloads:
        for k in range(2, len(b) - 3, 4):
            d = b[k: k + 4]
            spn = d[0] | (d[1] << 8) | ((d[2] >> 5) << 16)
            fmi = d[2] & 0x1F
            if (spn == 0 and fmi == 0) or spn == 0x7FFFF:
                continue
            e = seen.setdefault((sa, spn, fmi), {"source": sa, "spn": spn, "fmi": fmi, "first_s": t, "last_s": t,
                                                 "messages": 0, "occurrences": None})
            e["last_s"] = max(e["last_s"], t)
            e["first_s"] = min(e["first_s"], t)
            e["messages"] += 1
            oc = d[3] & 0x7F
            e["occurrences"] = None if oc == 0x7F else oc
    return sorted(seen.values(), key=lambda e: (e["source"], e["spn"], e["fmi"]))
