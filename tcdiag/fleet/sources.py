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
import datetime as _dt
import fnmatch
import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

from ..capture.formats import format_of_name, is_capture_name
from ..errors import TcdiagError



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


def _walk(root: Path, skip: set):
    """Files under ``root`` as found (symbolic links kept as the path they are found at; a linked
    folder followed once: a link loop is not walked twice), sorted; also the dangling links."""
    files, dangling, seen_dirs = [], [], set()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen_dirs or real in skip:
            dirnames[:] = []
            continue
        seen_dirs.add(real)
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and os.path.realpath(os.path.join(dirpath, d)) not in skip)
        for f in sorted(filenames):
            if f.startswith("."):
                continue
            p = os.path.join(dirpath, f)
            if os.path.isfile(p):
                files.append(Path(p))
            elif os.path.islink(p):
                dangling.append(Path(p))
    return sorted(files), dangling


def discover(srcs, exclude=(), skip_dirs=()) -> tuple[list[Source], list[Path], list[Path]]:
    """Captures under the given files/folders (recursive), the files ignored by name, and the
    dangling symbolic links met. A capture's path is where it was found, a symbolic link not resolved
    (its bus is where the link is); what it points at is its content, and the same content found
    twice is one capture (listed as a duplicate by :func:`tcdiag.fleet.ingest.ingest`)."""
    excl = {os.path.realpath(e) for e in exclude if e}
    skip = {os.path.realpath(d) for d in skip_dirs if d}
    found, ignored, dangling, seen = [], [], [], set()
    cwd = Path(os.path.abspath(os.getcwd()))
    for s in srcs:
        s = Path(s)
        if not s.exists():
            if s.is_symlink():
                dangling.append(Path(os.path.abspath(s)))
                continue
            raise FleetError(f"source not found: {s}")
        if s.is_dir():
            root = Path(os.path.abspath(s))
            files, dl = _walk(root, skip)
            dangling += dl
        else:
            p = Path(os.path.abspath(s))
            root = cwd if p.is_relative_to(cwd) else p.parent
            files = [p]
        for p in files:
            p = Path(os.path.abspath(p))
            if p in seen or os.path.realpath(p) in excl:
                continue
            seen.add(p)
            if not is_capture_name(p) or p.name.endswith((".truth.json", ".meta.json")):
                ignored.append(p)
                continue
            found.append(Source(path=p, rel=p.relative_to(root).as_posix(), size=p.stat().st_size))
    return found, ignored, dangling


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
            date = r.get("date") or None
            if date is not None:
                date = _check_date(date, f"{p}:{i}")
            rows.append(ManifestRow(r["bus"], r["district"], r.get("pattern") or None, r.get("serial") or None, date))
    return rows


def _check_date(text: str, where: str) -> str:
    """A manifest date: a real calendar day written ``YYYY-MM-DD``, else an error naming the line."""
    if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", text):
        raise FleetError(f"{where}: date {text!r} is not written YYYY-MM-DD")
    try:
        _dt.date.fromisoformat(text)
    except ValueError as e:
        raise FleetError(f"{where}: date {text!r} is not a calendar day ({e})") from None
    return text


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
    kind = format_of_name(p)
    try:
        if kind == "mf4":
            from ..capture.mf4 import header_start_s

            return header_start_s(p)
        if kind == "asc":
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
