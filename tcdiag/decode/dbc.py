"""DBC loading (cantools) and the compiled, vectorizable form of each message and signal."""

from __future__ import annotations

import hashlib
import os
import pickle
import sys
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from ..errors import DBCError, option
from ..units import KM_PER_MILE, L_PER_GAL, M_S_TO_KPH, NM_PER_LBFT, RAD_S_TO_RPM, W_PER_KW


def _import_cantools():
    """cantools; in the ``tcdiag`` command's own process, without the 0.35 s of asammdf that
    python-can's MF4 module pulls in through cantools' tester.

    The command reads MF4 with its own reader (capture.mf4), never through python-can's MF4
    reader or asammdf, so there asammdf is hidden while cantools is imported (python-can then
    marks its MF4 reader and writer unavailable for that process). A library import never does
    this: a notebook's python-can keeps its MF4 support (the CLI entry point sets the flag)."""
    from .._tuning import FAST_CLI

    if sys.modules.get("cantools") is not None:
        return sys.modules["cantools"]
    hide = FAST_CLI and "asammdf" not in sys.modules and "can" not in sys.modules
    if hide:
        sys.modules["asammdf"] = None  # import asammdf -> ImportError: python-can marks MF4 unavailable
    try:
        import cantools
    finally:
        if hide and sys.modules.get("asammdf", 0) is None:
            del sys.modules["asammdf"]
    return cantools

BUNDLED = ("j1939_bus.dbc", "enova_hybrid.dbc")


def bundled_dbc_paths() -> list[Path]:
    """Paths of the two bundled DBCs: the J1939 vehicle bus and the hybrid system bus."""
    root = resources.files("tcdiag.data").joinpath("dbc")
    return [Path(str(root.joinpath(n))) for n in BUNDLED]


def j1939_pgn(frame_id: int) -> int:
    """PGN of a 29-bit J1939 identifier (PDU1: the destination byte is not part of it)."""
    pf = (frame_id >> 16) & 0xFF
    if pf < 240:
        return (frame_id >> 8) & 0x3FF00
    return (frame_id >> 8) & 0x3FFFF


