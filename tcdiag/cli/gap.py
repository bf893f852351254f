"""`tcdiag gap diagnose | validate | calibrate`: the sim-to-real gap, its blind check and a district's baseline."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from ..defaults import DEFAULT_VEHICLE
from ..errors import TcdiagError
from ._shared import WORKERS, _fail, _fail_write, _interrupted, _num, app, console, out

gap_app = typer.Typer(help="The sim-to-real gap: where model and bus disagree, which unmodelled effect explains it, checked blind.",
                      no_args_is_help=True)
app.add_typer(gap_app, name="gap")


@gap_app.command("diagnose")
def gap_diagnose(
    trips: List[Path] = typer.Argument(..., help="captures of one bus (any supported format); one is allowed (time folds)"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML the model starts from"),
    effects: str = typer.Option("all", "--effects", help="candidate effects: all, or names separated by commas"),
    holdout: List[str] = typer.Option(["auto"], "--holdout", help="auto (= blocks: four time folds of every trip) | leave-one-out (whole trips) | blocks | a trip file to hold out (repeat)"),
    metric: str = typer.Option("battery_energy", "--metric", help="headline quantity: battery_energy or motor_energy"),
    dbc: List[Path] = typer.Option([], "--dbc", help="DBC file; repeat (default: the bundled DBCs)"),
    out_dir: Optional[Path] = typer.Option(None, "-o", "--out", help="write gap.json, residuals.parquet and report.html here"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
    workers: Optional[int] = typer.Option(None, "--workers", help="simulation processes (default: one per core, at most 2)", callback=WORKERS),
    floor: bool = typer.Option(True, "--floor/--no-floor", help="with a --vehicle from `gap calibrate`: judge answers by the "
                               "objective above the type's floor (its calibration.json)"),
    correction: bool = typer.Option(True, "--correction/--no-correction", help="with a --vehicle from `gap calibrate`: subtract "
                                    "the type's model correction (its calibration.json) from every simulation's residuals"),
    fit_form: bool = typer.Option(True, "--fit-form/--no-fit-form", help="without a --vehicle from `gap calibrate`: fit the "
                                  "type's model form (converter capacity, inverter loss linear in torque, the pack's RC branch) on these trips first"),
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
    from ..gap.diagnose import diagnose

    ho = holdout[0] if len(holdout) == 1 and holdout[0] in ("auto", "leave-one-out", "blocks") else [h for h in holdout if h != "auto"]
    try:
        with console.status(f"diagnosing {len(trips)} trip(s) ..."):
            from contextlib import nullcontext

            from ..outdir import RunDir

            # the folder checked and locked before the diagnosis runs, its files moved in after it
            rd = RunDir(out_dir, force, "tcdiag gap diagnose " + " ".join(sys.argv[3:]),
                        expect=("gap.json", "residuals.parquet", "report.html")) if out_dir is not None else nullcontext()
            paths = None
            with rd as tmp:
                g = diagnose([str(t) for t in trips], vehicle=vehicle, effects=effects, holdout=ho, metric=metric,
                             dbc_paths=dbc or None, workers=workers, floor="auto" if floor else None,
                             correction="auto" if correction else None, form="auto" if fit_form else None)
                if tmp is not None:
                    from ..jobs.gap import write_gap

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
    above = any(r.get("heldout_shrink_above_floor") is not None for r in s["ranking"])
    helped = any(r.get("heldout_shrink_helped") is not None for r in s["ranking"])
    for c in ("effect", "fitted", "held-out shrink") + (("above the type's floor",) if above else ()) \
            + (("ranked by: with the bands' help",) if helped else ()) + ("accepted",):
        t.add_column(c)
    for r in s["ranking"]:
        t.add_row(r["effect"], ", ".join(f"{k}={v:.4g}" for k, v in r["params"].items()) or "-", f"{r['heldout_shrink']:.2f}",
                  *((f"{r['heldout_shrink_above_floor']:.2f}",) if above else ()),
                  *((f"{r['heldout_shrink_helped']:.2f}" if r.get("heldout_shrink_helped") is not None else "-",) if helped else ()),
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
                              "a bus simulator written apart from it (tcdiag.plant, docs/plant.md); independent-b: a second "
                              "one, written apart from both (tcdiag.plantb, docs/plantb.md)"),
    district: int = typer.Option(0, "--district", help="calibrate on this many clean buses of the plant first and diagnose "
                                 "every case against the calibrated vehicle (gap calibrate; 0: the preset)", callback=_num(lo=0, hi=1000)),
    holdout: str = typer.Option("auto", "--holdout", help="the diagnosis's held-out scheme: auto (= blocks) | leave-one-out | blocks"),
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

      tcdiag gap validate --plant independent --cases 40 --seed 7 --district 5

      tcdiag gap validate --plant independent-b --cases 40 --seed 3

      tcdiag gap validate --cases 5 --cycle cbd_bus --cycle new_york_bus --noise 2 --json
    """
    from rich.progress import Progress

    from ..gap.validate import CYCLES, validate, write_validation

    if plant not in ("model", "independent", "independent-b"):
        _fail(TcdiagError(f"--plant {plant!r}: choose model, independent or independent-b"))
    if holdout not in ("auto", "leave-one-out", "blocks"):
        _fail(TcdiagError(f"--holdout {holdout!r}: choose auto, leave-one-out or blocks"))
    if district in (1, 2):
        _fail(TcdiagError(f"--district {district}: a calibration needs at least 3 buses (or 0 for the preset)"))
    if cases < 1:
        _fail(TcdiagError(f"--cases {cases}: at least 1"))
    from contextlib import nullcontext

    from ..outdir import RunDir

    try:  # the folder checked and locked before the cases run, validation.json moved in after them
        rd = RunDir(out_dir, force, " ".join(["tcdiag"] + sys.argv[1:]), expect=("validation.json",)) if out_dir else nullcontext()
        with rd as tmp, Progress(console=console, transient=True) as prog:
            task = prog.add_task("validating", total=cases)

            def tick(k, n, r):
                prog.update(task, completed=k, description=f"case {k}/{n}: {r['truth_label']} -> {r['answer_label']}")

            summ = validate(cases=cases, seed=seed, cycles=tuple(cycle) or CYCLES, noise=noise, vehicle=vehicle, progress=tick,
                            plant=plant, district=district, holdout=holdout)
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
    out.print(f"  single effect ranked first {pct(summ['single_top1'])}, answered exactly {pct(summ['single_exact'])}, "
              f"named wrongly {pct(summ.get('single_named_wrong'))}, not named for a tie with its lookalike "
              f"{pct(summ.get('single_tie_with_truth'))}; both of a pair found {pct(summ['pair_both_found'])}; "
              f"clean answered none {pct(summ['clean_none'])}")
    if summ["n_outside"]:
        out.print(f"  causes outside the library answered unexplained or none {pct(summ['outside_unexplained'])}")
    mh = summ["median_heldout_shrink_true_effect"]
    me = summ["median_param_rel_error"]
    mf = summ.get("median_heldout_shrink_true_effect_above_floor")
    mg = summ.get("median_heldout_gap_shrink_true_effect")
    out.print(f"  median held-out shrink with the true effect {pct(mh)}" + (f" ({pct(mf)} of what lies above the type's floor)" if mf is not None else "")
              + (f", of the energy gap {pct(mg)}" if mg is not None else "")
              + (f" ({pct(summ['median_heldout_gap_shrink_true_effect_on_energy'])} over the {summ['n_single_on_energy']} "
                 "whose effect acts on that energy)" if summ.get("median_heldout_gap_shrink_true_effect_on_energy") is not None else "")
              + f"; parameter error median {pct(me)}, within 15 % {pct(summ['param_within_15pct'])}")
    conf = summ["confusion"]
    cols = sorted({a for row in conf.values() for a in row})
    t = Table(title="confusion (rows: hidden, columns: answer)")
    t.add_column("hidden")
    for c in cols:
        t.add_column(c, justify="right")
    for r, row in conf.items():
        t.add_row(r, *[str(row.get(c, 0)) or "" for c in cols])
    out.print(t)


