"""Logger formats through python-can's readers (ASC, BLF, TRC, CSV).

python-can yields one Message object per frame; this module gathers them into columns in one pass
and hands back the same :class:`Frames` table as the candump reader. MF4 has its own whole-array
reader (:mod:`tcdiag.capture.mf4`).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..errors import CaptureFormatError, option
from .frames import Frames, SkipReport, build_frames

READERS = {".asc": "ASCReader", ".blf": "BLFReader", ".trc": "TRCReader", ".csv": "CSVReader"}


def read_python_can(path: str | Path, strict: bool = False, fmt: str | None = None) -> Frames:
    """Read an ASC, BLF, TRC or python-can CSV capture (plain or compressed) through python-can's
    readers into :class:`Frames`; a file with no frame of that format is an error."""
    import can

    path = Path(path)
    suffix = fmt or path.suffix.lower()
    if suffix not in READERS:
        raise CaptureFormatError(f"{path}: python-can has no reader for {suffix!r}")
    reader_cls = getattr(can, READERS[suffix])
    ts, ch, ids, ext, fd, err, rtr, dlc, payloads = [], [], [], [], [], [], [], [], []
    rep = SkipReport()
    n = 0
    ended = ""
    src = str(path)
    from .candump import is_compressed, open_tolerant

    if is_compressed(path):  # python-can reads plain files: decompress (up to a cut, if cut) in memory
        with open_tolerant(path) as fh:
            raw = fh.read()
            ended = fh.ended_early
        src = io.BytesIO(raw) if suffix == ".blf" else io.TextIOWrapper(io.BytesIO(raw), encoding="utf-8", errors="replace")
    try:
        reader = reader_cls(src)
    except Exception as e:
        raise CaptureFormatError(f"{path}: python-can {READERS[suffix]} cannot open it: {e}") from None
    try:
        it = iter(reader)
        while True:
            try:
                msg = next(it)
            except StopIteration:
                break
            except Exception as e:  # a corrupt record: python-can cannot resume, keep what was read
                rep.add(f"unreadable record ({type(e).__name__})", [n + 1])
                break
            n += 1
            ts.append(msg.timestamp)
            ch.append("" if msg.channel is None else str(msg.channel))
            ids.append(msg.arbitration_id)
            ext.append(msg.is_extended_id)
            fd.append(msg.is_fd)
            err.append(msg.is_error_frame)
            rtr.append(msg.is_remote_frame)
            d = bytes(msg.data)
            dlc.append(len(d) if not msg.is_remote_frame else msg.dlc)
            payloads.append(d)
    finally:
        stop = getattr(reader, "stop", None)
        if stop:
            stop()
    fr = _assemble(ts, ch, ids, ext, fd, err, rtr, dlc, payloads, n, str(path))
    fr.skipped = rep
    fr.ended_early = ended
    if n == 0 and not ended and path.stat().st_size > 0:
        from .formats import BY_SUFFIX

        kind = BY_SUFFIX[suffix].kind
        hint = _sniff_hint(path)
        raise CaptureFormatError(f"{path}: not a {kind} file: python-can's {READERS[suffix]} finds no frame in it"
                                 + (f" ({rep.describe()})" if rep.total else "") + (f"; its content looks like {hint}" if hint else "")
                                 + f"; pass {option('fmt')} if it is another format")
    if strict and (rep.total or ended):
        raise CaptureFormatError(f"{path}: {rep.describe() if rep.total else 'the file ends early, ' + ended} ({option('strict', 'True')})")
    if len(fr) > 1:
        d = np.diff(fr.timestamp_s)
        if (d < 0).any() or (np.abs(d) > 5.0).any():
            fr = fr.repair_clock(np.arange(1, len(fr) + 1))
    return fr


def _sniff_hint(path) -> str:
    """What a file's content looks like (the format registry's sniffing), or ""."""
    from .formats import BY_NAME, read_head, sniff

    try:
        k = sniff(read_head(path))
    except Exception:
        return ""
    return BY_NAME[k].looks_like if k else ""


def _assemble(ts, ch, ids, ext, fd, err, rtr, dlc, payloads, n, source) -> Frames:
    width = 64 if any(fd) or any(len(p) > 8 for p in payloads) else 8
    blob = b"".join(p.ljust(width, b"\0")[:width] for p in payloads)
    data = np.frombuffer(blob, dtype=np.uint8).reshape(len(payloads), width) if payloads else np.zeros((0, width), np.uint8)
    names = sorted(set(ch))
    lut = {c: i for i, c in enumerate(names)}
    codes = np.fromiter((lut[c] for c in ch), dtype=np.int16, count=len(ch))
    fr = build_frames(np.asarray(ts, float), codes, names, np.asarray(ids, np.uint32), ext, fd, err, rtr,
                      np.asarray(dlc, np.uint8), data.copy(), lines_read=n, source=source)
    return fr
