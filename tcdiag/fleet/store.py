"""The fleet store: a Parquet dataset any tool reads without tcdiag, that stays fast as it grows.

::

    STORE/
      fleet.json                                        store format, kind
      .lock                                             the ingest lock (an OS file lock; who holds it)
      trips/part-<key>.parquet                          one row per capture, as a worker lands it
      trips/c-<n>t-<rows>r-<id>.parquet                 compacted: many trips, one row group per district
      states/district=D/week=YYYY-Www/part-<key>.parquet      a capture's per-sample states (+ bus, date, trip)
      states/district=D/week=YYYY-Www/c-<n>t-<rows>r-<id>.parquet   compacted: many captures of D's week
      gap/part-<key>.parquet, gap/c-*.parquet           one row per bus diagnosed with --gap (GAP_SCHEMA)
      errors/part-<id>.parquet, errors/c-*.parquet      one row per capture that failed (file, stage, message)
      runs/run-<utc>.json                               what each ingest run did
      quarantine/                                       unreadable files set aside, and why (quarantine.jsonl)

**Landing.** A worker writes each capture's states part, then its trips part, each under a temporary
dot-name renamed into place: a reader never sees half a file (pyarrow, pandas and Dask skip dot-files;
DuckDB's ``*.parquet`` glob does not match the ``.tmp`` suffix). The trips part is the mark that a trip
is done.

**Compaction** (the ingest's last step, under the lock; see :meth:`Store.compact`): the parts of a table
(or of a states partition) are merged into one compacted file; compacted files of the same size class
(``floor(log8(trips))``) are merged when eight of them exist, so a table of N trips is O(log N) files and
each row is rewritten O(log N) times (size-tiered, as an LSM tree; Delta Lake's OPTIMIZE bins small
files towards a target size the same way). A states file stops growing at :data:`STATES_TARGET_ROWS`.
A compaction writes its new file (temporary name, rename), then deletes the files it replaces; the new
file's footer lists what it replaces (``tcdiag.replaces``), and a landed part wins over a compacted row
with its key. So a crash between the rename and the deletes leaves files a reader can resolve, and the
next ingest finishes the deletes; a reader that lists the folder in that instant may see both, except
tcdiag's own reader (:meth:`Store.read_rows`), which resolves them, and retries if a file it listed has
gone since: it always reads one consistent snapshot.

**Deletes** (a changed capture, a healed one) rewrite the compacted file without the rows (copy on
write), the same way.

**Schema evolution.** Files are read each with its own schema and unified: a column added to a table
later reads as null in older files (pyarrow's ``promote_options="default"``); compaction rewrites to
the union. Outside tcdiag: ``pyarrow.dataset.dataset(..., schema=...)`` or DuckDB's ``union_by_name``.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import re
import socket
import sys
import time
import uuid
from pathlib import Path
from urllib.parse import quote, unquote

import pyarrow as pa
import pyarrow.parquet as pq

from ..converter.states import STATE_NAMES
from .sources import FleetError

FORMAT = 2
# the converter states (tcdiag.converter.states) as column-name parts: no_flow, regime_1, ..., stall_at_stop, ...
STATE_KEYS = tuple(n.replace("-", "_") for n in STATE_NAMES)

TRIP_SCHEMA = pa.schema([
    ("key", pa.string()), ("source", pa.string()), ("source_rel", pa.string()), ("source_bytes", pa.int64()),
    ("content_hash", pa.string()), ("bus", pa.string()), ("district", pa.string()), ("date", pa.string()),
    ("week", pa.string()), ("start_utc", pa.string()), ("assigned_by", pa.string()),
    ("frames", pa.int64()), ("samples", pa.int64()), ("skipped_lines", pa.int64()), ("unknown_frames", pa.int64()),
    ("duration_s", pa.float64()), ("moving_s", pa.float64()), ("distance_mi", pa.float64()),
    ("battery_energy_wh", pa.float64()), ("kwh_per_mile", pa.float64()),
    ("pack_energy_wh", pa.float64()), ("pack_kwh_per_mile", pa.float64()), ("pack_energy_method", pa.string()),
    ("motor_traction_wh", pa.float64()), ("motor_regen_wh", pa.float64()),
    ("converter_loss_wh", pa.float64()),
    *[(f"converter_loss_{k}_wh", pa.float64()) for k in STATE_KEYS],
    *[(f"time_{k}_s", pa.float64()) for k in STATE_KEYS],
    ("engine_braking_wh", pa.float64()), ("engine_braking_locked_wh", pa.float64()),
    ("converter_loss_while_motor_drives_wh", pa.float64()), ("engine_braking_while_motor_drives_wh", pa.float64()),
    ("overrun_time_share", pa.float64()),
    ("converter_loss_share_pct", pa.float64()), ("engine_braking_share_pct", pa.float64()),
    ("fuel_l", pa.float64()), ("missing_signals", pa.string()), ("notes", pa.string()),
    ("settings", pa.string()), ("tcdiag_version", pa.string()),
])

GAP_SCHEMA = pa.schema([
    ("key", pa.string()), ("bus", pa.string()), ("district", pa.string()), ("trips", pa.int64()),
    ("trip_keys", pa.string()), ("effects", pa.string()), ("answer", pa.string()), ("fitted", pa.string()),
    ("gap_before_pct", pa.float64()), ("gap_after_pct", pa.float64()), ("shrink", pa.float64()),
    ("objective_shrink_heldout", pa.float64()), ("objective_floor_heldout", pa.float64()),
    ("objective_shrink_heldout_above_floor", pa.float64()), ("kwh_per_mile_logged", pa.float64()),
    ("kwh_per_mile_sim_before", pa.float64()), ("kwh_per_mile_sim_after", pa.float64()),
    ("holdout", pa.string()), ("error", pa.string()),
])

ERROR_SCHEMA = pa.schema([("id", pa.string()), ("source", pa.string()), ("content_hash", pa.string()),
                          ("stage", pa.string()), ("message", pa.string()), ("bus", pa.string()),
                          ("district", pa.string())])

#: the row tables: their key column and schema
TABLES = {"trips": ("key", TRIP_SCHEMA), "gap": ("key", GAP_SCHEMA), "errors": ("id", ERROR_SCHEMA)}

FANOUT = 8                      # compacted files of one size class merged when this many exist
STATES_TARGET_ROWS = 1_000_000  # a states file stops growing here (~100 MB of real states)
STATES_ROW_GROUP = 131_072      # rows per row group of a compacted states file (bus min/max prune a query)
READ_RETRIES = 20

_COMPACT_RE = re.compile(r"^c-(\d+)t-(\d+)r-[0-9A-Za-z]+\.parquet$")
_PART_RE = re.compile(r"^part-(.+)\.parquet$")


def seg(value: str) -> str:
    """A hive partition value, percent-encoded as pyarrow's default ``segment_encoding='uri'`` decodes it."""
    return quote(str(value), safe="")


