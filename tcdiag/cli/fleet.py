"""`tcdiag fleet ingest | report | status | demo`: every capture of every bus into one store, reports per district."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.markup import escape

from ..defaults import DEFAULT_VEHICLE
from ..errors import TcdiagError
from ._shared import RATE_HZ, WORKERS, _fail, _fail_write, _interrupted, app, console, out

fleet_app = typer.Typer(help="Fleet batch: every capture of every bus into one Parquet store, a report per school district.",
                        no_args_is_help=True)
app.add_typer(fleet_app, name="fleet")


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
        for d, c in (g.get("calibrated") or {}).items():
            out.print(f"    district {d}: its {c['buses']} buses calibrated the type (STORE/calibration/); "
                      "its buses diagnosed against it")
        for d, why in (g.get("calibration_failed") or {}).items():
            out.print(f"    district {d}: not calibrated ({why}); its buses diagnosed against the preset")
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
    gap_baseline: str = typer.Option("preset", "--gap-baseline",
                                     help="what each bus is diagnosed against: preset (--vehicle) or district (each district "
                                          "of 3+ buses calibrated on its own buses first, as gap calibrate)"),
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

      tcdiag fleet ingest /data/loggers --store fleet-store --gap --gap-baseline district

      tcdiag fleet ingest /data/loggers --store /shared/store --scheduler tcp://10.0.0.5:8786

      tcdiag fleet ingest /data/loggers --store fleet-store --wait   # a cron job: queue behind a running ingest
    """
    from ..fleet.ingest import default_settings, ingest

    settings = default_settings(vehicle=None if vehicle == DEFAULT_VEHICLE else vehicle, dbc=dbc, rate_hz=rate, signal_map=signal_map)
    if gap_baseline not in ("preset", "district"):
        _fail(TcdiagError(f"--gap-baseline {gap_baseline!r}: choose preset or district"))
    if gap_baseline != "preset" and not gap:
        _fail(TcdiagError("--gap-baseline needs --gap"))
    try:
        with _fleet_progress() as prog:
            s = ingest([str(p) for p in src], store, manifest=manifest, workers=workers, scheduler=scheduler,
                       gap=(gap_baseline if gap and gap_baseline == "district" else gap),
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
    from ..fleet.report import report

    from ..outdir import RunDir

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
    from ..fleet.report import TOP, _names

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
    from ..fleet.ingest import status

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
    from ..fleet.demo import make_fleet
    from ..fleet.ingest import ingest
    from ..fleet.report import report

    from ..outdir import InPlaceDir

    out_dir = Path(out_dir)
    try:  # written in place (the store records where its captures are), a new or empty folder only (tcdiag.outdir)
        with InPlaceDir(out_dir, " ".join(["tcdiag"] + sys.argv[1:]),
                        "fleet demo writes captures/, store/ and report/ into a new or empty folder"):
            with _fleet_progress() as prog:
                p = _RichProgress(prog)
                fl = make_fleet(out_dir, seed=seed, workers=workers, progress=p)
                s = ingest([fl["captures"]], out_dir / "store", workers=workers, scheduler=scheduler, gap=gap, progress=p)
            r = report(out_dir / "store", out_dir / "report")
    except (TcdiagError, FileNotFoundError, OSError) as e:
        _fail(e)
    except KeyboardInterrupt:
        _interrupted(out_dir)
    _print_ingest(s)
    truth = {(b["district"], b["bus"]): b["effects"] for b in fl["truth"]["buses"]}
    for d in r["districts"]:
        out.print(f"[bold]{d['district']}[/] ranked by kWh/mi:")
        for b in d["buses_table"]:
            hid = truth.get((d["district"], b["bus"])) or ["none"]
            out.print(f"  {b['rank']}. {b['bus']}: {b['pack_kwh_per_mile']:.3f} kWh/mi ({b['vs_district_pct']:+.0f} %)"
                      + (f"; gap: {b['gap_effects']}" if b["gap_effects"] else "") + f"   [dim](hidden: {', '.join(hid)})[/]")
    out.print(f"  wrote {r['index']}")
