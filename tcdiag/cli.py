"""The tcdiag command line. Every command is a library call plus argument parsing."""

from __future__ import annotations

import json
import math
import os
import re
import sys
import time
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from . import __version__
from .defaults import DEFAULT_GEOMETRY, DEFAULT_VEHICLE
from .errors import TcdiagError

app = typer.Typer(
    name="tcdiag",
    help="CAN captures of hybrid school buses turned into torque-converter and engine-braking diagnoses.",
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
)
converter_app = typer.Typer(help="The torque converter model: curves, coefficient tables, single operating points.",
                            no_args_is_help=True)
app.add_typer(converter_app, name="converter")
gap_app = typer.Typer(help="The sim-to-real gap: where model and bus disagree, which unmodelled effect explains it, checked blind.",
                      no_args_is_help=True)
app.add_typer(gap_app, name="gap")
fleet_app = typer.Typer(help="Fleet batch: every capture of every bus into one Parquet store, a report per school district.",
                        no_args_is_help=True)
app.add_typer(fleet_app, name="fleet")

# to a terminal, its own width; to a pipe or a file, whole values: rich would size tables to 80
# columns and cut a capture's path to "/home/…/fl…"
_WIDE = 4096
console = Console(stderr=True, soft_wrap=True, width=None if sys.stderr.isatty() else _WIDE)
out = Console(soft_wrap=True, width=None if sys.stdout.isatty() else _WIDE)  # one line per line, never wrapped


def _fail_write(e: OSError, out_dir) -> None:
    """An OSError while a command wrote into ``-o DIR``: one line that names the folder."""
    line = os_error_line(e)
    if not e.filename or ".tcdiag-tmp-" in str(e.filename):
        line = line.split(";")[0] + f" (writing into {out_dir}; nothing of this run was kept there, what an earlier run left is unchanged)"
    console.print(f"[bold red]error:[/] {escape(line)}")
    raise typer.Exit(2)


def _fail(e: Exception) -> None:
    console.print(f"[bold red]error:[/] {escape(os_error_line(e) if isinstance(e, OSError) else str(e))}")
    raise typer.Exit(2)


def os_error_line(e: OSError) -> str:
    """An OSError as one line: what the system said, about which file (a path inside an output
    folder's temporary folder named by the output folder)."""
    import errno

    text = str(e).splitlines()[0] if str(e) else type(e).__name__
    num = e.errno
    if num is None:  # pyarrow: "Error writing bytes to file. Detail: [errno 28] No space left on device"
        m = re.search(r"\[errno (\d+)\]", str(e), re.I)
        num = int(m.group(1)) if m else None
    what = {errno.ENOSPC: "no space left on the device", errno.EFBIG: "file too large (a file-size limit: ulimit -f)",
            errno.EACCES: "permission denied", errno.EROFS: "read-only file system", errno.EDQUOT: "disk quota exceeded",
            errno.EPERM: "operation not permitted"}.get(num, e.strerror or text)
    fn = str(e.filename or "")
    staged = ".tcdiag-tmp-" in fn
    if staged:
        fn = re.sub(r"/\.tcdiag-tmp-[^/]+", "", fn)
    return what + (f": {fn}" if fn else "") + ("; nothing of this run was kept in its output folder" if staged else "")


