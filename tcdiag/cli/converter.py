"""`tcdiag converter solve | curves`: one operating point of the converter, its characteristic curves."""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from ..defaults import DEFAULT_GEOMETRY
from ..errors import TcdiagError
from ..units import rpm_to_rad_s
from ._shared import _fail, _fail_write, _interrupted, _num, app, out

converter_app = typer.Typer(help="The torque converter model: curves, coefficient tables, single operating points.",
                            no_args_is_help=True)
app.add_typer(converter_app, name="converter")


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
    return rpm_to_rad_s(v) if m.group(2).lower() == "rpm" else v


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
    from ..converter.tables import solve_point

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
    from ..converter.tables import coefficient_comparison
    from ..jobs.converter import write_curves

    from ..outdir import RunDir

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
