"""Output folders: one rule for every command that writes a folder (``-o DIR``).

* A run writes into its own temporary folder inside DIR (``.tcdiag-tmp-*``); only when it has
  finished are its files moved into DIR, and a manifest (``tcdiag-run.json``: command, time, every
  file with its size and SHA-256) written beside them. An interrupted or failed run removes its
  temporary folder and leaves DIR as the previous run left it (a DIR it created is removed).
* One run at a time: a run holds a lock on DIR (``flock`` on the folder itself, released by the
  kernel when the process ends, however it ends); a second run into the same folder is refused in
  one line. Temporary folders an earlier killed run left are removed only under that lock.
* Nothing outside DIR is ever touched. The previous run's manifest says which files it wrote; a
  manifest that is not tcdiag's (not JSON, not its layout, a path that is absolute, has ``..`` or
  leads through a symbolic link) is refused, and a listed file is removed only if it is still a
  regular file of the size written, inside DIR.
* A non-empty DIR that no tcdiag run wrote (no manifest) is refused unless ``--force``. An output
  never replaces a folder, a symbolic link or anything but a regular file, with or without
  ``--force``; a regular file of the same name is replaced only if a tcdiag run wrote it (the
  manifest lists it) or with ``--force``.

Three shapes of output, one set of rules: :class:`RunDir` (a folder, staged: ``decode``,
``analyze``, ``simulate``, ``demo``, ``converter curves``, ``gap``, ``fleet report``),
:class:`BatchDir` (a folder of per-capture :class:`RunDir` s), :class:`RunFiles` (``-o`` names a
file: ``synth -o CAPTURE`` and the truth files beside it, staged the same way; the named files are
replaced, as the command line names them, but never a folder, a link or a special file) and
:class:`InPlaceDir` (a new or empty folder written where its files stay, because what it writes
records where they are: ``fleet demo``'s store names its captures; a failed run removes what it
wrote; no manifest, so no later run may remove it). :func:`refuse_foreign` is for ``live``, which writes as it goes.
"""

from __future__ import annotations

import datetime as _dt
import fnmatch
import json
import os
import shutil
import stat
import tempfile
from pathlib import Path, PurePosixPath

from ._hashing import file_sha256 as _sha
from .errors import TcdiagError

MANIFEST = "tcdiag-run.json"
TMP_PREFIX = ".tcdiag-tmp-"
MANIFEST_MAX_BYTES = 16 << 20
_LOCK_FDS: set = set()  # lock descriptors this process holds (a forked worker closes its copies)
COMMITTED: set = set()  # output folders whose run this process completed (an interrupt after that changes nothing)


class OutputDirError(TcdiagError, ValueError):
    """An output folder cannot be used (a file, someone else's folder or manifest, another run's)."""


def close_inherited_locks() -> None:
    """In a forked child: close the output-folder locks inherited from the parent, so that a warm
    worker does not keep a finished run's folder locked."""
    for fd in list(_LOCK_FDS):
        try:
            os.close(fd)
        except OSError:
            pass
    _LOCK_FDS.clear()


def _safe_rel(rel) -> str | None:
    """The manifest entry as a relative POSIX path inside the folder, or None if it is not one."""
    if not isinstance(rel, str) or not rel or "\x00" in rel or "\\" in rel:
        return None
    p = PurePosixPath(rel)
    if p.is_absolute() or any(part in ("", ".", "..") for part in rel.split("/")):
        return None
    return p.as_posix()


def _inside(root: Path, p: Path) -> bool:
    """True if ``p``'s parent folder, symbolic links resolved, is ``root`` or below it."""
    r = os.path.realpath(root)
    q = os.path.realpath(p.parent)
    return q == r or q.startswith(r.rstrip(os.sep) + os.sep)