_SAID = {"interrupted": False, "signal": None}


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread like Ctrl-C's KeyboardInterrupt, so that every
    command stops the same way: children stopped, shared memory and temporary folders removed."""


def _on_signal(signum, frame):
    import signal

    from ._procs import HOLD

    if HOLD["depth"]:  # processes being started or files moved in: raised when that is done (tcdiag._procs.held)
        HOLD["pending"] = HOLD["pending"] or signum
        return
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    if _SAID["signal"] is not None:
        return  # once: the clean-up the first one started runs undisturbed
    _SAID["signal"] = signum
    raise Terminated(signum)


def install_signal_handlers() -> None:
    """SIGTERM (what timeout, systemd and docker send) and SIGHUP (the terminal closed) handled as
    Ctrl-C is: see :class:`Terminated`. Exit status 128 + the signal's number. Any of them, Ctrl-C
    too, waits while processes are being started or outputs moved in (tcdiag._procs.held)."""
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _on_signal)


def _stop_word() -> tuple[str, int]:
    """("interrupted", 130) for Ctrl-C, ("terminated (SIGTERM)", 143) for SIGTERM, ..."""
    import signal

    num = _SAID["signal"]
    if num is None:
        return "interrupted", 130
    return f"terminated ({signal.Signals(num).name})", 128 + num


def _interrupted(out_dir=None, what: str | None = None) -> None:
    """Say in one line what an interrupt (Ctrl-C, SIGTERM) left, and exit with 130 (143 for SIGTERM)."""
    from .outdir import COMMITTED

    if what is None and out_dir is not None and str(out_dir) in COMMITTED:  # it came while the outputs moved in
        what = f"after the run had completed: its outputs are in {out_dir}"
    elif what is None and out_dir is not None:
        what = f"nothing of this run was written to {out_dir}; what an earlier run left there is unchanged"
    word, code = _stop_word()
    console.print(f"[yellow]{word}[/]" + (f": {what}" if what else ""))
    _SAID["interrupted"] = True
    raise typer.Exit(code)


def _version(value: bool) -> None:
    if value:
        out.print(f"tcdiag {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", is_eager=True, callback=_version,
                                       help="Print the version and exit.")):
    """CAN captures of hybrid school buses turned into torque-converter and engine-braking diagnoses."""


# -- numeric options: every one checked before a command starts ---------------------------

def _num(lo=None, hi=None, above=None, below=None, what=""):
    """A typer callback: the value (or each of a list) finite and within the bounds; a usage error
    (one line, exit 2) otherwise."""
    rule = " and ".join(x for x in (
        f"above {above:g}" if above is not None else "", f"at least {lo:g}" if lo is not None else "",
        f"below {below:g}" if below is not None else "", f"at most {hi:g}" if hi is not None else "") if x)

    def check(value):
        for v in (value if isinstance(value, (list, tuple)) else [value]):
            if v is None:
                continue
            if not math.isfinite(v) or (above is not None and v <= above) or (lo is not None and v < lo) \
                    or (below is not None and v >= below) or (hi is not None and v > hi):
                raise typer.BadParameter(f"{v:g}: give a number {rule}{what}")
        return value

    return check


RATE_HZ = _num(above=0, hi=1000, what=" Hz")
WORKERS = _num(lo=1, hi=256)


# -- converter ---------------------------------------------------------------------------

_SPEED = re.compile(r"^\s*([-+]?\d*\.?\d+(?:[eE][-+]?\d+)?)\s*(rpm|rad/s|rads|rad_s)\s*$", re.I)
_TORQUE = re.compile(r"^\s*([-+]?\d*\.?\d+(?:[eE][-+]?\d+)?)\s*(n[·.*]?m|nm)?\s*$", re.I)


def parse_speed(text: str, name: str) -> float:
    """'1000rpm' or '104.7rad/s' -> rad/s. A unit is required: a bare number is ambiguous."""
    m = _SPEED.match(text)
    if not m:
        raise typer.BadParameter(f"{text!r}: give a speed with its unit, e.g. 1000rpm or 104.7rad/s", param_hint=name)
    v = float(m.group(1))
    if not math.isfinite(v):
        raise typer.BadParameter(f"{text!r}: give a finite speed", param_hint=name)
    return v * math.pi / 30.0 if m.group(2).lower() == "rpm" else v


def parse_torque(text: str, name: str) -> float:
    m = _TORQUE.match(text)
    if not m:
        raise typer.BadParameter(f"{text!r}: give a torque in N·m, e.g. 250 or 250Nm", param_hint=name)
    if not math.isfinite(float(m.group(1))):
        raise typer.BadParameter(f"{text!r}: give a finite torque", param_hint=name)
    return float(m.group(1))


@converter_app.command("solve")
def converter_solve(
    mode: str = typer.Option(..., "--mode", "-m", help="known-speeds | known-turbine | known-impeller | known-torques"),
    wi: Optional[str] = typer.Option(None, "--wi", help="impeller (engine) speed, with unit: 1000rpm or 104.7rad/s"),
    wt: Optional[str] = typer.Option(None, "--wt", help="turbine (transmission input) speed, with unit"),
    ti: Optional[str] = typer.Option(None, "--ti", help="impeller torque, N·m"),
    tt: Optional[str] = typer.Option(None, "--tt", help="turbine torque, N·m"),
    model: str = typer.Option("physics", "--model", help="physics | curvefit | seed-curvefit | advisor-lookup"),
    geometry: str = typer.Option(DEFAULT_GEOMETRY, "--geometry", "-g", help="preset name or TOML file"),
    no_idle_floor: bool = typer.Option(False, "--no-idle-floor", help="known-turbine: let the impeller fall below idle"),
    as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
):
    """Solve one operating point of the converter.

    [bold]Examples[/]

      tcdiag converter solve --mode known-speeds --wi 1000rpm --wt 1500rpm

      tcdiag converter solve --mode known-turbine --tt -90 --wt 1300rpm --json

      tcdiag converter solve --mode known-impeller --ti 300 --wi 1800rpm --model curvefit
    """
    from .converter.tables import solve_point

    knowns = {}
    if wi is not None:
        knowns["omega_i"] = parse_speed(wi, "--wi")
    if wt is not None:
        knowns["omega_t"] = parse_speed(wt, "--wt")
    if ti is not None:
        knowns["tau_i"] = parse_torque(ti, "--ti")
    if tt is not None:
        knowns["tau_t"] = parse_torque(tt, "--tt")
    try:
        row = solve_point(mode, model, geometry, knowns, idle_floor=not no_idle_floor)
    except (TcdiagError, ValueError) as e:
        _fail(e)
    if as_json:
        out.print_json(json.dumps(row))
        return
    t = Table(title=f"{mode} · {model} · {geometry}", show_header=True)
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_column("unit")
    rows = [
        ("regime", row["regime_name"], ""), ("speed ratio SR", f"{row['sr']:.4f}", ""), ("torque ratio TR", f"{row['tr']:.4f}", ""),
        ("impeller speed ω_i", f"{row['omega_i_rpm']:.1f}", "rpm"), ("turbine speed ω_t", f"{row['omega_t_rpm']:.1f}", "rpm"),
        ("stator speed ω_s", f"{row['omega_s_rpm']:.1f}", "rpm"), ("flow Q", f"{row['Q']:.5f}", "m³/s"),
        ("impeller torque τ_i", f"{row['tau_i']:.2f}", "N·m"), ("turbine torque τ_t", f"{row['tau_t']:.2f}", "N·m"),
        ("stator torque τ_s", f"{row['tau_s']:.2f}", "N·m"), ("loss", f"{row['loss']:.1f}", "W"),
    ]
    for r in rows:
        t.add_row(*r)
    out.print(t)


@converter_app.command("curves")
def converter_curves(
    out_dir: Path = typer.Option(Path("converter-curves"), "-o", "--out", help="output folder"),
    geometry: str = typer.Option(DEFAULT_GEOMETRY, "--geometry", "-g", help="preset name or TOML file"),
    speeds: List[float] = typer.Option([800.0, 1200.0, 1600.0, 2000.0], "--speed", help="impeller speeds (rpm); repeat",
                                       callback=_num(above=0, hi=10000, what=" rpm")),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
):
    """Characteristic curves (TR, K-factor, Q, efficiency, loss vs SR 0–2.5), regenerated vs
    published curve-fit coefficients, and each fast mode's error against the exact physics.

    [bold]Examples[/]

      tcdiag converter curves -o out/

      tcdiag converter curves --geometry my_converter.toml --speed 1000 --speed 1800 -o out/
    """
    from .converter.tables import coefficient_comparison
    from .jobs.converter import write_curves

    from .outdir import RunDir

    try:
        rd = RunDir(out_dir, force, "tcdiag converter curves " + " ".join(sys.argv[3:]))
        with rd as tmp:
            summary = write_curves(tmp, geometry, speeds_rpm=tuple(speeds))
        summary["files"] = {k: rd.final(v) for k, v in summary["files"].items()}
    except TcdiagError as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)
    if as_json:
        out.print_json(json.dumps(summary))
        return
    out.print(f"coupling point SR = {summary['coupling_point']:.4f}, stall torque ratio = {summary['stall_torque_ratio']:.4f}")
    coef = coefficient_comparison(geometry)
    t = Table(title="curve-fit coefficients: regenerated / published (seed Tables 3-3, 3-4, 3-5)")
    for c in ("fit", "regime", "a", "b", "c", "R²"):
        t.add_column(c)
    for r in coef.itertuples():
        t.add_row(r.label, str(r.regime), f"{r.regenerated_a:.4g} / {r.published_a:.4g}", f"{r.regenerated_b:.4g} / {r.published_b:.4g}",
                  f"{r.regenerated_c:.4g} / {r.published_c:.4g}", f"{r.regenerated_r2:.4f} / {r.published_r2:.4f}")
    out.print(t)
    for k, v in summary["files"].items():
        out.print(f"  wrote {v}")


# -- capture and decode ------------------------------------------------------------------

def _source_filter(text: Optional[str]):
    if not text:
        return None
    try:
        return [int(x, 0) for x in text.split(",")]
    except ValueError:
        raise typer.BadParameter(f"{text!r}: give source addresses like 0x00,0x03", param_hint="--source")


@app.command()
def decode(
    captures: List[Path] = typer.Argument(..., help="capture file(s): candump log or screen output (.gz too), .asc, .blf, .trc, .csv, .mf4; or folders"),
    dbc: List[Path] = typer.Option([], "--dbc", help="DBC file; repeat for several (default: the bundled J1939 and hybrid DBCs)"),
    out_dir: Path = typer.Option(..., "-o", "--out", help="output folder for signals.parquet, wide.parquet (and frames.parquet); several captures: one subfolder each"),
    workers: Optional[int] = typer.Option(None, "--workers", "-w", help="several captures: processes (default: one per core from 8 captures)",
                                         callback=WORKERS),
    rate: float = typer.Option(10.0, "--rate", help="wide table rate, Hz (above 0, at most 1000)", callback=RATE_HZ),
    staleness: Optional[float] = typer.Option(None, "--staleness", help="zero-order-hold limit, s (default: 3 periods of each signal)",
                                             callback=_num(above=0, what=" s")),
    frames_out: bool = typer.Option(False, "--frames", help="also write frames.parquet"),
    fmt: Optional[str] = typer.Option(None, "--format", help="force the capture format (candump-log, candump-screen, asc, blf, trc, csv, mf4)"),
    source: Optional[str] = typer.Option(None, "--source", help="J1939 source addresses to keep, e.g. 0x00,0x03"),
    strict: bool = typer.Option(False, "--strict", help="fail on the first bad line instead of skipping and counting"),
    signal_map: Optional[Path] = typer.Option(None, "--signal-map", help="TOML: canonical name = DBC signal (J1939 signals map by SPN without it)"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
):
    """Decode a capture into Parquet time series of canonical signals.

    [bold]Examples[/]

      tcdiag decode bus.log -o out/

      tcdiag decode truck.log --dbc j1939_demo.dbc -o out/ --frames

      tcdiag decode logger.blf --dbc dbc/j1939_bus.dbc --dbc dbc/enova_hybrid.dbc --rate 20 -o out/

      tcdiag decode loggers/day1/ -o decoded/      (every capture under the folder, one process or a pool)
    """
    from .jobs.decode import decode_to
    from .outdir import RunDir

    if len(captures) > 1 or captures[0].is_dir():
        if source:
            _fail(TcdiagError("--source applies to one capture at a time"))
        kw = dict(dbc=dbc or None, fmt=fmt, strict=strict, signal_map=signal_map, rate_hz=rate, staleness_s=staleness,
                  write_frames=frames_out)
        _run_batch("decode", captures, out_dir, kw, force, workers, as_json)
        return
    capture = captures[0]
    try:
        with console.status(f"decoding {capture} ..."):
            rd = RunDir(out_dir, force, "tcdiag decode " + " ".join(sys.argv[2:]),
                        expect=("signals.parquet", "wide.parquet") + (("frames.parquet",) if frames_out else ()))
            with rd as tmp:
                frames, decoded, dbcs, summary = decode_to(tmp, capture, dbc or None, fmt=fmt, strict=strict,
                                                           source_filter=_source_filter(source), signal_map=signal_map,
                                                           rate_hz=rate, staleness_s=staleness, write_frames=frames_out)
            summary["files"] = {k: rd.final(v) for k, v in summary["files"].items()}
    except TcdiagError as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)
    summary.update(frames=len(frames), skipped=frames.skipped.as_dict(), stats=decoded.stats)
    if as_json:
        out.print_json(json.dumps(summary, default=str))
        return
    st = decoded.stats
    tp = st.get("transport")
    tp_txt = (f"; {tp['frames']} J1939 transport frames: {tp['complete']} of {tp['sessions']} sessions reassembled"
              if tp and "sessions" in tp else "")
    out.print(f"[bold]{capture}[/]: {len(frames)} frames, {st['decoded_frames']} decoded into {len(decoded.signals)} signals; "
              f"{st['unknown_frames']} frames of {len(st['unknown_ids'])} unknown ids"
              + (f"; {st['filtered_frames']} frames of other sources left out by --source" if st.get("filtered_frames") else "")
              + tp_txt)
    if frames.skipped.total:
        out.print(f"[yellow]{frames.skipped.describe()}[/]")
    if st.get("clock_problem"):
        console.print(f"[bold yellow]warning: clock:[/] {escape(st['clock_problem'])}; wide.parquet has no time axis to speak of")
    if frames.ended_early:
        out.print(f"[yellow]file ended early: {escape(frames.ended_early)}[/]")
    for w in dbcs.warnings:
        out.print(f"[yellow]DBC: {w}[/]")
    if st.get("undecodable_frames"):
        out.print("[yellow]frames cantools could not decode: " + ", ".join(f"{k} {v}" for k, v in st["undecodable_frames"].items()) + "[/]")
    for k, v in summary["files"].items():
        out.print(f"  wrote {v}")


@app.command()
def info(
    capture: Path = typer.Argument(..., help="capture file"),
    dbc: List[Path] = typer.Option([], "--dbc", help="DBC file; repeat (default: the bundled DBCs)"),
    fmt: Optional[str] = typer.Option(None, "--format", help="force the capture format"),
    strict: bool = typer.Option(False, "--strict", help="fail on bad lines"),
    signal_map: Optional[Path] = typer.Option(None, "--signal-map", help="TOML: canonical name = DBC signal (J1939 signals map by SPN without it)"),
    as_json: bool = typer.Option(False, "--json", help="print as JSON (the frame count is `frames`)"),
):
    """Duration, frame count, ids with rates, bus load, error frames, unknown ids, skipped lines.

    [bold]Examples[/]

      tcdiag info bus.log

      tcdiag info truck.log --dbc j1939_demo.dbc --json
    """
    from .jobs.decode import capture_info

    try:
        i = capture_info(capture, dbc or None, fmt=fmt, strict=strict, signal_map=signal_map)
    except (TcdiagError, OSError) as e:
        _fail(e)
    except KeyboardInterrupt:
        _interrupted()
    if as_json:
        out.print_json(json.dumps(i, default=str))
        return
    out.print(f"[bold]{i['capture']}[/] ({i['format']}): {i['frames']} frames over {i['duration_s']:.3f} s, "
              f"channels {', '.join(i['channels']) or '-'}")
    for ch, l in i["bus_load"].items():
        bl = l["bus_load_pct"]
        out.print(f"  {ch}: bus load {bl:.1f} % of {l['assumed_bitrate'] // 1000} kbit/s" if bl is not None else f"  {ch}: bus load n/a")
    out.print(f"  error frames {i['error_frames']}, remote frames {i['remote_frames']}, FD frames {i['fd_frames']}")
    out.print(f"  unknown ids {len(i['unknown_ids'])} ({i['unknown_frames']} frames)")
    tp = i.get("transport")
    if tp:
        what = ", ".join(f"{k} {v}" for k, v in sorted(tp["messages"].items(), key=lambda kv: -kv[1]))
        fails = [f"{tp[k]} {k}" for k in ("incomplete", "aborted") if tp[k]] + ([f"{tp['orphan_packets']} packets of no session"]
                                                                                  if tp["orphan_packets"] else [])
        out.print(f"  J1939 transport: {tp['sessions']} sessions, {tp['complete']} complete"
                  + (f" ({what})" if what else "") + (f"; {', '.join(fails)}" if fails else ""))
    if i.get("active_dtcs"):
        out.print("  [yellow]active DTCs (DM1):[/] " + "; ".join(
            f"SA 0x{d['source']:02X} SPN {d['spn']} FMI {d['fmi']}" + (f" ×{d['occurrences']}" if d["occurrences"] else "")
            for d in i["active_dtcs"][:8]) + (" ..." if len(i["active_dtcs"]) > 8 else ""))
    sk = i["skipped"]
    out.print(f"  skipped lines {sk['total']}" + (f": {sk['counts']}, first at {sk['first_lines']}" if sk["total"] else ""))
    if i["clock"].get("summary"):
        out.print(f"  [yellow]{i['clock']['summary']}[/]")
        for st in i["clock"].get("steps_back", [])[:5]:
            out.print(f"    clock step back of {-st['seconds']:.1f} s at line {st.get('line', st['frame'] + 1)}")
        for g in i["clock"].get("gaps", [])[:5]:
            out.print(f"    gap of {g['seconds']:.1f} s before line {g.get('line', g['frame'] + 1)}")
    if i["ended_early"]:
        out.print(f"  [yellow]file ended early:[/] {i['ended_early']}")
    if i.get("clock_problem"):
        out.print(f"  [bold yellow]clock:[/] {escape(i['clock_problem'])}")
    for w in i.get("dbc_warnings", []):
        out.print(f"  [yellow]DBC:[/] {w}")
    cs = i.get("canonical_signals", {})
    out.print(f"  canonical signals {len(cs)} present (of {i.get('canonical_signals_in_dbcs', len(cs))} the DBCs map): " + ", ".join(f"{k}" + ("" if v == "name" else f" [dim]<- {v}[/]") for k, v in cs.items()))
    t = Table(title="ids")
    for c in ("channel", "id", "message", "frames", "rate Hz"):
        t.add_column(c)
    for r in i["ids"][:60]:
        t.add_row(r["channel"], r["id"], r["message"] or "[dim]unknown[/]", str(r["frames"]), f"{r['rate_hz']:.1f}" if r["rate_hz"] else "-")
    out.print(t)
    if len(i["ids"]) > 60:
        out.print(f"  ... {len(i['ids']) - 60} more ids (--json lists all)")


@app.command()
def demo(
    out_dir: Path = typer.Option(Path("demo-output"), "-o", "--out", help="output folder"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
):
    """Run the main job on the bundled sample capture and write its outputs.

    [bold]Example[/]

      tcdiag demo --out demo-output
    """
    from .demo import run_demo
    from .outdir import RunDir

    class _Final:  # what the demo prints names the output folder, not its temporary one
        def print(self, *a, **k):
            out.print(*(x.replace(str(tmp), str(out_dir)) if isinstance(x, str) else x for x in a), **k)

    try:
        with RunDir(out_dir, force, "tcdiag demo " + " ".join(sys.argv[2:]), expect=("info.json",)) as tmp:
            run_demo(tmp, console=_Final())
    except TcdiagError as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)


def _run_batch(kind, captures, out_dir, kw, force, workers, as_json):
    from .batch import expand, run_many

    files = expand(captures)
    if not files:
        _fail(TcdiagError(f"no captures in {', '.join(map(str, captures))}"))
    missing = [f for f in files if not f.exists()]
    if missing:
        _fail(TcdiagError(f"capture not found: {missing[0]}"))
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    try:
        with Progress(TextColumn(f"{kind} {{task.description}}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console, transient=True) as prog:
            task = prog.add_task("", total=len(files))
            s = run_many(kind, files, out_dir, kw, force=force, workers=workers, command=f"tcdiag {kind} " + " ".join(sys.argv[2:]),
                         on_result=lambda r: prog.advance(task))
    except (TcdiagError, OSError) as e:
        _fail(e)
    except KeyboardInterrupt:
        _interrupted(what=f"the captures finished before it are in {out_dir}, each in its own folder; {out_dir}/batch.json "
                          "is not written")
    if as_json:
        out.print_json(json.dumps(s, default=float))
    else:
        t = Table(title=f"{s['ok']} of {s['captures']} captures ({s['workers']} process{'es' if s['workers'] > 1 else ''})")
        cols = (("capture", "out"), ("converter loss (Wh)", "engine braking (Wh)", "kWh/mi")) if kind == "analyze" else \
            (("capture", "out"), ("frames", "signals", "skipped"))
        for c in cols[0] + cols[1]:
            t.add_column(c)
        for r in s["results"]:
            if not r["ok"]:
                t.add_row(r["capture"], f"[red]{r['error']}[/]", *[""] * len(cols[1]))
            elif kind == "analyze":
                f = lambda x, d=0: "—" if x is None else f"{x:,.{d}f}"  # noqa: E731
                t.add_row(r["capture"], r["out"], f(r["converter_loss_wh"]), f(r["engine_braking_wh"]), f(r["kwh_per_mile"], 2))
            else:
                t.add_row(r["capture"], r["out"], f"{r['frames']:,}", str(r["signals"]), str(r["skipped"]))
        out.print(t)
        out.print(f"  wrote {Path(out_dir) / 'batch.json'}")
    if s["failed"]:
        console.print(f"[bold red]error:[/] {s['failed']} of {s['captures']} captures failed "
                      f"(each one's error in {escape(str(Path(out_dir) / 'batch.json'))}); the others are done")
        raise typer.Exit(1)


# -- analysis ----------------------------------------------------------------------------

@app.command()
def analyze(
    captures: List[Path] = typer.Argument(..., help="capture file(s) (any supported format) or folders of them"),
    out_dir: Path = typer.Option(Path("analysis"), "-o", "--out", help="output folder (several captures: one subfolder each)"),
    workers: Optional[int] = typer.Option(None, "--workers", "-w", help="several captures: processes (default: one per core from 8 captures)",
                                         callback=WORKERS),
    dbc: List[Path] = typer.Option([], "--dbc", help="DBC file; repeat (default: the bundled DBCs)"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML (gear ratios, final drive, reference torque)"),
    model: str = typer.Option("physics", "--model", help="converter model for all regimes: physics, curvefit, seed-curvefit, advisor-lookup"),
    drive_model: Optional[str] = typer.Option(None, "--drive-model", help="override the model for regimes 1-2"),
    overrun_model: Optional[str] = typer.Option(None, "--overrun-model", help="override the model for regime 3"),
    geometry: str = typer.Option(DEFAULT_GEOMETRY, "--geometry", "-g", help="converter geometry preset or TOML"),
    rate: float = typer.Option(20.0, "--rate", help="analysis grid, Hz (above 0, at most 1000)", callback=RATE_HZ),
    fmt: Optional[str] = typer.Option(None, "--format", help="force the capture format"),
    png: bool = typer.Option(False, "--png", help="also write PNG figures (needs a static renderer: pip install kaleido)"),
    strict: bool = typer.Option(False, "--strict", help="fail on bad input lines"),
    signal_map: Optional[Path] = typer.Option(None, "--signal-map", help="TOML: canonical name = DBC signal (J1939 signals map by SPN without it)"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
    as_json: bool = typer.Option(False, "--json", help="print the ledger as JSON"),
):
    """Every sample's converter regime and loss, engine braking, the trip ledger, the seed's figures
    and one self-contained report.html.

    [bold]Examples[/]

      tcdiag analyze capture.log

      tcdiag analyze bus.blf --dbc my_bus.dbc -o out/ --json

      tcdiag analyze fixtures/candumps/udds_hdv_baseline.log.xz --drive-model advisor-lookup -o out/

      tcdiag analyze day/*.log -o out/          (several: out/<capture>/ each, out/batch.json)
    """
    from .jobs.analyze import run_analyze
    from .outdir import RunDir

    if len(captures) > 1 or captures[0].is_dir():
        kw = dict(dbc=dbc or None, vehicle=vehicle, rate_hz=rate, drive_model=drive_model or model, overrun_model=overrun_model or model,
                  geometry=geometry, fmt=fmt, strict=strict, png=png, signal_map=signal_map)
        _run_batch("analyze", captures, out_dir, kw, force, workers, as_json)
        return
    capture = captures[0]
    try:
        with console.status(f"analyzing {capture} ..."):
            rd = RunDir(out_dir, force, "tcdiag analyze " + " ".join(sys.argv[2:]), expect=("states.parquet", "ledger.json", "report.html"))
            with rd as tmp:
                a, paths = run_analyze(capture, tmp, dbc=dbc or None, vehicle=vehicle, rate_hz=rate, drive_model=drive_model or model,
                                       overrun_model=overrun_model or model, geometry=geometry, fmt=fmt, strict=strict, png=png,
                                       signal_map=signal_map)
            paths = {k: rd.final(v) for k, v in paths.items()}
    except (TcdiagError, FileNotFoundError, ValueError) as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)
    L = a.ledger
    if as_json:
        out.print_json(json.dumps({"ledger": L, "notes": a.notes, "files": paths}, default=float))
        return
    dash = lambda x, fmt: "—" if x is None else format(x, fmt)  # noqa: E731  (— : not computed, never 0)
    out.print(f"[bold]{capture}[/]: {L['duration_s']:.0f} s, {dash(L['distance_mi'], '.2f')} mi")
    t = Table(title="converter and engine braking")
    for c in ("state", "time (s)", "converter loss (Wh)", "engine braking (Wh)"):
        t.add_column(c, justify="right" if c != "state" else "left")
    for k, v in L["by_state"].items():
        if v["time_s"] > 0:
            t.add_row(k, f"{v['time_s']:,.1f}", dash(v["converter_loss_wh"], ",.1f"), dash(v["engine_braking_wh"], ",.1f"))
    out.print(t)
    kpm = L.get("kwh_per_mile")
    out.print(f"  converter loss {dash(L['converter_loss_wh'], ',.0f')} Wh, engine braking {dash(L['engine_braking_wh'], ',.0f')} Wh, "
              f"{dash(kpm, '.2f')} kWh/mi")
    for n in a.notes:
        out.print(f"  [yellow]note:[/] {n}")
    figs = [k for k in paths if k not in ("report", "states", "ledger") and not k.endswith("_png")]
    out.print(f"  wrote {paths['report']} (and states.parquet, ledger.json"
              + (f", {len(figs)} figures: {', '.join(figs)}" if figs else "; no figure: the signals they need are missing") + ")")


# -- simulation --------------------------------------------------------------------------

@app.command()
def simulate(
    cycle: str = typer.Option("wvu_suburban", "--cycle", "-c", help="bundled cycle name or CSV (time_s, speed_mph)"),
    trace: Optional[Path] = typer.Option(None, "--trace", help="drive the bus with the vehicle speed logged in this capture instead"),
    effect: List[str] = typer.Option([], "--effect", "-e", help="effect to switch on, e.g. engine_braking or payload_mass:kg=3000; repeat"),
    compare_effect: Optional[str] = typer.Option(None, "--compare", help="run the baseline and the baseline plus this effect, both formulations"),
    formulation: str = typer.Option("physical", "--formulation", help="physical (engine-converter balance) or seed (ADVISOR known-turbine)"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML file"),
    out_dir: Optional[Path] = typer.Option(None, "-o", "--out", help="write trace.parquet and ledger.json here"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
    as_json: bool = typer.Option(False, "--json", help="print the ledger(s) as JSON"),
):
    """Run the hybrid bus on a drive cycle (backward-facing, 0.1 s) and print its energy ledger.

    [bold]Examples[/]

      tcdiag simulate --cycle wvu_suburban --compare converter_overrun

      tcdiag simulate --cycle udds_hdv --effect converter_overrun --effect engine_braking -o sim/

      tcdiag simulate --cycle my_route.csv --effect payload_mass:kg=1500 --json

      tcdiag simulate --trace logged_route.log -e converter_overrun -e engine_braking
    """
    from .vehicle.compare import compare as run_compare
    from .vehicle.model import simulate as run_sim

    try:
        if trace is not None:
            from .samples import cycle_from_capture

            cycle = cycle_from_capture(trace)
        if compare_effect:
            res = run_compare(cycle, compare_effect, base_effects=effect, vehicle=vehicle)
            if out_dir is not None:
                _write_folder(out_dir, force, "simulate", {"compare.json": json.dumps(res, indent=2, default=float)})
                console.print(f"wrote {out_dir / 'compare.json'} (both formulations, baseline and + {compare_effect}, full ledgers)")
            if as_json:
                out.print_json(json.dumps(res, default=float))
                return
            _print_compare(res)
            return
        r = run_sim(cycle, vehicle, effects=effect, formulation=formulation)
        if out_dir is not None:
            _write_folder(out_dir, force, "simulate", {"trace.parquet": lambda p: r.trace.to_parquet(p, index=False),
                                                       "ledger.json": json.dumps(r.ledger, indent=2, default=float)})
    except (TcdiagError, FileNotFoundError, ValueError) as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)
    if as_json:
        out.print_json(json.dumps(r.ledger, default=float))
        return
    _print_ledger(r.ledger)


def _write_folder(out_dir, force: bool, command: str, files: dict) -> None:
    """Write a few files into an output folder under the output-folder rule (tcdiag.outdir):
    ``files`` maps a name to its text or to a function that writes the path it is given."""
    from .outdir import RunDir

    with RunDir(out_dir, force, " ".join(["tcdiag"] + sys.argv[1:]), expect=tuple(files)) as tmp:
        for name, what in files.items():
            if callable(what):
                what(tmp / name)
            else:
                (tmp / name).write_text(what)


def _print_ledger(L: dict) -> None:
    out.print(f"[bold]{L['cycle']}[/] · {L['vehicle']} · {L['formulation']} · effects: {', '.join(L['effects']) or 'none (baseline)'}")
    out.print(f"  {L['distance_mi']:.2f} mi in {L['duration_s']:.0f} s; battery {L['battery_energy_wh'] / 1000:.2f} kWh at the "
              f"terminals = {L['kwh_per_mile']:.2f} kWh/mi ({L['battery_cell_kwh']:.2f} kWh from the cells); "
              f"fuel {L['fuel_gal']:.3f} gal = {L['mpg']:.1f} MPG")
    t = Table(title="energy ledger (Wh)")
    t.add_column("sink")
    t.add_column("Wh", justify="right")
    for k, v in L["sinks"].items():
        t.add_row(k.replace("_wh", ""), f"{v:,.0f}")
    for k, v in L["sources"].items():
        t.add_row(f"[bold]{k.replace('_wh', '')}[/]", f"[bold]{v:,.0f}[/]")
    out.print(t)
    out.print(f"  closure {L['closure_error_pct']:+.3f} %, cycle following RMS {L['cycle_following_rms_mph']:.2f} mph, "
              f"shortfall {L['shortfall_time_s']:.1f} s")


def _print_compare(res: dict) -> None:
    seed = res.get("seed")
    for form, d in res["formulations"].items():
        t = Table(title=f"{res['cycle']}: baseline vs + {res['effect']} — {form} formulation")
        for c in ("", "baseline", f"+ {res['effect']}", "seed: lookup / model"):
            t.add_column(c, justify="right")
        b, e = d["baseline"], d["with_effect"]

        def row(label, key, fmt, seedkey=None):
            sv = ""
            if seed and seedkey:
                a, m = seed[seedkey]["lookup"], seed[seedkey]["model"]
                sv = f"{a:g} / {m:g}"
            t.add_row(label, fmt.format(b[key]), fmt.format(e[key]), sv)

        row("converter loss (Wh)", "converter_loss_wh", "{:,.0f}", "converter_loss_wh")
        row("  of which in overrun (Wh)", "converter_loss_overrun_wh", "{:,.0f}")
        row("  of which at stops (Wh)", "converter_loss_at_stops_wh", "{:,.0f}")
        row("share of battery energy, terminals (%)", "converter_loss_share_of_battery_pct", "{:.1f}", "share_of_battery_pct")
        row("share of motor traction (%)", "converter_loss_share_of_traction_pct", "{:.1f}")
        row("engine braking (Wh)", "engine_braking_wh", "{:,.0f}")
        row("battery energy from the cells (kWh)", "battery_cell_kwh", "{:.2f}", "battery_kwh")
        row("kWh per mile, terminals", "kwh_per_mile", "{:.2f}")
        row("fuel economy (MPG)", "mpg", "{:.1f}", "mpg")
        row("ledger closure (%)", "closure_error_pct", "{:+.3f}")
        out.print(t)
        if d["ratio_converter_loss"]:
            out.print(f"  converter loss ratio: {d['ratio_converter_loss']:.1f}x (seed: 683/36 = 19.0x)")


@app.command()
def synth(
    cycle: str = typer.Option("wvu_suburban", "--cycle", "-c", help="bundled cycle name or CSV"),
    out_path: Path = typer.Option(..., "-o", "--out", help="capture to write (candump -l; .gz compresses)"),
    effect: List[str] = typer.Option([], "--effect", "-e", help="effect to switch on; repeat"),
    formulation: str = typer.Option("physical", "--formulation", help="physical or seed"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML"),
    seed: int = typer.Option(0, "--seed", help="random seed (jitter, noise, drops)"),
    jitter_ms: float = typer.Option(0.3, "--jitter-ms", help="send-time jitter (standard deviation)", callback=_num(lo=0, hi=1000, what=" ms")),
    drop_rate: float = typer.Option(0.0005, "--drop-rate", help="probability a frame is lost", callback=_num(lo=0, below=1)),
    na_rate: float = typer.Option(0.0, "--na-rate", help="probability a J1939 frame carries not-available codes", callback=_num(lo=0, hi=1)),
    bus: str = typer.Option("bus-001", "--bus", help="bus id (ground-truth metadata)"),
    district: str = typer.Option("demo-district", "--district", help="school district (ground-truth metadata)"),
    date: str = typer.Option("2025-10-09", "--date", help="capture date YYYY-MM-DD; timestamps start at 07:00 UTC that day"),
    truth_trace: bool = typer.Option(False, "--truth-trace", help="also write the per-sample truth (NAME.truth.parquet)"),
):
    """Simulate a run and write it as a two-bus candump capture with a ground-truth JSON beside it.

    [bold]Examples[/]

      tcdiag synth --cycle wvu_suburban -o wvu.log.gz

      tcdiag synth --cycle udds_hdv --effect converter_overrun --effect engine_braking --seed 7 -o udds.log
    """
    from .synth.capture import synth_capture

    try:
        res = synth_capture(cycle, out_path, effects=effect, formulation=formulation, vehicle=vehicle, seed=seed,
                            jitter_ms=jitter_ms, drop_rate=drop_rate, na_rate=na_rate, bus=bus, district=district, date=date,
                            truth_trace=truth_trace)
    except (TcdiagError, FileNotFoundError, ValueError) as e:
        _fail(e)
    out.print(f"wrote {res['capture']} ({res['frames']} frames) and {res['truth']}")


# -- live --------------------------------------------------------------------------------

def _dashboard(lc):
    from rich.panel import Panel

    st = lc.stats
    el = max(time.time() - st.started, 1e-9)
    t = Table.grid(padding=(0, 2))
    t.add_column(justify="right")
    t.add_column()
    lt = lc.latest
    t.add_row("state", f"[bold]{lt.get('state', '-')}[/]")
    t.add_row("speed ratio", f"{lt.get('speed_ratio', float('nan')):.3f}")
    t.add_row("converter loss", f"{lt.get('loss_kw', float('nan')):.2f} kW")
    t.add_row("engine / turbine", f"{lt.get('engine_rpm', float('nan')):.0f} / {lt.get('turbine_rpm', float('nan')):.0f} rpm")
    t.add_row("frames", f"{st.received:,} ({st.received / el:,.0f}/s), recorded {st.recorded:,}")
    t.add_row("error frames / bus errors", f"{st.error_frames} / {st.bus_errors} (reconnects {st.reconnects})")
    t.add_row("kernel drops", str(st.kernel_drops))
    ref = lc.reference_torque_nm
    t.add_row("reference torque", f"{ref:.0f} N·m (EC1)" if ref else "vehicle preset (no EC1 yet)")
    if lc.transport_messages:
        t.add_row("J1939 transport", ", ".join(f"{k} {v}" for k, v in sorted(lc.transport_messages.items())))
    dtcs = lc.active_dtcs
    if dtcs:
        t.add_row("[yellow]active DTCs (DM1)[/]", "; ".join(
            f"SA 0x{d['source']:02X} SPN {d['spn']} FMI {d['fmi']}" + (f" ×{d['occurrences']}" if d["occurrences"] else "")
            for d in dtcs[:6]) + (" ..." if len(dtcs) > 6 else ""))
    for k, v in lc.cumulative_wh.items():
        if v:
            t.add_row(f"loss in {k}", f"{v:,.1f} Wh")
    t.add_row("engine braking", f"{lc.engine_braking_wh:,.1f} Wh")
    return Panel(t, title="tcdiag live", subtitle=st.last_error or "Ctrl-C to stop")


@app.command()
def live(
    interface: str = typer.Option("socketcan", "--interface", "-i", help="python-can interface: socketcan, virtual, udp_multicast, ..."),
    channel: str = typer.Option("vcan0", "--channel", "-c", help="bus channel"),
    dbc: List[Path] = typer.Option([], "--dbc", help="DBC file; repeat (default: the bundled DBCs)"),
    record: Optional[Path] = typer.Option(None, "--record", help="append every frame to this candump -l file"),
    out_dir: Optional[Path] = typer.Option(None, "--out", "-o", help="rolling Parquet segments of states and live.json"),
    duration: Optional[float] = typer.Option(None, "--duration", help="stop after this many seconds", callback=_num(above=0, what=" s")),
    model: str = typer.Option("physics", "--model", help="converter model for all regimes (as analyze)"),
    drive_model: Optional[str] = typer.Option(None, "--drive-model", help="override the model for regimes 1-2"),
    overrun_model: Optional[str] = typer.Option(None, "--overrun-model", help="override the model for regime 3"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML (as analyze)"),
    geometry: str = typer.Option(DEFAULT_GEOMETRY, "--geometry", "-g", help="converter geometry preset or TOML (as analyze)"),
    rate: float = typer.Option(20.0, "--rate", help="analysis grid, Hz (as analyze)", callback=RATE_HZ),
    ready_file: Optional[Path] = typer.Option(None, "--ready-file", help="touch this file once the bus is open"),
    quiet: bool = typer.Option(False, "--quiet", help="no dashboard"),
):
    """Decode and classify a live bus; record it losslessly. Ctrl-C or SIGTERM flushes and exits.

    [bold]Examples[/]

      tcdiag live --interface socketcan --channel vcan0 --record bus.log --out live/

      tcdiag live -i virtual -c test --duration 10 --quiet
    """
    from .live import LiveCapture

    if out_dir is not None:  # written as it comes (no staging), into a new folder or one of live's own
        from .outdir import refuse_foreign

        try:
            refuse_foreign(out_dir, allow=("states-*.parquet", "live.json", ".*"))
        except TcdiagError as e:
            _fail(e)
    lc = LiveCapture({"interface": interface, "channel": channel}, dbcs=dbc or None, record=record, out_dir=out_dir,
                     drive_model=drive_model or model, overrun_model=overrun_model or model, vehicle=vehicle,
                     geometry=geometry, rate_hz=rate)
    try:
        lc.start()
        if ready_file is not None:
            ready_file.write_text("ready\n")
        if quiet:
            summary = lc.run(duration)
        else:
            from rich.live import Live

            with Live(_dashboard(lc), console=console, refresh_per_second=4) as view:
                summary = lc.run(duration, on_tick=lambda c: view.update(_dashboard(c)))
    except (TcdiagError, OSError) as e:
        _fail(e)
    out.print_json(json.dumps(summary, default=float))


@app.command()
def replay(
    capture: Path = typer.Argument(..., help="capture to play"),
    interface: str = typer.Option("socketcan", "--interface", "-i", help="python-can interface"),
    channel: str = typer.Option("vcan0", "--channel", "-c", help="bus channel"),
    rate: float = typer.Option(1.0, "--rate", help="1 = original timing, 2 = twice as fast, 0 = as fast as possible",
                              callback=_num(lo=0, hi=1e6)),
):
    """Play a capture onto a bus with its original timing (or faster), for benches and tests.

    [bold]Examples[/]

      tcdiag replay fixtures/candumps/udds_hdv_baseline.log.xz -i socketcan -c vcan0

      tcdiag replay bus.log -i virtual -c test --rate 10
    """
    from .live import replay as do_replay

    try:
        n = do_replay(capture, bus_kwargs={"interface": interface, "channel": channel}, rate=rate)
    except (TcdiagError, OSError) as e:
        _fail(e)
    out.print(f"sent {n:,} frames")


# -- gap ---------------------------------------------------------------------------------

@gap_app.command("diagnose")
def gap_diagnose(
    trips: List[Path] = typer.Argument(..., help="captures of one bus (any supported format); one is allowed (time folds)"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML the model starts from"),
    effects: str = typer.Option("all", "--effects", help="candidate effects: all, or names separated by commas"),
    holdout: List[str] = typer.Option(["auto"], "--holdout", help="auto | leave-one-out | blocks | a trip file to hold out (repeat)"),
    metric: str = typer.Option("battery_energy", "--metric", help="headline quantity: battery_energy or motor_energy"),
    dbc: List[Path] = typer.Option([], "--dbc", help="DBC file; repeat (default: the bundled DBCs)"),
    out_dir: Optional[Path] = typer.Option(None, "-o", "--out", help="write gap.json, residuals.parquet and report.html here"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
    workers: Optional[int] = typer.Option(None, "--workers", help="simulation processes (default: one per core, at most 2)", callback=WORKERS),
    as_json: bool = typer.Option(False, "--json", help="print gap.json"),
):
    """Simulate each trip on its logged speed (gear and lockup as logged), compare every logged
    quantity, fit every effect of the library and pairs on training trips, score them on held-out
    trips, and say which effect explains the gap and how far it shrinks.

    [bold]Examples[/]

      tcdiag gap diagnose trip1.log trip2.log trip3.log -o gap/

      tcdiag gap diagnose fixtures/candumps/*overrun_braking.log.xz --json

      tcdiag gap diagnose day.blf --dbc my_bus.dbc --effects accessory_load,payload_mass --holdout blocks
    """
    from .gap.diagnose import diagnose

    ho = holdout[0] if len(holdout) == 1 and holdout[0] in ("auto", "leave-one-out", "blocks") else [h for h in holdout if h != "auto"]
    try:
        with console.status(f"diagnosing {len(trips)} trip(s) ..."):
            from contextlib import nullcontext

            from .outdir import RunDir

            # the folder checked and locked before the diagnosis runs, its files moved in after it
            rd = RunDir(out_dir, force, "tcdiag gap diagnose " + " ".join(sys.argv[3:]),
                        expect=("gap.json", "residuals.parquet", "report.html")) if out_dir is not None else nullcontext()
            paths = None
            with rd as tmp:
                g = diagnose([str(t) for t in trips], vehicle=vehicle, effects=effects, holdout=ho, metric=metric,
                             dbc_paths=dbc or None, workers=workers)
                if tmp is not None:
                    from .jobs.gap import write_gap

                    paths = write_gap(tmp, g)
            if paths:
                paths = {k: rd.final(v) for k, v in paths.items()}
    except (TcdiagError, FileNotFoundError) as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)
    s = g.summary
    if as_json:
        out.print_json(json.dumps(s, default=float))
        return
    gp = s["gap"]
    out.print(f"[bold]{s['answer']}[/]")
    if gp["logged_wh"] is None:  # the headline channel is not logged: say what is missing, never print zeros
        miss = next((n for n in s["notes"] if n.startswith(f"metric {s['gap']['metric']}") or "cannot be computed" in n), "")
        out.print(f"  gap: {miss or 'the headline channel is not logged'}; held-out objective shrink "
                  f"{gp['objective_shrink_heldout']:.2f}")
    else:
        out.print(f"  gap ({gp['metric']}): {gp['before']:+,.0f} Wh ({gp['before_pct'] or 0:+.1f} %) -> {gp['after']:+,.0f} Wh "
                  f"({gp['after_pct'] or 0:+.1f} %); kWh/mi logged {gp['kwh_per_mile_logged']:.3f}, simulated "
                  f"{gp['kwh_per_mile_sim_before']:.3f} -> {gp['kwh_per_mile_sim_after']:.3f}")
    t = Table(title="candidates (fitted on training trips, scored on held-out ones)")
    for c in ("effect", "fitted", "held-out shrink", "accepted"):
        t.add_column(c)
    for r in s["ranking"]:
        t.add_row(r["effect"], ", ".join(f"{k}={v:.4g}" for k, v in r["params"].items()) or "-", f"{r['heldout_shrink']:.2f}",
                  "yes" if r["accepted"] else "no")
    out.print(t)
    for w in s["where"][:3]:
        out.print(f"  where: {w['by']} = {w['bin']}: {100 * w['share_of_gap']:.0f} % of the gap in {100 * w['share_of_time']:.0f} % of the time")
    for n in s["notes"]:
        out.print(f"  [yellow]note:[/] {n}")
    if paths:
        out.print(f"  wrote {paths['report']}, {paths['gap']}, {paths['residuals']}")


@gap_app.command("validate")
def gap_validate(
    cases: int = typer.Option(10, "--cases", help="withheld cases to make and diagnose", callback=_num(lo=1, hi=100000)),
    seed: int = typer.Option(0, "--seed", help="random seed of the cases"),
    cycle: List[str] = typer.Option([], "--cycle", "-c", help="cycles to draw trips from; repeat (default: the six bundled bus cycles)"),
    noise: float = typer.Option(1.0, "--noise", help="sensor-noise level (1 = typical; 0 = none)", callback=_num(lo=0, hi=100)),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset the cases vary around"),
    plant: str = typer.Option("model", "--plant", help="model: tcdiag's own vehicle model, varied per bus; independent: "
                              "a bus simulator written apart from it (tcdiag.plant, docs/plant.md)"),
    out_dir: Optional[Path] = typer.Option(None, "-o", "--out", help="write validation.json here"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
    as_json: bool = typer.Option(False, "--json", help="print the validation summary as JSON"),
):
    """The blind check: synthesize buses with a hidden effect (or none, or two), their own mass,
    rolling resistance, drag and motor losses, sensor noise and dropped frames; diagnose each
    without telling it; print the confusion matrix and the scores. With [bold]--plant independent[/]
    the buses come from a forward simulator of its own (driver, shift and lockup dynamics, inertias,
    its own loss forms, battery RC and BMS, J1939 as an ECU sends it) and some carry causes the
    library lacks, which must come out `unexplained`.

    [bold]Examples[/]

      tcdiag gap validate --cases 20 --seed 1

      tcdiag gap validate --plant independent --cases 40 --seed 7 -o validation/

      tcdiag gap validate --cases 5 --cycle cbd_bus --cycle new_york_bus --noise 2 --json
    """
    from rich.progress import Progress

    from .gap.validate import CYCLES, validate, write_validation

    if plant not in ("model", "independent"):
        _fail(TcdiagError(f"--plant {plant!r}: choose model or independent"))
    if cases < 1:
        _fail(TcdiagError(f"--cases {cases}: at least 1"))
    from contextlib import nullcontext

    from .outdir import RunDir

    try:  # the folder checked and locked before the cases run, validation.json moved in after them
        rd = RunDir(out_dir, force, " ".join(["tcdiag"] + sys.argv[1:]), expect=("validation.json",)) if out_dir else nullcontext()
        with rd as tmp, Progress(console=console, transient=True) as prog:
            task = prog.add_task("validating", total=cases)

            def tick(k, n, r):
                prog.update(task, completed=k, description=f"case {k}/{n}: {r['truth_label']} -> {r['answer_label']}")

            summ = validate(cases=cases, seed=seed, cycles=tuple(cycle) or CYCLES, noise=noise, vehicle=vehicle, progress=tick,
                            plant=plant)
            if tmp is not None:
                write_validation(summ, tmp)
    except (TcdiagError, FileNotFoundError) as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)
    if as_json:
        out.print_json(json.dumps({k: v for k, v in summ.items()}, default=float))
        return
    pct = lambda x: "—" if x is None else f"{100 * x:.0f} %"  # noqa: E731
    out.print(f"[bold]{summ['cases']} withheld cases ({plant} plant)[/]: {summ['n_single']} single, {summ['n_pair']} pairs, "
              f"{summ['n_clean']} clean, {summ['n_outside']} outside the library")
    out.print(f"  single effect ranked first {pct(summ['single_top1'])}, answered exactly {pct(summ['single_exact'])}; "
              f"both of a pair found {pct(summ['pair_both_found'])}; clean answered none {pct(summ['clean_none'])}")
    if summ["n_outside"]:
        out.print(f"  causes outside the library answered unexplained or none {pct(summ['outside_unexplained'])}")
    mh = summ["median_heldout_shrink_true_effect"]
    me = summ["median_param_rel_error"]
    out.print(f"  median held-out shrink with the true effect {pct(mh)}; parameter error median {pct(me)}, within 15 % {pct(summ['param_within_15pct'])}")
    conf = summ["confusion"]
    cols = sorted({a for row in conf.values() for a in row})
    t = Table(title="confusion (rows: hidden, columns: answer)")
    t.add_column("hidden")
    for c in cols:
        t.add_column(c, justify="right")
    for r, row in conf.items():
        t.add_row(r, *[str(row.get(c, 0)) or "" for c in cols])
    out.print(t)


# -- fleet -------------------------------------------------------------------------------

class _RichProgress:
    """The fleet's progress bars (start a stage, advance it per finished task)."""

    def __init__(self, prog):
        self.prog, self.task = prog, None

    def start(self, label, total):
        if self.task is not None:
            self.prog.update(self.task, visible=False)
        self.task = self.prog.add_task(label, total=total)

    def advance(self, r=None):
        if self.task is not None:
            self.prog.advance(self.task)


def _fleet_progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description:>14}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), console=console, transient=True)


def _print_ingest(s: dict) -> None:
    out.print(f"[bold]{s['sources']} captures[/]: {s['done']} analyzed, {s['skipped']} already in the store, "
              f"{s['failed']} failed, {s['unassigned']} without a bus ({s['executor']}, {s['seconds']:.1f} s"
              + (f", {s['bytes_ingested'] / 1e6 / max(s['ingest_seconds'], 1e-9):.1f} MB/s" if s["done"] else "") + ")")
    for f in s["failures"]:
        out.print(f"  [red]failed[/] {f['source']} ({f['stage']}): {f['message']}")
    for u in s["unassigned_sources"]:
        out.print(f"  [yellow]no bus[/] {u['source']}: {u['why']}")
    for d in s["duplicates"]:
        other = (f"; [red]assigned to {d['district']}/{d['bus']} here, to {d['same_as_district']}/{d['same_as_bus']} there[/]"
                 if (d.get("bus"), d.get("district")) != (d.get("same_as_bus"), d.get("same_as_district")) else "")
        out.print(f"  [yellow]duplicate[/] {d['source']} (same content as {d['same_as']}"
                  + (", already in the store" if d.get("stored") else "") + f"; not analyzed again{other})")
    for p in s.get("dangling_links", []):
        out.print(f"  [yellow]skipped[/] {p}: a symbolic link to nothing")
    h = s.get("healed") or {}
    for q in h.get("quarantined", []):
        out.print(f"  [red]unreadable[/] {q['path']} ({q['error']}): set aside in {q['moved_to']}")
    if h.get("states_redone"):
        out.print(f"  healed: {len(h['states_redone'])} trips whose states were missing or unreadable redone")
    if h.get("states_missing"):
        out.print(f"  [yellow]{len(h['states_missing'])} trips have no states[/] and their captures were not among the sources "
                  f"(first: {h['states_missing'][0]}); ingest them again to redo")
    if h.get("orphan_states_removed"):
        out.print(f"  healed: {h['orphan_states_removed']} states parts without a trip (an interrupted run's) removed")
    lk = s.get("lock") or {}
    if lk.get("stale"):
        st = lk["stale"]
        out.print(f"  [yellow]stale lock[/]: the run of pid {st.get('pid')} on {st.get('host')} (started {st.get('started_utc')}) "
                  "ended without releasing the store; taken over, its leftovers healed")
    if s.get("gap"):
        g = s["gap"]
        out.print(f"  gap diagnosis: {g['done']} buses diagnosed, {g['skipped']} unchanged, {g['failed']} failed")
        for b in g["buses"]:
            out.print(f"    {b['district']}/{b['bus']}: " + (b["effects"] or "") + (f" [red]{b['error']}[/]" if b["error"] else ""))


@fleet_app.command("ingest")
def fleet_ingest(
    src: List[Path] = typer.Argument(..., help="capture files or folders (recursive); DISTRICT/BUS/... unless --manifest"),
    store: Path = typer.Option(..., "--store", "-s", help="the store folder (created if new)"),
    manifest: Optional[Path] = typer.Option(None, "--manifest", "-m", help="CSV: pattern or serial -> bus, district (date optional)"),
    workers: Optional[int] = typer.Option(None, "--workers", "-w", help="worker processes (default: one per core)", callback=WORKERS),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask: tcp://host:8786, or 'local' for a LocalCluster"),
    gap: bool = typer.Option(False, "--gap", help="also run the gap diagnosis per bus over its trips"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML"),
    dbc: List[Path] = typer.Option([], "--dbc", help="DBC file; repeat (default: the bundled DBCs)"),
    rate: float = typer.Option(20.0, "--rate", help="analysis grid, Hz (above 0, at most 1000)", callback=RATE_HZ),
    signal_map: Optional[Path] = typer.Option(None, "--signal-map", help="TOML: canonical name = DBC signal (J1939 maps by SPN without it)"),
    wait: bool = typer.Option(False, "--wait", help="when another ingest holds the store, wait for it instead of stopping"),
    as_json: bool = typer.Option(False, "--json", help="print the run summary as JSON"),
):
    """Decode and analyze every capture once into a Parquet store (skips what is done, redoes what
    changed, records what fails and goes on). Parallel on a local process pool, or on Dask.

    [bold]Examples[/]

      tcdiag fleet ingest /data/loggers --store fleet-store

      tcdiag fleet ingest day1/ day2/ --store fleet-store --manifest fleet.csv --gap

      tcdiag fleet ingest /data/loggers --store /shared/store --scheduler tcp://10.0.0.5:8786

      tcdiag fleet ingest /data/loggers --store fleet-store --wait   # a cron job: queue behind a running ingest
    """
    from .fleet.ingest import default_settings, ingest

    settings = default_settings(vehicle=None if vehicle == DEFAULT_VEHICLE else vehicle, dbc=dbc, rate_hz=rate, signal_map=signal_map)
    try:
        with _fleet_progress() as prog:
            s = ingest([str(p) for p in src], store, manifest=manifest, workers=workers, scheduler=scheduler, gap=gap,
                       settings=settings, progress=_RichProgress(prog), wait=wait,
                       on_wait=lambda who: console.print(f"waiting for the ingest running on {store} ({who})"))
    except (TcdiagError, FileNotFoundError, OSError) as e:
        _fail(e)
    except KeyboardInterrupt:
        _interrupted(what=f"{store} keeps every capture finished so far (each written whole or not at all); "
                          "the same command again goes on from there")
    if as_json:
        out.print_json(json.dumps(s, default=float))
    else:
        _print_ingest(s)
    g = s.get("gap") or {}
    if s["failed"] or g.get("failed"):
        console.print(f"[bold red]error:[/] {s['failed']} of {s['sources']} captures failed"
                      + (f", {g['failed']} gap diagnoses failed" if g.get("failed") else "")
                      + f" (recorded in {escape(str(store))}: tcdiag fleet status lists them); the others are in the store")
        raise typer.Exit(1)


@fleet_app.command("report")
def fleet_report(
    store: Path = typer.Argument(..., help="the store folder"),
    out_dir: Path = typer.Option(Path("fleet-report"), "-o", "--out", help="output folder"),
    district: List[str] = typer.Option([], "--district", "-d", help="only this district; repeat"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
    as_json: bool = typer.Option(False, "--json", help="print the rankings as JSON"),
):
    """One self-contained HTML per district (buses ranked by kWh/mi, converter-loss and engine-braking
    shares, weekly trends, the buses that stand out and what the gap diagnosis says) plus an index,
    with the tables as CSV beside them. Reads only the store.

    [bold]Examples[/]

      tcdiag fleet report fleet-store -o report/

      tcdiag fleet report fleet-store --district lincoln --json
    """
    from .fleet.report import report

    from .outdir import RunDir

    try:
        rd = RunDir(out_dir, force, "tcdiag fleet report " + " ".join(sys.argv[3:]), expect=("index.html", "districts.csv"))
        with rd as tmp, _fleet_progress() as prog:
            r = report(store, tmp, districts=district or None, progress=_RichProgress(prog))
        r["index"], r["files"] = rd.final(r["index"]), [rd.final(f) for f in r["files"]]
    except (TcdiagError, FileNotFoundError) as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)
    for p in r.get("unreadable", []):
        console.print(f"[red]unreadable[/] {p['path']} ({p['error']}): left out; the next ingest sets it aside and redoes its captures")
    if as_json:
        out.print_json(json.dumps({"index": r["index"], "districts": [{k: v for k, v in d.items()} for d in r["districts"]]},
                                  default=float))
        return
    from .fleet.report import TOP, _names

    for d in r["districts"]:
        top = ", ".join(f"{b['bus']} {b['pack_kwh_per_mile']:.3f}" if b["pack_kwh_per_mile"] is not None else b["bus"]
                        for b in d["buses_table"][:TOP])
        out.print(f"[bold]{d['district']}[/]: {d['buses']} buses, {d['trips']:,} trips; highest kWh/mi: {top}"
                  + (" …" if d["buses"] > TOP else "")
                  + (f"; stand out ({d['stand_out']}): {_names(d['stand_out_buses'])}" if d["stand_out_buses"] else "; none stands out"))
    out.print(f"  wrote {r['index']} and {len(r['files']) - 1} more files")


@fleet_app.command("status")
def fleet_status(
    store: Path = typer.Argument(..., help="the store folder"),
    as_json: bool = typer.Option(False, "--json", help="print as JSON"),
):
    """What the store holds: trips and buses per district, captures that failed (file, stage, message).

    [bold]Example[/]

      tcdiag fleet status fleet-store
    """
    from .fleet.ingest import status

    try:
        s = status(store)
    except (TcdiagError, FileNotFoundError, OSError) as e:
        _fail(e)
    if as_json:
        out.print_json(json.dumps(s, default=float))
        return
    out.print(f"[bold]{s['store']}[/]: {s['trips']:,} trips of {s['buses']} buses; {s['failed']} captures failed; "
              f"{s['gap_diagnoses']} gap diagnoses ({s['gap_failed']} failed); {s['runs']} ingest runs")
    if s.get("ingest_running"):
        h = s["ingest_running"]
        out.print(f"  [yellow]an ingest is running[/] (pid {h.get('pid')} on {h.get('host')}, since {h.get('started_utc')}); "
                  "this is the store as it was when read")
    for k, d in s["districts"].items():
        out.print(f"  {k}: {d['buses']} buses, {d['trips']:,} trips, {d['miles']:,.1f} mi, {d['hours']:,.1f} h")
    for p in s.get("unreadable", []):
        out.print(f"  [red]unreadable[/] {p['path']} ({p['error']}): the next ingest sets it aside and redoes its captures")
    if s.get("states_missing"):
        out.print(f"  [yellow]{s['states_missing']} trips have no states[/] (a part deleted or unreadable): the next ingest of "
                  "their captures redoes them")
    for q in s.get("quarantined", [])[-10:]:
        out.print(f"  set aside {q['utc']}: {q['path']} ({q['error']}) -> {q['moved_to']}; {q['consequence']}")
    if s["last_run"]:
        lr = s["last_run"]
        out.print(f"  last run {lr['started_utc']}: done {lr['done']}, skipped {lr['skipped']}, failed {lr['failed']}, "
                  f"without a bus {lr['unassigned']} ({lr['executor']}, {lr['seconds']:.1f} s)")
    for e in s["errors"]:
        out.print(f"  [red]failed[/] {e['source']} ({e['stage']}): {e['message']}")


@fleet_app.command("demo")
def fleet_demo(
    out_dir: Path = typer.Option(Path("fleet-demo"), "-o", "--out", help="output folder (captures/, store/, report/)"),
    gap: bool = typer.Option(True, "--gap/--no-gap", help="run the gap diagnosis per bus"),
    workers: Optional[int] = typer.Option(None, "--workers", "-w", help="worker processes (default: one per core)", callback=WORKERS),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask: tcp://host:8786, or 'local'"),
    seed: int = typer.Option(11, "--seed", help="random seed of the synthetic fleet"),
):
    """A small synthetic fleet (2 districts x 3 buses x 3 days, three buses with a hidden effect:
    engine braking, extra accessories, an aged pack), ingested and reported.

    [bold]Examples[/]

      tcdiag fleet demo -o fleet-demo

      tcdiag fleet demo --no-gap --scheduler local
    """
    from .fleet.demo import make_fleet
    from .fleet.ingest import ingest
    from .fleet.report import report

    from .outdir import OutputDirError

    out_dir = Path(out_dir)
    if (out_dir / "store").exists():
        _fail(TcdiagError(f"{out_dir / 'store'} exists: remove {out_dir} or choose another -o"))
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):  # it makes a store: a new or empty folder only
        _fail(OutputDirError(f"-o {out_dir}: " + ("is a file" if not out_dir.is_dir() else "is not empty")
                             + "; fleet demo writes captures/, store/ and report/ into a new or empty folder"))
    try:
        with _fleet_progress() as prog:
            p = _RichProgress(prog)
            fl = make_fleet(out_dir, seed=seed, workers=workers, progress=p)
            s = ingest([fl["captures"]], out_dir / "store", workers=workers, scheduler=scheduler, gap=gap, progress=p)
        r = report(out_dir / "store", out_dir / "report")
    except (TcdiagError, FileNotFoundError, OSError) as e:
        _fail(e)
    _print_ingest(s)
    truth = {(b["district"], b["bus"]): b["effects"] for b in fl["truth"]["buses"]}
    for d in r["districts"]:
        out.print(f"[bold]{d['district']}[/] ranked by kWh/mi:")
        for b in d["buses_table"]:
            hid = truth.get((d["district"], b["bus"])) or ["none"]
            out.print(f"  {b['rank']}. {b['bus']}: {b['pack_kwh_per_mile']:.3f} kWh/mi ({b['vs_district_pct']:+.0f} %)"
                      + (f"; gap: {b['gap_effects']}" if b["gap_effects"] else "") + f"   [dim](hidden: {', '.join(hid)})[/]")
    out.print(f"  wrote {r['index']}")


def main():
    """The console entry point: typer's app; an interrupt outside a command's own handling is one line."""
    from . import _tuning

    _tuning.FAST_CLI = True  # this process is the command's own: see decode.dbc._import_cantools
    _tuning.tune_malloc()  # the command's own process (never a library caller's): see tcdiag._tuning
    install_signal_handlers()
    try:
        _run_app()
    finally:
        # the command has finished (its outputs moved in, or its error said): an interrupt during the
        # interpreter's exit (joining threads, closing the worker pool) can no longer change the result
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_IGN)


def _run_app() -> None:
    """typer's app in non-standalone mode: every way a command ends becomes one line and a status."""
    cx = sys.modules[typer.BadParameter.__module__]  # the click typer runs on (its own copy since typer 0.22)
    try:
        rc = app(standalone_mode=False)
    except cx.NoArgsIsHelpError as e:  # `tcdiag` alone: its help (printed already)
        sys.exit(e.exit_code)
    except cx.ClickException as e:  # a usage error: one line, like every other error
        ctx = getattr(e, "ctx", None)
        hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
        console.print("[bold red]error:[/] " + escape(" ".join(e.format_message().split())) + escape(hint))
        sys.exit(e.exit_code)
    except typer.Abort:
        word, code = _stop_word()
        console.print(f"[yellow]{word}[/]")
        sys.exit(code)
    except TcdiagError as e:
        console.print(f"[bold red]error:[/] {escape(str(e))}")
        sys.exit(2)
    except KeyboardInterrupt:
        word, code = _stop_word()
        console.print(f"[yellow]{word}[/]")
        sys.exit(code)
    except OSError as e:  # the system refused: permission, a full disk, a file-size limit, ...
        console.print(f"[bold red]error:[/] {escape(os_error_line(e))}")
        sys.exit(2)
    except MemoryError:
        console.print("[bold red]error:[/] out of memory (a smaller capture, a lower --rate, or more memory)")
        sys.exit(2)
    # typer turns an interrupt inside a command into exit status 130 without a word: say it once
    if rc == 130 and not _SAID["interrupted"]:
        word, rc = _stop_word()
        console.print(f"[yellow]{word}[/]")
    sys.exit(rc if isinstance(rc, int) else 0)


_EXIT = {"code": 0}


def run():
    """The ``tcdiag`` console script: :func:`main`, then the process ends without the interpreter's
    teardown. After the threads are joined and every atexit handler has run (the worker pool shut
    down), stdout and stderr are flushed and the process leaves with the command's status: freeing
    a decode's gigabyte of arrays object by object and clearing every module cost 0.04-0.06 s of
    each 4M-frame run. Every output is complete by then: files are closed and moved in by the
    command itself (tcdiag.outdir.RunDir)."""
    import atexit

    atexit.register(_leave)  # registered first: runs last
    try:
        main()
    except SystemExit as e:
        _EXIT["code"] = e.code
        raise
    except KeyboardInterrupt:
        _EXIT["code"] = 130
        raise
    except BaseException:  # the interpreter prints the traceback before the atexit handlers run
        _EXIT["code"] = 1
        raise


def _leave() -> None:
    code = _EXIT["code"]
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except Exception:
        return  # a closed or broken stream: let the interpreter finish as usual
    if code is None:
        code = 0
    elif not isinstance(code, int):
        return  # sys.exit("message"): the interpreter prints it
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