@gap_app.command("calibrate")
def gap_calibrate(
    trips: List[Path] = typer.Argument(..., help="captures of several buses of one type (grouped by the bus their sidecar names, else by folder)"),
    vehicle: str = typer.Option(DEFAULT_VEHICLE, "--vehicle", help="vehicle preset or TOML to calibrate"),
    dbc: List[Path] = typer.Option([], "--dbc", help="DBC file; repeat (default: the bundled DBCs)"),
    out_dir: Path = typer.Option(..., "-o", "--out", help="write vehicle.toml and calibration.json here"),
    force: bool = typer.Option(False, "--force", help="write into a non-empty folder no tcdiag run wrote"),
    workers: Optional[int] = typer.Option(None, "--workers", help="simulation processes (default: one per core, at most 2)", callback=WORKERS),
    correction: bool = typer.Option(True, "--correction/--no-correction", help="also learn the type's model correction "
                                    "(the part of the model's form error its buses share)"),
    as_json: bool = typer.Option(False, "--json", help="print calibration.json"),
):
    """Calibrate the model on a district's buses of one type: the baseline each bus is diagnosed against.

    Fits mass, rolling resistance, drag, base load, pack resistance, motor losses and axle ratio per
    bus on all its trips, takes the median over the buses (a minority with a real effect does not
    move it) and writes the calibrated vehicle, which `gap diagnose --vehicle` takes. Then learns
    the type's model correction (what the model's form gets wrong alike on every bus, chosen bus-out)
    and measures the type's objective floor; both go into calibration.json beside the vehicle, and
    `gap diagnose` reads them. At least three buses.

    [bold]Examples[/]

      tcdiag gap calibrate district/*/*.log -o cal/

      tcdiag gap diagnose district/bus-07/*.log --vehicle cal/vehicle.toml -o gap-07/
    """
    from ..gap.calibrate import CalibrationError, calibrate, group_by_bus, write_calibration

    buses = group_by_bus(trips)
    try:
        from ..outdir import RunDir

        rd = RunDir(out_dir, force, " ".join(["tcdiag"] + sys.argv[1:]), expect=("vehicle.toml", "calibration.json"))
        with rd as tmp, console.status(f"calibrating on {len(buses)} bus(es), {len(trips)} trip(s) ..."):
            veh, report = calibrate(buses, vehicle=vehicle, dbc_paths=dbc or None, workers=workers, correction=correction)
            paths = write_calibration(veh, report, tmp)
        paths = {k: rd.final(v) for k, v in paths.items()}
    except (TcdiagError, CalibrationError, FileNotFoundError) as e:
        _fail(e)
    except OSError as e:
        _fail_write(e, out_dir)
    except KeyboardInterrupt:
        _interrupted(out_dir)
    if as_json:
        out.print_json(json.dumps(report, default=float))
        return
    t = Table(title=f"{report['vehicle']} calibrated on {report['buses']} buses (median over buses)")
    for c in ("parameter", "preset", "calibrated", "unit"):
        t.add_column(c)
    for n, v in report["values"].items():
        t.add_row(f"{n} ({report['params'][n]})", f"{report['preset'][n]:.4g}", f"{v:.4g}", report["units"][n])
    out.print(t)
    corr = report.get("correction")
    if corr:
        rm = [v for v in corr["removed_loo"].values() if v is not None]
        out.print(f"  model correction on {', '.join(corr['ridge']) or 'no channel'}: removes {min(rm):.0%}-{max(rm):.0%} of a "
                  "bus's objective when fitted on the other buses" if rm else "  model correction: none")
    out.print(f"  wrote {paths['vehicle']}, {paths['calibration']}")
