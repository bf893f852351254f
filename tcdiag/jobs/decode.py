"""The decode job: a decoded capture written as Parquet (`tcdiag decode`), and a capture's summary
(`tcdiag info`)."""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from .._hashing import file_sha256 as _sha256
from ..capture import Frames, detect_format, read_capture
from ..decode.dbc import load_dbcs
from ..decode.decoder import TP_GROUP, DecodedCapture, Decoder


_HASHING: dict = {}  # (path, size, mtime) -> Future of the hash started by hash_in_background


def _stat_key(path):
    st = os.stat(path)
    return (str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


def hash_in_background(path) -> None:
    """Start hashing a file on a thread (hashlib releases the GIL), for :func:`file_sha256` to
    collect: a 200 MB capture costs 0.19 s of hashing, hidden behind the decode that follows."""
    from concurrent.futures import ThreadPoolExecutor

    try:
        key = _stat_key(path)
    except OSError:
        return
    if key not in _HASHING:
        ex = ThreadPoolExecutor(1)
        _HASHING[key] = ex.submit(_sha256, path)
        ex.shutdown(wait=False)


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (hex), as written into every output's metadata."""
    try:
        fut = _HASHING.pop(_stat_key(path), None)
    except OSError:
        fut = None
    return fut.result() if fut is not None else _sha256(path)


def _meta(path, dbcs, extra=None, hash_path=None) -> dict:
    m = {
        "tcdiag_version": __version__,
        "capture": str(path),
        "capture_sha256": file_sha256(hash_path or path),
        "dbc": json.dumps([{"name": n, "sha256": h} for n, h in dbcs.files]),
    }
    if extra:
        m.update({k: (v if isinstance(v, str) else json.dumps(v)) for k, v in extra.items()})
    return m


SIGNALS_PARQUET = dict(compression="zstd", use_dictionary=["signal", "message", "channel", "label"],
                       column_encoding={"timestamp_s": "BYTE_STREAM_SPLIT", "value": "BYTE_STREAM_SPLIT"},
                       write_statistics=["timestamp_s", "signal"])


def _meta_keys(meta: dict) -> dict:
    return {f"tcdiag.{k}".encode(): str(v).encode() for k, v in meta.items()}


def _with_meta(table: pa.Table, meta: dict) -> pa.Table:
    md = dict(table.schema.metadata or {})
    md.update(_meta_keys(meta))
    return table.replace_schema_metadata(md)


ROW_GROUP_ROWS = 1 << 20  # pyarrow's default row group size, kept
FLUSH_ROWS = 1 << 17  # signals handed to the encoding thread once this many rows wait: it starts early, ends soon after the decode


class SignalsWriter:
    """signals.parquet written while the decode runs: the decoder hands over each message's signals
    (``writer(series)``), row groups of about :data:`ROW_GROUP_ROWS` rows are encoded on a thread
    (Arrow's writer releases the GIL), and :meth:`close` adds the metadata.

    The metadata is known only at the end (decode statistics), so the file's Arrow schema (the
    ``ARROW:schema`` footer entry from which pyarrow rebuilds dictionary columns and schema
    metadata) is written at close, not at open: readers see the same schema and metadata as a file
    written in one go. A 4M-frame hour: the decode and the encoding overlap (0.23 + 0.19 s one
    after the other, 0.25 s together, in-process).
    """

    def __init__(self, path, channels, code_type=None):
        from concurrent.futures import ThreadPoolExecutor

        from ..decode.decoder import long_schema

        self.path = Path(path)
        self.channels = list(channels)
        self.code_type = code_type or pa.int16()
        self.schema = long_schema(self.code_type)
        self.rows = 0
        self._pending: list = []
        self._pending_rows = 0
        self._ex = ThreadPoolExecutor(1, thread_name_prefix="signals.parquet")
        self._jobs: list = []
        self._pw = None

    def __call__(self, series) -> None:
        self._pending += series
        self._pending_rows += sum(s.timestamp_s.size for s in series)
        if self._pending_rows >= FLUSH_ROWS:
            self._flush()

    def _flush(self) -> None:
        # the table is built here, in the decoding thread (a few ms of small numpy and Arrow calls
        # that need the GIL); the thread only encodes, without the GIL
        if self._pending:
            from ..decode.decoder import long_table

            t = long_table(self._pending, self.channels, self.code_type)
            self._jobs.append(self._ex.submit(self._write, t))
            self.rows += self._pending_rows
            self._pending, self._pending_rows = [], 0

    def _open(self):
        if self._pw is None:
            self._pw = pq.ParquetWriter(self.path, self.schema, store_schema=False, **SIGNALS_PARQUET)
        return self._pw

    def _write(self, table) -> None:
        self._open().write_table(table, row_group_size=ROW_GROUP_ROWS)

    def close(self, meta: dict):
        """Write what is left and the metadata; returns a future (the caller goes on meanwhile)."""
        self._flush()
        return self._ex.submit(self._close, meta)

    def _close(self, meta: dict) -> int:
        for j in self._jobs:
            j.result()  # an encoding error surfaces here
        kv = _meta_keys(meta)
        schema = self.schema.with_metadata(kv)
        kv[b"ARROW:schema"] = base64.b64encode(schema.serialize().to_pybytes())
        pw = self._open()
        pw.add_key_value_metadata(kv)
        pw.close()
        self._ex.shutdown(wait=False)
        return self.rows

    def abort(self) -> None:
        """Stop after a failed decode: queued row groups dropped, the partial file removed."""
        for j in self._jobs:
            j.cancel()
        self._ex.shutdown(wait=True)
        if self._pw is not None:
            try:
                self._pw.close()
            except Exception:
                pass
        self.path.unlink(missing_ok=True)


def write_decoded(out_dir, path, frames: Frames, decoded: DecodedCapture, dbcs, rate_hz=10.0, staleness_s=None,
                  write_frames=False, signals_writer: SignalsWriter | None = None, hash_path=None) -> dict:
    """Write signals.parquet (long), wide.parquet (fixed rate) and, with ``write_frames``,
    frames.parquet into ``out_dir``, each with provenance metadata; returns a summary with the
    paths. ``signals_writer``: the :class:`SignalsWriter` the decode fed (signals.parquet is then
    only closed with its metadata). ``hash_path``: the file whose bytes are the capture's, when
    ``path`` is a stream that was copied (:func:`tcdiag.capture.materialized`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = _meta(path, dbcs, {"skipped": frames.skipped.as_dict(), "stats": decoded.stats}, hash_path=hash_path)
    paths = {}
    # encodings chosen by measurement (benchmarks/parquet_encodings.py: 4M-frame capture, 5.17M samples,
    # two runs): dictionary pages for the repeated strings, byte-stream-split for the two float columns
    # (their bytes grouped by position compress well and fast), zstd, statistics only where a reader
    # filters (time, signal): 0.27 s and 13.0 MB, against 0.47-0.51 s / 33 MB for pyarrow's defaults,
    # 0.36-0.51 s / 17.2 MB for zstd without the split and 0.32 s / 13.7 MB for lz4 with it; then
    # 0.19-0.20 s with the columns chunked by signal (no join) and never-null ones declared so.
    # Without a SignalsWriter the long table is written on a second thread while the wide table is
    # built (Arrow's writer releases the GIL).
    from concurrent.futures import ThreadPoolExecutor

    paths["signals"] = str(out / "signals.parquet")
    with ThreadPoolExecutor(1) as ex:
        if signals_writer is not None:
            job = signals_writer.close(meta)
        else:
            lt = _with_meta(decoded.long_table(), meta)
            job = ex.submit(lambda: pq.write_table(lt, out / "signals.parquet", **SIGNALS_PARQUET) or lt.num_rows)
        wide = decoded.wide(rate_hz=rate_hz, staleness_s=staleness_s, as_frame=False)
        from .._arrow import num

        wt = pa.Table.from_arrays([num(np.asarray(v, float)) for v in wide.values()], names=list(wide))
        wt = _with_meta(wt, dict(meta, rate_hz=str(rate_hz), staleness_s="auto" if staleness_s is None else str(staleness_s)))
        pq.write_table(wt, out / "wide.parquet", compression="zstd", use_dictionary=False, write_statistics=["timestamp_s"],
                       column_encoding={c: "BYTE_STREAM_SPLIT" for c in wt.column_names})
        paths["wide"] = str(out / "wide.parquet")
        rows_long = job.result()
    if write_frames:
        ft = _with_meta(frames.to_arrow(), meta)
        pq.write_table(ft, out / "frames.parquet", compression="zstd")
        paths["frames"] = str(out / "frames.parquet")
    return {"files": paths, "rows_long": rows_long, "rows_wide": wt.num_rows, "signals": decoded.names()}


def decode_to(out_dir, path, dbc_paths=None, fmt=None, strict=False, source_filter=None, signal_map=None, rate_hz=10.0,
              staleness_s=None, write_frames=False):
    """Read and decode a capture and write its outputs into ``out_dir`` (what `tcdiag decode`
    does): signals.parquet is written while the decode runs, the capture's hash computed beside
    them. Returns (frames, decoded, dbcs, summary) as :func:`write_decoded`'s summary.

    A clock that gives no time axis (every frame at one timestamp, more frames per second than
    CAN carries) is no error here (signals.parquet keeps every value in order) but a loud note:
    ``decoded.stats["clock_problem"]``. A rate or staleness that is not a positive number, or a
    wide table too large to build, is an error before anything is decoded or written."""
    from ..capture import materialized
    from ..capture.clock import check_grid, time_axis_problem

    check_grid(0.0, 0.0, rate_hz)
    if staleness_s is not None and not (np.isfinite(staleness_s) and staleness_s > 0):
        from ..errors import TcdiagError

        raise TcdiagError(f"staleness {staleness_s!r} s: give a positive number of seconds (or leave it out: automatic)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dbcs = load_dbcs(dbc_paths, signal_map)
    with materialized(path) as real:
        frames = read_capture(real, fmt=fmt, strict=strict, on_read=lambda: hash_in_background(real))
        frames.source = str(path)
        n_sig = sum(len(m.signals) for m in dbcs.messages)
        w = SignalsWriter(out / "signals.parquet", frames.channels, pa.int16() if n_sig < 32768 else pa.int32())
        try:
            decoded = Decoder(dbcs, source_filter=source_filter).decode(frames, sink=w)
            problem = time_axis_problem(frames.timestamp_s, len(frames.channels), distinct=False) if len(frames) else None
            if problem:
                decoded.stats["clock_problem"] = problem
            elif len(frames):
                check_grid(float(frames.timestamp_s[0]), float(frames.timestamp_s[-1]), rate_hz, len(decoded.signals) + 1)
            summary = write_decoded(out, path, frames, decoded, dbcs, rate_hz=rate_hz, staleness_s=staleness_s,
                                    write_frames=write_frames, signals_writer=w, hash_path=real)
        except BaseException:
            w.abort()  # its thread stopped and its partial file gone before the caller cleans up
            raise
    return frames, decoded, dbcs, summary


def capture_info(path, dbc_paths=None, fmt=None, strict=False, signal_map=None) -> dict:
    """Summary of a capture: duration, frames, ids with rates, bus load, errors, unknown ids, skips."""
    from ..capture import materialized

    with materialized(path) as real:
        fmt = fmt or detect_format(real)
        frames = read_capture(real, fmt=fmt, strict=strict)
    frames.source = str(path)
    dbcs = load_dbcs(dbc_paths, signal_map)
    dec = Decoder(dbcs)
    midx = dec.match(frames)
    n = len(frames)
    dur = float(frames.timestamp_s[-1] - frames.timestamp_s[0]) if n > 1 else 0.0
    ids = []
    if n:
        key = frames.arbitration_id.astype(np.int64) | (frames.is_extended.astype(np.int64) << 32) | (frames.channel.astype(np.int64) << 40)
        uk, first, inv, counts = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
        # bits on the wire per frame (classic CAN without stuffing): 47 + 8·dlc standard, 67 + 8·dlc extended
        bits = np.where(frames.is_extended, 67, 47) + 8 * frames.dlc.astype(np.int64)
        bits_per_key = np.bincount(inv, weights=bits)
        for j, k in enumerate(uk):
            i = first[j]
            ext = bool(frames.is_extended[i])
            m = int(midx[i])
            ids.append({
                "id": f"0x{int(frames.arbitration_id[i]):08X}" if ext else f"0x{int(frames.arbitration_id[i]):03X}",
                "extended": ext, "channel": frames.channels[frames.channel[i]] if frames.channels else "",
                "frames": int(counts[j]), "rate_hz": float(counts[j] / dur) if dur > 0 else None,
                "message": dbcs.messages[m].name if m >= 0 else (_TP_NAMES.get(int(frames.arbitration_id[i] >> 16) & 0xFF)
                                                                 if m == TP_GROUP else None),
                "bits": float(bits_per_key[j]),
            })
        ids.sort(key=lambda r: (r["channel"], -r["frames"]))
    load = {}
    for ch in frames.channels:
        bits = sum(r["bits"] for r in ids if r["channel"] == ch)
        # nominal bit rates: J1939 250 kbit/s; an 11-bit-only channel is taken as the 500 kbit/s hybrid bus
        any_ext = any(r["extended"] for r in ids if r["channel"] == ch)
        rate = 250_000 if any_ext else 500_000
        load[ch] = {"assumed_bitrate": rate, "bus_load_pct": (100.0 * bits / dur / rate) if dur > 0 else None}
    for r in ids:
        r.pop("bits")
    unknown = [r for r in ids if r["message"] is None]
    transport, dtcs = _transport_summary(frames, dbcs)
    return {
        "capture": str(path), "format": fmt, "duration_s": dur, "frames": n,
        "start_s": float(frames.timestamp_s[0]) if n else None, "end_s": float(frames.timestamp_s[-1]) if n else None,
        "channels": list(frames.channels), "bus_load": load,
        "error_frames": int(frames.is_error.sum()), "remote_frames": int(frames.is_remote.sum()),
        "fd_frames": int(frames.is_fd.sum()),
        "ids": ids, "unknown_ids": [r["id"] for r in unknown], "unknown_frames": int(sum(r["frames"] for r in unknown)),
        "transport": transport, "active_dtcs": dtcs,
        "skipped": frames.skipped.as_dict(), "lines_read": frames.lines_read,
        "clock": dict(frames.clock, summary=_clock_line(frames)), "ended_early": frames.ended_early or None,
        "clock_problem": _time_axis_problem(frames),
        "dbc": [n for n, _ in dbcs.files], "dbc_warnings": list(dbcs.warnings),
        # the canonical signals this capture carries (a message of theirs is in it, as a frame or a
        # complete transport session), not every name the DBCs map
        "canonical_signals": _present_signals(dbcs, midx, transport),
        "canonical_signals_in_dbcs": len(dbcs.mapping),
    }


def _present_signals(dbcs, midx, transport) -> dict:
    present = set(np.unique(midx[midx >= 0]).tolist()) if midx.size else set()
    tp_names = set((transport or {}).get("messages", {})) if (transport or {}).get("complete") else set()
    names = set()
    for i, m in enumerate(dbcs.messages):
        if i in present or m.name in tp_names:
            names.update(getattr(s, "out_name", s.name) for s in m.signals)
    return {k: v for k, v in sorted(dbcs.mapping.items()) if k in names}


_TP_NAMES = {0xEC: "TP.CM (J1939 transport)", 0xEB: "TP.DT (J1939 transport)"}


def _transport_summary(frames, dbcs):
    """J1939 transport sessions by parameter group, and the active DTCs of every DM1 (single
    frames and sessions): (summary or None, list of DTCs)."""
    from ..decode.transport import DM1, KNOWN_PGNS, active_dtcs, reassemble, tp_kind

    names = {m.pgn: m.name for m in dbcs.messages if m.j1939}
    kind = tp_kind(frames)
    cm, dt = np.flatnonzero(kind == 1), np.flatnonzero(kind == 2)
    summary = None
    payloads = []
    if cm.size or dt.size:
        msgs, rep = reassemble(frames, cm, dt, None)
        pg = ((msgs.arbitration_id >> 8) & 0x3FFFF).astype(np.int64)
        by = {}
        for p in pg.tolist():
            key = names.get(p) or KNOWN_PGNS.get(p) or f"PGN 0x{p:04X}"
            by[key] = by.get(key, 0) + 1
        summary = dict(rep, frames=int(cm.size + dt.size), messages=by)
        for i in np.flatnonzero(pg == DM1):
            payloads.append((int(msgs.arbitration_id[i] & 0xFF), float(msgs.timestamp_s[i]), bytes(msgs.data[i, : msgs.dlc[i]])))
    ids = frames.arbitration_id
    single = np.flatnonzero(frames.is_extended & ~frames.is_error & ~frames.is_remote & (((ids >> 8) & 0x3FFFF) == DM1))
    for i in single:
        payloads.append((int(ids[i] & 0xFF), float(frames.timestamp_s[i]), bytes(frames.data[i, : frames.dlc[i]])))
    return summary, active_dtcs(payloads)


def _time_axis_problem(frames):
    from ..capture.clock import time_axis_problem

    return time_axis_problem(frames.timestamp_s, len(frames.channels)) if len(frames) else None


def _clock_line(frames) -> str:
    from ..capture.clock import describe

    return describe(frames.clock, len(frames)) if frames.clock else ""
