"""`tcdiag analyze`: a capture's converter states, engine braking, ledger, figures and report."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from ..defaults import DEFAULT_GEOMETRY, DEFAULT_VEHICLE
from ..errors import TcdiagError
from ._shared import RATE_HZ, WORKERS, _fail, _fail_write, _interrupted, _run_batch, app, console, out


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
    from ..jobs.analyze import run_analyze
    from ..outdir import RunDir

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
