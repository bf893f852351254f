"""Capture readers: one entry point, a registry keyed by suffix, content sniffing for the rest.

>>> from tcdiag.capture import read_capture
>>> frames = read_capture("bus.log")          # doctest: +SKIP
"""

from __future__ import annotations

import os
import stat
from contextlib import contextmanager
from pathlib import Path

from ..errors import CaptureFormatError
from .candump import read_candump_log, read_candump_screen, sniff_candump
from .frames import Frames, SkipReport
from .mf4 import read_mf4
from .pycan import read_python_can

FORMATS = {
    "candump-log": read_candump_log,
    "candump-screen": read_candump_screen,
    "asc": lambda p, strict=False: read_python_can(p, strict, ".asc"),
    "blf": lambda p, strict=False: read_python_can(p, strict, ".blf"),
    "trc": lambda p, strict=False: read_python_can(p, strict, ".trc"),
    "csv": lambda p, strict=False: read_python_can(p, strict, ".csv"),
    "mf4": read_mf4,
}
SUFFIXES = {".asc": "asc", ".blf": "blf", ".trc": "trc", ".csv": "csv", ".mf4": "mf4", ".mdf": "mf4"}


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
    import shutil
    import sys
    import tempfile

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
    suffixes = [s.lower() for s in p.suffixes]
    if suffixes and suffixes[-1] in (".gz", ".xz", ".bz2"):
        suffixes = suffixes[:-1]
    if suffixes and suffixes[-1] in SUFFIXES:
        return SUFFIXES[suffixes[-1]]
    from .candump import open_maybe_gzip

    with open_maybe_gzip(p) as fh:
        head = fh.read(8192)
    if head[:4] == b"LOGG":
        return "blf"
    if head[:3] == b"MDF" or head[:8] == b"UnFinMF ":  # an unfinalized MDF 4 (as CANedge loggers write)
        return "mf4"
    kind = sniff_candump(head)
    if kind:
        return kind
    if b"date " in head[:200].lower() and b"base " in head[:400].lower():
        return "asc"
    if not head.strip():
        return "candump-log"  # empty: let the reader report it
    raise CaptureFormatError(
        f"{p}: cannot tell the capture format from its name or content; supported: candump -l logs, candump "
        f"screen output, .asc, .blf, .trc, .csv (python-can), .mf4 (MDF 4 bus logging); pass --format to force one"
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
    if fmt == "candump-log":
        return FORMATS[fmt](path, strict=strict, on_read=on_read)
    fr = FORMATS[fmt](path, strict=strict)
    if on_read is not None:
        on_read()
    return fr


__all__ = ["Frames", "SkipReport", "read_capture", "detect_format", "materialized", "is_stream", "FORMATS"]
