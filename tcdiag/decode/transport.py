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


def tp_kind(frames: Frames) -> np.ndarray:
    """Per frame: 1 for TP.CM, 2 for TP.DT, 0 otherwise (29-bit J1939 ids, data frames only)."""
    pf = (frames.arbitration_id >> 16) & 0xFF
    dp = (frames.arbitration_id >> 24) & 0x3  # EDP, DP: both 0 for the transport PGNs
    ok = frames.is_extended & ~frames.is_error & ~frames.is_remote & (dp == 0) & (frames.dlc >= 8)
    return np.where(ok & (pf == 0xEC), 1, np.where(ok & (pf == 0xEB), 2, 0)).astype(np.int8)


def reassemble(frames: Frames, idx_cm: np.ndarray, idx_dt: np.ndarray, wanted: dict | None = None):
    """Messages carried by transport sessions. ``idx_cm``/``idx_dt``: indices of the TP.CM and
    TP.DT frames (file order); ``wanted``: {PGN: bytes} to keep (sessions of other PGNs are
    counted, not assembled). Returns (Frames of the messages, width = the longest, report)."""
    rep = {"sessions": 0, "complete": 0, "incomplete": 0, "aborted": 0, "other_pgns": 0, "orphan_packets": 0}
    out_t, out_ch, out_id, out_len, out_data = [], [], [], [], []
    if idx_cm.size == 0:
        rep["orphan_packets"] = int(idx_dt.size)
        return _frames(frames, out_t, out_ch, out_id, out_len, out_data), rep
    ids = frames.arbitration_id
    # a session's key: channel, sender, destination (the PDU-specific byte of its TP frames)
    key = (frames.channel.astype(np.int64) << 16) | ((ids & 0xFF).astype(np.int64) << 8) | ((ids >> 8) & 0xFF).astype(np.int64)
    cm = idx_cm
    ctrl = frames.data[cm, 0]
    # a CTS or end-of-message acknowledgement comes from the receiver: its key is the session's
    # reversed (receiver -> sender), so it neither starts nor ends the sender's session
    starts = cm[(ctrl == BAM) | (ctrl == RTS)]
    aborts = cm[ctrl == ABORT]
    dt_key = key[idx_dt]
    used = np.zeros(idx_dt.size, bool)
    order_dt = np.argsort(dt_key, kind="stable")  # per key, in file order
    sk = dt_key[order_dt]
    for i, a in enumerate(starts):
        rep["sessions"] += 1
        k = key[a]
        d = frames.data[a]
        size = int(d[1]) | (int(d[2]) << 8)
        npk = int(d[3])
        pgn = int(d[5]) | (int(d[6]) << 8) | ((int(d[7]) & 0x3) << 16)
        # the session ends at the sender's next announcement to the same destination, or at an
        # abort from either end
        later = starts[i + 1:]
        nxt_start = later[key[later] == k][:1]
        rev = (k & ~0xFFFF) | ((k & 0xFF) << 8) | ((k >> 8) & 0xFF)
        ab = aborts[(aborts > a) & ((key[aborts] == k) | (key[aborts] == rev))][:1]
        end = int(min(np.concatenate([nxt_start, ab]))) if (nxt_start.size or ab.size) else None
        aborted = bool(ab.size and end == int(ab[0]))
        lo, hi = np.searchsorted(sk, k), np.searchsorted(sk, k, side="right")
        cand = order_dt[lo:hi]
        pos = idx_dt[cand]
        sel = pos > a
        if end is not None:
            sel &= pos < end
        cand, pos = cand[sel], pos[sel]
        # J1939-21 T1: no packet more than 750 ms after the one before (the first after the announcement)
        if pos.size:
            tt = frames.timestamp_s[np.concatenate([[a], pos])]
            late = np.flatnonzero(np.diff(tt) > T1_S)
            if late.size:
                cand, pos = cand[: late[0]], pos[: late[0]]
        used[cand] = True
        if wanted is not None and pgn not in wanted:
            rep["other_pgns"] += 1
            continue
        if not (9 <= size <= 1785) or npk != (size + 6) // 7:
            rep["incomplete"] += 1  # an announcement that contradicts itself
            continue
        seq = frames.data[pos, 0].astype(np.int64)
        ok = (seq >= 1) & (seq <= npk)
        pos, seq = pos[ok], seq[ok]
        # a packet sent again (an RTS/CTS receiver asks for it once more): its last copy counts
        last = np.full(npk + 1, -1, np.int64)
        last[seq] = pos  # fancy assignment keeps the last of repeated indices
        if (last[1:] < 0).any():
            rep["aborted" if aborted else "incomplete"] += 1
            continue
        payload = frames.data[last[1:], 1:8].reshape(-1)[:size]
        keep = min(size, wanted[pgn]) if wanted is not None else size
        rep["complete"] += 1
        out_t.append(float(frames.timestamp_s[last[1:]].max()))
        out_ch.append(int(frames.channel[a]))
        sa = int(ids[a] & 0xFF)
        da = int((ids[a] >> 8) & 0xFF)
        pf = (pgn >> 8) & 0xFF
        pgn_id = (pgn & 0x3FF00) | da if pf < 240 else pgn
        out_id.append((6 << 26) | (pgn_id << 8) | sa)
        out_len.append(keep)
        out_data.append(payload[:keep])
    rep["orphan_packets"] = int((~used).sum())
    return _frames(frames, out_t, out_ch, out_id, out_len, out_data), rep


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
