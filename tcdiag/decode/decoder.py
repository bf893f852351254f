"""Frames -> signals: message matching (exact ids, J1939 by PGN), decoding, long and wide tables."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pyarrow as pa

from ..capture.frames import Frames
from .dbc import DBCSet, load_dbcs
from .vectorized import decode_message, decode_message_fallback


@dataclass
class SignalSeries:
    name: str
    message: str
    timestamp_s: np.ndarray
    value: np.ndarray  # NaN where not available
    raw: np.ndarray | None  # raw fields, kept for signals with a value table
    channel: np.ndarray  # int16 codes into DecodedCapture.channels
    source: np.ndarray | None  # J1939 source address per sample, None for non-J1939
    choices: dict | None
    unit: str = ""
    period_s: float | None = None  # the message's DBC cycle time, when it has one


@dataclass
class DecodedCapture:
    signals: dict  # name -> SignalSeries
    channels: list
    stats: dict = field(default_factory=dict)

    def names(self) -> list[str]:
        return list(self.signals)

    def long_table(self) -> pa.Table:
        """Tidy long form: timestamp_s, signal, value, label, message, channel, source."""
        names = list(self.signals)
        if not names:
            return pa.table({"timestamp_s": pa.array([], pa.float64()), "signal": pa.array([], pa.string()),
                             "value": pa.array([], pa.float64()), "label": pa.array([], pa.string()),
                             "message": pa.array([], pa.string()), "channel": pa.array([], pa.string()),
                             "source": pa.array([], pa.uint8())})
        ts = np.concatenate([self.signals[n].timestamp_s for n in names])
        val = np.concatenate([self.signals[n].value for n in names])
        counts = np.array([self.signals[n].timestamp_s.size for n in names])
        sig_codes = np.repeat(np.arange(len(names), dtype=np.int32), counts)
        msgs = sorted({self.signals[n].message for n in names})
        msg_codes = np.repeat(np.array([msgs.index(self.signals[n].message) for n in names], dtype=np.int32), counts)
        chan = np.concatenate([self.signals[n].channel for n in names]).astype(np.int32)
        src = np.concatenate([self.signals[n].source if self.signals[n].source is not None
                              else np.full(self.signals[n].timestamp_s.size, 255, np.uint8) for n in names])
        src_valid = np.concatenate([np.full(self.signals[n].timestamp_s.size, self.signals[n].source is not None) for n in names])
        # labels for signals with value tables
        labels: list = []
        label_index: dict = {}
        label_codes = np.full(ts.size, -1, dtype=np.int32)
        pos = 0
        for n in names:
            s = self.signals[n]
            k = s.timestamp_s.size
            if s.choices:
                keys = np.array(sorted(s.choices), dtype=np.int64)
                codes_of = []
                for x in keys:  # per value-table entry, not per sample
                    lab = s.choices[int(x)]
                    if lab not in label_index:
                        label_index[lab] = len(labels)
                        labels.append(lab)
                    codes_of.append(label_index[lab])
                codes_of = np.asarray(codes_of, dtype=np.int32)
                r = s.raw.astype(np.int64)
                j = np.searchsorted(keys, r)
                jj = np.minimum(j, keys.size - 1)
                hit = keys[jj] == r
                label_codes[pos:pos + k] = np.where(hit, codes_of[jj], -1)
            pos += k
        label_arr = pa.DictionaryArray.from_arrays(pa.array(label_codes, mask=label_codes < 0), pa.array(labels, pa.string()))
        return pa.table({
            "timestamp_s": ts,
            "signal": pa.DictionaryArray.from_arrays(pa.array(sig_codes), pa.array(names, pa.string())),
            "value": pa.array(val, mask=np.isnan(val)),
            "label": label_arr,
            "message": pa.DictionaryArray.from_arrays(pa.array(msg_codes), pa.array(msgs, pa.string())),
            "channel": pa.DictionaryArray.from_arrays(pa.array(chan), pa.array(self.channels, pa.string())),
            "source": pa.array(src, mask=~src_valid),
        })

    def wide(self, rate_hz: float = 10.0, staleness_s: float | None = None, signals=None,
             t_start: float | None = None, t_end: float | None = None, method: str = "zoh") -> pd.DataFrame:
        """One column per signal on a fixed-rate grid, gaps kept as gaps.

        ``method="zoh"`` (zero-order hold): a grid point takes the latest sample at or before it,
        unless that sample is older than the staleness limit (default: three of the signal's median
        periods, at least two grid steps), or was itself not available: then it is NaN.
        ``method="linear"``: signals without a value table are interpolated between the samples that
        bracket the grid point when those lie within the staleness limit of each other (signals
        sent by different ECUs then line up in time instead of lagging by up to a period); signals
        with a value table are held as with zoh.
        """
        names = [n for n in (signals or self.signals) if n in self.signals]
        if not names:
            return pd.DataFrame({"timestamp_s": np.zeros(0)})
        t0 = min(self.signals[n].timestamp_s[0] for n in names if self.signals[n].timestamp_s.size) if t_start is None else t_start
        t1 = max(self.signals[n].timestamp_s[-1] for n in names if self.signals[n].timestamp_s.size) if t_end is None else t_end
        dt = 1.0 / rate_hz
        k0 = np.ceil(t0 * rate_hz - 1e-9)
        k1 = np.floor(t1 * rate_hz + 1e-9)
        grid = np.arange(k0, k1 + 1) / rate_hz
        cols = {"timestamp_s": grid}
        for n in names:
            s = self.signals[n]
            if s.timestamp_s.size == 0:
                cols[n] = np.full(grid.size, np.nan)
                continue
            if staleness_s is None:
                # the signal's period: its DBC cycle time, else the median of (at most) its first
                # 4096 intervals (the DBC's makes the grid independent of where a window starts)
                if s.period_s:
                    per = s.period_s
                else:
                    per = float(np.median(np.diff(s.timestamp_s[:4097]))) if s.timestamp_s.size > 1 else dt
                stale = max(3.0 * per, 2.0 * dt)
            else:
                stale = staleness_s
            i = np.searchsorted(s.timestamp_s, grid, side="right") - 1
            ok = i >= 0
            ii = np.maximum(i, 0)
            ok &= (grid - s.timestamp_s[ii]) <= stale
            held = np.where(ok, s.value[ii], np.nan)
            if method == "linear" and not s.choices and s.timestamp_s.size > 1:
                j = np.minimum(ii + 1, s.timestamp_s.size - 1)
                ta, tb = s.timestamp_s[ii], s.timestamp_s[j]
                span = tb - ta
                with np.errstate(divide="ignore", invalid="ignore"):
                    f = np.where(span > 0, (grid - ta) / span, 0.0)
                lin = s.value[ii] + f * (s.value[j] - s.value[ii])
                use = ok & (span > 0) & (span <= stale) & (f >= 0) & (f <= 1)
                held = np.where(use, lin, held)
            cols[n] = held
        return pd.DataFrame(cols)


class Decoder:
    """Decode frames with a set of DBCs.

    Parameters
    ----------
    dbcs : DBCSet or list of paths, optional
        Default: the bundled ``j1939_bus.dbc`` and ``enova_hybrid.dbc``.
    source_filter : int or iterable of int, optional
        Keep only J1939 frames from these source addresses.
    """

    def __init__(self, dbcs=None, source_filter=None):
        self.dbcs = dbcs if isinstance(dbcs, DBCSet) else load_dbcs(dbcs)
        if source_filter is not None and not np.iterable(source_filter):
            source_filter = [source_filter]
        self.source_filter = None if source_filter is None else np.asarray(list(source_filter), dtype=np.uint32)
        msgs = self.dbcs.messages
        if len(msgs) > 32000:
            raise ValueError("more than 32000 messages in the DBCs")
        self._std_lut = np.full(2048, -1, dtype=np.int16)
        ext = []
        self._pgn_lut = None
        for i, m in enumerate(msgs):
            if m.j1939:
                if self._pgn_lut is None:
                    self._pgn_lut = np.full(1 << 18, -1, dtype=np.int16)
                self._pgn_lut[m.pgn] = i
            elif m.is_extended:
                ext.append((m.frame_id, i))
            else:
                self._std_lut[m.frame_id & 0x7FF] = i
        ext.sort()
        self._ext_keys = np.array([k for k, _ in ext], dtype=np.uint32)
        self._ext_idx = np.array([i for _, i in ext], dtype=np.int16)

    def match(self, frames: Frames) -> np.ndarray:
        """Index of the DBC message of every frame (-1: unknown id, error or remote frame).

        Lookup tables instead of searches: 11-bit ids index a 2048-entry table, J1939 PGNs an
        18-bit table; only non-J1939 extended ids (rare) are searched.
        """
        n = len(frames)
        out = np.full(n, -1, dtype=np.int16)
        ids = frames.arbitration_id
        usable = ~frames.is_error & ~frames.is_remote
        ext = frames.is_extended
        std = usable & ~ext
        if std.any():
            j = np.flatnonzero(std)
            out[j] = self._std_lut[ids[j] & 0x7FF]
        ext_u = usable & ext
        if ext_u.any():
            j = np.flatnonzero(ext_u)
            e = ids[j]
            if self._ext_keys.size:
                k = np.searchsorted(self._ext_keys, e)
                kk = np.minimum(k, self._ext_keys.size - 1)
                hit = self._ext_keys[kk] == e
                out[j[hit]] = self._ext_idx[kk[hit]]
                j, e = j[~hit], e[~hit]
            if self._pgn_lut is not None and j.size:
                pf = (e >> 16) & 0xFF
                pgn = np.where(pf < 240, (e >> 8) & 0x3FF00, (e >> 8) & 0x3FFFF)
                m = self._pgn_lut[pgn]
                if self.source_filter is not None:
                    m = np.where(np.isin(e & 0xFF, self.source_filter), m, -1)
                out[j] = m
        return out

    def decode(self, frames: Frames) -> DecodedCapture:
        midx = self.match(frames)
        signals = {}
        per_msg = {}
        short = 0
        na = {}
        order = np.argsort(midx, kind="stable")  # int16 keys: numpy's stable sort is a radix sort
        sorted_m = midx[order]
        bounds = np.searchsorted(sorted_m, np.arange(-1, len(self.dbcs.messages) + 1))
        for k, msg in enumerate(self.dbcs.messages):
            idx = order[bounds[k + 1]:bounds[k + 2]]
            if idx.size == 0:
                continue
            per_msg[msg.name] = int(idx.size)
            data = frames.data[idx]
            dlc = frames.dlc[idx]
            short += int((dlc < msg.length).sum())
            cols = decode_message(msg, data, dlc) if msg.vectorizable else decode_message_fallback(msg, data, dlc)
            ts = frames.timestamp_s[idx]
            ch = frames.channel[idx]
            src = (frames.arbitration_id[idx] & 0xFF).astype(np.uint8) if msg.j1939 else None
            for sig in msg.signals:
                val, present, raw = cols[sig.out_name]
                if sig.j1939_na or sig.is_float:
                    nn = int((present & np.isnan(val)).sum())
                    if nn:
                        na[sig.out_name] = nn
                if not sig.choices:
                    raw = None  # raw fields are kept only where a value table labels them
                sel = present if not present.all() else slice(None)
                signals[sig.out_name] = SignalSeries(sig.out_name, msg.name, ts[sel], val[sel], None if raw is None else raw[sel], ch[sel],
                                                     None if src is None else src[sel], sig.choices, sig.unit,
                                                     msg.cycle_time_ms / 1000.0 if msg.cycle_time_ms else None)
        unknown = midx < 0
        unk_ids, unk_counts = np.unique(frames.arbitration_id[unknown & ~frames.is_error & ~frames.is_remote], return_counts=True)
        stats = {
            "frames": len(frames), "decoded_frames": int((~unknown).sum()), "messages": per_msg,
            "unknown_frames": int((unknown & ~frames.is_error & ~frames.is_remote).sum()),
            "unknown_ids": {f"0x{int(i):X}": int(c) for i, c in zip(unk_ids, unk_counts)},
            "error_frames": int(frames.is_error.sum()), "remote_frames": int(frames.is_remote.sum()),
            "short_frames": short, "not_available_samples": na,
        }
        return DecodedCapture(signals, list(frames.channels), stats)
