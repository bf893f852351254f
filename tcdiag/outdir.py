"""Output folders that never mix two runs.

A command writes into a fresh temporary folder inside ``-o DIR``; only when it has finished are its
files moved into DIR, and a manifest (``tcdiag-run.json``: command, time, every file with its size
and SHA-256) written beside them. Files the previous run's manifest lists and this run did not
write are removed; an interrupted or failed run removes its temporary folder and leaves DIR as the
previous run left it. A non-empty DIR that no tcdiag run wrote (no manifest) is refused unless
``--force``.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import uuid
from pathlib import Path

from ._hashing import file_sha256 as _sha
from .errors import TcdiagError

MANIFEST = "tcdiag-run.json"


class OutputDirError(TcdiagError, ValueError):
    """An output folder cannot be used (a file, or someone else's non-empty folder)."""


class RunDir:
    """``with RunDir(out, force, command) as tmp:`` write into ``tmp``; ``.final(path)`` maps a path."""

    def __init__(self, out, force: bool = False, command: str = ""):
        self.out = Path(out)
        self.force = force
        self.command = command
        self.tmp: Path | None = None
        self.files: list[str] = []

    def __enter__(self) -> Path:
        o = self.out
        if o.exists() and not o.is_dir():
            raise OutputDirError(f"-o {o}: is a file; give a folder (it is created if new)")
        if o.exists() and not (o / MANIFEST).exists() and not self.force:
            others = [p.name for p in o.iterdir() if not p.name.startswith(".tcdiag-tmp-")]
            if others:
                raise OutputDirError(f"-o {o}: the folder has files no tcdiag run wrote ({', '.join(sorted(others)[:4])}"
                                     f"{', ...' if len(others) > 4 else ''}); choose an empty or new folder, or pass --force")
        self._created = not o.exists()
        o.mkdir(parents=True, exist_ok=True)
        for old in o.glob(".tcdiag-tmp-*"):  # what an earlier killed run left
            shutil.rmtree(old, ignore_errors=True)
        self.tmp = o / f".tcdiag-tmp-{uuid.uuid4().hex[:8]}"
        self.tmp.mkdir()
        return self.tmp

    def final(self, p) -> str:
        """Where a file written into the temporary folder ends up in the output folder."""
        p = Path(p)
        try:
            return str(self.out / p.relative_to(self.tmp))
        except ValueError:
            return str(p)

    def __exit__(self, et, ev, tb):
        if et is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            if self._created:  # a run that failed leaves no folder it made
                try:
                    self.out.rmdir()
                except OSError:
                    pass
            return False
        prev = {}
        mp = self.out / MANIFEST
        if mp.exists():
            try:
                prev = json.loads(mp.read_text()).get("files", {})
            except (OSError, ValueError):
                prev = {}
        new = {}
        for p in sorted(self.tmp.rglob("*")):
            if p.is_file():
                rel = p.relative_to(self.tmp).as_posix()
                new[rel] = {"bytes": p.stat().st_size, "sha256": _sha(p)}
        # move in: files first (each rename atomic), then drop what the previous run wrote and this one did not
        for rel in new:
            dst = self.out / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            if dst.is_dir():
                shutil.rmtree(dst)
            os.replace(self.tmp / rel, dst)
        for rel in prev:
            if rel not in new:
                (self.out / rel).unlink(missing_ok=True)
        shutil.rmtree(self.tmp, ignore_errors=True)
        man = {"command": self.command, "finished_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
               "files": new}
        t = self.out / f".{MANIFEST}.tmp"
        t.write_text(json.dumps(man, indent=2))
        os.replace(t, mp)
        self.files = list(new)
        return False
