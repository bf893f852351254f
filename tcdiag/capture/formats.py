"""The capture formats, declared once: name, what a file name says, what the first bytes say, reader.

Every place that asks "is this a capture, and which format?" asks here: ``read_capture`` and
``detect_format`` (decode, info, analyze, live's replay, the gap diagnosis), the folder search of
a batch (``tcdiag decode DIR``, ``analyze DIR``) and of the fleet (``fleet/sources.py``), a
reader's hint when a file is not what its name says, the fleet's capture start time.

A new format: a reader ``read_x(path, strict=False) -> Frames`` in its own module of this package
and one :class:`CaptureFormat` row in :data:`REGISTRY` (its suffixes, its magic bytes or a sniff
test) and its name in :data:`NAMES`; nothing else changes (the CLI's ``--format`` help lists the
names: docs/cli.md too).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .candump import open_maybe_gzip, read_candump_log, read_candump_screen, sniff_candump
from .mf4 import read_mf4
from .pycan import read_python_can

COMPRESSED = (".gz", ".xz", ".bz2")  # read through (candump.open_maybe_gzip); the suffix before them names the format
HEAD_BYTES = 8192  # what content sniffing reads (decompressed)


@dataclass(frozen=True)
class CaptureFormat:
    """One capture format.

    ``suffixes``: a file named so (before a compression suffix) is this format, unread;
    ``names``: a capture's name that says nothing of the format (its content decides);
    ``magic``: first bytes that say it; ``sniff``: a test of the first bytes (text formats);
    ``kind``: the format in a message ("not a {kind} file"); ``looks_like``: what a file whose
    content says this format looks like ("its content looks like {looks_like}")."""

    name: str
    kind: str
    looks_like: str
    reader: Callable  # reader(path, strict=False) -> Frames
    suffixes: tuple = ()
    names: tuple = ()
    magic: tuple = ()
    sniff: Callable[[bytes], bool] | None = field(default=None, compare=False)

    def read(self, path, strict: bool = False, on_read=None):
        """Read a file of this format into :class:`Frames` (``on_read``: see ``read_capture``)."""
        f = self.reader
        if self.name == "candump-log":  # the one reader that reads in parallel and says when its bytes are read
            return f(path, strict=strict, on_read=on_read)
        fr = f(path, strict=strict)
        if on_read is not None:
            on_read()
        return fr


def _candump(kind: str) -> Callable[[bytes], bool]:
    def test(head: bytes) -> bool:
        return sniff_candump(head) == kind

    return test


def _python_can(suffix: str) -> Callable:
    def read(path, strict: bool = False):
        return read_python_can(path, strict, suffix)

    return read


def _asc(head: bytes) -> bool:
    return b"date " in head[:200].lower() and b"base " in head[:400].lower()


# in the order content sniffing tries them
REGISTRY: tuple[CaptureFormat, ...] = (
    CaptureFormat("blf", "BLF", "a BLF file", _python_can(".blf"), suffixes=(".blf",), magic=(b"LOGG",)),
    CaptureFormat("mf4", "MDF 4", "an MDF 4 file", read_mf4, suffixes=(".mf4", ".mdf"),
                  magic=(b"MDF", b"UnFinMF ")),  # UnFinMF: an unfinalized MDF 4 (as CANedge loggers write)
    CaptureFormat("candump-log", "candump -l log", "a candump -l log", read_candump_log,
                  names=(".log", ".candump"), sniff=_candump("candump-log")),
    CaptureFormat("candump-screen", "candump screen output", "candump screen output", read_candump_screen,
                  names=(".log", ".candump"), sniff=_candump("candump-screen")),
    CaptureFormat("asc", "Vector ASC", "a Vector ASC file", _python_can(".asc"), suffixes=(".asc",), sniff=_asc),
    CaptureFormat("trc", "PEAK TRC", "a PEAK TRC file", _python_can(".trc"), suffixes=(".trc",)),
    CaptureFormat("csv", "python-can CSV", "a python-can CSV file", _python_can(".csv"), suffixes=(".csv",)),
)
BY_NAME = {f.name: f for f in REGISTRY}
# the order ``--format`` lists them in
NAMES = ("candump-log", "candump-screen", "asc", "blf", "trc", "csv", "mf4")
BY_SUFFIX = {s: f for f in REGISTRY for s in f.suffixes}
CAPTURE_SUFFIXES = frozenset(s for f in REGISTRY for s in f.suffixes + f.names)


def capture_names_text() -> str:
    """The capture names, for a message: ".log, .candump, .blf, ..., .gz/.xz/.bz2 of those"."""
    seen = dict.fromkeys(s for n in ("candump-log",) + NAMES for s in BY_NAME[n].names + BY_NAME[n].suffixes)
    return ", ".join(seen) + ", " + "/".join(COMPRESSED) + " of those"


def base_suffix(path) -> str:
    """A file name's last suffix, lower case, after dropping one compression suffix (``.log.gz`` ->
    ``.log``); "" if none."""
    suf = [s.lower() for s in Path(path).suffixes]
    if suf and suf[-1] in COMPRESSED:
        suf = suf[:-1]
    return suf[-1] if suf else ""


def is_capture_name(path) -> bool:
    """True for a capture's file name: a format's suffix or a candump name (.log, .candump), also
    compressed."""
    return base_suffix(path) in CAPTURE_SUFFIXES


def format_of_name(path) -> str | None:
    """The format a file's name says (``x.blf.gz`` -> "blf"), or None (the content decides)."""
    f = BY_SUFFIX.get(base_suffix(path))
    return f.name if f else None


def sniff(head: bytes) -> str | None:
    """The format a file's first bytes say, or None."""
    for f in REGISTRY:
        if any(head.startswith(m) for m in f.magic) or (f.sniff is not None and f.sniff(head)):
            return f.name
    return None


def read_head(path, n: int = HEAD_BYTES) -> bytes:
    """A capture's first ``n`` bytes, decompressed."""
    with open_maybe_gzip(path) as fh:
        return fh.read(n)


__all__ = ["CaptureFormat", "REGISTRY", "BY_NAME", "NAMES", "COMPRESSED", "CAPTURE_SUFFIXES", "base_suffix",
           "is_capture_name", "format_of_name", "capture_names_text", "sniff", "read_head"]