def iso_week(date: str | None) -> str:
    """The ISO week (``2025-W41``) of a ``YYYY-MM-DD`` date; ``unknown`` for an unknown date."""
    try:
        y, w, _ = _dt.date.fromisoformat(str(date)).isocalendar()
    except ValueError:
        return "unknown"
    return f"{y}-W{w:02d}"


def atomic_write_table(table: pa.Table, path: Path, **kw) -> None:
    """Write a Parquet file under a temporary dot-name and rename it into place (readers never see half
    a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        pq.write_table(table, tmp, compression="zstd", **kw)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(text: str, path: Path) -> None:
    """Write a text file under a temporary dot-name and rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def level(n_keys: int) -> int:
    """A compacted file's size class: floor(log8(trips it holds)); a landed part is class 0."""
    n, lv = max(1, int(n_keys)), 0
    while n >= FANOUT:
        n //= FANOUT
        lv += 1
    return lv


def conform(t: pa.Table, schema: pa.Schema) -> pa.Table:
    """``t`` with ``schema``'s columns first, in its order and types (missing ones null), then any column
    ``t`` has beyond it (a newer writer's), metadata dropped."""
    cols, names = [], []
    for f in schema:
        if f.name in t.column_names:
            c = t.column(f.name)
            if c.type != f.type:
                try:
                    c = c.cast(f.type)
                except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
                    pass
            cols.append(c)
        else:
            cols.append(pa.nulls(t.num_rows, f.type))
        names.append(f.name)
    for n in t.column_names:
        if n not in names:
            cols.append(t.column(n))
            names.append(n)
    return pa.Table.from_arrays(cols, names=names)


def concat(tables: list[pa.Table], schema: pa.Schema | None = None) -> pa.Table:
    """Tables of one table's files as one (schemas unified: a column one file lacks is null there)."""
    tables = [t.replace_schema_metadata(None) for t in tables]
    if not tables:
        return schema.empty_table() if schema is not None else pa.table({})
    t = pa.concat_tables(tables, promote_options="default")
    return conform(t, schema) if schema is not None else t


class FileSet:
    """The files of one table folder (or states partition) as listed: landed parts by key, compacted
    files with their trips and rows (from their names)."""

    def __init__(self, d: Path):
        self.dir = d
        self.parts: dict[str, Path] = {}
        self.compacted: list[tuple[Path, int, int]] = []   # (path, trips, rows)
        try:
            with os.scandir(d) as it:
                for e in it:
                    n = e.name
                    if n.startswith("part-") and n.endswith(".parquet"):
                        self.parts[n[5:-8]] = Path(e.path)
                    elif n.startswith("c-") and n.endswith(".parquet"):
                        m = _COMPACT_RE.match(n)
                        if m:
                            self.compacted.append((Path(e.path), int(m.group(1)), int(m.group(2))))
        except FileNotFoundError:
            pass
        self.compacted.sort()

    def __len__(self):
        return len(self.parts) + len(self.compacted)


def compact_name(n_keys: int, rows: int) -> str:
    """A compacted file's name: how many trips and rows it holds (a listing is its manifest), and a
    time-ordered unique id."""
    return f"c-{n_keys}t-{rows}r-{time.time_ns():x}{uuid.uuid4().hex[:8]}.parquet"


def _meta(pf: pq.ParquetFile) -> dict:
    m = pf.schema_arrow.metadata or {}
    out = {}
    for k in (b"tcdiag.replaces", b"tcdiag.keys", b"tcdiag.methods"):
        if k in m:
            out[k.decode()[7:]] = json.loads(m[k])
    return out


class Unreadable(Exception):
    """A store file that exists but cannot be read (truncated, corrupt)."""


def _bad(e: Exception) -> bool:
    return isinstance(e, (pa.ArrowInvalid, pa.ArrowIOError, OSError, ValueError, KeyError, json.JSONDecodeError)) \
        and not isinstance(e, FileNotFoundError)


