"""`tcdiag decode` and `tcdiag info`: a capture into Parquet signals; what a capture holds."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.markup import escape
from rich.table import Table

from ..errors import TcdiagError
from ._shared import RATE_HZ, WORKERS, _fail, _fail_write, _interrupted, _num, _run_batch, app, console, out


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
    from ..jobs.decode import decode_to
    from ..outdir import RunDir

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
    from ..jobs.decode import capture_info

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
