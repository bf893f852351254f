"""Frames -> signals: message matching (exact ids, J1939 by PGN), decoding, long and wide tables."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pyarrow as pa

from .._arrow import chunked_dictionary, num, strs
from ..capture.frames import Frames
from .dbc import DBCSet, load_dbcs
from .transport import TP_CM, TP_DT, reassemble, tp_kind
from .vectorized import decode_message, decode_message_fallback


@dataclass
class SignalSeries:
    """One decoded signal: timestamps (s), physical values (NaN = not available), raw fields where a
    value table labels them, channel codes, J1939 source addresses, unit, nominal period (s)."""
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

    _ARRAYS = ("timestamp_s", "value", "raw", "channel", "source")

    def since(self, t: float) -> "SignalSeries":
        """The samples at or after time ``t`` (s)."""
        keep = self.timestamp_s >= t
        return replace(self, **{k: None if getattr(self, k) is None else getattr(self, k)[keep] for k in self._ARRAYS})

    def then(self, later: "SignalSeries") -> "SignalSeries":
        """These samples followed by ``later``'s (its metadata; an optional array present only if
        both have it)."""
        a = {k: None if getattr(self, k) is None or getattr(later, k) is None
             else np.concatenate([getattr(self, k), getattr(later, k)]) for k in self._ARRAYS}
        return replace(later, **a)

    def sorted(self) -> "SignalSeries":
        """The samples in time order (stable)."""
        o = np.argsort(self.timestamp_s, kind="stable")
        return replace(self, **{k: None if getattr(self, k) is None else getattr(self, k)[o] for k in self._ARRAYS})


class SignalWindow:
    """The recent samples of every signal, for a capture decoded batch by batch as it arrives (live):
    each batch's decode is appended, and what lies before a horizon (s) is let go."""

    def __init__(self):
        self.signals: dict = {}

    def add(self, dec: "DecodedCapture", horizon: float) -> None:
        """Append a batch's decoded signals, dropping samples older than ``horizon``."""
        for name, s in dec.signals.items():
            old = self.signals.get(name)
            self.signals[name] = s if old is None else old.since(horizon).then(s)

    def capture(self, channels: list) -> "DecodedCapture":
        """The window as a :class:`DecodedCapture` (for ``wide()``)."""
        return DecodedCapture(self.signals, list(channels))

    def __bool__(self) -> bool:
        return bool(self.signals)


def long_schema(code_type=pa.int16()) -> pa.Schema:
    """The long table's columns (``code_type``: the signal and message dictionaries' index type;
    labels are int32-coded: value tables can name many states). Never-null columns are declared
    so: Parquet then writes no definition levels for them (0.05 s less for a 5M-row hour)."""
    d, d32 = pa.dictionary(code_type, pa.string()), pa.dictionary(pa.int32(), pa.string())
    return pa.schema([
        pa.field("timestamp_s", pa.float64(), nullable=False), pa.field("signal", d, nullable=False),
        pa.field("value", pa.float64()), pa.field("label", d32), pa.field("message", d, nullable=False),
        pa.field("channel", pa.dictionary(pa.int16(), pa.string()), nullable=False), pa.field("source", pa.uint8()),
    ])


LONG_SCHEMA = long_schema()


def long_table(sigs: list, channels: list, code_type=None) -> pa.Table:
    """The long table of these signals (rows by signal, then time) on ``channels`` (the names their
    channel codes index). ``code_type``: the signal/message dictionaries' index type (default int16,
    int32 from 32768 signals).

    Each column is chunked by signal over the signals' own arrays (no copy of the samples: a
    4M-frame hour is 5M rows, and joining them cost 0.07-0.1 s before the writer read them once).
    """
    def col(chunks, typ):
        return pa.chunked_array(chunks, type=typ) if chunks else pa.chunked_array([], type=typ)

    names = [s.name for s in sigs]
    ct = code_type or (pa.int16() if len(names) < 32768 else pa.int32())
    cnp = np.dtype(ct.to_pandas_dtype())
    schema = long_schema(ct)
    if not names:
        return pa.Table.from_arrays([col([], f.type) for f in schema], schema=schema)
    counts = [s.timestamp_s.size for s in sigs]
    msgs = sorted({s.message for s in sigs})
    # labels of value tables: one dictionary for the column, codes per signal from its raw fields
    labels: list = []
    label_index: dict = {}
    label_codes = []
    for s, k in zip(sigs, counts):
        if not s.choices:
            label_codes.append(None)
            continue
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
        label_codes.append(np.where(keys[jj] == r, codes_of[jj], -1).astype(np.int32))
    chan = [np.asarray(s.channel).astype(np.int16, copy=False) for s in sigs]
    src = [num(s.source) if s.source is not None else pa.nulls(k, pa.uint8()) for s, k in zip(sigs, counts)]
    lab = chunked_dictionary([(c, c < 0) if c is not None else (k, None) for c, k in zip(label_codes, counts)], strs(labels), pa.int32())
    # arrays from buffers, not pa.array: that one imports pandas (0.25 s of a `tcdiag decode` process)
    return pa.Table.from_arrays([
        col([num(s.timestamp_s) for s in sigs], pa.float64()),
        chunked_dictionary([(np.full(k, i, cnp), False) for i, k in enumerate(counts)], strs(names), ct),
        col([num(s.value, np.isnan(s.value)) for s in sigs], pa.float64()),
        lab,
        chunked_dictionary([(np.full(k, msgs.index(s.message), cnp), False) for s, k in zip(sigs, counts)], strs(msgs), ct),
        chunked_dictionary([(c, False) for c in chan], strs(channels)),
        col(src, pa.uint8()),
    ], schema=schema)