class Store:
    """A fleet store folder (layout in the module doc); ``create`` makes a new one, refusing a foreign
    non-empty folder."""
    def __init__(self, root, create: bool = False):
        self.root = Path(root)
        meta = self.root / "fleet.json"
        self.problems: list[dict] = []   # unreadable files met by the reads of this object (path, table, error)
        if not meta.exists():
            if not create:
                raise FleetError(f"{self.root}: not a fleet store (no fleet.json); run `tcdiag fleet ingest SRC --store {self.root}`")
            if self.root.exists() and self.root.is_file():
                raise FleetError(f"{self.root}: is a file; a store is a folder")
            if self.root.exists() and any(self.root.iterdir()):
                raise FleetError(f"{self.root}: exists, is not empty and is not a fleet store; choose a new folder")
            self.root.mkdir(parents=True, exist_ok=True)
            atomic_write_text(json.dumps({"format": FORMAT, "kind": "tcdiag-fleet-store"}, indent=2), meta)
        try:
            m = json.loads(meta.read_text(encoding="utf-8"))
            if not isinstance(m, dict):
                raise ValueError("not a JSON object")
        except (ValueError, UnicodeDecodeError) as e:
            raise FleetError(f"{meta}: unreadable ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'empty'}); "
                             "it should hold {\"format\": 2, \"kind\": \"tcdiag-fleet-store\"}") from None
        self.format = m.get("format")
        if self.format not in (1, FORMAT):
            raise FleetError(f"{meta}: store format {self.format!r} is not one this tcdiag reads (1 or {FORMAT})")

    # -- paths ------------------------------------------------------------------------------------
    def states_dir(self, district, date) -> Path:
        """A states partition: the district's ISO week of ``date`` (values percent-encoded)."""
        return self.root / "states" / f"district={seg(district)}" / f"week={seg(iso_week(date))}"

    def states_path(self, district, date, key) -> Path:
        """Where a trip's states part lands."""
        return self.states_dir(district, date) / f"part-{key}.parquet"

    def trip_path(self, key) -> Path:
        """Where a trip's row lands."""
        return self.root / "trips" / f"part-{key}.parquet"

    def gap_path(self, key) -> Path:
        """Where a bus's gap diagnosis row lands."""
        return self.root / "gap" / f"part-{key}.parquet"

    def error_path(self, eid) -> Path:
        """Where a capture's error row lands."""
        return self.root / "errors" / f"part-{eid}.parquet"

    # -- row tables (trips, gap, errors) ------------------------------------------------------------
    def read_rows(self, table: str, columns=None, districts=None, with_file: bool = False, stats: dict | None = None) -> pa.Table:
        """One consistent snapshot of a row table: only ``columns`` (all when None), only the row groups
        whose ``district`` can be in ``districts``; superseded files and rows resolved (see the module
        doc); a file gone between listing and reading makes the read start over. Unreadable files are
        skipped and added to ``self.problems``. ``with_file`` adds a ``_file`` column (the file each row
        is in); ``stats`` receives the files and row groups read."""
        for _ in range(READ_RETRIES):
            try:
                return self._read_rows_once(table, columns, districts, with_file, stats)
            except FileNotFoundError:
                time.sleep(0.01)
        raise FleetError(f"{self.root / table}: files keep vanishing under the read (a compaction loop?)")

    def _read_rows_once(self, table, columns, districts, with_file, stats):
        keycol, schema = TABLES[table]
        want = None if columns is None else list(dict.fromkeys([keycol, *columns]))
        out_schema = schema if want is None else pa.schema([schema.field(c) if c in schema.names else pa.field(c, pa.string())
                                                           for c in want])
        if with_file:
            out_schema = out_schema.append(pa.field("_file", pa.dictionary(pa.int32(), pa.string())))
        fs = FileSet(self.root / table)
        dset = set(districts) if districts else None
        problems = []
        comp, replaced = [], set()
        for path, _, _ in fs.compacted:
            try:
                pf = pq.ParquetFile(path)
                meta = _meta(pf)
                rgs = list(range(pf.metadata.num_row_groups))
                if dset is not None and "district" in pf.schema_arrow.names:
                    rgs = [i for i in rgs if _may_hold(pf, i, "district", dset)]
                cols = None if want is None else [c for c in want if c in pf.schema_arrow.names]
                t = pf.read_row_groups(rgs, columns=cols) if rgs else pf.schema_arrow.empty_table().select(cols or pf.schema_arrow.names)
            except FileNotFoundError:
                raise
            except Exception as e:
                if not _bad(e):
                    raise
                problems.append({"table": table, "path": str(path), "error": _why(e)})
                continue
            replaced.update(meta.get("replaces", []))
            if stats is not None:
                stats.setdefault("files", []).append(path.name)
                stats.setdefault("row_groups", 0)
                stats["row_groups"] += len(rgs)
                stats.setdefault("row_groups_total", 0)
                stats["row_groups_total"] += pf.metadata.num_row_groups
            comp.append((path, t))
        tabs = []
        live_parts = set(fs.parts)
        for path, t in comp:
            if path.name in replaced:
                if stats is not None:
                    stats.setdefault("superseded", []).append(path)
                continue
            if live_parts and t.num_rows:
                import pyarrow.compute as pc

                t = t.filter(pc.invert(pc.is_in(t.column(keycol), pa.array(sorted(live_parts)))))
            if with_file:
                t = t.append_column("_file", pa.array([path.name] * t.num_rows, pa.string()).dictionary_encode())
            tabs.append(conform(t, out_schema))
        for key, path in sorted(fs.parts.items()):
            try:
                t = pq.read_table(path, columns=None)
                t = t.select([c for c in want if c in t.column_names]) if want is not None else t
            except FileNotFoundError:
                raise
            except Exception as e:
                if not _bad(e):
                    raise
                problems.append({"table": table, "path": str(path), "error": _why(e)})
                continue
            if dset is not None and "district" in t.column_names and t.num_rows and t.column("district")[0].as_py() not in dset:
                continue
            if stats is not None:
                stats.setdefault("files", []).append(path.name)
            if with_file:
                t = t.append_column("_file", pa.array([path.name] * t.num_rows, pa.string()).dictionary_encode())
            tabs.append(conform(t, out_schema))
        res = concat(tabs, out_schema)
        if dset is not None and "district" in res.column_names and res.num_rows:
            import pyarrow.compute as pc

            res = res.filter(pc.is_in(res.column("district"), pa.array(sorted(dset))))
        if len(tabs) > 1:  # keys are unique within a file: only across files can one repeat
            res = _unique(res, keycol)
        self._note(problems)
        return res

    def _note(self, problems):
        seen = {p["path"] for p in self.problems}
        self.problems += [p for p in problems if p["path"] not in seen]

    def district_names(self) -> list[str]:
        """The districts with trips, sorted, from the compacted files' row-group statistics (each row
        group holds one district) and the landed parts: no trip row is read for it."""
        for _ in range(READ_RETRIES):
            try:
                return self._district_names_once()
            except FileNotFoundError:
                time.sleep(0.01)
        raise FleetError(f"{self.root / 'trips'}: files keep vanishing under the read")

    def _district_names_once(self):
        fs = FileSet(self.root / "trips")
        names, replaced, per_file, problems = set(), set(), [], []
        for path, _, _ in fs.compacted:
            try:
                pf = pq.ParquetFile(path)
                replaced.update(_meta(pf).get("replaces", []))
                got = set()
                j = pf.schema_arrow.get_field_index("district")
                for i in range(pf.metadata.num_row_groups):
                    st = pf.metadata.row_group(i).column(j).statistics if j >= 0 else None
                    if st is not None and st.has_min_max and st.min == st.max and st.null_count == 0:
                        got.add(st.min)
                    elif j >= 0:
                        got.update(v for v in pf.read_row_group(i, columns=["district"]).column(0).to_pylist() if v is not None)
                per_file.append((path.name, got))
            except FileNotFoundError:
                raise
            except Exception as e:
                if not _bad(e):
                    raise
                problems.append({"table": "trips", "path": str(path), "error": _why(e)})
        for n, got in per_file:
            if n not in replaced:
                names |= got
        for _, path in fs.parts.items():
            try:
                names.update(v for v in pq.read_table(path, columns=["district"]).column(0).to_pylist() if v is not None)
            except FileNotFoundError:
                raise
            except Exception as e:
                if not _bad(e):
                    raise
                problems.append({"table": "trips", "path": str(path), "error": _why(e)})
        self._note(problems)
        return sorted(names)

    def trips(self, columns=None, districts=None) -> pa.Table:
        """The trips table (TRIP_SCHEMA, or just ``columns``), one row per capture."""
        return self.read_rows("trips", columns, districts)

    def gaps(self) -> pa.Table:
        """The gap table (GAP_SCHEMA)."""
        return self.read_rows("gap")

    def errors(self) -> pa.Table:
        """The error table (ERROR_SCHEMA)."""
        return self.read_rows("errors")

    def runs(self, last: int | None = None) -> list[dict]:
        """The ingest runs' summaries, oldest first (only the ``last`` few when given)."""
        d = self.root / "runs"
        files = sorted(d.glob("run-*.json")) if d.exists() else []
        out = []
        for p in files[-last:] if last else files:
            try:
                out.append(json.loads(p.read_text(encoding="utf-8")))
            except (OSError, ValueError):
                continue
        return out

    def run_count(self) -> int:
        """How many ingest runs the store has recorded."""
        d = self.root / "runs"
        return sum(1 for _ in d.glob("run-*.json")) if d.exists() else 0

    def states_dataset(self):
        """The per-sample states as a pyarrow dataset with hive partitioning (district, week)."""
        import pyarrow.dataset as ds

        return ds.dataset(self.root / "states", format="parquet", partitioning="hive")

    # -- states index -------------------------------------------------------------------------------
    def states_partitions(self) -> list[Path]:
        """Every states partition folder (``district=D/week=W``)."""
        d = self.root / "states"
        out = []
        if not d.exists():
            return out
        for a in sorted(os.scandir(d), key=lambda e: e.name):
            if a.is_dir() and a.name.startswith("district="):
                for b in sorted(os.scandir(a.path), key=lambda e: e.name):
                    if b.is_dir() and b.name.startswith("week="):
                        out.append(Path(b.path))
        return out

    def states_index(self, check_parts: bool = True) -> dict:
        """Which trips have states, and where: ``{key: path}``, from the parts' names and the compacted
        files' footers (``tcdiag.keys``). Files a compaction has replaced are left out (``superseded``);
        unreadable ones go to ``self.problems``. ``check_parts`` also reads each part's footer (a
        truncated part is found here, not only by the next compaction)."""
        for _ in range(READ_RETRIES):
            try:
                return self._states_index_once(check_parts)
            except FileNotFoundError:
                time.sleep(0.01)
        raise FleetError(f"{self.root / 'states'}: files keep vanishing under the read")

    def _states_index_once(self, check_parts):
        index, superseded, problems = {}, [], []
        for part in self.states_partitions():
            fs = FileSet(part)
            replaced, comp = set(), []
            for path, _, _ in fs.compacted:
                try:
                    kv = pq.read_metadata(path).metadata or {}
                    meta = {"keys": json.loads(kv[b"tcdiag.keys"]), "replaces": json.loads(kv.get(b"tcdiag.replaces", b"[]"))}
                    keys = meta["keys"]
                except FileNotFoundError:
                    raise
                except Exception as e:
                    if not _bad(e):
                        raise
                    problems.append({"table": "states", "path": str(path), "error": _why(e)})
                    continue
                replaced.update(meta.get("replaces", []))
                comp.append((path, keys))
            for path, keys in comp:
                if path.name in replaced:
                    superseded.append(path)
                    continue
                index.update(dict.fromkeys(keys, path))
            for k, path in fs.parts.items():
                if check_parts:
                    try:
                        pq.read_metadata(path)
                    except FileNotFoundError:
                        raise
                    except Exception as e:
                        if not _bad(e):
                            raise
                        problems.append({"table": "states", "path": str(path), "error": _why(e)})
                        continue
                index[k] = path   # a landed part wins over a compacted copy
        self._note(problems)
        return {"index": index, "superseded": superseded}

    def states_counts(self) -> dict:
        """Trips with states per partition, from the file names alone (a compacted file's name says how
        many trips it holds), each file's Parquet tail checked (a truncated file has lost it; unreadable
        ones go to ``self.problems``): ``{(district, week): (trips, [files])}``. What `fleet status`
        compares with the trips table; the ingest's heal reads every footer instead."""
        out, problems = {}, []
        for part in self.states_partitions():
            pv = partition_values(part)
            fs = FileSet(part)
            n, files = 0, []
            for path, k in [(p, c) for p, c, _ in fs.compacted] + [(p, 1) for p in fs.parts.values()]:
                try:
                    with open(path, "rb") as fh:
                        size = fh.seek(0, 2)
                        if size < 12:
                            raise ValueError(f"{size} bytes: not a Parquet file")
                        fh.seek(size - 8)
                        tail = fh.read(8)
                        if tail[4:] != b"PAR1" or int.from_bytes(tail[:4], "little") > size - 12:
                            raise ValueError("no Parquet footer at the end (cut short?)")
                except FileNotFoundError:
                    continue  # compacted away since the listing
                except (OSError, ValueError) as e:
                    problems.append({"table": "states", "path": str(path), "error": _why(e)})
                    continue
                n += k
                files.append(path)
            out[(pv.get("district"), pv.get("week"))] = (n, files)
        self._note(problems)
        return out

    # -- housekeeping (under the lock) ------------------------------------------------------------
    def sweep_temporaries(self) -> int:
        """Remove temporaries a crashed run left (they were never visible to readers)."""
        n = 0
        for p in self.root.rglob(".*.tmp"):
            p.unlink(missing_ok=True)
            n += 1
        return n

    def quarantine(self, problem: dict, why: str) -> str | None:
        """Set an unreadable file aside under ``quarantine/`` (same relative path), and log it."""
        src = Path(problem["path"])
        if not src.exists():
            return None
        rel = src.relative_to(self.root)
        dst = self.root / "quarantine" / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.exists():
            dst = dst.with_name(f"{dst.name}.{uuid.uuid4().hex[:6]}")
        os.replace(src, dst)
        entry = {"utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "table": problem["table"],
                 "path": str(src), "moved_to": str(dst), "error": problem["error"], "consequence": why}
        with open(self.root / "quarantine" / "quarantine.jsonl", "a", encoding="utf-8") as fh:
            fh.write(json.dumps(entry) + "\n")
        return str(dst)

    def quarantined(self) -> list[dict]:
        """What earlier ingests set aside (path, where it went, the error, what follows)."""
        p = self.root / "quarantine" / "quarantine.jsonl"
        if not p.exists():
            return []
        out = []
        for line in p.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue
        return out

    def remove_rows(self, table: str, keys, files: dict | None = None) -> int:
        """Remove rows by key from a row table: their parts unlinked, the compacted files holding them
        rewritten without them (copy on write). ``files`` ({key: file name}) saves the search."""
        keys = set(keys)
        if not keys:
            return 0
        keycol, schema = TABLES[table]
        d = self.root / table
        fs = FileSet(d)
        n = 0
        for k in keys & set(fs.parts):
            fs.parts[k].unlink(missing_ok=True)
            n += 1
        names = {f for k, f in (files or {}).items() if k in keys and not f.startswith("part-")} if files is not None else None
        for path, _, _ in fs.compacted:
            if names is not None and path.name not in names:
                continue
            try:
                t = pq.read_table(path)
            except FileNotFoundError:
                continue
            import pyarrow.compute as pc

            mask = pc.is_in(t.column(keycol), pa.array(sorted(keys)))
            hit = pc.sum(mask).as_py() or 0
            if not hit:
                continue
            rest = t.filter(pc.invert(mask))
            self._replace(d, [path], conform(rest, schema) if rest.num_rows else None, table)
            n += hit
        return n

    def remove_states(self, keys, index: dict) -> int:
        """Remove trips' states: parts unlinked, compacted files rewritten without them."""
        keys = set(keys)
        by_file: dict[Path, set] = {}
        for k in keys:
            p = index.get(k)
            if p is not None:
                by_file.setdefault(Path(p), set()).add(k)
        n = 0
        for path, ks in by_file.items():
            if path.name.startswith("part-"):
                path.unlink(missing_ok=True)
                n += 1
                continue
            try:
                pf = pq.ParquetFile(path)
                meta = _meta(pf)
                t = pf.read()
            except FileNotFoundError:
                continue
            import pyarrow.compute as pc

            rest = t.filter(pc.invert(pc.is_in(t.column("trip").cast(pa.string()), pa.array(sorted(ks)))))
            keep = [k for k in meta.get("keys", []) if k not in ks]
            methods = {m: [k for k in v if k not in ks] for m, v in meta.get("methods", {}).items()}
            self._write_states(path.parent, [rest], keep, {m: v for m, v in methods.items() if v}, replaces=[path])
            n += len(ks)
        return n

    def _replace(self, d: Path, old: list[Path], new: pa.Table | None, table: str) -> None:
        """Write ``new`` (a row table's rows, or nothing) as one compacted file replacing ``old``, then
        delete ``old``."""
        if new is not None and new.num_rows:
            self._write_rows(d, new, table, replaces=[p.name for p in old if not p.name.startswith("part-")])
        for p in old:
            p.unlink(missing_ok=True)

    def _write_rows(self, d: Path, t: pa.Table, table: str, replaces=()) -> Path:
        keycol, _ = TABLES[table]
        sort = [c for c in ("district", "bus", "date", "start_utc", keycol) if c in t.column_names]
        t = t.sort_by([(c, "ascending") for c in sort])
        meta = {b"tcdiag.replaces": json.dumps(sorted(replaces)).encode(), b"tcdiag.table": table.encode()}
        t = t.replace_schema_metadata(meta)
        d.mkdir(parents=True, exist_ok=True)
        path = d / compact_name(t.num_rows, t.num_rows)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            with pq.ParquetWriter(tmp, t.schema, compression="zstd") as w:
                if "district" in t.column_names and t.num_rows:
                    # one row group per district (sorted): a reader of one district skips the others by
                    # their min/max statistics
                    import pyarrow.compute as pc

                    dist = t.column("district").combine_chunks()
                    vals = pc.unique(dist)
                    for v in vals:
                        idx = pc.indices_nonzero(pc.equal(dist, v)) if v.is_valid else pc.indices_nonzero(pc.is_null(dist))
                        sub = t.take(idx)
                        w.write_table(sub, row_group_size=max(1, sub.num_rows))
                    if dist.null_count and not any(not v.is_valid for v in vals):
                        sub = t.filter(pc.is_null(dist))
                        w.write_table(sub, row_group_size=max(1, sub.num_rows))
                else:
                    w.write_table(t, row_group_size=max(1, t.num_rows))
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return path

    def _write_states(self, d: Path, tables: list[pa.Table], keys: list, methods: dict, replaces=()) -> list[Path]:
        """Write states tables (whole trips, in the order given) as compacted files of at most
        :data:`STATES_TARGET_ROWS` rows, replacing ``replaces`` (deleted after)."""
        t = concat(tables) if tables else None
        written = []
        groups, cur, cur_rows = [], [], 0
        if t is not None:
            # whole trips, split at trip boundaries into files of at most the target
            for (_, _, k), st, e in _trips_of(t):
                if cur and cur_rows + (e - st) > STATES_TARGET_ROWS:
                    groups.append(cur)
                    cur, cur_rows = [], 0
                cur.append((k, st, e))
                cur_rows += e - st
            if cur:
                groups.append(cur)
            in_data = {k for g in groups for k, _, _ in g}
            extra = [k for k in keys if k not in in_data]  # a trip of no samples still has its (empty) states
            if extra:
                if not groups:
                    groups.append([])
                groups[-1] = groups[-1] + [(k, 0, 0) for k in extra]
        for g in groups:
            spans = [(s0, e1) for _, s0, e1 in g if e1 > s0]
            sub = t.slice(spans[0][0], spans[-1][1] - spans[0][0]) if spans else t.slice(0, 0)
            gk = list(dict.fromkeys(k for k, _, _ in g))
            gs = set(gk)
            meta = {b"tcdiag.replaces": json.dumps(sorted(Path(p).name for p in replaces)).encode(),
                    b"tcdiag.keys": json.dumps(gk).encode(),
                    b"tcdiag.methods": json.dumps({m: [k for k in v if k in gs] for m, v in methods.items()
                                                   if any(k in gs for k in v)}).encode(),
                    b"tcdiag.table": b"states"}
            sub = sub.replace_schema_metadata(meta)
            d.mkdir(parents=True, exist_ok=True)
            path = d / compact_name(len(gk), sub.num_rows)
            tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
            try:
                pq.write_table(sub, tmp, compression="zstd", row_group_size=STATES_ROW_GROUP)
                os.replace(tmp, path)
            finally:
                if tmp.exists():
                    tmp.unlink()
            written.append(path)
        for p in replaces:
            Path(p).unlink(missing_ok=True)
        return written

    # -- compaction -------------------------------------------------------------------------------
    def compact(self, tables=("trips", "gap", "errors", "states"), progress=None, partitions=None) -> dict:
        """Merge small files (see the module doc): in every row table and every states partition (or
        only ``partitions``), all landed parts into one file, then any eight compacted files of one
        size class into one, repeatedly. Unreadable inputs are left in place for the heal (and added
        to ``self.problems``). Returns the files before/after and the rows rewritten."""
        res = {"files_before": 0, "files_after": 0, "rows_rewritten": 0}
        for table in tables:
            if table == "states":
                parts = partitions if partitions is not None else self.states_partitions()
                if progress:
                    progress.start("compacting", len(parts))
                for d in parts:
                    self._compact_dir(Path(d), "states", res)
                    if progress:
                        progress.advance()
            else:
                self._compact_dir(self.root / table, table, res)
        return res

    def _shadowed(self, fs: FileSet, table: str) -> list[Path]:
        """Compacted files holding a key a landed part also has (a crash after a compaction's rename,
        before its deletes; or a row written again): merged with the parts, so the part's row wins
        and no key stays in two files."""
        if not fs.parts or not fs.compacted:
            return []
        keys = set(fs.parts)
        out = []
        for path, _, _ in fs.compacted:
            try:
                if table == "states":
                    kv = pq.read_metadata(path).metadata or {}
                    have = set(json.loads(kv.get(b"tcdiag.keys", b"[]")))
                else:
                    have = set(pq.read_table(path, columns=[TABLES[table][0]]).column(0).to_pylist())
            except FileNotFoundError:
                continue
            except Exception as e:
                if not _bad(e):
                    raise
                continue  # unreadable: the heal sets it aside
            if have & keys:
                out.append(path)
        return out

    def _plan(self, fs: FileSet, table: str) -> list[list[Path]]:
        groups = []
        shadowed = self._shadowed(fs, table)
        if len(fs.parts) >= 2 or shadowed:
            groups.append(sorted(fs.parts.values()) + shadowed)
        full = STATES_TARGET_ROWS // 2 if table == "states" else None
        by_level: dict[int, list[Path]] = {}
        for path, n, rows in fs.compacted:
            if (full is not None and rows >= full) or path in shadowed:
                continue
            by_level.setdefault(level(n), []).append(path)
        for lv, paths in sorted(by_level.items()):
            if len(paths) >= FANOUT:
                groups.append(paths)
        return groups

    def _compact_dir(self, d: Path, table: str, res: dict) -> None:
        for _ in range(8):  # a merge can fill a size class above it: a few rounds at most
            fs = FileSet(d)
            if not fs:
                return
            groups = self._plan(fs, table)
            if not groups:
                res["files_before"] += 0
                break
            for g in groups:
                before = len(g)
                rows = self._merge(d, g, table)
                res["files_before"] += before
                res["rows_rewritten"] += rows
        res["files_after"] += len(FileSet(d))

    def _merge(self, d: Path, paths: list[Path], table: str) -> int:
        tabs, ok = [], []
        methods: dict[str, list] = {}
        allkeys: list = []
        problems = []
        for p in paths:
            try:
                if table == "states":
                    pf = pq.ParquetFile(p)
                    t = pf.read()
                    meta = _meta(pf)
                    allkeys += [p.name[5:-8]] if p.name.startswith("part-") else meta.get("keys", [])
                    if p.name.startswith("part-"):
                        m = (t.schema.metadata or {}).get(b"tcdiag.method")
                        if m is not None:
                            methods.setdefault(m.decode(), []).append(p.name[5:-8])
                    else:
                        for m, v in meta.get("methods", {}).items():
                            methods.setdefault(m, []).extend(v)
                else:
                    t = pq.read_table(p)
            except FileNotFoundError:
                continue
            except Exception as e:
                if not _bad(e):
                    raise
                problems.append({"table": table, "path": str(p), "error": _why(e)})
                continue
            tabs.append(t)
            ok.append(p)
        self._note(problems)
        if len(ok) < 2:
            return 0
        if table == "states":
            # whole trips, ordered by bus, date, trip: a query for one bus reads few row groups; a
            # landed part wins over a compacted copy of its trip, a later compacted file over an earlier
            best = {}
            for i, t in enumerate(tabs):
                rank = (ok[i].name.startswith("part-"), ok[i].name)
                for sk, s, e in _trips_of(t):
                    if sk[2] not in best or rank > best[sk[2]][0]:
                        best[sk[2]] = (rank, sk, i, s, e)
            sel = sorted(best.values(), key=lambda x: x[1])
            out = [tabs[i].slice(s, e - s) for _, _, i, s, e in sel]
            kept = [x[1][2] for x in sel]
            kept += [k for k in dict.fromkeys(allkeys) if k not in best]  # trips without a states row
            ks = set(kept)
            methods = {m: list(dict.fromkeys(k for k in v if k in ks)) for m, v in methods.items()}
            self._write_states(d, out, kept, {m: v for m, v in methods.items() if v}, replaces=ok)
            return sum(t.num_rows for t in out)
        keycol, schema = TABLES[table]
        # parts win over compacted rows with their key; a later compacted file over an earlier one
        ordered = sorted(zip(ok, tabs), key=lambda x: (x[0].name.startswith("part-"), x[0].name))
        t = concat([conform(t, schema) for _, t in ordered], schema)
        t = _unique(t, keycol, keep="last")
        self._replace(d, ok, t, table)
        return t.num_rows


