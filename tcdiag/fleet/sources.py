"""Which files of a fleet are captures, whose bus they are, and what their content is (hash).

Assignment, in order:

1. a manifest CSV (``--manifest``) with columns ``bus`` and ``district`` and one of
   ``pattern`` (a glob on the capture's path, matched against its absolute path and its path
   relative to the source folder; ``**`` spans folders) or ``serial`` (a logger serial: matched
   against every folder name and the file name's leading part, as loggers such as CANedge name
   their folders by serial). An optional ``date`` column overrides the capture's own date. The first
   matching row wins.
2. else the folder layout ``DISTRICT/BUS/...`` relative to the source folder given on the command
   line (a capture given as a file: relative to the current directory, when it lies under it).

A capture that neither assigns is *listed* (``unassigned``) and recorded, never guessed.
"""

from __future__ import annotations

import csv
import fnmatch
import hashlib
from dataclasses import dataclass
from pathlib import Path

from ..errors import TcdiagError

CAPTURE_SUFFIXES = {".log", ".candump", ".asc", ".blf", ".trc", ".csv", ".mf4", ".mdf"}
COMPRESSED = {".gz", ".xz", ".bz2"}


class FleetError(TcdiagError, ValueError):
    """A fleet command cannot go on (bad manifest, bad store, no sources)."""


@dataclass
class Source:
    """One capture found: absolute path, path relative to its source folder, size (bytes), bus,
    district, date override, how assigned, content digest."""
    path: Path            # absolute
    rel: str              # relative to the source root it was found under (posix)
    size: int
    bus: str | None = None
    district: str | None = None
    date: str | None = None  # from the manifest, if it says
    how: str = ""            # "manifest:pattern", "manifest:serial", "layout", ""
    digest: str | None = None


def is_capture_name(p: Path) -> bool:
    """True for a capture's file name (.log, .asc, .blf, .trc, .csv, .mf4, .mdf, .candump; also
    compressed)."""
    suf = [s.lower() for s in p.suffixes]
    if suf and suf[-1] in COMPRESSED:
        suf = suf[:-1]
    return bool(suf) and suf[-1] in CAPTURE_SUFFIXES


def discover(srcs, exclude=()) -> tuple[list[Source], list[Path]]:
    """Captures under the given files/folders (recursive); also the files ignored by name."""
    excl = {Path(e).resolve() for e in exclude if e}
    found, ignored, seen = [], [], set()
    cwd = Path.cwd().resolve()
    for s in srcs:
        s = Path(s)
        if not s.exists():
            raise FleetError(f"source not found: {s}")
        if s.is_dir():
            root = s.resolve()
            files = sorted(p for p in root.rglob("*") if p.is_file())
        else:
            p = s.resolve()
            root = cwd if p.is_relative_to(cwd) else p.parent
            files = [p]
        for p in files:
            p = p.resolve()
            if p in excl or p in seen or any(part.startswith(".") for part in p.relative_to(root).parts):
                continue
            seen.add(p)
            if not is_capture_name(p) or p.name.endswith((".truth.json", ".meta.json")):
                ignored.append(p)
                continue
            found.append(Source(path=p, rel=p.relative_to(root).as_posix(), size=p.stat().st_size))
    return found, ignored


@dataclass
class ManifestRow:
    """One manifest row: bus, district, a path pattern or a logger serial, an optional date."""
    bus: str
    district: str
    pattern: str | None = None
    serial: str | None = None
    date: str | None = None


def load_manifest(path) -> list[ManifestRow]:
    """Rows of a fleet manifest CSV (bus, district, pattern or serial, optional date); a bad manifest
    is an error naming the line."""
    p = Path(path)
    if not p.is_file():
        raise FleetError(f"manifest not found: {p}")
    with open(p, newline="", encoding="utf-8-sig") as fh:
        rd = csv.DictReader(fh)
        cols = {c.strip().lower() for c in (rd.fieldnames or [])}
        if not {"bus", "district"} <= cols or not ({"pattern", "serial"} & cols):
            raise FleetError(f"{p}: a manifest needs columns bus, district and pattern or serial; it has "
                             f"{', '.join(sorted(cols)) or 'none'}")
        rows = []
        for i, r in enumerate(rd, start=2):
            r = {k.strip().lower(): (v or "").strip() for k, v in r.items() if k}
            if not r.get("bus") or not r.get("district") or not (r.get("pattern") or r.get("serial")):
                raise FleetError(f"{p}:{i}: bus, district and a pattern or serial are required")
            rows.append(ManifestRow(r["bus"], r["district"], r.get("pattern") or None, r.get("serial") or None,
                                    r.get("date") or None))
    return rows


def _match(row: ManifestRow, src: Source) -> bool:
    if row.pattern:
        pat = row.pattern
        return any(fnmatch.fnmatchcase(c, pat) or fnmatch.fnmatchcase(c, "*/" + pat) for c in (src.path.as_posix(), src.rel))
    parts = src.path.parts[:-1] + (src.path.name.split(".")[0],)
    return any(part == row.serial or part.startswith(row.serial + "_") or part.startswith(row.serial + "-")
               for part in parts)


def assign(sources: list[Source], manifest: list[ManifestRow] | None) -> None:
    """Set each source's bus and district from the manifest (first match) or the DISTRICT/BUS/ folder
    layout; unassigned stay None."""
    for s in sources:
        if manifest:
            for row in manifest:
                if _match(row, s):
                    s.bus, s.district, s.date = row.bus, row.district, row.date
                    s.how = "manifest:" + ("pattern" if row.pattern else "serial")
                    break
            continue
        parts = s.rel.split("/")
        if len(parts) >= 3:
            s.district, s.bus, s.how = parts[0], parts[1], "layout"


def file_digest(path: Path) -> str:
    """BLAKE2b-128 of the file's bytes (the identity of a capture's content)."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def capture_start_s(path) -> float | None:
    """The absolute start time (s since 1970) a capture's header states, or None: an MF4's header
    block (its start time, UTC or local as flagged) or a Vector ASC's first ``Begin Triggerblock``
    date, else its ``date`` line (the time its frames' times count from, as python-can's ASC reader
    takes it: local time, parsed by that reader, in this machine's zone). For captures whose
    frames carry times from their file's start (an ASC's are relative), this dates the trip."""
    p = Path(path)
    suf = [x.lower() for x in p.suffixes]
    if suf and suf[-1] in COMPRESSED:
        suf = suf[:-1]
    kind = suf[-1] if suf else ""
    try:
        if kind in (".mf4", ".mdf"):
            from ..capture.mf4 import header_start_s

            return header_start_s(p)
        if kind == ".asc":
            import re

            from can.io.asc import ASCReader

            from ..capture.candump import open_maybe_gzip

            with open_maybe_gzip(p) as fh:
                head = fh.read(4096).decode("utf-8", "replace")
            # "Begin Triggerblock Thu Jan 02 03:04:05.250 2025", "date Thu Jan 2 03:04:05.250 pm 2025"
            m = (re.search(r"^\s*begin\s+triggerblock\s+\w+\s+(.+?)\s*$", head, re.M | re.I)
                 or re.search(r"^\s*date\s+\w+\s+(.+?)\s*$", head, re.M | re.I))
            return ASCReader._datetime_to_timestamp(m.group(1)) if m else None
    except (OSError, ValueError, EOFError):
        return None
    return None