class _Folder:
    """The checks, lock and manifest shared by a staged run (:class:`RunDir`) and a batch's folder
    (:class:`BatchDir`)."""

    def __init__(self, out, force: bool = False, command: str = "", expect=()):
        self.out = Path(out)
        self.force = force
        self.command = command
        self.expect = tuple(expect)
        self.prev: dict = {}
        self._fd: int | None = None
        self._created = False

    # -- checks --------------------------------------------------------------------------
    def _err(self, why: str) -> OutputDirError:
        return OutputDirError(f"-o {self.out}: {why}")

    def _read_manifest(self) -> dict:
        mp = self.out / MANIFEST
        if not os.path.lexists(mp):
            return {}
        why = None
        try:
            st = os.lstat(mp)
            if not stat.S_ISREG(st.st_mode):
                why = "is not a regular file"
            elif st.st_size > MANIFEST_MAX_BYTES:
                why = f"is {st.st_size:,} bytes"
            else:
                m = json.loads(mp.read_text(encoding="utf-8"))
                files = m.get("files") if isinstance(m, dict) else None
                if not isinstance(files, dict):
                    why = "has no list of files"
                else:
                    for rel, v in files.items():
                        if _safe_rel(rel) is None:
                            why = f"lists {rel!r}, a path outside the folder"
                            break
                        if not isinstance(v, dict) or not isinstance(v.get("bytes"), int) or not isinstance(v.get("sha256"), str):
                            why = f"lists {rel!r} without its size and SHA-256"
                            break
                        if not _inside(self.out, self.out / rel):
                            why = f"lists {rel!r}, which leads outside the folder through a symbolic link"
                            break
                    else:
                        return files
        except (OSError, ValueError, UnicodeDecodeError) as e:
            why = f"cannot be read ({type(e).__name__})"
        if self.force:
            return {}  # --force: someone else's folder; its manifest is not trusted to remove anything
        raise self._err(f"{MANIFEST} is not a tcdiag run manifest ({why}); nothing was changed. Choose another "
                        "folder, or pass --force to write into it (no file it lists is removed then)")

    def _check_dst(self, rel: str) -> None:
        """Raise unless a run may put its file ``rel`` at DIR/rel."""
        dst = self.out / rel
        parts = PurePosixPath(rel).parts
        for k in range(1, len(parts)):  # every folder on the way: a real folder inside DIR, or absent
            q = self.out.joinpath(*parts[:k])
            if os.path.islink(q) or (q.exists() and not q.is_dir()):
                raise self._err(f"{q} is {'a symbolic link' if os.path.islink(q) else 'a file'} where this run writes the "
                                f"folder {'/'.join(parts[:k])}; move it away (nothing was changed)")
        if not os.path.lexists(dst):
            return
        st = os.lstat(dst)
        if stat.S_ISDIR(st.st_mode):
            raise self._err(f"{dst} is a folder, and this run writes a file of that name; tcdiag never replaces a folder "
                            "(not even with --force): move it away or choose another -o")
        if not stat.S_ISREG(st.st_mode):
            raise self._err(f"{dst} is {'a symbolic link' if stat.S_ISLNK(st.st_mode) else 'not a regular file'}, and this "
                            "run writes a file of that name; tcdiag replaces only regular files: move it away")
        if rel not in self.prev and not self.force:
            raise self._err(f"{dst} exists and no tcdiag run wrote it (the manifest does not list it); move it away, "
                            "or pass --force to replace it")

    def _open(self) -> None:
        o = self.out
        if o.exists() and not o.is_dir():
            raise self._err("is a file; give a folder (it is created if new)")
        try:
            if o.exists() and not os.path.lexists(o / MANIFEST) and not self.force:
                others = [p.name for p in o.iterdir() if not p.name.startswith(TMP_PREFIX)]
                if others:
                    raise self._err(f"the folder has files no tcdiag run wrote ({', '.join(sorted(others)[:4])}"
                                    f"{', ...' if len(others) > 4 else ''}); choose an empty or new folder, or pass --force")
            self._created = not o.exists()
            o.mkdir(parents=True, exist_ok=True)
            fd = os.open(o, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError as e:
            raise self._err(f"cannot use the folder: {e.strerror or e}") from None
        self._lock(fd)
        try:
            self.prev = self._read_manifest()
            for rel in self.expect:
                self._check_dst(rel)
            for old in o.glob(TMP_PREFIX + "*"):  # what an earlier killed run left (no run is alive: we hold the lock)
                if old.is_dir() and not old.is_symlink():
                    shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            self._close(failed=True)
            raise

    def _lock(self, fd: int) -> None:
        """Hold the folder's lock (``fd``: the folder opened), or refuse: another run holds it."""
        import fcntl

        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise self._err("another tcdiag run is writing into this folder now; wait for it to end, or choose "
                            "another folder") from None
        self._fd = fd
        _LOCK_FDS.add(fd)

    def _close(self, failed: bool) -> None:
        if failed and self._created:  # a run that failed leaves no folder it made
            try:
                self.out.rmdir()
            except OSError:
                pass
        if self._fd is not None:
            _LOCK_FDS.discard(self._fd)
            os.close(self._fd)
            self._fd = None

    def _write_manifest(self, files: dict, **extra) -> None:
        man = {"tcdiag_manifest": 1, "command": self.command,
               "finished_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "files": files, **extra}
        t = self.out / f".{MANIFEST}.tmp"
        try:
            t.write_text(json.dumps(man, indent=2))
            os.replace(t, self.out / MANIFEST)
        finally:
            if os.path.lexists(t):
                os.unlink(t)

    def _remove_stale(self, keep) -> None:
        """Remove what the previous run wrote and this one did not: only regular files inside DIR,
        still of the size written."""
        for rel, v in self.prev.items():
            if rel in keep:
                continue
            p = self.out / rel
            try:
                st = os.lstat(p)
            except OSError:
                continue
            if stat.S_ISREG(st.st_mode) and st.st_size == v.get("bytes") and _inside(self.out, p):
                p.unlink()


class _Staged:
    """What a staged run shares: its files are written into ``self.tmp`` and moved into
    ``self._dest()`` by ``self._commit()`` when the run finishes; the temporary folder goes whatever
    happens, and ``self._release(failed)`` unlocks (and removes a folder it made, when failed)."""

    tmp: Path | None

    def final(self, p) -> str:
        """Where a file written into the temporary folder ends up."""
        p = Path(p)
        try:
            return str(self._dest() / p.relative_to(self.tmp))
        except ValueError:
            return str(p)

    def __exit__(self, et, ev, tb):
        ok = False
        try:
            if et is None:
                self._commit()
                ok = True
        finally:
            if self.tmp is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
            self._release(failed=not ok)
        return False


class RunDir(_Staged, _Folder):
    """``with RunDir(out, force, command) as tmp:`` write into ``tmp``; ``.final(path)`` maps a path.

    ``expect``: names the run will write, checked before it starts (a user's folder named
    ``signals.parquet`` refuses the run before any reading, not after it)."""

    def __init__(self, out, force: bool = False, command: str = "", expect=()):
        super().__init__(out, force, command, expect)
        self.tmp: Path | None = None
        self.files: list[str] = []

    def _dest(self) -> Path:
        return self.out

    def _release(self, failed: bool) -> None:
        self._close(failed=failed)

    def __enter__(self) -> Path:
        self._open()
        try:
            self.tmp = Path(tempfile.mkdtemp(prefix=TMP_PREFIX, dir=self.out))
        except OSError as e:
            self._close(failed=True)
            raise self._err(f"cannot write into the folder: {e.strerror or e}") from None
        return self.tmp

    def _commit(self) -> None:
        new = {}
        for p in sorted(self.tmp.rglob("*")):
            if p.is_symlink() or not (p.is_file() or p.is_dir()):
                raise self._err(f"the run wrote {p.name}, which is not a regular file")
            if p.is_file():
                rel = p.relative_to(self.tmp).as_posix()
                new[rel] = {"bytes": p.stat().st_size, "sha256": _sha(p)}
        for rel in new:  # every destination checked before anything moves: a refused run changes nothing
            self._check_dst(rel)
        # the manifest first lists both runs' files (a crash while moving leaves none unaccounted for),
        # then the files move in (each rename atomic), then what only the previous run wrote goes;
        # an interrupt meanwhile waits until the folder is whole (it is a few renames)
        from ._procs import held

        with held():
            self._write_manifest({**{k: v for k, v in self.prev.items() if k not in new}, **new}, complete=False)
            for rel in new:
                dst = self.out / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(self.tmp / rel, dst)
            self._remove_stale(new)
            self._write_manifest(new)
            self.files = list(new)
            COMMITTED.add(str(self.out))


class RunFiles(_Staged):
    """``with RunFiles(path, names, command) as tmp:`` a run whose ``-o`` names a file (``synth -o
    CAPTURE``): it writes ``names`` (the file's own name and the files named after it) into ``tmp``;
    when it has finished they move into the file's folder, each rename atomic. Refused before the
    run starts, and again before anything moves: a destination that is a folder, a symbolic link or
    not a regular file (never replaced). The folder is locked for the run (as a :class:`RunDir`
    locks its own); temporary folders a killed run left are removed under the lock. An interrupted
    or failed run leaves nothing (a folder it created is removed)."""

    def __init__(self, path, names, command: str = ""):
        self.path = Path(path)
        self.names = tuple(names)
        self._folder = _Folder(self.path.parent if str(self.path.parent) else Path("."), False, command)
        self.tmp: Path | None = None
        self.files: list[str] = []

    def _err(self, why: str) -> OutputDirError:
        return OutputDirError(f"-o {self.path}: {why}")

    def _check(self, name: str) -> None:
        dst = self._folder.out / name
        if not os.path.lexists(dst):
            return
        st = os.lstat(dst)
        if stat.S_ISDIR(st.st_mode):
            raise self._err(f"{dst} is a folder, and this run writes a file of that name; tcdiag never replaces a folder: "
                            "move it away or choose another -o")
        if not stat.S_ISREG(st.st_mode):
            raise self._err(f"{dst} is {'a symbolic link' if stat.S_ISLNK(st.st_mode) else 'not a regular file'}, and this "
                            "run writes a file of that name; tcdiag replaces only regular files: move it away")

    def __enter__(self) -> Path:
        f = self._folder
        if os.path.lexists(self.path) and os.path.isdir(self.path) and not os.path.islink(self.path):
            raise self._err("is a folder; give the file to write")
        for name in self.names:  # before any folder is made or locked
            self._check(name)
        o = f.out
        if os.path.lexists(o) and not o.is_dir():
            raise self._err(f"{o} is a file, where this run writes into a folder")
        try:
            f._created = not o.exists()
            o.mkdir(parents=True, exist_ok=True)
            fd = os.open(o, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError as e:
            raise self._err(f"cannot use the folder {o}: {e.strerror or e}") from None
        f._lock(fd)
        try:
            for old in o.glob(TMP_PREFIX + "*"):  # what an earlier killed run left (no run is alive: we hold the lock)
                if old.is_dir() and not old.is_symlink():
                    shutil.rmtree(old, ignore_errors=True)
            self.tmp = Path(tempfile.mkdtemp(prefix=TMP_PREFIX, dir=o))
        except OSError as e:
            f._close(failed=True)
            raise self._err(f"cannot write into the folder {o}: {e.strerror or e}") from None
        return self.tmp

    def _dest(self) -> Path:
        return self._folder.out

    def _release(self, failed: bool) -> None:
        self._folder._close(failed=failed)

    def _commit(self) -> None:
        new = sorted(p.name for p in self.tmp.iterdir())
        for name in new:
            q = self.tmp / name
            if name not in self.names or q.is_symlink() or not q.is_file():
                raise self._err(f"the run wrote {name}, which is not one of the files it names")
        for name in new:  # every destination checked before anything moves: a refused run changes nothing
            self._check(name)
        from ._procs import held

        with held():
            for name in new:
                os.replace(self.tmp / name, self._folder.out / name)
            self.files = [str(self._folder.out / n) for n in new]
            COMMITTED.add(str(self.path))


class InPlaceDir(_Folder):
    """``with InPlaceDir(out, command, what) as out:`` a run that writes a new or empty folder in
    place (not staged), because what it writes records where its files are (``fleet demo``: the
    store names its captures by path). Refused unless the folder is new or empty (``what`` says what
    the command writes there); locked for the run; an interrupted or failed run removes everything
    it wrote (and the folder, if it made it). No manifest: the folder is data that lives on (later
    ingests add to its store), not a run's output that another run into it may replace and remove —
    a later ``-o`` into it is refused as any folder no tcdiag run wrote."""

    def __init__(self, out, command: str = "", what: str = ""):
        super().__init__(out, False, command)
        self.what = what

    def __enter__(self) -> Path:
        o = self.out
        if os.path.lexists(o) and (os.path.islink(o) or not o.is_dir()):
            raise self._err(f"is {'a symbolic link' if os.path.islink(o) else 'a file'}; {self.what}")
        if o.exists() and any(o.iterdir()):
            raise self._err(f"is not empty; {self.what}")
        self._open()
        return o

    def __exit__(self, et, ev, tb):
        ok = False
        try:
            if et is None:
                COMMITTED.add(str(self.out))
                ok = True
        finally:
            if not ok:  # the folder was empty when the run began: everything in it is the run's
                for p in list(self.out.iterdir()) if self.out.is_dir() else ():
                    if p.is_dir() and not p.is_symlink():
                        shutil.rmtree(p, ignore_errors=True)
                    else:
                        p.unlink(missing_ok=True)
            self._close(failed=not ok)
        return False


class BatchDir(_Folder):
    """The folder of a batch (``decode A B C -o DIR``): each capture's subfolder is a
    :class:`RunDir` of its own; this holds the lock and writes ``batch.json`` and the manifest."""

    def __enter__(self):
        self._open()
        return self

    def write(self, name: str, text: str, folders=()) -> Path:
        """Write the batch's own file (atomically) and the manifest that lists it."""
        self._check_dst(name)
        dst = self.out / name
        fd, t = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=self.out)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(t, dst)
        finally:
            if os.path.lexists(t):
                os.unlink(t)
        files = {name: {"bytes": dst.stat().st_size, "sha256": _sha(dst)}}
        self._remove_stale(files)
        self._write_manifest(files, folders=sorted(folders))
        return dst

    def __exit__(self, et, ev, tb):
        self._close(failed=et is not None and not any(self.out.iterdir()))
        return False


def refuse_foreign(out, force: bool = False, allow=()) -> None:
    """For a command that writes as it goes (no staging): refuse a non-empty folder none of whose
    entries it would write (``allow``: glob patterns of its own names) unless ``force``."""
    o = Path(out)
    if o.exists() and not o.is_dir():
        raise OutputDirError(f"-o {o}: is a file; give a folder (it is created if new)")
    if force or not o.exists():
        return

    others = [p.name for p in o.iterdir() if not any(fnmatch.fnmatch(p.name, a) for a in allow)]
    if others:
        raise OutputDirError(f"-o {o}: the folder has files this command does not write ({', '.join(sorted(others)[:4])}"
                             f"{', ...' if len(others) > 4 else ''}); choose an empty or new folder, or pass --force")