@dataclass
class DecodedCapture:
    """The decoded signals of a capture by name, with decode statistics; ``long_table()`` and
    ``wide()`` give tables."""
    signals: dict  # name -> SignalSeries
    channels: list
    stats: dict = field(default_factory=dict)

    def names(self) -> list[str]:
        """The decoded signals' names."""
        return list(self.signals)

    def long_table(self) -> pa.Table:
        """Tidy long form: timestamp_s, signal, value, label, message, channel, source (see
        :func:`long_schema`); rows by signal, then time. See :func:`long_table`."""
        return long_table(list(self.signals.values()), self.channels)

    def wide(self, rate_hz: float = 10.0, staleness_s: float | None = None, signals=None,
             t_start: float | None = None, t_end: float | None = None, method: str = "zoh", as_frame: bool = True):
        """One column per signal on a fixed-rate grid, gaps kept as gaps.

        ``method="zoh"`` (zero-order hold): a grid point takes the latest sample at or before it,
        unless that sample is older than the staleness limit (default: three of the signal's median
        periods, at least two grid steps), or was itself not available: then it is NaN.
        ``method="linear"``: signals without a value table are interpolated between the samples that
        bracket the grid point when those lie within the staleness limit of each other (signals
        sent by different ECUs then line up in time instead of lagging by up to a period); signals
        with a value table are held as with zoh. ``as_frame=False`` returns the columns as a dict
        of arrays (no DataFrame).
        """
        names = [n for n in (signals or self.signals) if n in self.signals]
        if not names:
            if not as_frame:
                return {"timestamp_s": np.zeros(0)}
            import pandas as pd

            return pd.DataFrame({"timestamp_s": np.zeros(0)})
        t0 = min(self.signals[n].timestamp_s[0] for n in names if self.signals[n].timestamp_s.size) if t_start is None else t_start
        t1 = max(self.signals[n].timestamp_s[-1] for n in names if self.signals[n].timestamp_s.size) if t_end is None else t_end
        dt = 1.0 / rate_hz
        k0 = np.ceil(t0 * rate_hz - 1e-9)
        k1 = np.floor(t1 * rate_hz + 1e-9)
        grid = np.arange(k0, k1 + 1) / rate_hz
        cols = {"timestamp_s": grid}
        where_cache: dict = {}  # signals of one message share their timestamp array: search it once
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
            key = (id(s.timestamp_s), stale)
            if key not in where_cache:
                i = np.searchsorted(s.timestamp_s, grid, side="right") - 1
                ok = i >= 0
                ii = np.maximum(i, 0)
                ta = s.timestamp_s[ii]
                ok &= (grid - ta) <= stale
                lin = None
                if method == "linear" and s.timestamp_s.size > 1:
                    j = np.minimum(ii + 1, s.timestamp_s.size - 1)
                    span = s.timestamp_s[j] - ta
                    with np.errstate(divide="ignore", invalid="ignore"):
                        f = (grid - ta) / span
                    use = ok & (span > 0) & (span <= stale) & (f >= 0) & (f <= 1)
                    f[~use] = 0.0
                    lin = (j, f, use)
                where_cache[key] = (ii, ~ok, lin, s.timestamp_s)  # the array is kept alive with its id
            ii, stale_at, lin, _ = where_cache[key]
            held = s.value[ii]
            if lin is not None and not s.choices:
                j, f, use = lin
                interp = held + f * (s.value[j] - held)
                held = np.where(use, interp, held)
            held[stale_at] = np.nan
            cols[n] = held
        if not as_frame:
            return cols
        import pandas as pd  # lazily: `tcdiag info` and the decode path never need it

        return pd.DataFrame(cols)