def _trips_of(t: pa.Table):
    """(sort key, table index placeholder, start, end) of each trip's rows in a states table."""
    import pyarrow.compute as pc

    trip = t.column("trip").cast(pa.string()).combine_chunks()
    runs = pc.run_end_encode(trip)
    keys = runs.values.to_pylist()
    ends = runs.run_ends.to_numpy()
    bus = t.column("bus").cast(pa.string()).combine_chunks() if "bus" in t.column_names else None
    date = t.column("date").cast(pa.string()).combine_chunks() if "date" in t.column_names else None
    start = 0
    for k, e in zip(keys, ends):
        yield ((bus[start].as_py() if bus is not None else "") or "", (date[start].as_py() if date is not None else "") or "", k), start, int(e)
        start = int(e)


def _unique(t: pa.Table, keycol: str, keep: str = "first") -> pa.Table:
    """Rows with a key seen before dropped (``keep='last'``: the last occurrence kept). Hash-based; a
    table without repeated keys (the usual case) costs one distinct count."""
    if not t.num_rows or keycol not in t.column_names:
        return t
    import pyarrow.compute as pc

    k = t.column(keycol)
    if pc.count_distinct(k, mode="all").as_py() == t.num_rows:
        return t
    pos = pa.array(range(t.num_rows), pa.int64())
    g = pa.table({"k": k, "i": pos}).group_by("k", use_threads=False).aggregate([("i", "max" if keep == "last" else "min")])
    idx = pc.sort_indices(g.column(1))
    return t.take(pc.take(g.column(1), idx))


