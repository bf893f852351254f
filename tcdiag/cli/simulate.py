"""`tcdiag simulate` and `tcdiag synth`: the bus on a drive cycle; a synthetic capture of it."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from ..defaults import DEFAULT_VEHICLE
from ..errors import TcdiagError
from ..units import WH_PER_KWH
from ._shared import _fail, _fail_write, _interrupted, _num, app, console, out


@app.command()
def simulate(
    cycle: str = typer.Option("wvu_suburban", "--cycle", "-c", help="bundled cycle name or CSV (time_s, speed_mph)"),
    trace: Optional[Path] = typer.Option(None, "--trace", help="drive the bus with the vehicle speed logged in this capture instead"),
    effect: List[str] = typer.Option([], "--effect", "-e", help="effect to switch on, e.g. engine_braking or payload_mass:kg=3000; repeat"),
    compare_effect: Optional[str] = typer.Option(None, "--compare", help="run the baseline and the baseline plus this effect, both formulations"),
    formulation: str = typer.Option("physical", "--formulation", help="physical (engine-converter balance) or seed (ADVISOR known-turbine)"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML file"),
    ambient: Optional[float] = typer.Option(None, "--ambient", help="air temperature (°C) of the run, for hvac_ambient"),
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

      tcdiag simulate --cycle new_york_bus -e hvac_ambient:w_per_k=400 --ambient 33
    """
    from ..vehicle.compare import compare as run_compare
    from ..vehicle.model import simulate as run_sim

    try:
        hvac = any(e.split(":")[0].strip() == "hvac_ambient" for e in list(effect) + [compare_effect or ""])
        if hvac and ambient is None:
            raise TcdiagError("hvac_ambient draws by the air temperature: give it with --ambient C (°C), e.g. --ambient 33")
        if ambient is not None and compare_effect:
            raise TcdiagError("--ambient is for a single run, not with --compare")
        if trace is not None:
            from ..decode import cycle_from_capture

            cycle = cycle_from_capture(trace)
        if compare_effect:
            res = run_compare(cycle, compare_effect, base_effects=effect, vehicle=vehicle)
            if out_dir is not None:
                from ..jobs.simulate import COMPARE_FILES, write_compare

                with _run_dir(out_dir, force, COMPARE_FILES) as tmp:
                    write_compare(tmp, res)
                console.print(f"wrote {out_dir / 'compare.json'} (both formulations, baseline and + {compare_effect}, full ledgers)")
            if as_json:
                out.print_json(json.dumps(res, default=float))
                return
            _print_compare(res)
            return
        r = run_sim(cycle, vehicle, effects=effect, formulation=formulation, ambient_c=ambient)
        if out_dir is not None:
            from ..jobs.simulate import SIMULATION_FILES, write_simulation

            with _run_dir(out_dir, force, SIMULATION_FILES) as tmp:
                write_simulation(tmp, r)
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


def _run_dir(out_dir, force: bool, expect):
    """The output folder of ``simulate -o`` (tcdiag.outdir): written whole or not at all."""
    from ..outdir import RunDir

    return RunDir(out_dir, force, " ".join(["tcdiag"] + sys.argv[1:]), expect=expect)


def _print_ledger(L: dict) -> None:
    out.print(f"[bold]{L['cycle']}[/] · {L['vehicle']} · {L['formulation']} · effects: {', '.join(L['effects']) or 'none (baseline)'}")
    out.print(f"  {L['distance_mi']:.2f} mi in {L['duration_s']:.0f} s; battery {L['battery_energy_wh'] / WH_PER_KWH:.2f} kWh at the "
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
    from ..outdir import RunFiles
    from ..synth.capture import synth_capture, truth_names

    out_path = Path(out_path)
    try:  # the capture and its truth files staged, moved in when whole (tcdiag.outdir)
        with RunFiles(out_path, truth_names(out_path.name, truth_trace), " ".join(["tcdiag"] + sys.argv[1:])) as tmp:
            res = synth_capture(cycle, tmp / out_path.name, effects=effect, formulation=formulation, vehicle=vehicle, seed=seed,
                                jitter_ms=jitter_ms, drop_rate=drop_rate, na_rate=na_rate, bus=bus, district=district, date=date,
                                truth_trace=truth_trace)
    except (TcdiagError, FileNotFoundError, ValueError) as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_path)
    except KeyboardInterrupt:
        _interrupted(out_path)
    out.print(f"wrote {out_path} ({res['frames']} frames) and {out_path.with_name(Path(res['truth']).name)}")