TP_GROUP = -3  # Decoder.match's code for J1939 transport frames (TP.CM, TP.DT)
MATCH_BLOCK = 1 << 16  # frames matched at a time (Decoder.match)
GROUP_BLOCK = 1 << 16  # frames grouped by message at a time (Decoder._groups)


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
        by_pgn: dict = {}
        for i, m in enumerate(msgs):
            if m.j1939:
                by_pgn.setdefault(m.pgn, []).append(i)
        # a PGN defined for several source addresses: matched by (PGN, source); -2 marks them in the table
        self._by_sa = {}
        for i, m in enumerate(msgs):
            if m.j1939:
                if self._pgn_lut is None:
                    self._pgn_lut = np.full(1 << 18, -1, dtype=np.int16)
                if len(by_pgn[m.pgn]) > 1:
                    self._pgn_lut[m.pgn] = -2
                    lut = self._by_sa.setdefault(m.pgn, np.full(256, -1, dtype=np.int16))
                    lut[m.source_address] = i
                else:
                    self._pgn_lut[m.pgn] = i
            elif m.is_extended:
                ext.append((m.frame_id, i))
            else:
                self._std_lut[m.frame_id & 0x7FF] = i
        ext.sort()
        self._ext_keys = np.array([k for k, _ in ext], dtype=np.uint32)
        self._ext_idx = np.array([i for _, i in ext], dtype=np.int16)
        # J1939 messages longer than 8 bytes arrive as transport sessions (tcdiag.decode.transport):
        # their TP.CM/TP.DT frames are set apart in the lookup (unless a DBC defines them itself)
        self._tp_want = {m.pgn: m.length for m in msgs if m.j1939 and m.length > 8}
        if self._tp_want and self._pgn_lut is not None:
            for p_ in (TP_CM, TP_DT):
                if self._pgn_lut[p_] == -1:
                    self._pgn_lut[p_] = TP_GROUP
        # one table for both id kinds: key = bits 8..25 of a 29-bit id (J1939 PF, PS, DP, EDP, with
        # PDU1 destinations folded in), or 2^18 + an 11-bit id
        self._lut = np.full((1 << 18) + 2048, -1, dtype=np.int16)
        if self._pgn_lut is not None:
            x = np.arange(1 << 18, dtype=np.int64)
            pgn = np.where(((x >> 8) & 0xFF) < 240, x & 0x3FF00, x)
            self._lut[: 1 << 18] = self._pgn_lut[pgn]
        self._lut[1 << 18:] = self._std_lut

    def match(self, frames: Frames) -> np.ndarray:
        """Index of the DBC message of every frame (-1: unknown id, error or remote frame;
        :data:`TP_GROUP`: a J1939 transport frame, when a DBC message needs them).

        Lookup tables instead of searches: one table indexed by the J1939 PGN bits of 29-bit ids
        (PDU1 destinations folded in) and by 11-bit ids; only non-J1939 extended ids (rare) are
        searched. Frame by frame, so in blocks of :data:`MATCH_BLOCK` frames: their temporaries
        stay in the cache and in memory already used, where the whole table's were fresh pages (a
        4M-frame hour: ~100 MB of them, a quarter of the decode stage's page faults).
        """
        n = len(frames)
        out = np.empty(n, np.int16)
        for a in range(0, n, MATCH_BLOCK):
            b = min(a + MATCH_BLOCK, n)
            out[a:b] = self._match(frames.arbitration_id[a:b], frames.is_extended[a:b], frames.is_error[a:b],
                                   frames.is_remote[a:b])
        return out

    def _match(self, ids, ext, is_error, is_remote) -> np.ndarray:
        key = (ids >> 8) & 0x3FFFF
        std = ~ext
        if std.any():
            key = np.where(ext, key, (ids & 0x7FF) + (1 << 18))
        out = self._lut[key]
        if self._by_sa:
            multi = np.flatnonzero(out == -2)
            if multi.size:
                k = key[multi].astype(np.int64)
                pgn = np.where(((k >> 8) & 0xFF) < 240, k & 0x3FF00, k)
                sa = (ids[multi] & 0xFF).astype(np.int64)
                res = np.full(multi.size, -1, dtype=np.int16)
                for p_, lut in self._by_sa.items():
                    m_ = pgn == p_
                    res[m_] = lut[sa[m_]]
                out[multi] = res
        if self.source_filter is not None and self._pgn_lut is not None:
            j1939 = ext & (out >= 0)
            out[j1939 & ~np.isin(ids & 0xFF, self.source_filter)] = -1
        if self._ext_keys.size:
            j = np.flatnonzero(ext)
            e = ids[j]
            k = np.searchsorted(self._ext_keys, e)
            kk = np.minimum(k, self._ext_keys.size - 1)
            hit = self._ext_keys[kk] == e
            out[j[hit]] = self._ext_idx[kk[hit]]
        unusable = is_error | is_remote
        if unusable.any():
            out[unusable] = -1
        return out

    def _groups(self, frames: Frames, keys: np.ndarray):
        """The frames of each group of ``keys`` (:meth:`match`'s codes), each group's rows in frame
        order, as one stable sort by code would give them: ``rows[0]`` the codes below -1 (transport
        frames), ``rows[k + 1]`` message k's. The unknown frames (-1) only as what the stats say
        of them: their ids with counts (error and remote frames aside, and the frames of a known
        message from a source ``source_filter`` leaves out, which are counted as filtered),
        ``n_unk`` = (unknown frames, of which neither error nor remote nor filtered), filtered.

        Block by block (:data:`GROUP_BLOCK` frames: a stable sort of each block's codes), where one
        sort of the whole table took two fresh 8-byte-per-frame arrays (its order and the sort's
        own buffer) and the unknown frames a third: a 4M-frame hour's decode stage touched ~100 MB
        less memory (page faults) and ran in the cache."""
        m = len(self.dbcs.messages)
        n = len(keys)
        probes = np.arange(-1, m + 1).astype(keys.dtype)
        pieces: list = [[] for _ in range(m + 1)]
        ids_p, counts_p = [], []
        n_unk, n_usable, filtered = 0, 0, 0
        ids_all, err, rtr = frames.arbitration_id, frames.is_error, frames.is_remote
        any_bad = bool(err.any() or rtr.any())
        for a in range(0, n, GROUP_BLOCK):
            kb = keys[a: a + GROUP_BLOCK]
            o = np.argsort(kb, kind="stable")
            bnd = np.searchsorted(kb[o], probes)
            if bnd[0]:
                pieces[0].append(o[: bnd[0]] + a)
            for k in range(m):
                if bnd[k + 2] > bnd[k + 1]:
                    pieces[k + 1].append(o[bnd[k + 1]: bnd[k + 2]] + a)
            unk = o[bnd[0]: bnd[1]] + a
            n_unk += unk.size
            if any_bad and unk.size:
                unk = unk[~(err[unk] | rtr[unk])]
            if self.source_filter is not None and unk.size:
                # frames of a known message from a source --source left out: filtered, not unknown
                uid = ids_all[unk]
                known = frames.is_extended[unk] & (self._lut[(uid >> 8) & 0x3FFFF] != -1)
                drop = known & ~np.isin(uid & 0xFF, self.source_filter)
                filtered += int(np.count_nonzero(drop))
                unk = unk[~drop]
            n_usable += unk.size
            if unk.size:
                u, c = np.unique(ids_all[unk], return_counts=True)
                ids_p.append(u)
                counts_p.append(c)
        empty = np.zeros(0, np.intp)
        rows = [np.concatenate(p) if len(p) > 1 else (p[0] if p else empty) for p in pieces]
        if rows[0].size:
            rows[0] = rows[0][np.argsort(keys[rows[0]], kind="stable")]  # by code, then frame (codes below -1)
        if ids_p:
            u, inv = np.unique(np.concatenate(ids_p), return_inverse=True)
            c = np.bincount(inv.ravel(), weights=np.concatenate(counts_p), minlength=u.size).astype(np.int64)
        else:
            u, c = ids_all[:0], np.zeros(0, np.int64)
        return rows, u, c, (n_unk, n_usable), filtered

    def decode(self, frames: Frames, signals=None, sink=None) -> DecodedCapture:
        """Decode every frame of a known message; ``signals`` (names) limits which are extracted.
        ``sink``, when given, is called with each message's new SignalSeries (a list, in the order
        the result holds them) as soon as they are decoded: the decode job writes them out
        meanwhile."""
        wanted = None if signals is None else set(signals)
        midx = self.match(frames)
        signals = {}
        per_msg = {}
        short = 0
        undecodable = {}
        na = {}
        # numpy's stable sort of small integers is a radix sort: one pass per byte (int8 keys when the
        # DBCs have fewer than 127 messages: 4M frames 56 -> 35 ms)
        keys = midx.astype(np.int8) if len(self.dbcs.messages) < 127 else midx
        # the frames of each group in frame order: transport frames (TP_GROUP), unknown (-1), each message
        rows, unk_ids, unk_counts, n_unk, filtered = self._groups(frames, keys)
        n_tp = rows[0].size
        n_known = len(frames) - n_tp - n_unk[0]
        # 8-byte payloads are gathered as one uint64 per frame (a 2-D row gather is ~6x slower)
        d64 = frames.data.view(np.uint64).ravel() if frames.width == 8 and frames.data.flags.c_contiguous else None
        all8 = d64 is not None and bool((frames.dlc == 8).all())  # then no per-message length check
        for k, msg in enumerate(self.dbcs.messages):
            idx = rows[k + 1]
            if idx.size == 0:
                continue
            per_msg[msg.name] = int(idx.size)
            if wanted is not None and not any(sig.out_name in wanted for sig in msg.signals):
                continue
            data = d64[idx].view(np.uint8).reshape(idx.size, 8) if d64 is not None else frames.data[idx]
            dlc = frames.dlc[idx] if not all8 else np.broadcast_to(np.uint8(8), idx.shape)
            short += int(np.count_nonzero(dlc < msg.length)) if not all8 else 0
            cols = decode_message(msg, data, dlc, wanted) if msg.vectorizable else decode_message_fallback(msg, data, dlc)
            bad = cols.pop("__undecodable__", 0) if "__undecodable__" in cols else 0
            if bad:
                undecodable[msg.name] = bad
            ts = frames.timestamp_s[idx]
            ch = frames.channel[idx]
            src = (frames.arbitration_id[idx] & 0xFF).astype(np.uint8) if msg.j1939 else None
            period = msg.cycle_time_ms / 1000.0 if msg.cycle_time_ms else None
            new = []
            for sig in msg.signals:
                if sig.out_name not in cols:
                    continue
                val, present, raw, n_na = cols[sig.out_name]
                if n_na:
                    na[sig.out_name] = n_na
                if not sig.choices:
                    raw = None  # raw fields are kept only where a value table labels them
                if present.flags.writeable and not present.all():
                    val, raw = val[present], None if raw is None else raw[present]
                    sts, sch, ssrc = ts[present], ch[present], None if src is None else src[present]
                else:
                    sts, sch, ssrc = ts, ch, src
                signals[sig.out_name] = SignalSeries(sig.out_name, msg.name, sts, val, raw, sch, ssrc, sig.choices, sig.unit, period)
                new.append(signals[sig.out_name])
            if sink is not None and new:
                sink(new)
        n_err, n_rtr = int(frames.is_error.sum()), int(frames.is_remote.sum())
        # transport frames are neither decoded nor unknown: counted here even when no wanted signal
        # travels by transport (then they are not reassembled)
        transport = {"frames": int(n_tp)} if n_tp else None
        if n_tp and (wanted is None or any(sig.out_name in wanted for m in self.dbcs.messages
                                                 if m.pgn in self._tp_want and m.j1939 for sig in m.signals)):
            # transport frames: reassemble the sessions, decode the messages they carried
            tp = rows[0]
            kind = tp_kind(frames, tp)  # 0: a short or CAN FD frame with a TP id, counted, not read past its end
            msgs_tp, transport = reassemble(frames, tp[kind == 1], tp[kind == 2], self._tp_want)
            transport["frames"] = int(tp.size)
            transport["malformed_frames"] = int(np.count_nonzero(kind == 0))
            if len(msgs_tp):
                sub = self.decode(msgs_tp, None if wanted is None else list(wanted), sink)
                for name, sr in sub.signals.items():
                    signals[name] = signals[name].then(sr).sorted() if name in signals else sr
                for k, v in sub.stats["messages"].items():
                    per_msg[k] = per_msg.get(k, 0) + v
                for k, v in sub.stats["not_available_samples"].items():
                    na[k] = na.get(k, 0) + v
                for k, v in sub.stats["undecodable_frames"].items():
                    undecodable[k] = undecodable.get(k, 0) + v
                short += sub.stats["short_frames"]
        stats = {
            "frames": len(frames), "decoded_frames": int(n_known), "messages": per_msg,
            "unknown_frames": int(n_unk[1]), "filtered_frames": filtered,
            "unknown_ids": {f"0x{int(i):X}": int(c) for i, c in zip(unk_ids, unk_counts)},
            "error_frames": n_err, "remote_frames": n_rtr,
            "short_frames": short, "not_available_samples": na, "undecodable_frames": undecodable,
        }
        if transport is not None:
            stats["transport"] = transport
        return DecodedCapture(signals, list(frames.channels), stats)
