"""Capture readers: one entry point over the format registry (:mod:`tcdiag.capture.formats`: suffixes,
magic bytes and content sniffing, reader).

>>> from tcdiag.capture import read_capture
>>> frames = read_capture("bus.log")          # doctest: +SKIP
"""

from __future__ import annotations

import os
import shutil
import stat
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

from ..errors import CaptureFormatError, option
from .formats import BY_NAME, NAMES, format_of_name, read_head, sniff
from .frames import Frames, SkipReport

FORMATS = {n: BY_NAME[n] for n in NAMES}  # name -> CaptureFormat (tcdiag.capture.formats: the one registry)


def is_stream(path) -> bool:
    """True for ``-`` (stdin) and for what is not a regular file or a folder: a pipe, a FIFO, a
    character device (``/dev/stdin`` of ``cat x | tcdiag info /dev/stdin``)."""
    if str(path) == "-":
        return True
    try:
        m = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(m) or stat.S_ISDIR(m))


@contextmanager
def materialized(path):
    """A capture as a regular file: the file itself, or for a stream (:func:`is_stream`) every one
    of its bytes copied to a temporary file first (removed afterwards, also on an interrupt).

    A stream can be read once: sniffing its format and then reading it would lose the bytes the
    sniffing took (a pipe's first 4096 bytes), and the split reader, the hash of the capture and
    the binary formats need a file they can seek in. Memory stays bounded (1 MiB at a time); a
    compressed stream is copied compressed, its suffix kept for the format."""
    if not is_stream(path):
        yield Path(path)
        return

    name = str(path)
    suffix = "".join(Path(name).suffixes[-2:]) if name != "-" else ""
    fd, tmp = tempfile.mkstemp(prefix="tcdiag-stream-", suffix=suffix)
    try:
        with os.fdopen(fd, "wb") as dst:
            if name == "-":
                shutil.copyfileobj(sys.stdin.buffer, dst, 1 << 20)
            else:
                with open(name, "rb") as src:
                    shutil.copyfileobj(src, dst, 1 << 20)
        yield Path(tmp)
    finally:
        os.unlink(tmp)


def detect_format(path: str | Path) -> str:
    """Format name from the suffix (ignoring .gz), else from the content."""
    p = Path(path)
    if not p.exists():
        raise CaptureFormatError(f"capture not found: {p}")
    if p.is_dir():
        raise CaptureFormatError(f"{p}: is a folder; give a capture file (for a folder of captures: tcdiag fleet ingest)")
    named = format_of_name(p)
    if named:
        return named
    head = read_head(p)
    kind = sniff(head)
    if kind:
        return kind
    if not head.strip():
        return "candump-log"  # empty: let the reader report it
    raise CaptureFormatError(
        f"{p}: cannot tell the capture format from its name or content; supported: candump -l logs, candump "
        f"screen output, .asc, .blf, .trc, .csv (python-can), .mf4 (MDF 4 bus logging); pass {option('fmt')} to force one"
    )


def read_capture(path: str | Path, fmt: str | None = None, strict: bool = False, on_read=None) -> Frames:
    """Read any supported capture into a :class:`Frames` table. ``on_read()``, when given, is
    called as soon as this process has read its share of the file's bytes, before the frames are
    joined and their clock checked (the decode job starts hashing the file there, on a core the
    reader no longer needs). ``-`` reads stdin; a pipe or FIFO is read whole (:func:`materialized`)."""
    if is_stream(path):
        with materialized(path) as real:
            fr = read_capture(real, fmt, strict, on_read)
        fr.source = str(path)
        return fr
    if fmt and Path(path).is_dir():
        detect_format(path)  # the folder error
    fmt = fmt or detect_format(path)
    if fmt not in FORMATS:
        raise CaptureFormatError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    return FORMATS[fmt].read(path, strict=strict, on_read=on_read)


__all__ = ["Frames", "SkipReport", "read_capture", "detect_format", "materialized", "is_stream", "FORMATS"]