@dataclass
class CSignal:
    """One DBC signal compiled for vectorized decoding: bit position and length, byte order, sign,
    scale and offset (physical = raw·scale + offset, in ``unit``), value table, multiplexing, J1939
    not-available handling, SPN."""
    name: str
    start: int
    length: int
    big_endian: bool
    signed: bool
    is_float: bool
    scale: float
    offset: float
    choices: dict | None
    mux_ids: tuple | None  # multiplexer values this signal appears under
    is_multiplexer: bool
    j1939_na: bool
    unit: str = ""
    spn: int | None = None
    out_name: str = ""

    @property
    def byte_span(self) -> tuple[int, int]:
        """First and last payload byte the signal occupies."""
        if self.big_endian:
            p = 8 * (self.start // 8) + (7 - self.start % 8)
            return p // 8, (p + self.length - 1) // 8
        return self.start // 8, (self.start + self.length - 1) // 8


@dataclass
class CMessage:
    """One DBC message compiled: id (J1939: matched on PGN, or on PGN and source), length (bytes),
    signals, cycle time (ms)."""
    name: str
    frame_id: int
    is_extended: bool
    j1939: bool
    pgn: int | None
    length: int
    signals: list
    cycle_time_ms: int | None
    db_name: str
    _cantools: object = field(repr=False, default=None)  # parsed on first use (a cached set has none)
    vectorizable: bool = True
    why_not: str = ""
    _dbc_text: str = field(repr=False, default="")  # the DBC's text, to parse the message from when asked

    @property
    def cantools_message(self):
        """cantools' own Message (for the per-frame fallback and tests); parsed on first use."""
        if self._cantools is None and self._dbc_text:
            self._cantools = _parse_dbc(self._dbc_text).get_message_by_name(self.name)
        return self._cantools

    def __getstate__(self):  # the compiled form only: cantools objects are parsed again on demand
        d = dict(self.__dict__)
        d["_cantools"] = None
        return d

    @property
    def source_address(self) -> int | None:
        """The J1939 source address of the message's id (None for non-J1939)."""
        return (self.frame_id & 0xFF) if self.j1939 else None


@dataclass
class DBCSet:
    """The messages of one or more DBCs, their files' hashes, load warnings and how each canonical
    signal was found (``mapping``)."""
    messages: list
    files: list  # [(name, sha256)]
    texts: list = field(default_factory=list, repr=False)  # each DBC's text, for cantools on demand
    warnings: list = field(default_factory=list)  # what in the DBCs can never decode, said once at load
    mapping: dict = field(default_factory=dict)  # canonical name -> how it was found ("name", "SPN 190 (EEC1.EngineSpeed)", ...)

    @property
    def databases(self) -> list:
        """cantools' Database of each DBC (parsed on first use)."""
        return [_parse_dbc(t) for t in self.texts]

    def by_name(self, name: str) -> CMessage:
        """The message called ``name`` (KeyError if none)."""
        for m in self.messages:
            if m.name == name:
                return m
        raise KeyError(name)

    def signal_names(self) -> list[str]:
        """Every signal's DBC name."""
        return [s.name for m in self.messages for s in m.signals]


_PARSED: dict = {}


def _parse_dbc(text: str):
    """cantools' Database of a DBC text (kept per process)."""
    if text not in _PARSED:
        _PARSED[text] = _import_cantools().database.load_string(text, database_format="dbc", strict=False)
    return _PARSED[text]


def _compile_message(m, db_name: str, text: str = "") -> CMessage:
    j1939 = m.is_extended_frame and (getattr(m, "protocol", None) == "j1939")
    sigs = []
    vec, why = True, ""
    mux_names = [s.name for s in m.signals if s.is_multiplexer]
    if len(mux_names) > 1:
        vec, why = False, f"{len(mux_names)} multiplexer signals (extended multiplexing)"
    for s in m.signals:
        if s.multiplexer_signal is not None and mux_names and s.multiplexer_signal != mux_names[0]:
            vec, why = False, "nested multiplexing"
        conv = s.conversion
        choices = {int(k): str(v) for k, v in s.choices.items()} if s.choices else None
        spn = None
        try:
            a = s.dbc.attributes.get("SPN") if s.dbc is not None else None
            spn = int(a.value) if a is not None else None
        except Exception:  # pragma: no cover - attribute shapes vary between DBC writers
            spn = None
        if s.length > 64:
            vec, why = False, f"signal {s.name} is longer than 64 bits"
        sigs.append(CSignal(
            name=s.name, start=s.start, length=s.length, big_endian=(s.byte_order == "big_endian"),
            signed=bool(s.is_signed), is_float=bool(s.is_float), scale=conv.scale, offset=conv.offset,
            choices=choices, mux_ids=tuple(s.multiplexer_ids) if s.multiplexer_ids else None,
            is_multiplexer=bool(s.is_multiplexer), j1939_na=bool(j1939 and not s.is_signed and not s.is_float and s.length >= 2),
            unit=s.unit or "", spn=spn,
        ))
    return CMessage(name=m.name, frame_id=m.frame_id, is_extended=m.is_extended_frame, j1939=j1939,
                    pgn=j1939_pgn(m.frame_id) if j1939 else None, length=m.length, signals=sigs,
                    cycle_time_ms=m.cycle_time, db_name=db_name, _cantools=m, vectorizable=vec, why_not=why,
                    _dbc_text=text)


_CACHE: dict = {}

# units a signal map may convert from, to the canonical name's unit: (factor, offset) per unit
_UNITS = {
    "rpm": {"rpm": (1, 0), "1/min": (1, 0), "r/min": (1, 0), "rad/s": (RAD_S_TO_RPM, 0), "rps": (60, 0), "hz": (60, 0)},
    "kph": {"km/h": (1, 0), "kph": (1, 0), "kmh": (1, 0), "mph": (KM_PER_MILE, 0), "m/s": (M_S_TO_KPH, 0)},
    "nm": {"nm": (1, 0), "n·m": (1, 0), "n.m": (1, 0), "n*m": (1, 0), "lbft": (NM_PER_LBFT, 0), "ft-lb": (NM_PER_LBFT, 0),
           "lb-ft": (NM_PER_LBFT, 0), "knm": (1000, 0)},
    "pct": {"%": (1, 0), "pct": (1, 0), "percent": (1, 0), "": (1, 0), "ratio": (100, 0), "1": (100, 0)},
    "v": {"v": (1, 0), "mv": (1e-3, 0), "kv": (1e3, 0)},
    "a": {"a": (1, 0), "ma": (1e-3, 0), "ka": (1e3, 0)},
    "c": {"degc": (1, 0), "°c": (1, 0), "c": (1, 0), "deg c": (1, 0), "k": (1, -273.15), "degf": (5 / 9, -160 / 9), "°f": (5 / 9, -160 / 9)},
    "w": {"w": (1, 0), "kw": (W_PER_KW, 0), "mw": (1e6, 0)},
    "lph": {"l/h": (1, 0), "lph": (1, 0), "gal/h": (L_PER_GAL, 0)},
}


def _unit_conversion(canonical: str, unit: str):
    """(factor, offset) taking a value in ``unit`` to the canonical name's unit (its suffix)."""
    suffix = canonical.rsplit("_", 1)[-1]
    table = _UNITS.get(suffix)
    u = (unit or "").strip().lower()
    if table is None:
        return (1.0, 0.0) if not u else None
    return table.get(u)


_CANON: dict = {}


def canonical_names() -> dict:
    """Canonical signal name -> its J1939 SPN (None for the hybrid bus), from the bundled DBCs."""
    if not _CANON:
        for p in bundled_dbc_paths():
            for m in _parse_dbc(Path(p).read_text()).messages:
                for sg in m.signals:
                    a = (sg.dbc.attributes if sg.dbc else {}).get("SPN")
                    _CANON[sg.name] = int(a.value) if a is not None else None
    return _CANON


def load_signal_map(path) -> dict:
    """A ``--signal-map`` TOML: ``[signals]`` canonical name = "DBC signal" (or MESSAGE.signal), or
    ``{ signal = "...", unit = "mph" }`` to say the signal's unit when the DBC does not."""
    p = Path(path)
    if not p.is_file():
        raise DBCError(f"signal map not found: {p}")
    try:
        d = tomllib.loads(p.read_text())
    except Exception as e:
        raise DBCError(f"{p}: not valid TOML: {e}") from None
    sec = d.get("signals", d)
    out = {}
    for k, v in sec.items():
        if isinstance(v, str):
            out[k] = {"signal": v}
        elif isinstance(v, dict) and "signal" in v:
            out[k] = {"signal": str(v["signal"]), "unit": v.get("unit")}
        else:
            raise DBCError(f"{p}: {k} = {v!r}: give a DBC signal name or {{ signal = \"...\", unit = \"...\" }}")
    return out


def _apply_mapping(msgs, signal_map, source="signal map") -> dict:
    canon = canonical_names()
    mapping = {}
    taken = {s.out_name for cm in msgs for s in cm.signals}
    for cm in msgs:
        for s in cm.signals:
            if s.out_name in canon:
                mapping[s.out_name] = "name"
    for name, spec in (signal_map or {}).items():
        if name not in canon:
            raise DBCError(f"{source}: {name!r} is not a canonical signal name; they are: {', '.join(sorted(canon))}")
        want = spec["signal"]
        hit = [(cm, s) for cm in msgs for s in cm.signals if want in (s.name, s.out_name, f"{cm.name}.{s.name}")]
        if not hit:
            raise DBCError(f"{source}: {name} = {want!r}: no such signal in the DBCs")
        cm, s = hit[0]
        unit = spec.get("unit") if spec.get("unit") is not None else s.unit
        conv = _unit_conversion(name, unit)
        if conv is None:
            raise DBCError(f"{source}: {name} = {want!r}: cannot convert its unit {unit!r} to {name}'s; "
                           f"say the unit with {{ signal = \"{want}\", unit = \"...\" }}")
        a, b = conv
        s.scale, s.offset = s.scale * a, s.offset * a + b
        s.out_name = name
        mapping[name] = f"signal map ({cm.name}.{s.name}" + (f", {unit} -> {name.rsplit('_', 1)[-1]}" if (a, b) != (1, 0) else "") + ")"
        taken.add(name)
    spn_to = {v: k for k, v in canon.items() if v is not None}
    for cm in msgs:
        for s in cm.signals:
            c = spn_to.get(s.spn) if s.spn else None
            if c and c not in taken and s.out_name not in canon:
                s.out_name = c
                mapping[c] = f"SPN {s.spn} ({cm.name}.{s.name})"
                taken.add(c)
    return mapping


def load_dbcs(paths=None, signal_map=None) -> DBCSet:
    """Load DBC files (default: the two bundled ones). Conflicting definitions raise DBCError.

    Parsed sets are kept per process by the files' content (a fleet worker decodes hundreds of
    captures with the same DBCs; an edited DBC is parsed again)."""
    if not paths:
        paths = bundled_dbc_paths()
    raws = []
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise DBCError(f"DBC file not found: {p}")
        if p.is_dir():
            raise DBCError(f"{p}: is a folder; {option('dbc')} takes a DBC file")
        raws.append((p, p.read_bytes()))
    sm = load_signal_map(signal_map) if isinstance(signal_map, (str, Path)) else signal_map
    key = tuple((str(p), hashlib.sha256(raw).hexdigest()) for p, raw in raws) + (repr(sorted((sm or {}).items())),)
    if key in _CACHE:
        return _CACHE[key]
    dbs_ = _disk_cached(raws, sm, str(signal_map) if signal_map else "signal map")
    if len(_CACHE) > 8:
        _CACHE.clear()
    _CACHE[key] = dbs_
    return dbs_


CACHE_FORMAT = 1  # the key also hashes this file's source, so a change here invalidates old entries


def cache_dir() -> Path | None:
    """Where compiled DBCs are kept between processes: $TCDIAG_CACHE_DIR, else
    $XDG_CACHE_HOME/tcdiag (~/.cache/tcdiag); TCDIAG_CACHE_DIR=off disables it."""
    d = os.environ.get("TCDIAG_CACHE_DIR")
    if d:
        return None if d.lower() in ("off", "0", "none") else Path(d)
    base = os.environ.get("XDG_CACHE_HOME")
    if not base:
        try:
            base = str(Path.home() / ".cache")
        except (RuntimeError, KeyError):  # no home directory to be found: no cache
            return None
    return Path(base) / "tcdiag"


def _disk_cached(raws, sm, sm_source) -> DBCSet:
    """The compiled DBC set from the cache when these exact files (names and bytes), this signal map
    and this tcdiag version were compiled before; else compiled with cantools and stored. A process
    that finds it skips importing cantools and parsing (0.1 s of every command). Any cache problem
    (unwritable, corrupt, stale) falls back to compiling."""
    import warnings as _w

    from .. import __version__

    h = hashlib.sha256(f"{CACHE_FORMAT}|{__version__}|{sm_source if sm else ''}|{sorted((sm or {}).items())!r}".encode())
    # the compiler's own source and the bundled DBCs the canonical names come from: an edited tcdiag
    # (same version number) never reads an old entry
    for src in [Path(__file__), *bundled_dbc_paths()]:
        try:
            h.update(src.read_bytes())
        except OSError:
            pass
    for p, raw in raws:
        h.update(p.name.encode() + b"\0" + hashlib.sha256(raw).digest())
    d = cache_dir()
    f = d / f"dbc-{h.hexdigest()[:32]}.pickle" if d else None
    if f is not None and f.is_file():
        try:
            dbs_ = pickle.loads(f.read_bytes())
            if isinstance(dbs_, DBCSet):
                for w in dbs_.warnings:  # said as a fresh load says them
                    _w.warn(w, stacklevel=4)
                return dbs_
        except Exception:  # a corrupt or foreign cache file: compile again
            pass
    dbs_ = _load_dbcs(raws, sm, sm_source)
    if f is not None:
        try:
            f.parent.mkdir(parents=True, exist_ok=True)
            tmp = f.with_name(f".{f.name}.{os.getpid()}")
            tmp.write_bytes(pickle.dumps(dbs_, protocol=pickle.HIGHEST_PROTOCOL))
            os.replace(tmp, f)
        except OSError:
            pass
    return dbs_


def _load_dbcs(raws, signal_map=None, sm_source="signal map") -> DBCSet:
    msgs, files, texts, warns = [], [], [], []
    seen_exact: dict = {}
    seen_pgn: dict = {}
    seen_signal: dict = {}
    for p, raw in raws:
        text = raw.decode("utf-8", errors="replace")
        try:
            db = _parse_dbc(text)
        except Exception as e:
            raise DBCError(f"{p}: cannot load as DBC: {e}") from None
        texts.append(text)
        files.append((p.name, hashlib.sha256(raw).hexdigest()))
        for m in db.messages:
            cm = _compile_message(m, p.name, text)
            if cm.j1939:
                # one PGN may be defined once per source address (J1939: the same parameter group
                # from two ECUs); the same PGN from the same source twice is a conflict
                key = (cm.pgn, cm.source_address)
                if key in seen_pgn:
                    raise DBCError(f"{p}: message {m.name} has PGN 0x{cm.pgn:X} from source 0x{cm.source_address:02X}, "
                                   f"already defined by {seen_pgn[key]}")
                seen_pgn[key] = f"{cm.name} in {cm.db_name}"
            else:
                key = (cm.frame_id, cm.is_extended)
                if key in seen_exact:
                    raise DBCError(f"{p}: message {m.name} has id 0x{cm.frame_id:X}, already defined by {seen_exact[key]}")
                seen_exact[key] = f"{cm.name} in {cm.db_name}"
            for s in cm.signals:
                seen_signal[s.name] = seen_signal.get(s.name, 0) + 1
                last = s.byte_span[1]
                if last >= 64 or (last >= 8 and cm.length <= 8 and not m.is_fd):
                    warns.append(f"{p.name}: signal {s.name} of {cm.name} ends in byte {last}, past any "
                                 f"{'CAN FD' if cm.length > 8 else 'classic CAN'} payload: it can never be decoded")
                elif last >= cm.length:
                    warns.append(f"{p.name}: signal {s.name} of {cm.name} ends in byte {last} but the message has "
                                 f"{cm.length} bytes: it is decoded only from frames longer than the DBC says, never else")
            msgs.append(cm)
    # output names: the signal name where it is unique, MESSAGE.signal where several messages share it
    for cm in msgs:
        for s in cm.signals:
            s.out_name = s.name if seen_signal[s.name] == 1 else f"{cm.name}.{s.name}"
    mapping = _apply_mapping(msgs, signal_map, sm_source)
    import warnings as _w

    for w in warns:
        _w.warn(w, stacklevel=3)
    return DBCSet(msgs, files, texts, warns, mapping)