def _may_hold(pf: pq.ParquetFile, rg: int, col: str, values: set) -> bool:
    """Whether row group ``rg`` may hold a value of ``values`` in ``col`` (by its min/max statistics)."""
    md = pf.metadata.row_group(rg)
    for j in range(md.num_columns):
        c = md.column(j)
        if c.path_in_schema == col:
            s = c.statistics
            if s is None or not s.has_min_max:
                return True
            return any(s.min <= v <= s.max for v in values)
    return True


def _why(e: Exception) -> str:
    s = str(e).strip().splitlines()
    return f"{type(e).__name__}: {s[0] if s else ''}"[:300]


# -- the ingest lock ------------------------------------------------------------------------------

class StoreLock:
    """The store's ingest lock: an OS lock (``flock``) on ``STORE/.lock``, which the kernel (or the NFS
    lock manager) releases when the holder dies, so a lock can never outlive its run; the file says who
    holds it (pid, host, start, command) for the message a second run prints. A file left saying
    "held" by a run that is gone is a *stale* lock: taken over, and said (``stale``)."""

    def __init__(self, store: Store):
        self.path = store.root / ".lock"
        self.fd = None
        self.stale: dict | None = None

    def holder(self) -> dict | None:
        """Who the lock file says holds it (None when nobody has said)."""
        try:
            d = json.loads(self.path.read_text(encoding="utf-8") or "null")
        except (OSError, ValueError):
            return None
        return d if isinstance(d, dict) and d.get("state") == "held" else None

    def acquire(self, wait: bool = False, on_wait=None, poll: float = 0.5, timeout: float | None = None) -> "StoreLock":
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        t0 = time.time()
        told = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                h = self.holder()
                who = _who(h)
                if not wait:
                    os.close(fd)
                    raise FleetError(f"{self.path.parent}: another ingest is running on this store ({who}); "
                                     "run again when it has finished, or pass --wait to queue behind it")
                if on_wait and not told:
                    on_wait(who)
                    told = True
                if timeout is not None and time.time() - t0 > timeout:
                    os.close(fd)
                    raise FleetError(f"{self.path.parent}: still locked after {timeout:.0f} s ({who})")
                time.sleep(poll)
            except OSError as e:
                os.close(fd)
                if e.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                    raise FleetError(f"{self.path}: this filesystem has no file locks ({e.strerror}); "
                                     "a store needs them to keep two ingests apart") from None
                raise
        self.fd = fd
        prev = self.holder()
        if prev is not None:
            self.stale = prev
        info = {"state": "held", "pid": os.getpid(), "host": socket.gethostname(),
                "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "command": " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))[:300]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        os.fsync(fd)
        return self

    def release(self) -> None:
        if self.fd is None:
            return
        import fcntl

        try:
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, json.dumps({"state": "released", "utc": _dt.datetime.now(_dt.timezone.utc)
                                           .isoformat(timespec="seconds")}).encode(), 0)
            fcntl.flock(self.fd, fcntl.LOCK_UN)
        finally:
            os.close(self.fd)
            self.fd = None

    def held_by_other(self) -> dict | None:
        """For readers: the holder when an ingest is running now (a shared lock not granted), else None."""
        import fcntl

        if not self.path.exists():
            return None
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            fcntl.flock(fd, fcntl.LOCK_UN)
            return None
        except BlockingIOError:
            return self.holder() or {"state": "held"}
        except OSError:
            return None
        finally:
            os.close(fd)

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *a):
        self.release()


def _who(h: dict | None) -> str:
    if not h:
        return "holder unknown"
    return f"pid {h.get('pid')} on {h.get('host')}, since {h.get('started_utc')}: {h.get('command', '')}".strip()


def partition_values(path: Path) -> dict:
    """The hive values of a states partition folder (``district``, ``week``), decoded."""
    out = {}
    for part in (path.parent.name, path.name):
        k, _, v = part.partition("=")
        out[k] = unquote(v)
    return out
