"""Synthetic captures: a time trace of canonical signals becomes CAN frames through the DBCs.

Each message is sent at its DBC cycle time with jitter; signals take the trace's value at the send
time (linear interpolation, then the DBC's quantization by the encoder); rolling counters count;
optional sensor noise, rare dropped frames and J1939 not-available values. Seeded, reproducible.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..capture.frames import Frames, build_frames
from ..decode.dbc import DBCSet, load_dbcs
from ..decode.vectorized import encode_message

DEFAULT_CHANNELS = {"j1939_bus.dbc": "can0", "enova_hybrid.dbc": "can1"}


def frames_from_trace(trace: pd.DataFrame, dbcs: DBCSet | None = None, seed: int = 0, jitter_ms: float = 0.3,
                      drop_rate: float = 0.0, na_rate: float = 0.0, noise: dict | None = None,
                      channels: dict | None = None, t0: float = 0.0) -> Frames:
    """Frames for every DBC message whose signals the trace carries.

    Parameters
    ----------
    trace : DataFrame
        ``time_s`` plus columns named by canonical signal (physical units of the DBC).
    seed : int
        Seed of every random choice (jitter, drops, noise, N/A).
    jitter_ms : float
        Standard deviation of the send-time jitter.
    drop_rate : float
        Probability that a frame is lost.
    na_rate : float
        Probability that a J1939 frame carries not-available codes in all its signals.
    noise : dict
        Signal name -> standard deviation of additive Gaussian sensor noise (physical units).
    t0 : float
        Absolute time of trace time 0 (epoch seconds), so captures carry real timestamps.
    """
    dbcs = dbcs or load_dbcs()
    channels = channels or DEFAULT_CHANNELS
    main_rng = np.random.default_rng(seed)
    # transport-protocol messages (longer than 8 bytes) draw from their own stream, so adding one to
    # the DBCs leaves every other frame of a seeded capture as it was
    tp_rng = np.random.default_rng([seed, 1939])
    noise = noise or {}
    t = trace["time_s"].to_numpy(float)
    parts = []
    chan_names = sorted(set(channels.get(m.db_name, "can0") for m in dbcs.messages))
    for msg in dbcs.messages:
        names = [s.name for s in msg.signals]
        have = [n for n in names if n in trace.columns]
        if not have or not msg.cycle_time_ms:
            continue
        rng = tp_rng if msg.length > 8 else main_rng
        per = msg.cycle_time_ms / 1000.0
        # a per-message phase so messages do not all fall on the same instant
        phase = rng.uniform(0, per)
        ts = np.arange(t[0] + phase, t[-1], per)
        ts = ts + rng.normal(0.0, jitter_ms / 1000.0, ts.size)
        ts = np.clip(ts, t[0], t[-1])
        if drop_rate > 0:
            ts = ts[rng.random(ts.size) >= drop_rate]
        n = ts.size
        vals = {}
        for name in have:
            v = np.interp(ts, t, trace[name].to_numpy(float))
            if name in noise:
                v = v + rng.normal(0.0, noise[name], n)
            vals[name] = v
        for s in msg.signals:
            if s.name.endswith("_counter") and s.name not in vals:
                vals[s.name] = np.arange(n) % (2 ** s.length)
        data = encode_message(msg, vals, n)
        if msg.j1939 and na_rate > 0:
            na = rng.random(n) < na_rate
            data[na] = 0xFF
        code = chan_names.index(channels.get(msg.db_name, "can0"))
        if msg.length > 8:
            if not msg.j1939:
                continue  # a classic-CAN capture carries no longer frames; CAN FD is not synthesized
            parts.append(_bam_parts(msg, data, ts + t0, code, chan_names))
            continue
        ids = np.full(n, msg.frame_id, np.uint32)
        parts.append(build_frames(ts + t0, np.full(n, code), chan_names, ids, np.full(n, msg.is_extended), np.zeros(n, bool),
                                  np.zeros(n, bool), np.zeros(n, bool), np.full(n, msg.length), data))
    fr = Frames.concat([p for p in parts if p is not None])
    order = np.argsort(fr.timestamp_s, kind="stable")
    out = fr.take(order)
    out.channels = chan_names
    return out


def _bam_parts(msg, data, ts, code, chan_names) -> Frames | None:
    """A J1939 message longer than 8 bytes as a real ECU sends it: a BAM transport session per
    send time (TP.CM, then TP.DT packets 50 ms apart; tcdiag.decode.transport.bam_frames)."""
    from ..decode.transport import bam_frames

    sa = msg.frame_id & 0xFF
    # bits no signal covers are sent as 1s, as a J1939 ECU does (not available / reserved)
    cov = np.zeros(msg.length * 8, bool)
    for sig in msg.signals:
        if sig.big_endian:
            b0, b1 = sig.byte_span
            cov[8 * b0: 8 * (b1 + 1)] = True
        else:
            cov[sig.start: sig.start + sig.length] = True
    data = data[:, : msg.length] | np.packbits(~cov, bitorder="little")[None, :]
    t_all, id_all, d_all = [], [], []
    for k in range(ts.size):
        t, ids, d = bam_frames(bytes(data[k, : msg.length]), msg.pgn, sa, float(ts[k]))
        t_all.append(t)
        id_all.append(ids)
        d_all.append(d)
    if not t_all:
        return None
    t, ids, d = np.concatenate(t_all), np.concatenate(id_all), np.concatenate(d_all)
    n = t.size
    return build_frames(t, np.full(n, code), chan_names, ids, np.ones(n, bool), np.zeros(n, bool), np.zeros(n, bool),
                        np.zeros(n, bool), np.full(n, 8), d)
